"""Per-particle SPH neighbour lists from the kd-tree: fixed capacity, overflow reported as data.

A neighbour list is built once per SPH evaluation and serves the density + h Newton
iterations and the hydro forces (PHANTOM builds one trial-neighbour cache per leaf with
``getneigh`` and reuses it the same way; Price et al. 2018, PASA 35, e031, section 2.1).

Search radii. Every particle i has a search smoothing length hs_i >= h_i; the list of i holds
every other particle j with

    |x_i - x_j| < R_kern max(hs_i, hs_j)          (R_kern = 2, the M4 support),

so it holds every j that a kernel of either particle reaches while h_i <= hs_i and
h_j <= hs_j: the density sum of i needs r < 2 h_i, the symmetric hydro force r < 2 max(h_i,
h_j). Membership is symmetric (j in i's list exactly when i is in j's): r^2 is computed
from x_i - x_j, which is x_j - x_i negated, bitwise.

How. The tree is built with h = hs; the mutual walk at theta = 1 (test (5) of the paper,
r > s_a + s_b + R_kern max(h_max^a, h_max^b)) gives the unordered leaf pairs whose particles
can be that close. They are turned receiver-major (a table of source leaves per leaf, both
directions of every pair), and each receiver leaf tests its particles against the candidate
slots of its source leaves, in batches of leaves (``lax.map``) so the candidate blocks never
exceed a fixed memory. Each particle's hits are compacted into its row of K entries, and the
hits past K of the few longer lists into spill rows (:class:`NeighbourCapacity`). The search
is tiered too: every leaf is first searched with its first C_1 source leaves and its first T_1
trial neighbours, the leaves that have more of either (the edge leaves) again with all C and
T_2 trials, and the few with more than T_2 a third time with all T (the same lists, bitwise).

Everything is in the tree's slot order (rows and entries are slot indices; padding slots have
empty rows). Capacities are static (:class:`NeighbourCapacity`); what each list needed is
reported (``needed``: requested / capacity, > 1 means overflow), and an overflowed list must
be rebuilt with more room -- it is never used truncated.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .solver import any_in_batch
from .sorting import stable_argsort_bounded
from .green import squared_norm
from .tree import Tree, TreeLayout, build_tree, to_slots, tree_layout
from .walks import R_KERN, WalkCapacity, mutual_walk

__all__ = ["NeighbourCapacity", "NeighbourList", "neighbour_lists", "lists_on_tree",
           "DEFAULT_NEIGHBOUR_CAPACITY", "LEAVES_PER_BATCH"]

LEAVES_PER_BATCH = 256  # receiver leaves tested at once (bounds the candidate blocks' memory)
REDO_BATCH = 32  # leaves searched again at once (a batch computes all its leaves, used or not)


def _rows_for(fraction: float, total: int) -> int:
    """ceil(fraction x total) rows, at least 1 and at most ``total`` (the fraction rounded up
    at 1/1024, so a fraction grown by float factors gives a stable count)."""
    return max(1, min(total, -(-int(fraction * total * 1024) // 1024)))


@dataclasses.dataclass(frozen=True)
class NeighbourCapacity:
    """Static capacities of a neighbour search.

    A particle's list is two-tier (sliced ELLPACK with one spill slice): its first
    ``per_particle`` neighbours (K) in a dense (n_pad, K) block, and, only for the few
    particles with more, the next ``spill_per_row`` (K_x) in one of ``spill_fraction * n_pad``
    spill rows (R). The counts are ragged at the edge of a star, where a particle's 2h sphere
    reaches into the dense interior (N = 1e4 neutron star: median 98, p99.9 128, max 271), so
    one dense block as wide as the largest list would be mostly padding for every sum.
    ``trial_per_leaf``: trial neighbours per leaf (T); ``leaves_per_leaf``: source leaves per
    receiver leaf (both directions, the leaf itself included); ``walk``: the leaf-pair walk's
    :class:`~fmmjax.walks.WalkCapacity` (its near list holds the unordered leaf pairs).
    The search is tiered as well: every leaf is searched with its first ``sources_first``
    (C_1) source leaves and ``trial_first`` (T_1) trial neighbours, and only the leaves with
    more of either (at most ``trial_spill_fraction`` of them: the edge leaves, whose sources'
    h reach far) are searched again with all C and the first ``trial_second`` (T_2) trial
    neighbours, and the few with more than T_2 (at
    most ``trial_third_fraction`` of the leaves) a third time with all T: a leaf's cost grows
    with the trial list it is searched with (the N = 1e4 star after 96 steps: median 110 source
    leaves per leaf, the largest 362; median 399 trial neighbours, 208 of 1024 leaves above
    512, 17 above 1024, the largest 2559)."""

    per_particle: int = 128
    trial_per_leaf: int = 1920
    leaves_per_leaf: int = 320
    walk: WalkCapacity = WalkCapacity(64, 80, 128)
    spill_per_row: int = 192
    spill_fraction: float = 1.0 / 8.0
    trial_first: int = 512
    trial_spill_fraction: float = 0.5
    sources_first: int = 160
    trial_second: int = 1024
    trial_third_fraction: float = 1.0 / 16.0

    def grown(self, factor: int = 2) -> "NeighbourCapacity":
        """Every capacity multiplied by ``factor`` except the dense block's width K: a list
        longer than K + K_x needs a wider spill row, more long lists need more spill rows,
        neither needs every particle's block widened."""
        return self.grown_parts(search=True, spill=True, factor=factor)

    def grown_parts(self, search: bool, spill: bool, factor: int = 2) -> "NeighbourCapacity":
        """The search tables (T, C, the leaf-pair walk) multiplied by ``factor`` if ``search``,
        the spill tier (K_x, R) if ``spill``; K never (see :meth:`grown`)."""
        t, c, walk = self.trial_per_leaf, self.leaves_per_leaf, self.walk
        kx, frac, leaf_frac = self.spill_per_row, self.spill_fraction, self.trial_spill_fraction
        third_frac = self.trial_third_fraction
        if search:
            t, c, walk = t * factor, c * factor, walk.grown(factor)
            leaf_frac = min(1.0, leaf_frac * factor)
            third_frac = min(1.0, third_frac * factor)
        if spill:
            kx, frac = kx * factor, min(1.0, frac * factor)
        return dataclasses.replace(self, trial_per_leaf=t, leaves_per_leaf=c, walk=walk,
                                   spill_per_row=kx, spill_fraction=frac,
                                   trial_spill_fraction=leaf_frac,
                                   trial_third_fraction=third_frac)

    def grown_to(self, needed, margin: float = 1.25) -> "NeighbourCapacity":
        """The capacities that overflowed grown to ``margin`` times what was requested, from
        ``needed`` (8,): the walk's (far, near, candidates), source leaves per leaf, trial
        neighbours per leaf, leaves searched again (more than C_1 sources or T_1 trials, of
        R_L; more than T_2 trials, of R_3: the larger ratio), neighbours per particle (of
        K + K_x), spill rows. A truncated list hides what the lists after it would need, so a
        retry may overflow again."""
        def grow(cap, ratio):
            ratio = float(ratio)
            return cap if ratio <= 1 else max(cap + 1, int(cap * ratio * margin + 1))

        def grow_fraction(fraction, ratio):
            ratio = float(ratio)
            return fraction if ratio <= 1 else min(1.0, fraction * ratio * margin)
        total = self.per_particle + self.spill_per_row
        return dataclasses.replace(
            self, trial_per_leaf=grow(self.trial_per_leaf, needed[4]),
            leaves_per_leaf=grow(self.leaves_per_leaf, needed[3]),
            walk=self.walk.grown_to(needed[:3], margin),
            trial_spill_fraction=grow_fraction(self.trial_spill_fraction, needed[5]),
            trial_third_fraction=grow_fraction(self.trial_third_fraction, needed[5]),
            spill_per_row=grow(total, needed[6]) - self.per_particle,
            spill_fraction=grow_fraction(self.spill_fraction, needed[7]))

    def sizes(self, layout: TreeLayout) -> tuple[int, int, int, int, int]:
        """The list sizes used for a tree of this layout: (K, T, C, R, K_x), each capped by
        what the tree can hold (a particle has at most n_pad - 1 neighbours, a leaf at most
        n_pad trial neighbours and 2^D source leaves), so small N pays for no padding beyond
        N; R = ceil(spill_fraction n_pad) >= 1."""
        n_leaves = layout.nodes(layout.depth)
        k = min(self.per_particle, layout.n_pad)
        return (k, min(self.trial_per_leaf, layout.n_pad), min(self.leaves_per_leaf, n_leaves),
                _rows_for(self.spill_fraction, layout.n_pad),
                max(1, min(self.spill_per_row, layout.n_pad - k)))

    def trial_tiers(self, layout: TreeLayout) -> tuple[int, int]:
        """(T_1, R_L) for a tree of this layout: the first tier's trial neighbours per leaf
        (at most T) and the leaves searched again with all C and T_2 trials
        (1 <= R_L <= 2^D)."""
        n_leaves = layout.nodes(layout.depth)
        t = self.sizes(layout)[1]
        return min(self.trial_first, t), _rows_for(self.trial_spill_fraction, n_leaves)

    def redo_tiers(self, layout: TreeLayout) -> tuple[tuple[int, int], ...]:
        """The tiers that search leaves again, (T_i, R_i) each for a tree of this layout:
        (T_2, R_L), then (T, R_3) when T_2 < T; R_3 = ceil(trial_third_fraction 2^D). None
        when the first tier reads every source leaf and trial (C_1 = C, T_1 = T: small N, one
        tier, no program for the others)."""
        n_leaves = layout.nodes(layout.depth)
        _, t, c, _, _ = self.sizes(layout)
        t1, r_leaves = self.trial_tiers(layout)
        if self.first_sources(layout) == c and t1 == t:
            return ()
        t2 = min(self.trial_second, t)
        tiers = [(t2, r_leaves)]
        if t2 < t:
            tiers.append((t, _rows_for(self.trial_third_fraction, n_leaves)))
        return tuple(tiers)

    def first_sources(self, layout: TreeLayout) -> int:
        """C_1 for a tree of this layout: the first tier's source leaves per leaf (at most
        C)."""
        return min(self.sources_first, self.sizes(layout)[2])


DEFAULT_NEIGHBOUR_CAPACITY = NeighbourCapacity()


class NeighbourList(NamedTuple):
    """Neighbours in slot order, two-tier (:class:`NeighbourCapacity`).

    index: (n_pad, K) int32 slot of each of a slot's first K neighbours (entries past the
    count point at the row's own slot); valid: (n_pad, K) bool; spill_rows: (R,) int32 the
    slots whose lists are longer than K (unused spill rows: slot 0 with nothing valid);
    spill_index, spill_valid: (R, K_x) their neighbours K+1..K+K_x; count: (n_pad,) int32 real
    neighbours of each slot (0 for padding); needed: (8,) requested / capacity (walk far,
    near, candidates; leaves per leaf; trial neighbours per leaf; leaves searched again (more
    than C_1 sources or T_1 trials of R_L, more than T_2 trials of R_3: the larger);
    neighbours per particle of K + K_x; spill rows); overflow: bool."""

    index: jax.Array
    valid: jax.Array
    spill_rows: jax.Array
    spill_index: jax.Array
    spill_valid: jax.Array
    count: jax.Array = None
    needed: jax.Array = None
    overflow: jax.Array = None


def _source_table(near, near_valid, n_leaves: int, cap: int):
    """Receiver-major table (n_leaves, cap) of source leaves from the unordered leaf pairs
    (P, 2) (both directions; a self pair once), its per-leaf counts (n_leaves,) and the
    largest count / cap."""
    a, b = near[:, 0], near[:, 1]
    recv = jnp.concatenate([a, b])
    src = jnp.concatenate([b, a])
    ok = jnp.concatenate([near_valid, near_valid & (a != b)])
    key = jnp.where(ok, recv, n_leaves)
    order = stable_argsort_bounded(key, n_leaves)  # 60 -> 11 ms at N = 1e4 (fmmjax.sorting)
    recv_sorted, src_sorted = key[order], src[order]
    counts = jax.ops.segment_sum(ok.astype(jnp.int32), jnp.where(ok, recv, 0),
                                 num_segments=n_leaves)
    starts = jnp.cumsum(counts) - counts
    rank = jnp.arange(recv.shape[0]) - starts[jnp.minimum(recv_sorted, n_leaves - 1)]
    kept = (recv_sorted < n_leaves) & (rank < cap)
    row = jnp.where(kept, recv_sorted, n_leaves)  # dropped entries go to a spare row
    table = jnp.zeros((n_leaves + 1, cap), jnp.int32).at[row, jnp.where(kept, rank, 0)].set(
        src_sorted)
    return table[:n_leaves], counts, jnp.max(counts) / cap


def _first_hits(hit, candidates, k: int, fill):
    """The first ``k`` candidates of each row where ``hit`` (R, M) is set, in candidate order:
    (R, k) entries (``fill`` past the row's count) and the counts (R,). Compaction by a binary
    search of the running hit count (the j-th hit is the first position where it reaches j),
    which costs O(k log M) per row instead of a scatter of all M candidates."""
    csum = jnp.cumsum(hit.astype(jnp.int32), axis=1)
    count = csum[:, -1]
    want = jnp.arange(1, k + 1, dtype=jnp.int32)
    pos = jax.vmap(lambda c: jnp.searchsorted(c, want, side="left"))(csum)
    pos = jnp.minimum(pos, hit.shape[1] - 1)
    chosen = jnp.take_along_axis(jnp.broadcast_to(candidates, hit.shape), pos, axis=1)
    return jnp.where(want[None, :] <= count[:, None], chosen, fill), count


def lists_on_tree(tree: Tree, layout: TreeLayout, x_slots, hs_slots,
                  capacity: NeighbourCapacity, r_kern: float = R_KERN) -> NeighbourList:
    """The neighbour lists of a tree built with h = hs (see the module docstring).

    x_slots (n_pad, 3) and hs_slots (n_pad,) are the positions and search smoothing lengths in
    the tree's slot order (``to_slots``); padding slots are excluded by ``tree.valid``.

    Three filters, each exact for what it keeps: the leaf pairs of the walk (no particle pair
    of a rejected leaf pair is within reach); per receiver leaf a, the trial neighbours j of its
    source leaves with |x_j - com_a| < s_a + R_kern max(hs_max^a, hs_j) (PHANTOM's per-leaf
    trial-neighbour cache; a particle i of a is within s_a of com_a, so every j it needs
    passes); per particle, r_ij < R_kern max(hs_i, hs_j)."""
    walk = mutual_walk(tree, layout, 1.0, capacity.walk, r_kern)
    depth = layout.depth
    n_leaves, s = layout.nodes(depth), layout.leaf_slots
    k, t, c, r_spill, k_spill = capacity.sizes(layout)
    table, leaf_counts, leaf_ratio = _source_table(walk.near, walk.near_valid, n_leaves, c)
    valid_slots = tree.valid
    com, size, hmax = tree.com[depth], tree.size[depth], tree.hmax[depth]

    t1, _ = capacity.trial_tiers(layout)
    c1 = capacity.first_sources(layout)

    def one_leaf(args, c_used, t):
        """The lists of one leaf's particles from its first ``c_used`` source leaves and
        ``t`` trial neighbours: (S, K + K_x) entries, (S,) counts (all hits among those
        trials), the trial count (among those sources)."""
        leaf, sources, n_sources = args
        sources = sources[:c_used]
        lane = jnp.arange(s, dtype=jnp.int32)  # int32 slots (not int64 under x64): half the
        own = leaf * s + lane                  # traffic of the candidate and result blocks (S,)
        cand = (sources[:, None] * s + lane[None, :]).reshape(-1)        # (c_used S,)
        cand_ok = jnp.repeat(jnp.arange(c_used) < n_sources, s) & valid_slots[cand]
        # trial neighbours of the leaf
        d = x_slots[cand] - com[leaf]
        reach_leaf = size[leaf] + r_kern * jnp.maximum(hmax[leaf], hs_slots[cand])
        near_leaf = cand_ok & (squared_norm(d) < reach_leaf * reach_leaf)
        trial, n_trial = _first_hits(near_leaf[None], cand[None], t, 0)
        trial, n_trial = trial[0], n_trial[0]
        trial_ok = jnp.arange(t) < n_trial
        # neighbours of each particle of the leaf among the trial neighbours
        dx = x_slots[own][:, None, :] - x_slots[trial][None, :, :]
        r2 = squared_norm(dx)                                            # (S, T)
        reach = r_kern * jnp.maximum(hs_slots[own][:, None], hs_slots[trial][None, :])
        hit = (trial_ok[None, :] & valid_slots[own][:, None] & (r2 < reach * reach)
               & (trial[None, :] != own[:, None]))
        index, count = _first_hits(hit, trial[None, :], k + k_spill, own[:, None])
        return index, count, n_trial

    leaves = jnp.arange(n_leaves, dtype=jnp.int32)
    n_sources = jnp.minimum(leaf_counts, c)
    # first tier: C_1 sources, T_1 trials
    index, count, n_trial = jax.lax.map(lambda a: one_leaf(a, c1, t1),
                                        (leaves, table, n_sources),
                                        batch_size=min(LEAVES_PER_BATCH, n_leaves))

    def redo(rows, flagged, t_tier, r_tier):
        """The ``flagged`` leaves (n_leaves,) searched again with all C and ``t_tier`` trials,
        at most ``r_tier`` of them, their rows replaced (their first trials and hits
        are the same, in the same order: the lists are those of one tier), in batches of
        REDO_BATCH leaves that are skipped past the last flagged one, so that a roomy R costs
        nothing until it is used; flagged leaves past R (reported through needed, never used)
        are dropped."""
        batch = min(REDO_BATCH, r_tier)
        n_batches = -(-r_tier // batch)
        again = jnp.nonzero(flagged, size=n_batches * batch,
                            fill_value=n_leaves)[0].astype(jnp.int32)
        safe = jnp.minimum(again, n_leaves - 1)
        target = jnp.where(jnp.arange(n_batches * batch) < r_tier, again, n_leaves)

        def redo_batch(rows, xs):
            leaf, sources, n_src, target = xs

            def run(rows):
                redone = jax.vmap(lambda *a: one_leaf(a, c, t_tier))(leaf, sources, n_src)
                return tuple(r.at[target].set(x, mode="drop") for r, x in zip(rows, redone))
            return jax.lax.cond(any_in_batch(target < n_leaves), run, lambda r: r, rows), None

        shaped = [a.reshape((n_batches, batch) + a.shape[1:])
                  for a in (safe, table[safe], n_sources[safe], target)]
        return jax.lax.scan(redo_batch, rows, shaped)[0]

    # the leaves with more than C_1 source leaves or T_1 trial neighbours, searched again with
    # all C and T_2 trials; those with more than T_2 trials (the count is complete once all C
    # are searched) a third time with all T
    # (none when the first tier reads every source and trial: NeighbourCapacity.redo_tiers)
    flagged = (n_sources > c1) | (n_trial > t1)
    long_ratio = jnp.zeros(())
    rows = (index, count, n_trial)
    for t_tier, r_tier in capacity.redo_tiers(layout):
        rows = redo(rows, flagged, t_tier, r_tier)
        long_ratio = jnp.maximum(long_ratio, jnp.sum(flagged) / r_tier)
        flagged = rows[2] > t_tier
    index, count, n_trial = rows
    index = index.reshape(n_leaves * s, k + k_spill)
    count = count.reshape(n_leaves * s)
    valid = jnp.arange(k)[None, :] < jnp.minimum(count, k)[:, None]
    # the lists longer than K go on in spill rows
    spilling = count > k
    n_spilling = jnp.sum(spilling)
    spill_rows = jnp.nonzero(spilling, size=r_spill, fill_value=0)[0].astype(jnp.int32)
    spill_valid = ((jnp.arange(r_spill) < n_spilling)[:, None]
                   & (k + jnp.arange(k_spill)[None, :] < count[spill_rows][:, None]))
    needed = jnp.concatenate([walk.needed, jnp.stack([
        leaf_ratio, jnp.max(n_trial) / t, long_ratio, jnp.max(count) / (k + k_spill),
        n_spilling / r_spill])]).astype(jnp.float32)
    return NeighbourList(index[:, :k].astype(jnp.int32), valid, spill_rows,
                         index[spill_rows, k:].astype(jnp.int32), spill_valid, count, needed,
                         jnp.any(needed > 1))


def neighbour_lists(positions, masses, h_search, *, leaf_size: int,
                    capacity: NeighbourCapacity = DEFAULT_NEIGHBOUR_CAPACITY):
    """Build the tree of (N, 3) ``positions`` with search smoothing lengths ``h_search`` (N,)
    and its neighbour lists: (Tree, NeighbourList), the lists in slot order. jit-able
    (``leaf_size``, ``capacity`` static); nothing is retried here (check ``overflow``)."""
    layout = tree_layout(positions.shape[0], leaf_size)
    tree = build_tree(positions, masses, h_search, leaf_size=leaf_size)
    lists = lists_on_tree(tree, layout, to_slots(positions, tree),
                          to_slots(h_search, tree, 1.0), capacity)
    return tree, lists
