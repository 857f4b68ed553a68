"""Stable argsorts as single-operand integer sorts.

XLA's CPU backend sorts one integer array much faster than it sorts with a comparator over
several operands or over floats. Measured (2-core EPYC, 327680 entries, min of 7 calls):
``lax.sort`` of one int32 or int64 array 10.4-10.8 ms; ``jnp.argsort(keys, stable=True)`` of
int32 keys (a sort of the pair (keys, iota)) 60.5 ms; of float64 keys 103 ms; one float32 or
float64 array alone 52-92 ms. An argsort whose keys are small integers is therefore done here
as one sort of key * n + index, which orders by key and breaks ties by index: the
permutation of the stable argsort, exactly.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["stable_argsort_bounded"]


def _int64_available() -> bool:
    return jax.dtypes.canonicalize_dtype(jnp.int64) == jnp.dtype(jnp.int64)


def stable_argsort_bounded(keys, bound: int):
    """``jnp.argsort(keys, stable=True)`` for integer ``keys`` (n,) with 0 <= keys <= ``bound``
    (static): the permutation that orders by key, equal keys by position. One int32 sort of
    key * n + position when (bound + 1) n < 2^31, else one int64 sort where int64 exists
    (``jax_enable_x64``), else ``jnp.argsort``. Keys outside [0, bound] give an undefined
    order (nothing is checked inside jit)."""
    n = keys.shape[0]
    span = (int(bound) + 1) * max(n, 1)
    if span < 2**31:
        dtype = jnp.int32
    elif span < 2**63 and _int64_available():
        dtype = jnp.int64
    else:
        return jnp.argsort(keys, stable=True).astype(jnp.int32)
    packed = keys.astype(dtype) * n + jnp.arange(n, dtype=dtype)
    return (jax.lax.sort(packed) % n).astype(jnp.int32)
