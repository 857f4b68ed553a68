"""Running counts (inclusive cumulative sums of integers) for the walks' and lists' compactions.

XLA's CPU backend lowers ``jnp.cumsum`` to a windowed reduction that is 2-2.5x slower than
``lax.associative_scan`` with an add (measured on the 2-core EPYC, int32, min of 20 calls:
(8192, 5) along axis 0 214 -> 119 us, the dual walk's per-round count; (2560, 512) along axis
1 4.5 -> 1.8 ms, the neighbour search's hit counts; (1571840,) 8.3 -> 3.5 ms, a list
compaction). Integer sums are exact, so the values are ``jnp.cumsum``'s bitwise.

In isolation, that is: inside the programs the gain is not general (measured, old and new
alternated in one process). The dual walk's per-round counts and stack pushes gained 13-15%
of the whole walk (Plummer N = 1e5, leaf 16, theta 0.5: median 575 -> 497 ms, lists bitwise
equal), but the same scan in ``walks.compact`` made PHANTOM's level walk on the settled
N = 1e4 star 18-45 -> 49-68 ms, and in the neighbour search's hit counts 165 -> 250 ms (XLA
fuses ``cumsum`` with its consumers; the scan's strided slices it does not). So only the dual
walk uses it.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["running_count"]


def running_count(x, axis: int = 0, dtype=jnp.int32):
    """``jnp.cumsum(x, axis, dtype=dtype)`` for integer or boolean ``x``: the inclusive running
    sum along ``axis`` as ``dtype`` (int32 by default, also under x64), by
    ``lax.associative_scan``."""
    x = jnp.asarray(x).astype(dtype)
    if x.ndim == 0 or x.shape[axis] <= 1:
        return x
    return jax.lax.associative_scan(jnp.add, x, axis=axis)
