"""Fixed-depth kd-trees, built under ``jit`` with static shapes: the balanced (median-split)
tree described here, and PHANTOM's centre-of-mass tree (``split="com"``, :func:`tree_layout`)
in the same slot layout.

Layout (all static, from N and the leaf size; :func:`tree_layout`):

* depth D = the smallest d >= 0 with ceil(N / 2^d) <= leaf_size, so there are 2^D leaves;
* particles are permuted into ``n_pad = ceil(N / 2^D) 2^D`` slots; node k of level l owns the
  contiguous slots [k S_l, (k+1) S_l) with S_l = n_pad / 2^l, and its children are nodes 2k and
  2k+1 of level l+1. Inside a leaf the real particles come first, then its padding slots (each
  child keeps its own padding, so an inner node's real particles are not contiguous);
* every split is at the median along the longest side of the bounding box of the node's own
  particles: the left child takes the ceil(c/2) particles with the smallest coordinate, the right
  the other floor(c/2) (ties broken by index). Particle counts at level l are therefore
  floor(N/2^l) or ceil(N/2^l); a node can only be empty when leaf_size = 1.

Padding slots carry no mass, position or h: every per-node quantity is computed from the real
particles only (tested against brute force for N = 1, 2, 3, primes and N < leaf size).

Per node and level: particle count, mass, centre of mass, size s (largest distance of a particle
from the centre of mass; PHANTOM's ``size`` without its epsilon), h_max, and optionally the
multipole moments about the centre of mass (P2M at the deepest moment level, exact M2M above,
in one scan). The tree is a pytree of arrays; it can be built under ``vmap`` for a batch of
particle sets of equal N.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .expansion import m2m
from .green import monomials, squared_norm
from .multiindex import num_components
from .sorting import ordered_by_group_and_key

__all__ = ["TreeLayout", "Tree", "tree_layout", "build_tree", "DEFAULT_LEAF_SIZE", "SPLITS",
           "median_depth", "near_field_leaves", "to_slots",
           "from_slots", "permute_to_slots", "permute_from_slots"]

DEFAULT_LEAF_SIZE = 10  # PHANTOM's minpart


@dataclasses.dataclass(frozen=True)
class TreeLayout:
    """Static shape of a tree: N, leaf size, depth D, padded slot count, and the split rule
    ("median", or "com" with PHANTOM's ``minpart``: see :func:`tree_layout`)."""

    n: int
    leaf_size: int
    depth: int
    n_pad: int
    split: str = "median"
    minpart: int | None = None

    @property
    def leaf_slots(self) -> int:
        return self.n_pad >> self.depth

    def slots(self, level: int) -> int:
        """Slots per node at ``level``."""
        return self.n_pad >> level

    def nodes(self, level: int) -> int:
        return 1 << level

    @property
    def com_depth(self) -> int | None:
        """Depth of the levels that PHANTOM's rule splits (split "com"; None for "median"): the
        depth itself for a tree of ``minpart`` leaves, less the ceil(log2 minpart) median levels
        that take the leaves apart into single particles in a full-depth tree (leaf size 1)."""
        if self.split != "com":
            return None
        if self.leaf_size == 1:
            return self.depth - _take_apart_levels(self.minpart)
        return self.depth


def _take_apart_levels(minpart: int) -> int:
    """ceil(log2 minpart): the median levels that take a leaf of at most ``minpart``
    particles apart into single particles (the full-depth com tree)."""
    return max(0, (minpart - 1).bit_length())


def near_field_leaves(layout: TreeLayout, leaf_size: int = DEFAULT_LEAF_SIZE) -> tuple:
    """(slots, level) of the near field's leaves of a tree of ``layout``: for a tree of
    ``leaf_size`` leaves its leaf slots and depth; for a full-depth tree (leaf size 1) the
    level whose nodes are the leaves of the ``leaf_size`` tree of the same split (median: the
    balanced tree's depth, each node of at most ceil(N / 2^D) particles; com: the com levels'
    depth, a node of at most ``minpart`` particles being a leaf wherever it sits)."""
    if layout.leaf_size != 1:
        return layout.leaf_slots, layout.depth
    if layout.split == "com":
        return layout.minpart, layout.com_depth
    leaves = tree_layout(layout.n, leaf_size)
    return leaves.leaf_slots, leaves.depth


SPLITS = ("median", "com")  # equal counts (default) or PHANTOM's centre-of-mass split


def median_depth(n: int, leaf_size: int = DEFAULT_LEAF_SIZE) -> int:
    """The smallest d >= 0 with ceil(N / 2^d) <= leaf_size: the balanced tree's depth."""
    depth = 0
    while math.ceil(n / 2**depth) > leaf_size:
        depth += 1
    return depth


@functools.lru_cache(maxsize=None)
def tree_layout(n: int, leaf_size: int = DEFAULT_LEAF_SIZE, *, split: str = "median",
                depth: int | None = None, minpart: int = DEFAULT_LEAF_SIZE) -> TreeLayout:
    """The static layout for N particles and leaves of at most ``leaf_size`` particles.

    ``split="median"`` (default): the balanced tree of the module docstring (``depth`` and
    ``minpart`` unused). ``split="com"``: PHANTOM's tree (``kdtree.F90``): a node of more
    than ``minpart`` particles is split at its centre of mass along the longest side of its
    bounding box (x <= pivot to the left), a node of at most ``minpart`` is a leaf. Its depth
    depends on the particles, so the layout has a static ``depth`` (None: the balanced depth
    + 1, enough for the polytropes measured at N = 1e3..1e4), every node of level l has
    ``leaf_size`` 2^(depth - l) slots (``leaf_size`` = ``minpart``: a leaf's slots hold it
    exactly), and a PHANTOM leaf above the deepest level is carried down as its own left
    child (a right sibling left empty: the same cell for every walk). A node that needs more
    levels than ``depth`` is *reported* (the built tree's ``needed`` > 1), never cut:
    redo with ``depth + 1``. ``leaf_size=1`` gives the full-depth com tree of the mutual
    walk: ``depth`` com levels, then ceil(log2 minpart) median levels that take every leaf
    apart into single particles."""
    if n < 1:
        raise ValueError(f"need at least one particle, got N = {n}")
    if leaf_size < 1:
        raise ValueError(f"leaf_size must be >= 1, got {leaf_size}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if split == "median":
        d = median_depth(n, leaf_size)
        return TreeLayout(n, leaf_size, d, math.ceil(n / 2**d) * 2**d)
    if leaf_size not in (1, minpart):
        raise ValueError(f"a com-split tree has leaves of minpart = {minpart} particles (or 1, "
                         f"full depth), got leaf_size {leaf_size}")
    if minpart < 1:
        raise ValueError(f"minpart must be >= 1, got {minpart}")
    com = median_depth(n, minpart) + 1 if depth is None else int(depth)
    if com < 0 or (minpart << com) < n:
        raise ValueError(f"a com tree of depth {depth} has room for {minpart} x 2^depth "
                         f"particles, fewer than N = {n}: the depth must be >= "
                         f"{median_depth(n, minpart)}")
    if leaf_size == 1:
        full = com + _take_apart_levels(minpart)
        return TreeLayout(n, 1, full, 1 << full, "com", minpart)
    return TreeLayout(n, minpart, com, minpart << com, "com", minpart)


class Tree(NamedTuple):
    """A built tree (a pytree of arrays). Per-level fields are tuples indexed by level 0..D.

    perm: (n_pad,) int, particle index held by each slot; padding slots hold the indices
        N..n_pad-1, so ``out = jnp.zeros(n_pad).at[perm].set(per_slot)[:N]`` maps back safely;
    valid: (n_pad,) bool, whether the slot holds a real particle;
    count[l]: (2^l,) int; mass[l]: (2^l,); com[l]: (2^l, 3); size[l]: (2^l,);
    hmax[l]: (2^l,) (zeros when no h was given); split_axis[l]: (2^l,) int for l < D (-1 for
        levels taken from a coarse seed, see :func:`build_tree`);
    moments[l]: (2^l, num_components(order)) for the levels l <= moment_depth (every level
        when :func:`build_tree` was given no ``moment_depth``; below it a node's moment set is
        its mass, ``mass[l]``), or an empty tuple when no order was given;
    needed: scalar, the largest child count / child slots of any split (com split only, 0 for
        the median split): > 1 means the layout was too shallow for PHANTOM's rule and the tree
        is not the one asked for (some node was split at its median instead): rebuild with a
        deeper layout (:func:`tree_layout`'s ``depth``).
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
    needed: jax.Array | float = 0.0


def _child_position(j, count, n_left, half, left, left_before):
    """Where the entry at position j of its node (real particles first, then padding) goes
    among the node's slots: a real particle sent ``left`` to rank ``left_before`` (the left
    ones before it) of the left child's slots, any other real one to the right child after
    the right ones before it; the first half - n_left padding slots fill the left child's
    padding, the rest stay where they are (the right child's padding)."""
    pad_rank = j - count
    return jnp.where(j < count,
                     jnp.where(left, left_before, half + j - left_before),
                     jnp.where(pad_rank < half - n_left, n_left + pad_rank, j))


def _halved_levels(perm, first: int, layout: TreeLayout):
    """Median splits of levels ``first`` .. D - 1 without geometry: every node's particles, in
    their order in ``perm`` (reals first, then padding), the first ceil(count / 2) to the left
    child and the rest to the right (each child's reals first), one scatter per level in a
    ``lax.scan``. For the levels below the mutual walk's near-field leaves, whose nodes are
    only ever taken apart into their particles (:func:`fmmjax.walks.dual_walk`): which halves
    they are decides only the order in which those particles are listed."""
    n_pad, max_nodes = layout.n_pad, layout.nodes(layout.depth)
    slot = jnp.arange(n_pad)

    def level_step(perm, level):
        slots = jnp.right_shift(n_pad, level)
        half = slots // 2
        node = slot // slots
        count = jax.ops.segment_sum((perm < layout.n).astype(jnp.int32), node,
                                    num_segments=max_nodes, indices_are_sorted=True)
        j = slot - node * slots
        c = count[node]
        n_left = (c + 1) // 2
        left = j < n_left
        pos = _child_position(j, c, n_left, half, left, jnp.minimum(j, n_left))
        return jnp.zeros_like(perm).at[node * slots + pos].set(perm, unique_indices=True), None

    perm, _ = jax.lax.scan(level_step, perm, jnp.arange(first, layout.depth))
    return perm


def _presorted_levels(pos_pad, m_pad, perm, valid, first: int, layout: TreeLayout,
                      halved_from: int | None = None):
    """The splits of levels ``first`` .. D - 1 without a sort per level, median or PHANTOM's
    centre-of-mass rule (``layout.split``).

    Each axis k keeps a list of the slots' particles (n_pad,) in which every node's real
    particles are sorted by (x_k, particle index), its padding after them; three stable sorts
    set them up (one per axis, or one per axis and node for a seeded start). A level then
    splits every node along its longest extent (read off the ends of its segments) and sends
    the first n_left of its particles in that axis's list to the left child: in each list a
    stable partition by that flag (a cumulative count and one scatter) keeps the children's
    segments sorted, so no level sorts again. Every array has a level-invariant shape, so one
    traced body serves every level of a ``lax.scan``.

    Median split: n_left = ceil(count / 2), ties on the split coordinate broken by particle
    index. Com split (PHANTOM's ``sort_particles_in_cell``): a node of more than ``minpart``
    particles sends those with x <= its centre of mass along the axis to the left (a prefix
    of the sorted list); a node of at most ``minpart`` is split at the median when the tree
    goes on to single particles (leaf size 1) and else kept whole in its left child. A child
    with more particles than its slots cannot be placed: that node is split at the median
    instead and counted in ``needed`` (the largest child count / child slots; > 1: the
    layout is too shallow).

    Measured (2-core EPYC): median splits of the full-depth tree of Plummer N = 2e4 (15
    levels) 204-221 -> 70-74 ms against a lexsort per level (the three first sorts 22 ms of
    it), of the leaf-10 tree of N = 1e4 45 -> 21 ms; the com tree of the settled N = 1e4
    neutron star (seventeenth session, bitwise the same permutation) 74-86 -> 38-46 ms with
    p = 3 moments at leaf size 10, 170 -> 87 ms at full depth.

    ``halved_from`` (median split only; None: the depth): the levels from it on are split by
    :func:`_halved_levels` (their split axes -1), each node's particles taken in the order of
    its parent's split axis (or of ``perm`` when no level above was split here).

    Returns (perm (n_pad,) with each leaf's particles in the order of its parent's split axis,
    valid (n_pad,), split axes (depth - first, 2^depth), needed (scalar; 0 for the median
    split))."""
    n_pad, max_nodes = layout.n_pad, layout.nodes(layout.depth)
    if halved_from is not None and halved_from < layout.depth:
        if layout.split != "median":
            raise ValueError("halved levels are median splits: not for a com-split tree")
        stop = max(first, halved_from)
        # the levels above ``stop`` on the same slots (a layout of that depth and n_pad)
        shallow = dataclasses.replace(layout, depth=stop)
        perm, _, axes, needed = _presorted_levels(pos_pad, m_pad, perm, valid, first, shallow)
        axes = jnp.pad(axes, ((0, layout.depth - stop), (0, max_nodes - axes.shape[1])),
                       constant_values=-1)
        perm = _halved_levels(perm, stop, layout)
        return perm, perm < layout.n, axes, needed
    slot = jnp.arange(n_pad)
    big = jnp.asarray(jnp.inf, pos_pad.dtype)
    coords = [pos_pad[:, k] for k in range(3)]
    first_slots = layout.slots(first)
    node0 = slot // first_slots
    if first == layout.depth:  # nothing split here: the given order
        return perm, valid, jnp.zeros((0, max_nodes), int), jnp.zeros((), pos_pad.dtype)
    lists = []
    for k in range(3):
        key = jnp.where(valid, coords[k][perm], big)
        # per node (contiguous), reals by (x_k, particle index), padding last (unseeded:
        # node0 is 0 and perm the identity); two integer sorts (fmmjax.sorting), at N = 1e5
        # 15 ms against 37 for the float argsort
        lists.append(ordered_by_group_and_key(perm, key, node0, layout.nodes(first)))
    lists = jnp.stack(lists)                                  # (3, n_pad)

    def level_step(lists, level):
        slots = jnp.right_shift(n_pad, level)
        half = slots // 2
        node = slot // slots
        real = lists[0] < layout.n  # the same pattern in every list
        count = jax.ops.segment_sum(real.astype(jnp.int32), node, num_segments=max_nodes,
                                    indices_are_sorted=True)
        g = jnp.arange(max_nodes)
        start = jnp.minimum(g * slots, n_pad - 1)
        end = jnp.minimum(g * slots + jnp.maximum(count, 1) - 1, n_pad - 1)
        extent = jnp.stack([coords[k][lists[k][end]] - coords[k][lists[k][start]]
                            for k in range(3)], axis=1)
        axis = jnp.argmax(jnp.where((count > 0)[:, None], extent, 0.0), axis=1)
        median = (count + 1) // 2
        # the particle at rank j of its node along the node's split axis goes left when
        # j < n_left: one flag per particle, read back in every list
        ranked = jnp.take_along_axis(lists, axis[node][None, :], axis=0)[0]
        needed = jnp.zeros((), pos_pad.dtype)
        if layout.split == "com":  # the sorted prefix x <= the centre of mass goes left
            coord = pos_pad[ranked, axis[node]]
            kw = dict(segment_ids=node, num_segments=max_nodes, indices_are_sorted=True)
            mw = jnp.where(real, m_pad[ranked], 0.0)
            mass = jax.ops.segment_sum(mw, **kw)
            mean = (jax.ops.segment_sum(jnp.where(real, coord, 0.0), **kw)
                    / jnp.maximum(count, 1))
            pivot = jnp.where(mass > 0, jax.ops.segment_sum(mw * coord, **kw)
                              / jnp.where(mass > 0, mass, 1.0), mean)
            below = jax.ops.segment_sum((real & (coord <= pivot[node])).astype(jnp.int32),
                                        **kw)
            kept = median if layout.leaf_size == 1 else count
            n_left = jnp.where(count > layout.minpart, below, kept)
            larger_child = jnp.maximum(n_left, count - n_left)
            needed = (jnp.max(larger_child).astype(pos_pad.dtype)
                      / jnp.maximum(half, 1).astype(pos_pad.dtype))
            n_left = jnp.where(larger_child > half, median, n_left)
        else:
            n_left = median
        j = slot - node * slots
        c, nl = count[node], n_left[node]
        goes_left = jnp.zeros((n_pad,), bool).at[ranked].set(real & (j < nl),
                                                                unique_indices=True)
        new = []
        for k in range(3):
            p = lists[k]
            left = goes_left[p]
            before = jnp.cumsum(left.astype(jnp.int32)) - left     # exclusive
            pos = _child_position(j, c, nl, half, left, before - before[node * slots])
            new.append(jnp.zeros_like(p).at[node * slots + pos].set(p, unique_indices=True))
        return jnp.stack(new), (axis, needed)

    lists, (axes, needed) = jax.lax.scan(level_step, lists, jnp.arange(first, layout.depth))
    # a leaf's particles in the order of its parent's split axis (as a sort at that level)
    parent_axis = axes[-1][slot // (2 * layout.leaf_slots)]
    perm = jnp.take_along_axis(lists, parent_axis[None, :], axis=0)[0]
    return perm, perm < layout.n, axes, jnp.max(needed, initial=0.0)


def _by_level(values, layout: TreeLayout) -> tuple:
    """A level-major array of the nodes of levels 0..L (2^(L + 1) - 1, ...), L <= D, as the
    tuple of its levels."""
    levels = min(layout.depth, (values.shape[0] + 1).bit_length() - 2)
    return tuple(values[(1 << lv) - 1:(2 << lv) - 1] for lv in range(levels + 1))


def _node_properties(x, m, h, v, layout: TreeLayout):
    """count, mass, centre of mass, h_max of all nodes, level-major ((n_nodes,) and
    (n_nodes, 3): node k of level l at 2^l - 1 + k), from the slot arrays (n_pad, ...): sums
    over each leaf's contiguous slots, then pairs of children added (h_max: their larger) up
    the levels in one ``lax.scan`` whose carry keeps the shape of the leaf level (the upper
    half zero), so compile time does not grow with the depth. The centre of mass is
    sum m x / sum m, or the mean position of a massless node's particles (0 for an empty
    node). Measured (2-core EPYC, Plummer N = 1e5, full depth 17): 0.11 -> 0.02 s against a
    segment sum over all slots per level (the same sums in another order: equal to
    round-off)."""
    depth, leaves = layout.depth, layout.nodes(layout.depth)
    mw = jnp.where(v, m, 0.0)
    per_leaf = lambda a, reduce=jnp.sum: reduce(a.reshape((leaves, -1) + a.shape[1:]), axis=1)
    bottom = (per_leaf(jnp.concatenate([mw[:, None], mw[:, None] * x,
                                        jnp.where(v[:, None], x, 0.0)], axis=1)),
              per_leaf(v.astype(jnp.int32)), per_leaf(jnp.where(v, h, 0.0), jnp.max))
    levels = []
    if depth > 0:
        half = leaves // 2

        def one_level(carry, _):
            # the two children added as two slices (a reduction over an axis of 2 is a
            # YNNPACK fusion on XLA's CPU backend, several times slower; the same sums)
            sums, count, hmax = (a.reshape((half, 2) + a.shape[1:]) for a in carry)
            parent = (sums[:, 0] + sums[:, 1], count[:, 0] + count[:, 1],
                      jnp.maximum(hmax[:, 0], hmax[:, 1]))
            return tuple(jnp.concatenate([a, jnp.zeros_like(a)]) for a in parent), parent

        _, up = jax.lax.scan(one_level, bottom, None, length=depth)  # step i: level D-1-i
        levels = [tuple(a[depth - 1 - lv, :1 << lv] for a in up) for lv in range(depth)]
    sums, count, hmax = (jnp.concatenate(parts) for parts in zip(*levels, bottom))
    mass, mx, sx = sums[:, 0], sums[:, 1:4], sums[:, 4:7]
    com = jnp.where((mass > 0)[:, None], mx / jnp.where(mass > 0, mass, 1.0)[:, None],
                    sx / jnp.maximum(count, 1)[:, None])
    return count, mass, com, hmax


def _level_size(x, v, com_all, level, layout: TreeLayout):
    """The size max |x - com| over the real particles of each node of ``level`` (traced;
    (2^depth,), those past 2^level unused), from the centres of all nodes ``com_all``
    (n_nodes, 3), level-major."""
    node = jnp.arange(layout.n_pad) // jnp.right_shift(layout.n_pad, level)
    d2 = squared_norm(x - com_all[(jnp.left_shift(1, level) - 1) + node])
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


P2M_CHUNK_SLOTS = 65536  # slots per step of the tree's bottom-level P2M


def _level_moments(x_slots, m_slots, com_all, layout: TreeLayout, order: int,
                   moment_depth: int | None = None):
    """Moments (2^(moment_depth + 1) - 1, M) of the nodes of the levels down to
    ``moment_depth`` (None: all levels, (n_nodes, M)) about their centres of mass (centres
    ``com_all`` (n_nodes, 3), level-major); the deeper nodes' moment set is their mass alone
    and is not stored (at N = 1e6, p = 5, leaf 16 the mutual walk's full-depth tree would
    hold (2^21, 56) float64 = 0.94 GB, 94% of it masses and zeros).

    Direct P2M (eq. 28) at level ``moment_depth``, whose nodes own contiguous equal runs of
    slots (a reshape and a sum, no scatter), then exact M2M (:func:`fmmjax.expansion.m2m`)
    up the levels in one ``lax.scan`` with a level-invariant body: each step re-centres the
    children of up to 2^(moment_depth - 1) parents (the lanes past a level's 2^l nodes are
    dropped), so compile time does not grow with the depth. Work: one P2M per slot, then
    moment_depth steps of 2^moment_depth M2Ms (462 products each at p = 5), none per particle
    above the bottom level. Measured (2-core EPYC, Plummer, float64, tree build with moments,
    old and new alternated in one process): N = 1e5, leaf 16, p 5 0.65 -> 0.41 s;
    N = 1e4, p 3 51 -> 41 ms (mutual) and 25 -> 21 ms (phantom's tree). The direct P2M at
    every level it replaces (O(D N M), a sorted scatter into the scan's carry) agreed to
    7e-14 of each level's largest moment."""
    offsets = [(1 << level) - 1 for level in range(layout.depth + 1)]
    n_moments = num_components(order)
    last = layout.depth if moment_depth is None else max(0, min(moment_depth, layout.depth))
    n_nodes = (2 << last) - 1  # the nodes of levels 0..last
    per_node = layout.n_pad >> last
    centres = com_all[offsets[last]:offsets[last] + (1 << last)]

    def p2m(x, m, centre):  # the moments (k, n_moments) of k nodes from their k per_node slots
        y = x - jnp.repeat(centre, per_node, axis=0)
        mono = jax.vmap(lambda v: monomials(v, order, scaled=True))(y) * m[:, None]
        mono = mono.reshape(centre.shape[0], per_node, n_moments)
        # a node's slots added in turn where they are few (a YNNPACK reduction otherwise:
        # 28 ms of the N = 1e5, p = 5 tree; ARCHITECTURE.md, eighteenth session)
        return (sum(mono[:, j] for j in range(per_node)) if per_node <= 32
                else mono.sum(axis=1))

    # at most P2M_CHUNK_SLOTS slots' monomials at a time (a lax.map over node chunks): at
    # N = 1e6, p = 5 the whole (n_pad, 56) set and its 56 columns were 0.9 GB, the peak of
    # the gravity program (ARCHITECTURE.md, twenty-second session)
    k = 1 << max(0, (P2M_CHUNK_SLOTS // per_node).bit_length() - 1)  # nodes per chunk
    if (1 << last) <= k:
        bottom = p2m(x_slots, m_slots, centres)
    else:
        c = (1 << last) // k
        bottom = jax.lax.map(lambda a: p2m(*a), (
            x_slots.reshape(c, k * per_node, 3), m_slots.reshape(c, k * per_node),
            centres.reshape(c, k, 3))).reshape(1 << last, n_moments)
    moments_all = jax.lax.dynamic_update_slice(
        jnp.zeros((n_nodes, n_moments), x_slots.dtype), bottom, (offsets[last], 0))
    if last > 0:
        width = 1 << (last - 1)  # the parents of the deepest step
        lane = jnp.arange(width)
        recentre = jax.vmap(lambda moments, shift: m2m(moments, shift, order))

        def one_level(carry, level):
            first = jnp.left_shift(1, level) - 1  # level's offset; it has first + 1 nodes
            live = lane <= first
            parent = jnp.where(live, first + lane, 0)
            left = jnp.where(live, 2 * first + 1 + 2 * lane, 0)
            children = jnp.concatenate([left, left + live])
            shift = com_all[children] - jnp.concatenate([com_all[parent]] * 2)
            both = recentre(carry[children], shift)  # one unrolled M2M for both children
            return carry.at[jnp.where(live, parent, n_nodes)].set(
                both[:width] + both[width:], mode="drop"), None

        moments_all, _ = jax.lax.scan(one_level, moments_all, jnp.arange(last - 1, -1, -1))
    return moments_all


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
               coarse_perm=None, coarse_leaf_size: int | None = None,
               layout: TreeLayout | None = None, halved_from: int | None = None) -> Tree:
    """Build the balanced kd-tree of (N, 3) ``positions`` with (N,) ``masses`` (and (N,) h).

    jit-able (``leaf_size``, ``multipole_order`` and ``moment_depth`` static) and vmap-able
    over a leading batch axis. ``multipole_order`` adds the moments M_m = sum m y^m / m! about
    each node's centre of mass for |m| <= order (P2M at the bottom, M2M above), as used by the
    kernels. ``moment_depth`` (None: every level) limits them to the levels <= moment_depth
    (``Tree.moments`` then has moment_depth + 1 levels): a deeper node's moment set is its
    mass (exact for single particles; the mutual walk's gravity asks for the near-field leaf
    level, below which only single particles are far partners).

    ``coarse_perm`` (n_pad of leaf size ``coarse_leaf_size``,) seeds the first levels: the
    slot order of a tree of the same particles with leaves of ``coarse_leaf_size`` (e.g. the
    SPH neighbour search's, made where the particles were at that search) gives the nodes
    down to its leaf level, and only the levels below are split here; every per-node
    quantity is computed from the current positions, so the tree is valid for any seed (a
    stale one only makes nodes less compact). Without it every level is split here.

    ``layout`` (static; default ``tree_layout(N, leaf_size)``, the balanced tree) selects the
    split rule: a ``tree_layout(N, 10, split="com", depth=D)`` builds PHANTOM's
    centre-of-mass tree (``tree.needed > 1`` when D was too shallow; no coarse seed).

    ``halved_from`` (static, median split only; None: no level): the levels from it on split
    each node into the halves of its particles in the order of its parent's split axis, with
    no geometry (``split_axis`` -1 there): the mutual walk's full-depth tree below its
    near-field leaves, whose nodes are only ever taken apart into their particles (the
    sizes, centres and counts of every node are computed as for any split). Measured
    (Plummer, 2-core EPYC): see ARCHITECTURE.md, twenty-third session.
    """
    n = positions.shape[0]
    if layout is None:
        layout = tree_layout(n, leaf_size)
    elif layout.n != n:
        raise ValueError(f"layout for N = {layout.n} given for {n} particles")
    if layout.split != "median" and coarse_perm is not None:
        raise ValueError("a coarse seed is a median tree's slot order: not for a com split")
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
    perm, valid, axes, needed = _presorted_levels(pos_pad, m_pad, perm, valid, first, layout,
                                                  halved_from)
    # the seeded levels' split axes are unknown: -1
    axes = jnp.concatenate([jnp.full((first, layout.nodes(layout.depth)), -1, axes.dtype),
                            axes])
    x_s, m_s, h_s = pos_pad[perm], m_pad[perm], h_pad[perm]

    count, mass_all, com_all, hmax = _node_properties(x_s, m_s, h_s, valid, layout)
    _, size = jax.lax.scan(lambda _, lv: (None, _level_size(x_s, valid, com_all, lv, layout)),
                           None, jnp.arange(layout.depth + 1))
    size = tuple(size[lv, :layout.nodes(lv)] for lv in range(layout.depth + 1))
    axes = tuple(axes[lv, :layout.nodes(lv)] for lv in range(layout.depth))
    moments = ()
    if multipole_order is not None:
        moments = _by_level(_level_moments(x_s, jnp.where(valid, m_s, 0.0), com_all, layout,
                                           multipole_order, moment_depth), layout)
    count, mass, com, hmax = (_by_level(a, layout) for a in (count, mass_all, com_all, hmax))
    return Tree(perm, valid, count, mass, com, size, hmax, tuple(axes), moments, needed)
