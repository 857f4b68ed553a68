"""Fixed-depth balanced kd-tree, built under ``jit`` with static shapes.

Layout (all static, from N and the leaf size; :func:`tree_layout`):

* depth D = the smallest d >= 0 with ceil(N / 2^d) <= leaf_size, so there are 2^D leaves;
* particles are permuted into ``n_pad = ceil(N / 2^D) 2^D`` slots; node k of level l owns the
  contiguous slots [k S_l, (k+1) S_l) with S_l = n_pad / 2^l, and its children are nodes 2k and
  2k+1 of level l+1. Inside a node the real particles come first, then padding slots;
* every split is at the median along the longest side of the bounding box of the node's own
  particles: the left child takes the ceil(c/2) particles with the smallest coordinate, the right
  the other floor(c/2) (ties broken by index). Particle counts at level l are therefore
  floor(N/2^l) or ceil(N/2^l); a node can only be empty when leaf_size = 1.

Padding slots carry no mass, position or h: every per-node quantity is computed from the real
particles only (tested against brute force for N = 1, 2, 3, primes and N < leaf size).

Per node and level: particle count, mass, centre of mass, size s (largest distance of a particle
from the centre of mass; PHANTOM's ``size`` without its epsilon), h_max, and optionally the
multipole moments about the centre of mass (P2M at the leaves, exact M2M upwards). The tree is a
pytree of arrays; it can be built under ``vmap`` for a batch of particle sets of equal N.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import expansion

__all__ = ["TreeLayout", "Tree", "tree_layout", "build_tree", "DEFAULT_LEAF_SIZE"]

DEFAULT_LEAF_SIZE = 10  # PHANTOM's minpart


@dataclasses.dataclass(frozen=True)
class TreeLayout:
    """Static shape of a tree: N, leaf size, depth D, padded slot count, leaf slot count."""

    n: int
    leaf_size: int
    depth: int
    n_pad: int

    @property
    def leaf_slots(self) -> int:
        return self.n_pad >> self.depth

    def slots(self, level: int) -> int:
        """Slots per node at ``level``."""
        return self.n_pad >> level

    def nodes(self, level: int) -> int:
        return 1 << level


@functools.lru_cache(maxsize=None)
def tree_layout(n: int, leaf_size: int = DEFAULT_LEAF_SIZE) -> TreeLayout:
    """The static layout for N particles and leaves of at most ``leaf_size`` particles."""
    if n < 1:
        raise ValueError(f"need at least one particle, got N = {n}")
    if leaf_size < 1:
        raise ValueError(f"leaf_size must be >= 1, got {leaf_size}")
    depth = 0
    while math.ceil(n / 2**depth) > leaf_size:
        depth += 1
    return TreeLayout(n, leaf_size, depth, math.ceil(n / 2**depth) * 2**depth)


class Tree(NamedTuple):
    """A built tree (a pytree of arrays). Per-level fields are tuples indexed by level 0..D.

    perm: (n_pad,) int, particle index held by each slot; padding slots hold the indices
        N..n_pad-1, so ``out = jnp.zeros(n_pad).at[perm].set(per_slot)[:N]`` maps back safely;
    valid: (n_pad,) bool, whether the slot holds a real particle;
    count[l]: (2^l,) int; mass[l]: (2^l,); com[l]: (2^l, 3); size[l]: (2^l,);
    hmax[l]: (2^l,) (zeros when no h was given); split_axis[l]: (2^l,) int for l < D;
    moments[l]: (2^l, num_components(order)) or an empty tuple when no order was given.
    """

    perm: jax.Array
    valid: jax.Array
    count: tuple
    mass: tuple
    com: tuple
    size: tuple
    hmax: tuple
    split_axis: tuple
    moments: tuple


def _split_level(perm, valid, positions, level, layout):
    """One level of median splits for all 2^level nodes at once."""
    nodes, slots = layout.nodes(level), layout.slots(level)
    x = positions[perm].reshape(nodes, slots, 3)
    v = valid.reshape(nodes, slots)
    big = jnp.asarray(jnp.inf, x.dtype)
    lo = jnp.min(jnp.where(v[..., None], x, big), axis=1)
    hi = jnp.max(jnp.where(v[..., None], x, -big), axis=1)
    axis = jnp.argmax(jnp.where(jnp.any(v, axis=1)[:, None], hi - lo, 0.0), axis=1)
    key = jnp.take_along_axis(x, axis[:, None, None], axis=2)[..., 0]
    key = jnp.where(v, key, big)
    order = jnp.argsort(key, axis=1, stable=True)  # real particles first, by coordinate
    count = jnp.sum(v, axis=1)
    n_left = (count + 1) // 2
    half = slots // 2
    j = jnp.arange(slots)[None, :]
    is_real = j < count[:, None]
    # left child: its real particles, then its padding; right child likewise
    child = jnp.where(is_real, j >= n_left[:, None], (j - count[:, None]) >= (half - n_left[:, None]))
    within = jnp.where(is_real, j, slots + j - count[:, None])
    regroup = jnp.argsort(child * (2 * slots) + within, axis=1)
    final = jnp.take_along_axis(order, regroup, axis=1)
    perm_nodes = perm.reshape(nodes, slots)
    new_perm = jnp.take_along_axis(perm_nodes, final, axis=1).reshape(-1)
    new_valid = jnp.take_along_axis(v, final, axis=1).reshape(-1)
    return new_perm, new_valid, axis


def _node_properties(x, m, h, v):
    """count, mass, centre of mass, size, h_max of nodes given slot arrays (nodes, slots, ...)."""
    count = jnp.sum(v, axis=1)
    mw = jnp.where(v, m, 0.0)
    mass = jnp.sum(mw, axis=1)
    safe_mass = jnp.where(mass > 0, mass, 1.0)
    mean = jnp.sum(jnp.where(v[..., None], x, 0.0), axis=1) / jnp.maximum(count, 1)[:, None]
    com = jnp.where((mass > 0)[:, None], jnp.einsum("ns,nsk->nk", mw, x) / safe_mass[:, None],
                    mean)
    d2 = jnp.sum((x - com[:, None, :]) ** 2, axis=-1)
    size = jnp.sqrt(jnp.max(jnp.where(v, d2, 0.0), axis=1))
    hmax = jnp.max(jnp.where(v, h, 0.0), axis=1)
    return count, mass, com, size, hmax


def build_tree(positions, masses, h=None, *, leaf_size: int = DEFAULT_LEAF_SIZE,
               multipole_order: int | None = None) -> Tree:
    """Build the balanced kd-tree of (N, 3) ``positions`` with (N,) ``masses`` (and (N,) h).

    jit-able (``leaf_size`` and ``multipole_order`` static) and vmap-able over a leading batch
    axis. ``multipole_order`` adds the moments M_m = sum m y^m / m! about each node's centre of
    mass for |m| <= order (P2M at the leaves, M2M up the tree), as used by the kernels.
    """
    n = positions.shape[0]
    layout = tree_layout(n, leaf_size)
    dtype = positions.dtype
    pad = layout.n_pad - n
    pos_pad = jnp.concatenate([positions, jnp.zeros((pad, 3), dtype)])
    m_pad = jnp.concatenate([masses, jnp.zeros((pad,), masses.dtype)])
    h_arr = jnp.zeros((n,), dtype) if h is None else jnp.broadcast_to(h, (n,)).astype(dtype)
    h_pad = jnp.concatenate([h_arr, jnp.zeros((pad,), dtype)])
    perm = jnp.arange(layout.n_pad)
    valid = perm < n
    axes = []
    for level in range(layout.depth):
        perm, valid, axis = _split_level(perm, valid, pos_pad, level, layout)
        axes.append(axis)
    x_s, m_s, h_s = pos_pad[perm], m_pad[perm], h_pad[perm]
    props = []
    for level in range(layout.depth + 1):
        shape = (layout.nodes(level), layout.slots(level))
        props.append(_node_properties(x_s.reshape(shape + (3,)), m_s.reshape(shape),
                                      h_s.reshape(shape), valid.reshape(shape)))
    count, mass, com, size, hmax = (tuple(p[i] for p in props) for i in range(5))
    moments = ()
    if multipole_order is not None:
        leaf_shape = (layout.nodes(layout.depth), layout.leaf_slots)
        leaf_x = x_s.reshape(leaf_shape + (3,))
        leaf_m = jnp.where(valid, m_s, 0.0).reshape(leaf_shape)
        level_moments = [jax.vmap(expansion.p2m, in_axes=(0, 0, 0, None))(
            leaf_x, leaf_m, com[layout.depth], multipole_order)]
        shift = jax.vmap(expansion.m2m, in_axes=(0, 0, None))
        for level in range(layout.depth - 1, -1, -1):
            child = level_moments[0]
            parent_com = jnp.repeat(com[level], 2, axis=0)
            shifted = shift(child, com[level + 1] - parent_com, multipole_order)
            level_moments.insert(0, shifted[0::2] + shifted[1::2])
        moments = tuple(level_moments)
    return Tree(perm, valid, count, mass, com, size, hmax, tuple(axes), moments)
