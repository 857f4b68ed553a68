"""Stable argsorts as single-operand integer sorts.

XLA's CPU backend sorts one integer array much faster than it sorts with a comparator over
several operands or over floats. Measured (2-core EPYC, 327680 entries, min of 7 calls):
``lax.sort`` of one int32 or int64 array 10.4-10.8 ms; ``jnp.argsort(keys, stable=True)`` of
int32 keys (a sort of the pair (keys, iota)) 60.5 ms; of float64 keys 103 ms; one float32 or
float64 array alone 52-92 ms. An argsort whose keys are small integers is therefore done here
as one sort of key * n + index, which orders by key and breaks ties by index: the
permutation of the stable argsort, exactly. A float key is first replaced by its dense rank
(one integer sort of its order-preserving bit pattern and a binary search), so that a
(group, float key, index) lexsort is two integer sorts: at n = 131072 15.4 ms against
55.7 ms for ``jnp.lexsort`` of the three and 36.6 ms for ``jnp.argsort`` of the floats alone;
at n = 10240 0.81 against 2.47 ms.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["stable_argsort_bounded", "ordered_by_group_and_key"]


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


def _ordered_bits(x):
    """Integers (n,) ordered as the floats ``x`` (n,) are (+0 and -0 equal): the IEEE bit
    pattern, its magnitude bits flipped for negative numbers."""
    x = jnp.where(x == 0, jnp.zeros_like(x), x)
    itype = {4: jnp.int32, 8: jnp.int64}[x.dtype.itemsize]
    bits = jax.lax.bitcast_convert_type(x, itype)
    return jnp.where(bits < 0, bits ^ jnp.asarray(jnp.iinfo(itype).max, itype), bits)


def ordered_by_group_and_key(values, key, group, n_groups: int):
    """``values[jnp.lexsort((values, key, group))]``: ``values`` (n,), distinct integers in
    [0, n) (a permutation, e.g. a tree's slot order), ordered by integer ``group`` (n,) in
    [0, n_groups) (static bound), then by float ``key`` (n,), then by value. With int64
    (``jax_enable_x64``), a float32 or float64 key and n_groups n^2 < 2^63: the key's dense
    rank r (its order-preserving bits sorted, then searched), then one sort of
    (group n + r) n + value; otherwise ``jnp.lexsort``. NaN keys give an undefined order
    (nothing is checked inside jit)."""
    n = values.shape[0]
    if (n == 0 or not _int64_available() or n_groups * n * n >= 2**63
            or jnp.dtype(key.dtype).itemsize not in (4, 8)):
        return values[jnp.lexsort((values, key, group))]
    bits = _ordered_bits(key)
    rank = jnp.searchsorted(jax.lax.sort(bits), bits, side="left").astype(jnp.int64)
    packed = (group.astype(jnp.int64) * n + rank) * n + values.astype(jnp.int64)
    return (jax.lax.sort(packed) % n).astype(values.dtype)
