"""What the stability cases share: the standard configuration, the calls of the solver and of
direct summation, and the accuracy bounds.

Accuracy is always measured against :func:`fmmjax.direct_gravity` with the same softening (the
paper's eq. 18, PHANTOM's symmetrised M4 pair force): the per-particle relative force error
e_i = |a_i - a_i^direct| / |a_i^direct| (:func:`fmmjax.metrics.relative_force_errors`,
reported as median / p99 / max) and the momentum residual |sum m a| / sum m |a| of one
evaluation (:func:`fmmjax.metrics.momentum_residual`, the normalised net force f of eq. 35).
The mutual walk keeps Newton's third law (eq. 20), so its residual sits at float64 round-off;
PHANTOM's leaf <- node walk does not.

To keep the number of compiled programs small, the geometry and parameter cases share one
configuration: N = 1000, leaf size 10, per-particle softening lengths h (float64), theta = 0.5,
the mutual walk with the symmetric p = 3 kernel (Dehnen's total-order series, eq. 26-28) and
PHANTOM's walk with its stepwise kernel (eq. 6-8).
"""
from __future__ import annotations

import numpy as np

from ...metrics import error_summary, momentum_residual, relative_force_errors

__all__ = ["N_STD", "THETA", "H_STD", "P99_MUTUAL", "P99_PHANTOM", "MOMENTUM_MUTUAL", "EXACT",
           "STD_BOUNDS", "STD_EXPECT", "uniform_ball", "standard_configuration", "solve",
           "direct", "error_text", "max_relative_potential_error", "accuracy", "exact_case"]

N_STD = 1000          # particles of the shared configuration
THETA = 0.5
H_STD = 0.05          # softening of the unit-ball configurations (mean spacing ~0.16)
# a-priori bounds for the shared configuration (uniform unit ball, theta = 0.5): the symmetric
# p = 3 truncation error at theta = 0.5 is ~theta^4 / few; PHANTOM's criterion (4) with the
# stepwise kernel has the heavier tail measured in README (p99 ~0.1 at N = 1e3)
P99_MUTUAL = 3e-2
P99_PHANTOM = 2e-1
MOMENTUM_MUTUAL = 1e-15   # float64 round-off: 1e-16-ish
EXACT = 1e-12             # direct summation in a different order

STD_BOUNDS = {"mutual": P99_MUTUAL, "phantom": P99_PHANTOM}
STD_EXPECT = (f"finite; p99 e < {P99_MUTUAL:g} (mutual p3), < {P99_PHANTOM:g} (phantom "
              f"stepwise); mutual momentum < {MOMENTUM_MUTUAL:g}")


def uniform_ball(n, radius=1.0, seed=0):
    """n points uniform in the ball of ``radius`` about the origin (n, 3)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return radius * d * rng.uniform(0, 1, n)[:, None] ** (1 / 3)


def standard_configuration(n=N_STD, seed=0):
    """(positions, masses, h): the unit ball, equal masses summing to 1, h = H_STD (float64)."""
    return uniform_ball(n, seed=seed), np.full(n, 1.0 / n), np.full(n, H_STD)


def solve(pos, m, h, walk, theta=THETA, dtype=np.float64, **kw):
    """:func:`fmmjax.gravity` with ``walk`` (the symmetric kernel for the mutual walk, the
    stepwise kernel for PHANTOM's unless ``kernel`` is given), inputs cast to ``dtype`` (as given
    when ``dtype`` is None); returns numpy (acc, phi)."""
    import jax.numpy as jnp

    from ... import gravity

    kernel = kw.pop("kernel", "symmetric" if walk == "mutual" else "stepwise")
    if dtype is None:  # as given (mixed dtypes)
        args, hh = [pos, m], h
    else:
        args = [jnp.asarray(np.asarray(a, dtype)) for a in (pos, m)]
        hh = None if h is None else jnp.asarray(np.asarray(h, dtype))
    acc, phi = gravity(*args, hh, theta=theta, walk=walk, kernel=kernel, **kw)
    return np.asarray(acc), np.asarray(phi)


def direct(pos, m, h):
    """The reference: :func:`fmmjax.direct_gravity` with the same softening; numpy (acc, phi)."""
    import jax.numpy as jnp

    from ... import direct_gravity

    acc, phi = direct_gravity(jnp.asarray(pos), jnp.asarray(m),
                              None if h is None else jnp.asarray(h))
    return np.asarray(acc), np.asarray(phi)


def error_text(e) -> str:
    """The text "median .. p99 .. max .." of a sample of errors
    (:func:`fmmjax.metrics.error_summary`)."""
    s = error_summary(e)
    return f"median {s['median']:.1e} p99 {s['p99']:.1e} max {s['max']:.1e}"


def max_relative_potential_error(phi, phi_exact) -> float:
    """max_i |Phi_i - Phi_i^exact| / max_i |Phi_i^exact|."""
    return float(np.max(np.abs(phi - phi_exact)) / max(np.max(np.abs(phi_exact)), 1e-300))


def accuracy(pos, m, h, bounds, theta=THETA, extra=None, norm="particle", **kw):
    """Both walks against direct summation: passed when each walk's p99 error is below its
    bound and the values are finite; the mutual walk's momentum residual must also be at
    round-off (< MOMENTUM_MUTUAL). bounds: {walk: p99 bound}. ``norm="mean"`` bounds
    |a - a_direct| / mean |a_direct| instead of the per-particle relative error (for
    geometries whose field vanishes inside, where the partial forces cancel). ``extra(walk,
    acc, phi, ref, ref_phi)`` -> (passed, observed) adds a check per walk."""
    ref, ref_phi = direct(pos, m, h)
    mean_ref = np.mean(np.linalg.norm(ref, axis=1))
    ok, parts = True, []
    for walk, bound in bounds.items():
        acc, phi = solve(pos, m, h, walk, theta, **kw)
        finite = bool(np.all(np.isfinite(acc)) and np.all(np.isfinite(phi)))
        e = relative_force_errors(acc, ref)
        e_mean = np.linalg.norm(acc - ref, axis=1) / mean_ref
        mom = momentum_residual(m, acc)
        good = finite and np.percentile(e if norm == "particle" else e_mean, 99) < bound
        if walk == "mutual":
            good = good and mom < MOMENTUM_MUTUAL
        ok &= good
        txt = f"{walk}: {error_text(e)}"
        if norm == "mean":
            txt += f", p99 |da|/mean|a| {np.percentile(e_mean, 99):.1e}"
        parts.append(txt + f", mom {mom:.1e}" + ("" if finite else ", NON-FINITE"))
        if extra is not None:
            g, txt = extra(walk, acc, phi, ref, ref_phi)
            ok &= g
            parts.append(txt)
    return bool(ok), "; ".join(parts)


def exact_case(pos, m, h, tol=EXACT, **kw):
    """Both walks must reproduce direct summation to ``tol``: max e_i < tol and
    :func:`max_relative_potential_error` < tol, all values finite."""
    ref, ref_phi = direct(pos, m, h)
    ok, parts = True, []
    for walk in ("mutual", "phantom"):
        acc, phi = solve(pos, m, h, walk, **kw)
        e = relative_force_errors(acc, ref)
        pe = max_relative_potential_error(phi, ref_phi)
        good = bool(np.all(np.isfinite(acc)) and np.all(np.isfinite(phi)) and e.max() < tol
                    and pe < tol)
        ok &= good
        parts.append(f"{walk}: max e {e.max():.1e}, max phi err {pe:.1e}")
    return bool(ok), "; ".join(parts)
