"""Input checks shared by the public entry points: clear errors before any work is done.

Every check runs in numpy/Python on the arguments as given, before anything is traced or
compiled, and the message names the argument. Shapes, dtypes, finiteness, mass sign, h > 0 and
theta in [0, 1] are checked on concrete arrays; under ``jit`` (tracers) only the static
properties (shapes, dtypes) can be checked, and :func:`fmmjax.solver.checked_gravity` adds
``jax.experimental.checkify`` checks for values that only appear during a run. Nothing is
clamped.
"""
from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np

from .walks import MACS, WALKS

__all__ = ["check_particles", "check_options", "check_scene", "check_sph_params",
           "check_density_inputs", "check_hydro_inputs", "check_theta", "check_step_factors",
           "check_t_end"]


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _values(x):
    """numpy view of a concrete array (no device computation, so nothing is compiled)."""
    return np.asarray(x)


def _host(x):
    """Python sequences become numpy arrays (so shape and dtype can be read without jnp, which
    would compile a conversion); jax and numpy arrays and tracers pass through."""
    if x is None or isinstance(x, (jax.Array, np.ndarray, np.generic, jax.core.Tracer)):
        return x
    return np.asarray(x)


def check_particles(positions, masses, h=None, theta=None, *, h_name: str = "h"):
    """Check positions (N, 3) floating, N >= 1, finite; masses (N,) floating, finite, >= 0;
    h (``h_name`` in messages) None, a scalar or (N,), finite and > 0; theta in [0, 1].
    Raises ValueError (values, shapes) or TypeError (dtypes) naming the bad argument. Call it
    on the arguments as given (before ``jnp.asarray``, which compiles a conversion)."""
    positions, masses, h = _host(positions), _host(masses), _host(h)
    shape = jnp.shape(positions)
    if len(shape) != 2 or shape[-1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {shape}")
    if shape[0] < 1:
        raise ValueError("positions must hold at least one particle, got N = 0")
    if jnp.shape(masses) != shape[:1]:
        raise ValueError(f"masses must have shape ({shape[0]},) to match positions, "
                         f"got {jnp.shape(masses)}")
    if not jnp.issubdtype(jnp.result_type(positions), jnp.floating):
        raise TypeError(f"positions must be a floating-point array, got "
                        f"{jnp.result_type(positions)}")
    if not jnp.issubdtype(jnp.result_type(masses), jnp.floating):
        raise TypeError(f"masses must be a floating-point array, got {jnp.result_type(masses)}")
    if h is not None and jnp.shape(h) not in ((), shape[:1]):
        raise ValueError(f"{h_name} must be a scalar or have shape ({shape[0]},), got "
                         f"{jnp.shape(h)}")
    # value checks, in numpy, on whatever is concrete (each array may be traced on its own, e.g.
    # under jax.grad with respect to the masses only; numpy keeps a check on a closed-over
    # constant from being staged into an outer jit)
    if _concrete(positions):
        x = _values(positions)
        if not np.all(np.isfinite(x)):
            raise ValueError("positions contain NaN or inf")
        _warn_if_unresolved(x)
    if _concrete(masses):
        m = _values(masses)
        if not np.all(np.isfinite(m)) or np.any(m < 0):
            raise ValueError("masses must be finite and >= 0")
    if h is not None and _concrete(h):
        hv = _values(h)
        if not np.issubdtype(hv.dtype, np.number) or np.issubdtype(hv.dtype, np.complexfloating):
            raise TypeError(f"{h_name} must be a real array, got {hv.dtype}")
        if not np.all(np.isfinite(hv)) or np.any(hv <= 0):
            raise ValueError(f"{h_name} must be finite and > 0")
    check_theta(theta)


RESOLVED_VALUES = 1000  # fewer distinct representable coordinates across the system: warn


def _warn_if_unresolved(x) -> None:
    """Warn (RuntimeWarning) when the dtype cannot resolve the particle distribution: the
    extent of the positions spans fewer than RESOLVED_VALUES units in the last place of the
    largest coordinate (e.g. float32 coordinates offset by 1e8: one ulp is 8)."""
    if x.size == 0 or x.shape[0] < 2:
        return
    ulp = float(np.spacing(np.max(np.abs(x)).astype(x.dtype)))
    extent = float(np.max(np.ptp(x, axis=0)))
    if ulp > 0 and 0 < extent < RESOLVED_VALUES * ulp:
        import warnings

        warnings.warn(f"positions ({x.dtype}) span {extent:.3g} but one unit in the last place "
                      f"of the largest coordinate is {ulp:.3g}: only ~{extent / ulp:.0f} "
                      "distinct values across the system; subtract the centre or use float64",
                      RuntimeWarning, stacklevel=3)


def _positive_int(value, name):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")


def check_options(*, leaf_size=None, walk=None, mac=None, kernel=None, order=None,
                  split=None, tree_depth=None, angular=False, body_order=None):
    """Static options of the tree solvers: leaf_size int >= 1, walk in
    :data:`fmmjax.walks.WALKS`, mac in :data:`fmmjax.walks.MACS` (and "source" unless the walk is
    "phantom": the mutual walk has one symmetric MAC), kernel name and order (through
    :func:`fmmjax.kernels.get_kernel`), split in :data:`fmmjax.tree.SPLITS`, tree_depth an
    int >= 0 (com split only), angular a bool and only with the mutual walk and the symmetric
    kernel (the stepwise kernel's pair energy differs between the two sides; PHANTOM's walk
    has no pairs), body_order None or an int in [1, order] with the mutual walk and the
    symmetric kernel and not with angular (the angular corrections are the full order's).
    Raises ValueError naming them."""
    if body_order is not None:
        if (isinstance(body_order, bool) or not isinstance(body_order, int)
                or walk not in (None, "mutual") or kernel not in (None, "symmetric")
                or angular or not isinstance(order, int) or not 1 <= body_order <= order):
            raise ValueError("body_order must be None or an int in [1, order] with "
                             "walk='mutual', kernel='symmetric' and angular=False (got "
                             f"body_order={body_order!r}, order={order!r}, walk={walk!r}, "
                             f"kernel={kernel!r}, angular={angular!r})")
    if not isinstance(angular, bool):
        raise ValueError(f"angular must be True or False, got {angular!r}")
    if angular and (walk not in (None, "mutual") or kernel not in (None, "symmetric")):
        raise ValueError("angular=True needs walk='mutual' and kernel='symmetric' (got "
                         f"walk={walk!r}, kernel={kernel!r})")
    if leaf_size is not None:
        _positive_int(leaf_size, "leaf_size")
    if split is not None:
        from .tree import SPLITS

        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if tree_depth is not None:
        if split != "com":
            raise ValueError("tree_depth applies to split='com' only (the median tree's depth "
                             "follows from N and leaf_size)")
        if isinstance(tree_depth, bool) or not isinstance(tree_depth, int) or tree_depth < 0:
            raise ValueError(f"tree_depth must be an int >= 0, got {tree_depth!r}")
    if walk is not None and walk not in WALKS:
        raise ValueError(f"walk must be one of {WALKS}, got {walk!r}")
    if mac is not None:
        if mac not in MACS:
            raise ValueError(f"mac must be one of {MACS}, got {mac!r}")
        if walk is not None and walk != "phantom" and mac != "source":
            raise ValueError("mac applies to walk='phantom' only (the mutual walk uses "
                             "theta r > s_a + s_b)")
    if kernel is not None:
        from .kernels import get_kernel

        get_kernel(kernel, order)


def check_sph_params(params) -> None:
    """SPH parameters: K >= 0, gamma >= 1, alpha_av >= 0, beta_av >= 0, h_fact > 0,
    alpha_min >= 0, alpha_max >= 0, alpha_u >= 0, all finite, and alpha_min <= alpha_max
    (checked where concrete). Raises ValueError naming the field."""
    rules = {"K": lambda v: v >= 0, "gamma": lambda v: v >= 1, "alpha_av": lambda v: v >= 0,
             "beta_av": lambda v: v >= 0, "h_fact": lambda v: v > 0,
             "alpha_min": lambda v: v >= 0, "alpha_max": lambda v: v >= 0,
             "alpha_u": lambda v: v >= 0}
    text = {"K": ">= 0", "gamma": ">= 1", "alpha_av": ">= 0", "beta_av": ">= 0",
            "h_fact": "> 0", "alpha_min": ">= 0", "alpha_max": ">= 0", "alpha_u": ">= 0"}
    for name, rule in rules.items():
        value = getattr(params, name)
        if not _concrete(value):
            continue
        v = np.asarray(value)
        if v.shape != () or not np.isfinite(v) or not rule(float(v)):
            raise ValueError(f"params.{name} must be a finite scalar {text[name]}, got {value!r}")
    lo, hi = params.alpha_min, params.alpha_max
    if _concrete(lo) and _concrete(hi) and float(np.asarray(lo)) > float(np.asarray(hi)):
        raise ValueError(f"params.alpha_min ({lo}) must not exceed params.alpha_max ({hi})")


def _check_per_particle(x, n, name, positive=False, vector=False):
    shape = (n, 3) if vector else (n,)
    if jnp.shape(x) != shape:
        raise ValueError(f"{name} must have shape {shape} to match positions, got {jnp.shape(x)}")
    if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
        raise TypeError(f"{name} must be a floating-point array, got {jnp.result_type(x)}")
    if _concrete(x):
        v = _values(x)
        if not np.all(np.isfinite(v)) or (positive and np.any(v <= 0)):
            raise ValueError(f"{name} must be finite" + (" and > 0" if positive else ""))


def check_density_inputs(positions, masses, h_guess, h_fact, search_factor) -> None:
    """Inputs of :func:`fmmjax.sph.density`: positions/masses as :func:`check_particles`,
    h_guess a scalar or (N,), finite and > 0, h_fact > 0 and search_factor >= 1 (finite)."""
    check_particles(positions, masses, h_guess, h_name="h_guess")
    for name, value, low, text in (("h_fact", h_fact, 0.0, "> 0"),
                                   ("search_factor", search_factor, 1.0, ">= 1")):
        if _concrete(value):
            v = float(np.asarray(value))
            if not np.isfinite(v) or v < low or (low == 0.0 and v == 0.0):
                raise ValueError(f"{name} must be finite and {text}, got {value!r}")


def check_hydro_inputs(positions, velocities, masses, rho, h, omega, params) -> None:
    """Inputs of :func:`fmmjax.sph.hydro_accelerations`: positions/masses as
    :func:`check_particles`, velocities (N, 3) finite, rho (N,) > 0, h (N,) > 0, omega (N,)
    finite and > 0 (the grad-h term divides), params as :func:`check_sph_params`."""
    check_particles(positions, masses)
    positions = _host(positions)
    velocities, rho, h, omega = (_host(a) for a in (velocities, rho, h, omega))
    n = jnp.shape(positions)[0]
    _check_per_particle(velocities, n, "velocities", vector=True)
    _check_per_particle(rho, n, "rho", positive=True)
    _check_per_particle(h, n, "h", positive=True)
    _check_per_particle(omega, n, "omega", positive=True)
    check_sph_params(params)


def check_scene(scene) -> None:
    """Check a :class:`fmmjax.scenes.Scene` before a run: particle arrays as
    :func:`check_particles`, velocities of the same shape and finite, h present and > 0,
    finite, non-negative damping, and for SPH scenes the parameters (:func:`check_sph_params`)
    with gamma > 1 (the thermal energy m K rho^(gamma-1) / (gamma-1) of the diagnostics).
    Raises ValueError/TypeError naming the field."""
    x = np.asarray(scene.positions)
    m = np.asarray(scene.masses)
    check_particles(x, m, None if scene.h is None else np.asarray(scene.h))
    v = np.asarray(scene.velocities)
    if v.shape != x.shape:
        raise ValueError(f"velocities must have shape {x.shape} to match positions, got {v.shape}")
    if not np.issubdtype(v.dtype, np.floating) or not np.all(np.isfinite(v)):
        raise ValueError("velocities must be a finite floating-point array")
    if not np.isfinite(scene.damping) or scene.damping < 0:
        raise ValueError(f"damping must be finite and >= 0, got {scene.damping}")
    if scene.hydro:
        check_sph_params(scene.params)
        if not float(scene.params.gamma) > 1.0:
            raise ValueError(f"params.gamma must be > 1 for a run (the thermal energy divides "
                             f"by gamma - 1), got {scene.params.gamma}")
    u = getattr(scene, "u", None)
    if u is not None:
        u = np.asarray(u)
        if u.shape != m.shape:
            raise ValueError(f"u must have shape {m.shape} (one internal energy per particle), "
                             f"got {u.shape}")
        if not np.issubdtype(u.dtype, np.floating) or not np.all(np.isfinite(u)) or np.any(u < 0):
            raise ValueError("u must be a finite floating-point array >= 0")
        if not scene.hydro:
            raise ValueError("u (internal energies) needs an SPH scene (hydro=True)")


def check_theta(theta) -> None:
    """theta (a scalar or an array of values, where concrete) in [0, 1]: 0 is direct
    summation, 1 the widest opening angle the walks accept. Raises ValueError."""
    if theta is None or not _concrete(theta):
        return
    t = np.asarray(theta, float)
    if not np.all((t >= 0.0) & (t <= 1.0)):  # also false for NaN
        raise ValueError(f"theta must lie in [0, 1], got {theta}")


def check_step_factors(c_cour, c_force) -> None:
    """The time-step factors of the Courant condition (39) and the force criterion: finite
    and > 0. Raises ValueError naming the factor."""
    for name, c in (("c_cour", c_cour), ("c_force", c_force)):
        if not (np.isfinite(c) and c > 0):
            raise ValueError(f"{name} must be finite and > 0, got {c}")


def check_t_end(t_end) -> None:
    """The end time of a run: finite and > 0. Raises ValueError."""
    if not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be finite and > 0, got {t_end}")
