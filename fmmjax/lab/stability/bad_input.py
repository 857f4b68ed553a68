"""Bad-input cases: every malformed argument of :func:`fmmjax.gravity`,
:func:`fmmjax.direct_gravity`, :mod:`fmmjax.sph` and :func:`fmmjax.simulate` (non-finite or
negative values, wrong shapes, lengths and dtypes, parameters out of range) must raise a
ValueError or TypeError naming the argument before JAX traces or compiles anything; a NaN made
inside ``jit`` is reported by :func:`fmmjax.solver.checked_gravity` (``checkify``)."""
from __future__ import annotations

import functools
import traceback

import numpy as np

from .common import standard_configuration
from .registry import BAD_INPUT, case

_COMPILE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "traces",
                   "/jax/core/compile/backend_compile_duration": "compiles"}


class count_compiles:
    """Context manager counting jaxpr traces and XLA backend compiles inside it (``.traces``,
    ``.compiles``), via ``jax.monitoring`` duration events."""

    def __enter__(self):
        import jax

        self.traces = self.compiles = 0

        def listener(event, duration, **kwargs):
            kind = _COMPILE_EVENTS.get(event)
            if kind is not None:
                setattr(self, kind, getattr(self, kind) + 1)

        self._listener = listener
        jax.monitoring.register_event_duration_secs_listener(listener)
        return self

    def __exit__(self, *exc):
        import jax

        jax.monitoring.unregister_event_duration_listener(self._listener)
        return False


def expect_error(call, exc, match):
    """Run ``call``; passed when it raises ``exc`` whose message contains ``match`` and no jaxpr
    was traced and nothing compiled before the error (and no frame of the traceback is inside
    jax)."""
    with count_compiles() as c:
        try:
            call()
        except exc as err:
            msg = str(err).splitlines()[0]
            # raised before any jax transformation: no frame of the traceback inside jax
            in_jax = any("/jax/" in f.filename for f in traceback.extract_tb(err.__traceback__))
            good = match in str(err) and c.traces == 0 and c.compiles == 0 and not in_jax
            return good, (f"{type(err).__name__}: {msg[:90]} ({c.traces} traces, "
                          f"{c.compiles} compiles{', raised inside jax' if in_jax else ''})")
        except Exception as err:  # noqa: BLE001
            return False, f"wrong error {type(err).__name__}: {str(err)[:90]}"
    return False, f"no error ({c.traces} traces, {c.compiles} compiles)"


def bad_gravity(mutate, exc, match, fn="gravity", **kw):
    """:func:`fmmjax.gravity` (or ``fn="direct"``: :func:`fmmjax.direct_gravity`) on 20
    standard particles whose arguments ``mutate`` changed, with the keyword arguments ``kw``:
    :func:`expect_error`."""
    from ... import direct_gravity, gravity

    pos, m, h = standard_configuration(20, seed=7)
    args = {"positions": pos, "masses": m, "h": h}
    mutate(args)
    f = gravity if fn == "gravity" else direct_gravity
    return expect_error(lambda: f(args["positions"], args["masses"], args["h"], **kw),
                        exc, match)


def set_argument(key, value):
    """A mutation of the argument dict: ``args[key]`` replaced by ``value(args[key])`` (or by
    ``value`` itself when it is not callable)."""
    def mutate(args):
        args[key] = value(args[key]) if callable(value) else value
    return mutate


def with_value(idx, value):
    """A function returning a copy of its array with element ``idx`` set to ``value``."""
    def f(a):
        a = np.array(a, copy=True)
        a[idx] = value
        return a
    return f


def leave_arguments(args):
    """The mutation that changes nothing (the bad input is a keyword argument)."""


def bad_sph(which, exc, match):
    """:func:`fmmjax.sph.density` (``which`` = density-nan, density-h, density-shape) or
    :func:`fmmjax.sph.hydro_accelerations` (hydro-rho, hydro-v, hydro-params) on 20 standard
    particles with one bad argument: :func:`expect_error`."""
    from ... import sph

    pos, m, h = standard_configuration(20, seed=8)
    if which.startswith("density"):
        args = dict(positions=pos, masses=m, h_guess=h * 4)
        if which == "density-nan":
            args["positions"] = with_value((3, 1), np.nan)(pos)
        elif which == "density-h":
            args["h_guess"] = -args["h_guess"]
        elif which == "density-shape":
            args["masses"] = m[:-1]
        return expect_error(lambda: sph.density(**args), exc, match)
    v = np.zeros_like(pos)
    rho, hh, om = np.ones(20), h * 4, np.ones(20)
    args = dict(positions=pos, velocities=v, masses=m, rho=rho, h=hh, omega=om,
                params=sph.SPHParams())
    if which == "hydro-rho":
        args["rho"] = -rho
    elif which == "hydro-v":
        args["velocities"] = v[:, :2]
    elif which == "hydro-params":
        args["params"] = sph.SPHParams(K=-1.0)
    return expect_error(lambda: sph.hydro_accelerations(**args), exc, match)


def bad_scene(change, exc, match, **kw):
    """:func:`fmmjax.simulate` of a 20-particle neutron star changed by ``change``, with the
    keyword arguments ``kw``: :func:`expect_error`."""
    from ... import scenes, simulate

    star = scenes.neutron_star(20)
    return expect_error(lambda: simulate(change(star), 1.0, progress=False, **kw), exc, match)


# (case name, mutation of the argument dict, exception, word its message must contain)
_GRAVITY_ARRAYS = [
    ("NaN position", set_argument("positions", with_value((4, 0), np.nan)), ValueError,
     "positions"),
    ("inf position", set_argument("positions", with_value((4, 2), np.inf)), ValueError,
     "positions"),
    ("negative mass", set_argument("masses", with_value(2, -1.0)), ValueError, "masses"),
    ("NaN mass", set_argument("masses", with_value(2, np.nan)), ValueError, "masses"),
    ("negative h", set_argument("h", with_value(5, -0.1)), ValueError, "h"),
    ("zero h", set_argument("h", with_value(5, 0.0)), ValueError, "h"),
    ("positions (N, 2)", set_argument("positions", lambda p: p[:, :2]), ValueError,
     "positions"),
    ("masses length N-1", set_argument("masses", lambda m: m[:-1]), ValueError, "masses"),
    ("h length N+1", set_argument("h", lambda h: np.append(h, 1.0)), ValueError, "h"),
    ("integer positions", set_argument("positions", lambda p: p.astype(np.int64)), TypeError,
     "positions"),
    ("integer masses", set_argument("masses", lambda m: np.ones(m.shape, np.int32)), TypeError,
     "masses"),
    ("N = 0", lambda a: a.update(positions=np.zeros((0, 3)), masses=np.zeros(0), h=None),
     ValueError, "positions"),
]
for _name, _mutate, _exc, _match in _GRAVITY_ARRAYS:
    case(f"gravity: {_name}", category=BAD_INPUT,
         expected=f"raises {_exc.__name__} mentioning '{_match}', no compile")(
        functools.partial(bad_gravity, _mutate, _exc, _match))

case("direct_gravity: NaN position", category=BAD_INPUT,
     expected="raises ValueError mentioning 'positions', no compile")(
    functools.partial(bad_gravity, set_argument("positions", with_value((1, 1), np.nan)),
                      ValueError, "positions", fn="direct"))

for _theta in (-0.1, 1.5, float("nan")):
    case(f"gravity: theta = {_theta}", category=BAD_INPUT,
         expected="raises ValueError mentioning 'theta', no compile")(
        functools.partial(bad_gravity, leave_arguments, ValueError, "theta", theta=_theta))

for _name, _kw, _match in [("order = 0", dict(order=0), "order"),
                           ("order = 11", dict(order=11), "order"),
                           ("order = 2.5", dict(order=2.5), "order"),
                           ("leaf_size = 0", dict(leaf_size=0), "leaf_size"),
                           ("walk = 'x'", dict(walk="x"), "walk"),
                           ("kernel = 'x'", dict(kernel="x"), "kernel")]:
    case(f"gravity: {_name}", category=BAD_INPUT,
         expected=f"raises ValueError mentioning '{_match}', no compile")(
        functools.partial(bad_gravity, leave_arguments, ValueError, _match, **_kw))

for _which, _match in [("density-nan", "positions"), ("density-h", "h_guess"),
                       ("density-shape", "masses"), ("hydro-rho", "rho"),
                       ("hydro-v", "velocities"), ("hydro-params", "K")]:
    case(f"sph.{_which}", category=BAD_INPUT,
         expected=f"raises ValueError mentioning '{_match}', no compile")(
        functools.partial(bad_sph, _which, ValueError, _match))

del _name, _mutate, _exc, _match, _theta, _kw, _which


@case("simulate: NaN velocity", category=BAD_INPUT,
      expected="raises ValueError mentioning 'velocities', no compile")
def simulate_nan_velocity():
    """A NaN in the scene's velocities."""
    return bad_scene(lambda s: s.replace(velocities=with_value((0, 0), np.nan)(s.velocities)),
                     ValueError, "velocities")


@case("simulate: negative mass", category=BAD_INPUT,
      expected="raises ValueError mentioning 'masses', no compile")
def simulate_negative_mass():
    """A negative mass in the scene."""
    return bad_scene(lambda s: s.replace(masses=with_value(0, -1.0)(s.masses)), ValueError,
                     "masses")


@case("simulate: gamma = 1", category=BAD_INPUT,
      expected="raises ValueError mentioning 'gamma', no compile")
def simulate_isothermal_gamma():
    """gamma = 1 in the scene's equation of state (u = P / ((gamma - 1) rho) is undefined)."""
    return bad_scene(lambda s: s.replace(params=s.params._replace(gamma=1.0)), ValueError, "gamma")


@case("simulate: theta = 2", category=BAD_INPUT,
      expected="raises ValueError mentioning 'theta', no compile")
def simulate_theta_out_of_range():
    """theta = 2 passed to simulate (outside [0, 1])."""
    return bad_scene(lambda s: s, ValueError, "theta", theta=2.0)


@case("checkify: NaN inside jit", category=BAD_INPUT,
      expected="checked_gravity under jit: no error for finite input, error naming "
               "'positions' for NaN made inside the jit")
def checkify_nan():
    """A NaN that only appears inside a jitted computation (positions scaled by a traced NaN)
    is caught by :func:`fmmjax.solver.checked_gravity`; finite input gives no error."""
    import jax
    import jax.numpy as jnp

    from ...solver import checked_gravity

    pos, m, h = standard_configuration(20, seed=9)

    @jax.jit
    def f(x, scale):
        return checked_gravity(x * scale, jnp.asarray(m), jnp.asarray(h))

    err, _ = f(jnp.asarray(pos), jnp.asarray(1.0))
    err_bad, _ = f(jnp.asarray(pos), jnp.asarray(np.nan))
    clean, caught = err.get() is None, err_bad.get()
    ok = clean and caught is not None and "positions" in caught
    return bool(ok), (f"finite input: no error; NaN input: "
                      f"{(caught or 'NOT CAUGHT').splitlines()[0][:80]}")
