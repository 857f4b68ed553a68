"""Input checks shared by the public entry points: clear errors before any work is done.

Shapes, dtypes, finiteness, mass sign, h > 0 and theta in [0, 1] are checked on concrete
arrays; under ``jit`` (tracers) only the static properties (shapes, dtypes) can be checked.
Nothing is clamped.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["check_particles"]


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_particles(positions, masses, h=None, theta=None):
    """Raise ValueError/TypeError naming the bad argument (see the module docstring)."""
    if positions.ndim != 2 or positions.shape[-1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {positions.shape}")
    if masses.shape != positions.shape[:1]:
        raise ValueError(f"masses must have shape ({positions.shape[0]},) to match positions, "
                         f"got {masses.shape}")
    if not jnp.issubdtype(positions.dtype, jnp.floating):
        raise TypeError(f"positions must be a floating-point array, got {positions.dtype}")
    if not jnp.issubdtype(masses.dtype, jnp.floating):
        raise TypeError(f"masses must be a floating-point array, got {masses.dtype}")
    if h is not None and jnp.shape(h) not in ((), masses.shape):
        raise ValueError(f"h must be a scalar or have shape {masses.shape}, got {jnp.shape(h)}")
    # value checks, in numpy, on whatever is concrete (each array may be traced on its own, e.g.
    # under jax.grad with respect to the masses only; numpy keeps a check on a closed-over
    # constant from being staged into an outer jit)
    if _concrete(positions) and not np.all(np.isfinite(np.asarray(positions))):
        raise ValueError("positions contain NaN or inf")
    if _concrete(masses):
        m = np.asarray(masses)
        if not np.all(np.isfinite(m)) or np.any(m < 0):
            raise ValueError("masses must be finite and >= 0")
    if h is not None and _concrete(h):
        hv = np.asarray(h)
        if not np.all(np.isfinite(hv)) or np.any(hv <= 0):
            raise ValueError("h must be finite and > 0")
    if theta is not None and _concrete(theta) and not (
            0.0 <= float(theta) <= 1.0):
        raise ValueError(f"theta must lie in [0, 1], got {theta}")


def check_scene(scene) -> None:
    """Check a :class:`fmmjax.scenes.Scene` before a run: particle arrays as
    :func:`check_particles`, velocities of the same shape and finite, h present and > 0, and
    finite, non-negative damping. Raises ValueError/TypeError naming the field."""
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
