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
multipole moments about the centre of mass (direct P2M at every level in one scan). The tree is a
pytree of arrays; it can be built under ``vmap`` for a batch of particle sets of equal N.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .green import monomials
from .multiindex import num_components

__all__ = ["TreeLayout", "Tree", "tree_layout", "build_tree", "DEFAULT_LEAF_SIZE", "to_slots",
           "from_slots", "permute_to_slots", "permute_from_slots"]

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
    hmax[l]: (2^l,) (zeros when no h was given); split_axis[l]: (2^l,) int for l < D (-1 for
        levels taken from a coarse seed, see :func:`build_tree`);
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


def _split_level(perm, valid, positions, level, layout: TreeLayout):
    """One level of median splits for all 2^level nodes at once, on the flat slot arrays.

    ``level`` may be traced: every array has the level-invariant shape (n_pad,) or
    (2^depth,) (node ids beyond 2^level are unused), so one traced body serves every level
    of a ``lax.scan``. Each node (a contiguous run of n_pad >> level slots) is split along its
    longest extent: its real particles sorted by that coordinate (stable), the first
    ceil(count / 2) to the left child, and its padding slots shared so that each child keeps
    half the slots. Returns (perm, valid, split axis per node (2^depth,))."""
    n_pad, max_nodes = layout.n_pad, layout.nodes(layout.depth)
    slots = jnp.right_shift(n_pad, level)          # slots per node at this level
    slot = jnp.arange(n_pad)
    node = slot // slots                           # sorted: nodes are contiguous
    x = positions[perm]
    big = jnp.asarray(jnp.inf, x.dtype)
    kw = dict(segment_ids=node, num_segments=max_nodes, indices_are_sorted=True)
    lo = jax.ops.segment_min(jnp.where(valid[:, None], x, big), **kw)
    hi = jax.ops.segment_max(jnp.where(valid[:, None], x, -big), **kw)
    count = jax.ops.segment_sum(valid.astype(jnp.int32), **kw)
    axis = jnp.argmax(jnp.where((count > 0)[:, None], hi - lo, 0.0), axis=1)
    key = jnp.where(valid, jnp.take_along_axis(x, axis[node][:, None], axis=1)[:, 0], big)
    order = jnp.lexsort((key, node))  # per node: real particles first, by coordinate (stable)
    # destination of the j-th slot of a node after the sort: left child = its real particles,
    # then its padding; right child likewise
    j = slot - node * slots
    c, n_left = count[node], (count[node] + 1) // 2
    half = slots // 2
    pad_rank = j - c
    pos = jnp.where(j < c,
                    jnp.where(j < n_left, j, half + j - n_left),
                    jnp.where(pad_rank < half - n_left, n_left + pad_rank,
                              half + (c - n_left) + pad_rank - (half - n_left)))
    dest = node * slots + pos
    new_perm = jnp.zeros_like(perm).at[dest].set(perm[order], unique_indices=True)
    new_valid = jnp.zeros_like(valid).at[dest].set(valid[order], unique_indices=True)
    return new_perm, new_valid, axis


def _level_properties(x, m, h, v, level, layout: TreeLayout):
    """count, mass, centre of mass, h_max of the nodes of ``level`` (traced), from the slot
    arrays (n_pad, ...), each padded to 2^depth nodes (those past 2^level unused)."""
    max_nodes = layout.nodes(layout.depth)
    node = jnp.arange(layout.n_pad) // jnp.right_shift(layout.n_pad, level)
    kw = dict(segment_ids=node, num_segments=max_nodes, indices_are_sorted=True)
    count = jax.ops.segment_sum(v.astype(jnp.int32), **kw)
    mw = jnp.where(v, m, 0.0)
    mass = jax.ops.segment_sum(mw, **kw)
    safe_mass = jnp.where(mass > 0, mass, 1.0)
    mean = (jax.ops.segment_sum(jnp.where(v[:, None], x, 0.0), **kw)
            / jnp.maximum(count, 1)[:, None])
    com = jnp.where((mass > 0)[:, None], jax.ops.segment_sum(mw[:, None] * x, **kw)
                    / safe_mass[:, None], mean)
    hmax = jax.ops.segment_max(jnp.where(v, h, 0.0), **kw)
    return count, mass, com, hmax


def _level_size(x, v, com, level, layout: TreeLayout):
    """The size max |x - com| over the real particles of each node of ``level``, from the
    materialised centres ``com`` (2^depth, 3) (computed in the same pass as com, XLA fused a
    recomputed com and left 1e-16 for coincident particles)."""
    node = jnp.arange(layout.n_pad) // jnp.right_shift(layout.n_pad, level)
    d2 = jnp.sum((x - com[node]) ** 2, axis=-1)
    return jnp.sqrt(jax.ops.segment_max(jnp.where(v, d2, 0.0), node,
                                        num_segments=layout.nodes(layout.depth),
                                        indices_are_sorted=True))


def permute_to_slots(values, perm, fill=0.0):
    """Per-particle values (N, ...) in the slot order of the permutation ``perm`` (n_pad,)
    (slot -> particle index, padding slots holding N..n_pad-1); the padding slots get ``fill``
    (0 for positions and masses, 1 for lengths and densities, so nothing divides by 0)."""
    pad = perm.shape[0] - values.shape[0]
    tail = jnp.full((pad,) + values.shape[1:], fill, values.dtype)
    return jnp.concatenate([values, tail])[perm]


def permute_from_slots(values, perm, n: int):
    """Per-slot values (n_pad, ...) of the permutation ``perm`` back in particle order (N, ...)."""
    return jnp.zeros_like(values).at[perm].set(values)[:n]


def to_slots(values, tree: Tree, fill=0.0):
    """Per-particle values (N, ...) in the tree's slot order (n_pad, ...)
    (:func:`permute_to_slots` with ``tree.perm``)."""
    return permute_to_slots(values, tree.perm, fill)


def from_slots(values, tree: Tree, n: int):
    """Per-slot values (n_pad, ...) back in particle order (N, ...)."""
    return permute_from_slots(values, tree.perm, n)


def _level_moments(x_slots, m_slots, com, mass, layout: TreeLayout, order: int,
                   moment_depth: int | None = None) -> tuple:
    """Moments of every node about its centre of mass, by direct P2M at every level down to
    ``moment_depth`` (None: all levels); the nodes below it get their monopole (mass) only.

    One ``lax.scan`` over the levels with the same traced body (monomials of the offsets of
    all slots from their node's centre, added per node into the scan's carry by a sorted
    scatter), so compile time does not grow with the depth; the D + 1 unrolled M2M passes it
    replaces took 5.5 s of compile at N = 1e4, p = 3. Work O(D N M), exact (no re-expansion
    round-off). Measured at N = 1e5, p = 5: a per-level segment sum added to the carry 0.52 s,
    the scatter into the carry 0.45 s."""
    offsets = [(1 << level) - 1 for level in range(layout.depth + 1)]
    com_all = jnp.concatenate(com)
    n_nodes = com_all.shape[0]
    slot = jnp.arange(layout.n_pad)
    last = layout.depth if moment_depth is None else max(0, min(moment_depth, layout.depth))

    def one_level(carry, level):
        node = (jnp.left_shift(1, level) - 1) + slot // jnp.right_shift(layout.n_pad, level)
        y = x_slots - com_all[node]
        mono = jax.vmap(lambda v: monomials(v, order, scaled=True))(y) * m_slots[:, None]
        return carry.at[node].add(mono, indices_are_sorted=True), None

    init = jnp.zeros((n_nodes, num_components(order)), x_slots.dtype)
    moments_all, _ = jax.lax.scan(one_level, init, jnp.arange(last + 1))
    if last < layout.depth:  # below: the monopole only
        deep = offsets[last + 1]
        moments_all = moments_all.at[deep:, 0].set(jnp.concatenate(mass)[deep:])
    return tuple(moments_all[o:o + layout.nodes(lv)] for lv, o in enumerate(offsets))


def _seeded_slots(coarse_perm, n: int, coarse_leaf_size: int, layout: TreeLayout):
    """The slot order (perm, valid) of ``layout`` whose nodes at the coarse tree's leaf level
    hold the coarse leaves' particles (real ones first, then padding), from the slot order
    ``coarse_perm`` of a tree of the same N particles with leaves of ``coarse_leaf_size``;
    and that level. Both trees have the same balanced counts per level, and a coarse leaf's
    slots fit into the node of this layout at its level (ceil(N / 2^d) <= n_pad / 2^d)."""
    coarse = tree_layout(n, coarse_leaf_size)
    level = coarse.depth
    if coarse_perm.shape != (coarse.n_pad,) or level > layout.depth:
        raise ValueError(f"a coarse slot order of shape {coarse_perm.shape} with leaf size "
                         f"{coarse_leaf_size} does not seed a tree of layout {layout}")
    s_coarse, s_fine = coarse.leaf_slots, layout.slots(level)
    slot = jnp.arange(coarse.n_pad)
    dest = (slot // s_coarse) * s_fine + slot % s_coarse
    real = coarse_perm < n
    index_dtype = jnp.arange(1).dtype  # as the unseeded tree's perm
    perm = jnp.full((layout.n_pad,), -1, index_dtype).at[dest].set(
        jnp.where(real, coarse_perm, -1).astype(index_dtype), unique_indices=True)
    valid = perm >= 0
    # padding slots hold the indices N..n_pad-1 (each once)
    pad_rank = jnp.cumsum(~valid) - 1
    perm = jnp.where(valid, perm, n + pad_rank)
    return perm, valid, level


def build_tree(positions, masses, h=None, *, leaf_size: int = DEFAULT_LEAF_SIZE,
               multipole_order: int | None = None, moment_depth: int | None = None,
               coarse_perm=None, coarse_leaf_size: int | None = None) -> Tree:
    """Build the balanced kd-tree of (N, 3) ``positions`` with (N,) ``masses`` (and (N,) h).

    jit-able (``leaf_size``, ``multipole_order`` and ``moment_depth`` static) and vmap-able
    over a leading batch axis. ``multipole_order`` adds the moments M_m = sum m y^m / m! about
    each node's centre of mass for |m| <= order (direct P2M at every level), as used by the
    kernels. ``moment_depth`` (None: every level) limits them to the levels <= moment_depth:
    deeper nodes get their mass as M_0 and zeros above (exact for single particles; the
    mutual walk's gravity asks for the near-field leaf level, below which only single
    particles are far partners).

    ``coarse_perm`` (n_pad of leaf size ``coarse_leaf_size``,) seeds the first levels: the
    slot order of a tree of the same particles with leaves of ``coarse_leaf_size`` (e.g. the
    SPH neighbour search's, made where the particles were at that search) gives the nodes
    down to its leaf level, and only the levels below are split here; every per-node
    quantity is computed from the current positions, so the tree is valid for any seed (a
    stale one only makes nodes less compact). Without it every level is split here.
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
    first = 0
    if coarse_perm is not None:
        perm, valid, first = _seeded_slots(coarse_perm, n, coarse_leaf_size, layout)

    # every level with one traced body (level-invariant shapes): compile time does not grow
    # with the depth (the unrolled levels took 3.3 s of compile at N = 2000, 8 levels)
    def split(carry, level):
        perm, valid, axis = _split_level(*carry, pos_pad, level, layout)
        return (perm, valid), axis

    (perm, valid), axes = jax.lax.scan(split, (perm, valid), jnp.arange(first, layout.depth))
    # the seeded levels' split axes are unknown: -1
    axes = jnp.concatenate([jnp.full((first, layout.nodes(layout.depth)), -1, axes.dtype),
                            axes])
    x_s, m_s, h_s = pos_pad[perm], m_pad[perm], h_pad[perm]

    def properties(_, level):
        return None, _level_properties(x_s, m_s, h_s, valid, level, layout)

    levels = jnp.arange(layout.depth + 1)
    _, (count, mass, com, hmax) = jax.lax.scan(properties, None, levels)
    _, size = jax.lax.scan(lambda _, lc: (None, _level_size(x_s, valid, lc[1], lc[0], layout)),
                           None, (levels, com))
    count, mass, com, size, hmax = (tuple(p[lv, :layout.nodes(lv)]
                                          for lv in range(layout.depth + 1))
                                    for p in (count, mass, com, size, hmax))
    axes = tuple(axes[lv, :layout.nodes(lv)] for lv in range(layout.depth))
    moments = ()
    if multipole_order is not None:
        moments = _level_moments(x_s, jnp.where(valid, m_s, 0.0), com, mass, layout,
                                 multipole_order, moment_depth)
    return Tree(perm, valid, count, mass, com, size, hmax, tuple(axes), moments)
