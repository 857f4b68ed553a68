"""Tree walks that build fixed-capacity interaction lists inside ``jit`` (falcON's
``MutualInteractor`` role; the kernel that evaluates an accepted pair is separate).

``phantom_walk`` (PHANTOM's ``getneigh``; the paper's section 2): every leaf alpha walks the tree
from the root. A node beta is *opened* when

    theta^2 r^2 <= s_b^2              (mac="source", criterion (4), PHANTOM v2025), or
    theta^2 r^2 <= (s_a + s_b)^2      (mac="pair", PHANTOM's later test), or
    r^2 < (s_a + s_b + R_kern max(h_max^a, h_max^b))^2                             (eq. 5),

with r the distance between the centres of mass of alpha and beta; an opened leaf is summed
directly into alpha (one-sided, ``near``), an opened node is replaced by its two children, and
a node that is not opened is accepted into alpha's far list (one-sided M2L into alpha's local
expansion about its own centre, no L2L). The walk is level-synchronous: the candidates at level
l are (leaf, node-of-level-l) pairs. The test is not symmetric, so Newton's third law is not
kept (section 2). The non-strict <= makes theta = 0 open everything (direct summation), also
for nodes of zero size.

``mutual_walk`` (Dehnen 2000/2002): every unordered pair of cells at one level is considered
once, starting from the root's self pair. A pair of distinct non-empty cells is *far* when

    theta r > s_a + s_b   and   r > s_a + s_b + R_kern max(h_max^a, h_max^b)       (cf. eq. 4-5)

(the symmetric MAC and PHANTOM's smoothing-overlap test (5)); far pairs are evaluated once by a
mutual M2L. Otherwise the pair is split into the pairs of children (a self pair into its two
children's self pairs and their cross pair), or, at the leaf level, kept as a *near* leaf pair
and summed directly once. theta = 0 makes every pair near: direct summation.

Lists have static capacities. Every compaction counts what it needed; ``overflow`` is true when
any list was too short, and the caller must redo the computation with more room (``fmmjax.gravity``
does) -- a list is never silently truncated.
"""
from __future__ import annotations

import dataclasses
import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .green import squared_norm
from .counting import running_count
from .tree import Tree, TreeLayout, near_field_leaves

__all__ = ["WalkCapacity", "InteractionLists", "DualLists", "MutualRules", "PhantomRules",
           "level_walk", "dual_walk", "mutual_walk", "phantom_walk", "WALKS", "MACS", "R_KERN",
           "compact", "WALK_CHUNK", "WIDE_LEAVES"]

WALKS = ("mutual", "phantom")  # the two walks: Dehnen's mutual dual walk, PHANTOM's leaf <- node
R_KERN = 2.0  # support radius of the M4 cubic spline in units of h
MACS = ("source", "pair")  # phantom_walk opening criteria: theta r vs s_b (eq. 4) or s_a + s_b


@dataclasses.dataclass(frozen=True)
class WalkCapacity:
    """Static list capacities. Mutual walk: far pairs per node at each level, near leaf pairs
    per leaf, candidate pairs per node, multiplied by the number of nodes of the level.
    Phantom walk: far nodes per leaf at each level, near leaves per leaf, candidates per leaf,
    multiplied by the number of leaves (a leaf has at most 2^l candidates at level l, which
    bounds the shallow levels)."""

    far_per_node: int = 48
    near_per_leaf: int = 48
    candidates_per_node: int = 48

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"WalkCapacity.{field.name} must be an integer >= 1, got "
                                 f"{value!r}")

    def grown(self, factor: int = 2) -> "WalkCapacity":
        """Every capacity multiplied by ``factor``."""
        return WalkCapacity(self.far_per_node * factor, self.near_per_leaf * factor,
                            self.candidates_per_node * factor)

    def at_least(self, other: "WalkCapacity") -> "WalkCapacity":
        """Each capacity the larger of this one's and ``other``'s."""
        return WalkCapacity(*(max(a, b) for a, b in zip(dataclasses.astuple(self),
                                                          dataclasses.astuple(other))))

    def grown_to(self, needed, margin: float = 1.25) -> "WalkCapacity":
        """The capacities that overflowed (needed[i] > 1, in the order far, near, candidates)
        grown to ``margin`` times what was requested; the others unchanged. A truncated
        candidate list hides what the deeper lists would need, so a retry may overflow again."""
        def grow(cap, ratio):
            ratio = float(ratio)
            return cap if ratio <= 1 else max(cap + 1, int(cap * ratio * margin + 1))
        return WalkCapacity(grow(self.far_per_node, needed[0]),
                            grow(self.near_per_leaf, needed[1]),
                            grow(self.candidates_per_node, needed[2]))


class InteractionLists(NamedTuple):
    """far: (C, 2) int32 far pairs of heap indices (node k of level l is 2^l - 1 + k) of every
    level, level after level (root first), each level's in candidate order; far_valid: (C,)
    bool, a prefix; C is the sum of the levels' capacities (``rules.far_capacity``), each
    level's pairs past its own capacity dropped. near: (P, 2) leaf pairs (indices within the
    leaf level; a == b for a leaf's self interaction), near_valid: (P,); needed: the largest
    requested size / capacity ratio of each kind of list, (3,) for (far, near, candidates), over
    all levels (> 1 means overflow); overflow: bool. Unused rows of far and near are zeros.
    Mutual walk: both entries of a far pair are nodes of one level, each pair stands for both
    directions. Phantom walk: entry 0 is the receiving *leaf*, entry 1 the source node; near
    pairs are (receiving leaf, source leaf), one direction only."""

    far: jax.Array
    far_valid: jax.Array
    near: jax.Array
    near_valid: jax.Array
    needed: jax.Array
    overflow: jax.Array


def _append(buf, items, mask, count, base=0, limit=None):
    """items[mask] (K, ...) written into ``buf`` at rows base + count, base + count + 1, ...
    in order, the ones past ``buf``'s end (or past the first ``limit`` of these rows)
    dropped: (buf, count + how many ``mask`` holds). ``count`` is what earlier appends of the
    same run requested, so a run of appends writes what one append of everything would."""
    pos = count + jnp.cumsum(mask.astype(jnp.int32)) - 1  # int32 even under x64: half the memory
    keep = mask if limit is None else mask & (pos < limit)
    buf = buf.at[jnp.where(keep, base + pos, buf.shape[0])].set(items, mode="drop")
    return buf, count + jnp.sum(mask, dtype=jnp.int32)


def scan_row_chunks(body, carry, rows, valid, chunk: int):
    """``lax.scan`` of ``body(carry, (block, v)) -> (carry, None)`` over ``rows`` (C, ...) and
    ``valid`` (C,) in consecutive chunks of ``chunk`` rows, each read from the arrays
    themselves by a dynamic slice: neither a padded copy nor a copy per column is made (at N
    = 1e6, PHANTOM's walk: the M2L's column copies of its far list were 1.18 GB;
    ARCHITECTURE.md, twenty-sixth session). Where C is not a multiple of ``chunk`` the last
    chunk is the last ``chunk`` rows, those of them that the chunk before holds masked
    invalid. Returns the carry (``carry`` itself for C = 0)."""
    c = valid.shape[0]
    if c == 0:
        return carry
    chunk = max(1, min(chunk, c))
    offsets = jnp.arange(chunk, dtype=jnp.int32)

    def step(carry, i):
        first = i * chunk
        start = jnp.minimum(first, c - chunk)
        block = jax.lax.dynamic_slice_in_dim(rows, start, chunk)
        v = jax.lax.dynamic_slice_in_dim(valid, start, chunk) & (start + offsets >= first)
        return body(carry, (block, v))

    carry, _ = jax.lax.scan(step, carry, jnp.arange(-(-c // chunk), dtype=jnp.int32))
    return carry


def compact(items, mask, capacity: int):
    """Pack items[mask] (K, ...) into a (capacity, ...) buffer: (buffer, valid, requested).

    Entries past the capacity are dropped here, but ``requested`` reports how many there were,
    so the caller can detect the overflow and retry."""
    buf, requested = _append(jnp.zeros((capacity,) + items.shape[1:], items.dtype), items, mask,
                             jnp.zeros((), jnp.int32))
    valid = jnp.arange(capacity) < jnp.minimum(requested, capacity)
    return buf, valid, requested


def _lists(far, far_valid, near, near_valid, ratios) -> InteractionLists:
    needed = jnp.stack([jnp.max(jnp.stack([r for k, r in ratios if k == kind] or [jnp.zeros(())]))
                        for kind in range(3)])
    return InteractionLists(far, far_valid, near, near_valid, needed,
                            jnp.any(needed > 1))


class MutualRules:
    """The mutual walk's policy (Dehnen 2002): candidates are unordered pairs of cells of one
    level, starting from the root's self pair. ``classify`` accepts a pair of distinct non-empty
    cells as far when theta r > s_a + s_b and r > s_a + s_b + R_kern max(h_max^a, h_max^b) (the
    symmetric MAC and the smoothing-overlap test (5)) and splits the rest; ``children`` replaces
    a self pair by its two children's self pairs and their cross pair, any other pair by its
    four children pairs. Capacities scale with the nodes of the level."""

    children_per_pair = 4
    every_child_kept = False  # a self pair has three children, not four

    def __init__(self, theta, r_kern: float = R_KERN):
        self.theta, self.r_kern = theta, r_kern

    def start(self, layout: TreeLayout):
        return jnp.zeros((1, 2), jnp.int32), jnp.ones((1,), bool)

    def classify(self, tree: Tree, layout: TreeLayout, level: int, cand, cand_valid):
        a, b = cand[:, 0], cand[:, 1]
        com, size, hmax, count = (tree.com[level], tree.size[level], tree.hmax[level],
                                  tree.count[level])
        same = a == b
        empty = (count[a] == 0) | (count[b] == 0)
        r = jnp.sqrt(squared_norm(com[a] - com[b]))
        reach = size[a] + size[b]
        separated = ((self.theta * r > reach)
                     & (r > reach + self.r_kern * jnp.maximum(hmax[a], hmax[b])))
        live = cand_valid & ~empty
        accept = live & ~same & separated
        return accept, live & ~accept

    def children(self, cand, split):
        a, b = cand[:, 0], cand[:, 1]
        same = a == b
        ca, cb = 2 * a, 2 * b
        kids = jnp.stack([
            jnp.stack([ca, cb], 1),
            jnp.stack([ca + 1, cb + 1], 1),
            jnp.stack([ca, cb + 1], 1),
            jnp.stack([ca + 1, cb], 1),
        ], axis=1)  # (K, 4, 2)
        return kids, jnp.stack([split, split, split, split & ~same], axis=1)

    def far_capacity(self, capacity: WalkCapacity, layout: TreeLayout, level: int) -> int:
        return capacity.far_per_node * layout.nodes(level)

    def heap_offsets(self, layout: TreeLayout, level: int) -> tuple:
        """The heap index offsets of a candidate's two entries at ``level``."""
        return ((1 << level) - 1, (1 << level) - 1)

    def near_capacity(self, capacity: WalkCapacity, layout: TreeLayout) -> int:
        return capacity.near_per_leaf * layout.nodes(layout.depth)

    def candidate_capacity(self, capacity: WalkCapacity, layout: TreeLayout, level: int) -> int:
        return capacity.candidates_per_node * layout.nodes(level)


class PhantomRules:
    """PHANTOM's policy (its ``getneigh``): candidates are (leaf, node of level l) pairs,
    starting from every leaf with the root. ``classify`` opens the node when
    theta^2 r^2 <= s_b^2 (``mac="source"``, criterion (4)) or theta^2 r^2 <= (s_a + s_b)^2
    (``mac="pair"``), or r^2 < (s_a + s_b + R_kern max(h_max^a, h_max^b))^2 (5), and accepts it
    otherwise; ``children`` replaces an opened node by its two children. Capacities scale with
    the number of leaves (a leaf has at most 2^l candidates at level l)."""

    children_per_pair = 2
    every_child_kept = True  # a split pair's children are all candidates (none masked)

    def __init__(self, theta, r_kern: float = R_KERN, mac: str = "source"):
        if mac not in MACS:  # phantom_walk is public: never fall through to a criterion
            raise ValueError(f"mac must be one of {MACS}, got {mac!r}")
        self.theta, self.r_kern, self.mac = theta, r_kern, mac

    def start(self, layout: TreeLayout):
        n_leaves = layout.nodes(layout.depth)
        cand = jnp.stack([jnp.arange(n_leaves, dtype=jnp.int32), jnp.zeros(n_leaves, jnp.int32)],
                         1)
        return cand, jnp.ones((n_leaves,), bool)

    def classify(self, tree: Tree, layout: TreeLayout, level: int, cand, cand_valid):
        depth = layout.depth
        leaf_com, leaf_size = tree.com[depth], tree.size[depth]
        leaf_h, leaf_count = tree.hmax[depth], tree.count[depth]
        leaf, node = cand[:, 0], cand[:, 1]
        com, size, hmax, count = (tree.com[level], tree.size[level], tree.hmax[level],
                                  tree.count[level])
        empty = (leaf_count[leaf] == 0) | (count[node] == 0)
        r2 = squared_norm(leaf_com[leaf] - com[node])
        reach = size[node] if self.mac == "source" else leaf_size[leaf] + size[node]
        overlap = leaf_size[leaf] + size[node] + self.r_kern * jnp.maximum(leaf_h[leaf],
                                                                           hmax[node])
        opened = (self.theta * self.theta * r2 <= reach * reach) | (r2 < overlap * overlap)
        live = cand_valid & ~empty
        return live & ~opened, live & opened

    def children(self, cand, split):
        leaf, node = cand[:, 0], cand[:, 1]
        kids = jnp.stack([jnp.stack([leaf, 2 * node], 1), jnp.stack([leaf, 2 * node + 1], 1)],
                         axis=1)  # (K, 2, 2)
        return kids, jnp.stack([split, split], axis=1)

    def far_capacity(self, capacity: WalkCapacity, layout: TreeLayout, level: int) -> int:
        return layout.nodes(layout.depth) * min(capacity.far_per_node, layout.nodes(level))

    def heap_offsets(self, layout: TreeLayout, level: int) -> tuple:
        """The heap index offsets of a candidate's entries: the leaf's, the node's."""
        return ((1 << layout.depth) - 1, (1 << level) - 1)

    def near_capacity(self, capacity: WalkCapacity, layout: TreeLayout) -> int:
        return layout.nodes(layout.depth) * min(capacity.near_per_leaf,
                                                layout.nodes(layout.depth))

    def candidate_capacity(self, capacity: WalkCapacity, layout: TreeLayout, level: int) -> int:
        return layout.nodes(layout.depth) * min(capacity.candidates_per_node,
                                                layout.nodes(level))


# scatter dimensions for updates (P, w, c) written (or added) as whole windows of w rows at
# the row starts (P, 1) of a (rows, c) operand: the children pairs of a split candidate (the
# level walk's and the dual walk's), the mutual near field's (ax, ay, az, phi) rows of a tile
# side (fmmjax.solver)
ROW_WINDOWS = jax.lax.ScatterDimensionNumbers(update_window_dims=(1, 2), inserted_window_dims=(),
                                              scatter_dims_to_operand_dims=(0,))


# candidates processed per step of a level of :func:`level_walk`: classifying them gathers a
# dozen per-candidate quantities (centres, sizes, h_max, counts of both nodes) and their far
# pairs and children need running counts and scatter targets, each an array over the
# level's candidates; at N = 1e6 (phantom walk, leaf 10: 2^17 leaves x 160 candidates = 21M
# per level) those were most of the program's 6.72 GiB of temporaries (ARCHITECTURE.md,
# twenty-fifth session). The lists are the same, in steps or not.
LEVEL_CHUNK = 1 << 20


def _level_step(rules, tree: Tree, layout: TreeLayout, level: int, cand, cand_valid, far,
                far_base, cap_far: int, cap_out: int):
    """One level of :func:`level_walk`: the candidates (K, 2) classified, the accepted ones
    appended to ``far`` (the pooled far list, heap indices) from row ``far_base`` on, at most
    ``cap_far`` of them, the split ones packed into the next list of ``cap_out`` rows (the
    near list at the leaf level, the next level's candidates above it). Returns (far, far
    pairs requested, next list, its valid mask, its rows requested).

    The candidates are taken LEVEL_CHUNK at a time (:func:`scan_row_chunks`; one step when
    they are fewer; the last step's rows already taken are masked invalid, and an invalid
    candidate is neither accepted nor split),
    each step writing at the counts of the steps before it, so the lists are those of one
    step over all of them. Where the rule keeps every child of a split pair (PHANTOM's two)
    and ``cap_out`` is a multiple of their number, the k-th split candidate's children go to
    rows c k .. c k + c - 1 as one window (written whole or dropped whole), without a running
    count over the children."""
    leaf_level = level == layout.depth
    c = rules.children_per_pair
    by_rank = not leaf_level and rules.every_child_kept and cap_out % c == 0
    offsets = jnp.asarray(rules.heap_offsets(layout, level), jnp.int32)
    drop = jax.lax.GatherScatterMode.FILL_OR_DROP

    def step(carry, chunk):
        far, n_far, out, n_out = carry
        pairs, valid = chunk
        accept, split = rules.classify(tree, layout, level, pairs, valid)
        far, n_far = _append(far, (pairs + offsets).astype(jnp.int32), accept, n_far,
                             base=far_base, limit=cap_far)
        if leaf_level:
            items, keep = pairs, split
        else:
            items, keep = rules.children(pairs, split)
        if by_rank:  # keep: (k, c) all equal to split
            rank = n_out + jnp.cumsum(split.astype(jnp.int32)) - 1
            start = jnp.where(split, c * rank, cap_out)
            out = jax.lax.scatter(out, start[:, None], items.astype(out.dtype), ROW_WINDOWS,
                                  mode=drop)
            n_out = n_out + jnp.sum(split, dtype=jnp.int32)
        else:
            out, n_out = _append(out, items.reshape(-1, 2).astype(out.dtype), keep.reshape(-1),
                                 n_out)
        return (far, n_far, out, n_out), None

    zero = jnp.zeros((), jnp.int32)
    # the next list's zeros made from this level's candidates (indices are >= 0, so their
    # minimum with 0 is 0): XLA merges equal constant zeros into one and gave every level's loop
    # its copy of it at the program's start, all live together (N = 1e6, PHANTOM's walk:
    # ten (21M, 2) lists, 1.6 GB; ARCHITECTURE.md, twenty-sixth session)
    start = jnp.min(cand[:1, 0], initial=0)  # 0, but from the data (and for no candidates)
    carry = (far, zero, jnp.full((cap_out, 2), start, cand.dtype), zero)
    if cand.shape[0] <= LEVEL_CHUNK:
        carry, _ = step(carry, (cand, cand_valid))
    else:
        carry = scan_row_chunks(step, carry, cand, cand_valid, LEVEL_CHUNK)
    far, n_far, out, n_out = carry
    out_requested = c * n_out if by_rank else n_out
    return far, n_far, out, jnp.arange(cap_out) < jnp.minimum(out_requested, cap_out), \
        out_requested


def level_walk(tree: Tree, layout: TreeLayout, rules, capacity: WalkCapacity) -> InteractionLists:
    """The one level-synchronous walk loop (falcON's interactor: the walk asks its ``rules``).

    At every level l the candidate pairs are classified by ``rules.classify`` into accepted
    (-> the far list) and split; at the leaf level the split pairs become the near list,
    above it ``rules.children`` gives the next level's candidates (:func:`_level_step`).
    Every list is compacted into its static capacity (``rules.*_capacity``) and reports what
    it needed.

    The far pairs of all levels go into one buffer (heap indices), each level's written at
    the count of the pairs before it and cut at its own capacity: the per-level lists and
    their copy into one list for the M2L are gone (the phantom walk at N = 1e6 held twelve
    (12.6M, 2) lists and a (155M, 2) copy of them; ARCHITECTURE.md, twenty-fifth session), the
    pairs and their order are the same."""
    cand, cand_valid = rules.start(layout)
    far_total = sum(rules.far_capacity(capacity, layout, lv) for lv in range(layout.depth + 1))
    far = jnp.zeros((far_total, 2), jnp.int32)
    filled = jnp.zeros((), jnp.int32)  # far pairs written so far
    ratios = []
    for level in range(layout.depth + 1):
        cap_far = rules.far_capacity(capacity, layout, level)
        leaf_level = level == layout.depth
        cap_out = (rules.near_capacity(capacity, layout) if leaf_level
                   else rules.candidate_capacity(capacity, layout, level + 1))
        far, req_far, cand, cand_valid, req = _level_step(rules, tree, layout, level, cand,
                                                          cand_valid, far, filled, cap_far,
                                                          cap_out)
        filled = filled + jnp.minimum(req_far, cap_far)
        ratios.append((0, req_far / cap_far))
        ratios.append((1 if leaf_level else 2, req / cap_out))
    return _lists(far, jnp.arange(far_total) < filled, cand, cand_valid, ratios)


def mutual_walk(tree: Tree, layout: TreeLayout, theta, capacity: WalkCapacity = WalkCapacity(),
                r_kern: float = R_KERN) -> InteractionLists:
    """Build the mutual (symmetric) interaction lists of ``tree`` (:class:`MutualRules`);
    theta traced, the rest static."""
    return level_walk(tree, layout, MutualRules(theta, r_kern), capacity)


def phantom_walk(tree: Tree, layout: TreeLayout, theta, capacity: WalkCapacity = WalkCapacity(),
                 r_kern: float = R_KERN, mac: str = "source") -> InteractionLists:
    """Build PHANTOM's leaf <- node interaction lists of ``tree`` (:class:`PhantomRules`);
    theta traced, the rest static."""
    return level_walk(tree, layout, PhantomRules(theta, r_kern, mac), capacity)


class DualLists(NamedTuple):
    """What :func:`dual_walk` returns. Nodes are heap indices of the full-depth tree (node k of
    level l is 2^l - 1 + k; its children are 2g + 1 and 2g + 2).

    far: (F, 2) mutual far pairs of nodes of any levels. Cell-cell pairs fill it from the front
    (``far_valid``), cell-body pairs (one node a single particle, always the second entry)
    from the back (``far_body_valid``). near: (P, 2) pairs of nodes of at most a leaf's
    particles, summed directly once (a == b: a node's own pairs); node-node pairs from the
    front (``near_valid``), node-body pairs (the body second) from the back
    (``near_body_valid``). near_wide: (P, 2) near pairs of a node of at most a leaf's particles
    (first) and a node of at most ``WIDE_LEAVES`` leaves' particles (second), valid where
    ``near_wide_valid``; the three near kinds share the near capacity P. needed: (3,) requested
    / capacity of the far, near (all three kinds together) and candidate lists (> 1 means
    overflow); overflow: bool; examined: candidate pairs classified (not the self pairs,
    settled before the walk)."""

    far: jax.Array
    far_valid: jax.Array
    far_body_valid: jax.Array
    near: jax.Array
    near_valid: jax.Array
    near_body_valid: jax.Array
    near_wide: jax.Array
    near_wide_valid: jax.Array
    needed: jax.Array
    overflow: jax.Array
    examined: jax.Array


def _packed_running_counts(flags, block: int = 32, bits: int = 6):
    """``running_count(flags, axis=0)`` of boolean ``flags`` (C, K) with K * bits <= 31: the K
    columns packed into the bit fields of one int32 (a field counts at most ``block`` < 2^bits
    rows), counted within blocks of ``block`` rows, then the blocks' totals counted. The same
    integers as one count of the (C, K) columns, but one int32 column scanned over log2(block)
    levels and (C / block, K) totals over log2(C / block) instead of (C, K) over log2(C): the
    dual walk's per-round count of its five kinds and of the pairs it splits (six columns in
    5-bit fields, blocks of 16; ARCHITECTURE.md, twenty-third and twenty-fourth sessions).
    Other shapes fall back to :func:`fmmjax.counting.running_count`."""
    c, k = flags.shape
    if c % block or k * bits > 31 or block >= (1 << bits):
        return running_count(flags, axis=0)
    packed = sum(flags[:, j].astype(jnp.int32) << (bits * j) for j in range(k))
    within = running_count(packed.reshape(c // block, block), axis=1)
    fields = jnp.stack([(within >> (bits * j)) & ((1 << bits) - 1) for j in range(k)], axis=2)
    totals = fields[:, -1]
    before = running_count(totals, axis=0) - totals
    return (fields + before[:, None, :]).reshape(c, k)


WALK_CHUNK = 8192
# a failing pair of a leaf-sized node and a node of at most WIDE_LEAVES leaves' particles is
# summed directly (one leaf x WIDE_LEAVES-leaf tile) instead of taking the leaf apart into
# cell-body pairs. Measured (Plummer, p = 5, theta 0.4, leaf size 10): N = 2e4 p99 3.7e-4 in
# 1.46 s -> 2.1e-4 in 1.06 s; N = 1e5 6.6e-4 in 8.2 s -> 6.6e-4 in 6.9 s (ARCHITECTURE.md)
WIDE_LEAVES = 4


def dual_walk(tree: Tree, layout: TreeLayout, theta, capacity: WalkCapacity, leaf_size: int,
              r_kern: float = R_KERN, chunk: int = WALK_CHUNK) -> DualLists:
    """falcON's mutual interactor (Dehnen 2002, sect. 3.2) on a full-depth tree (one particle
    per leaf slot, ``layout.leaf_size == 1``), as one rolled ``lax.while_loop``.

    Candidates are unordered pairs of nodes of any levels, starting from the root's self pair.
    A pair of distinct non-empty nodes is accepted as far (one mutual M2L) when

        theta r > s_a + s_b   and   r > s_a + s_b + R_kern max(h_max^a, h_max^b),

    the symmetric MAC and PHANTOM's smoothing-overlap test (5). A pair that fails is summed
    directly when both nodes hold at most ceil(N / 2^D) particles, the slots of a leaf of the
    ``leaf_size`` tree (:func:`fmmjax.tree.tree_layout`), or when one of two distinct nodes (no
    single particle) does and the other holds at most ``WIDE_LEAVES`` times that (a "wide"
    near tile, of the width :func:`fmmjax.solver.near_field` sums: exact, and cheaper than
    taking the leaf apart into one cell-body pair per particle); otherwise the larger node (by
    size s; a single particle is never split) is replaced by its two children, and a self pair
    by its children's self pairs and their cross pair. Nodes below the leaf level holding 2 or
    more particles are never far partners and are always the one split (their particles sit at
    their edge, the worst place for a local expansion), so a leaf that must be split is taken
    apart into its particles, which meet cells through cell-body pairs (a P2L for the cell, an
    M2P for the particle: :func:`fmmjax.solver.far_field_locals`).

    Self pairs are settled before the loop, all at once: a node's self pair is reached exactly
    when its parent holds more than a leaf's slots, and is then listed as near (at most a
    leaf's particles) or split into its children's self pairs and their cross pair, which
    starts the stack. The walk itself meets only pairs of distinct nodes, and a split one has
    exactly two children pairs. The candidates wait on the stack: each round pops the top
    ``chunk`` of them and pushes both children pairs of each split one as one (2, 2) window
    at twice its rank among the split (counted with the five kinds in one packed count), so
    the walk is depth first (the waiting pairs stay few: a breadth-first queue held 5x more at
    N = 1e4) and its work is proportional to the pairs examined, not to the capacities.
    Measured against the walk that started from the root's self pair and pushed up to three
    children per pair through a running count of its own (twenty-fourth session, the same
    lists as sets): Plummer 1e5, leaf 16, theta 0.52 0.334 -> 0.243 s, N = 1e4 leaf 10
    0.046 -> 0.031 s (min of 15-25 alternated calls).
    Capacities (static): far pairs ``far_per_node``, near pairs ``near_per_leaf`` and waiting
    candidates ``candidates_per_node``, each per leaf of the ``leaf_size`` tree (2^D leaves).
    Measured (Plummer N = 2e4, theta 0.5, leaf size 10): 0.19M cell-cell and 1.04M cell-body
    far pairs, 0.08M node and 0.07M node-body near pairs; p99 force error 1.6e-2 in 0.66 s
    against the same-level walk's (:func:`mutual_walk`) 2.7e-2 in 1.49 s. Every list reports
    what it requested; a list is never silently truncated (``overflow``)."""
    block, top = near_field_leaves(layout, leaf_size)  # the near field's leaves
    n_leaves = 1 << top
    cap_far = capacity.far_per_node * n_leaves
    cap_near = capacity.near_per_leaf * n_leaves
    cap_cand = max(capacity.candidates_per_node * n_leaves, 8 * chunk)  # the stack
    sg = jax.lax.stop_gradient
    com = sg(jnp.concatenate(tree.com))
    dtype = com.dtype
    count = jnp.concatenate(tree.count)
    size = sg(jnp.concatenate(tree.size))
    hmax = sg(jnp.concatenate(tree.hmax))
    centre = [com[:, k] for k in range(3)]
    # per-node flags, precomputed: small enough for the near field, can be split, and has a
    # non-empty left / right child. Separate arrays, not one table of rows: on this CPU a
    # 9-column row gather cost 15.6 ns, nine scalar gathers 8.8 ns
    kids_count = jnp.concatenate([count[1:], jnp.zeros((count.shape[0] + 1,), count.dtype)])
    small_node, can_split = count <= block, count > 1
    level = jnp.concatenate([jnp.full((1 << lv,), lv, jnp.int32)
                             for lv in range(layout.depth + 1)])
    # nodes below the leaves are far partners only as single particles (bodies): a node of 2-9
    # particles has them at its edge, the worst place for its local expansion
    if layout.split == "com":  # leaves sit at any level <= top: their parts are below them
        parent_count = jnp.concatenate([jnp.full((1,), count[0] + 1, count.dtype),
                                        count[(jnp.arange(1, count.shape[0]) - 1) // 2]])
        may_accept = ((level <= top) & (parent_count > block)) | (count == 1)
    else:
        may_accept = (level <= top) | (count == 1)
    below = ~may_accept  # a part of a taken-apart leaf: split on, down to its particles
    is_body = count == 1
    fits_wide = count <= WIDE_LEAVES * block
    left_ok, right_ok = kids_count[0::2] > 0, kids_count[1::2] > 0
    theta = sg(jnp.asarray(theta, dtype))
    lane = jnp.arange(chunk, dtype=jnp.int32)
    # self pairs are settled before the walk: a node's self pair is reached when its parent's
    # count exceeds a leaf's slots (counts shrink downwards, so then every ancestor's does),
    # and is then either summed directly (at most a leaf's particles; a single particle's
    # self pair is nothing) or split into its children's self pairs and their cross pair,
    # which is the walk's first candidate. So the walk meets only pairs of distinct nodes,
    # each split into exactly two children pairs
    n_nodes = count.shape[0]
    node = jnp.arange(n_nodes, dtype=jnp.int32)
    parent_big = jnp.concatenate([jnp.ones((1,), bool), count[(node[1:] - 1) // 2] > block])
    reached = parent_big & (count > 0)
    self_near = reached & small_node & can_split
    cross = reached & ~small_node & left_ok & right_ok
    self_pairs, _, n_self = compact(jnp.stack([node, node], 1), self_near, cap_near)
    stack, _, n_cross = compact(jnp.stack([2 * node + 1, 2 * node + 2], 1), cross, cap_cand)
    cap_lists = cap_far + 2 * cap_near  # far | near | wide, one buffer
    lists = jnp.zeros((cap_lists, 2), jnp.int32).at[cap_far:cap_far + cap_near].set(self_pairs)
    # a child pair whose node has no particles (the com split's empty right children) is kept
    # on the stack as this sentinel and is not live when popped
    empty_pair = jnp.full((2,), -1, jnp.int32)

    def body(state):
        stack, top, lists, counts, most, examined = state
        low = jnp.maximum(top - chunk, 0)  # pop the top chunk (depth first)
        cand = stack[jnp.minimum(low + lane, cap_cand - 1)]
        a, b = cand[:, 0], cand[:, 1]
        live = (low + lane < top) & (a >= 0)
        size_a, size_b = size[a], size[b]
        d = [c[a] - c[b] for c in centre]
        r = jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        reach = size_a + size_b
        separated = ((theta * r > reach)
                     & (r > reach + r_kern * jnp.maximum(hmax[a], hmax[b])))
        accept = live & separated & may_accept[a] & may_accept[b]
        failed = live & ~accept
        small = small_node[a] & small_node[b]
        to_near = failed & small
        body_a, body_b = is_body[a], is_body[b]
        with_body = body_a | body_b
        flipped = jnp.where(body_a[:, None], cand[:, ::-1], cand)  # the body second
        small_a = small_node[a]
        to_wide = (failed & ~small & ~with_body
                   & ((small_a & fits_wide[b]) | (small_node[b] & fits_wide[a])))
        ordered = jnp.where(small_a[:, None], cand, cand[:, ::-1])  # the leaf-sized node first
        split = failed & ~small & ~to_wide
        # each candidate joins at most one list; all five appended by one scatter into
        # ``lists`` = far (cell-cell from the front, cell-body from the back) | near (node
        # pairs from the front, node-body from the back) | wide, in the order of the stack;
        # the split ones push their two children pairs, counted in the same packed count
        kinds = jnp.stack([accept & ~with_body, accept & with_body, to_near & ~with_body,
                           to_near & with_body, to_wide, split], axis=1)
        # materialised before its running count: XLA's CPU backend otherwise fuses the
        # producer (the gathers above) into each of the scan's log2(chunk) levels.
        # Measured (Plummer 1e5, leaf 16, theta 0.52; the lists bitwise the same): the walk
        # 0.257 -> 0.242 s, the whole call 1.140 -> 1.110 s (min of 9-11 alternated calls)
        kinds = jax.lax.optimization_barrier(kinds)
        at = _packed_running_counts(kinds, block=16, bits=5) - 1  # (chunk, 6)
        at_list = counts + at[:, :5]
        target = jnp.select(
            [kinds[:, 0] & (at_list[:, 0] < cap_far), kinds[:, 1] & (at_list[:, 1] < cap_far),
             kinds[:, 2] & (at_list[:, 2] < cap_near), kinds[:, 3] & (at_list[:, 3] < cap_near),
             kinds[:, 4] & (at_list[:, 4] < cap_near)],
            [at_list[:, 0], cap_far - 1 - at_list[:, 1], cap_far + at_list[:, 2],
             cap_far + cap_near - 1 - at_list[:, 3], cap_far + cap_near + at_list[:, 4]],
            cap_lists)
        item = jnp.where((kinds[:, 1] | kinds[:, 3])[:, None], flipped,
                         jnp.where(kinds[:, 4][:, None], ordered, cand))
        lists = lists.at[target].set(item, mode="drop")
        counts = at_list[-1] + 1
        # which node of a pair to split: the larger one that can be split (not one particle)
        can_a, can_b = can_split[a], can_split[b]
        split_a = can_a & ((size_a >= size_b) | ~can_b | below[a]) & ~below[b]
        split_node = jnp.where(split_a, a, b)
        kid = 2 * split_node + 1  # its children are kid and kid + 1
        sa = split_a[:, None]
        one = jnp.where(sa, jnp.stack([kid, b], 1), jnp.stack([a, kid], 1))
        two = jnp.where(sa, jnp.stack([kid + 1, b], 1), jnp.stack([a, kid + 1], 1))
        one = jnp.where(left_ok[split_node][:, None], one, empty_pair)
        two = jnp.where(right_ok[split_node][:, None], two, empty_pair)
        # both children pairs of the k-th split candidate at low + 2k, low + 2k + 1: one
        # windowed scatter of (2, 2) rows per candidate (the others dropped)
        n_split = at[-1, 5] + 1
        push = jnp.where(split, low + 2 * at[:, 5], cap_cand)
        stack = jax.lax.scatter(stack, push[:, None], jnp.stack([one, two], 1), ROW_WINDOWS,
                                mode=jax.lax.GatherScatterMode.FILL_OR_DROP)
        top = low + 2 * n_split
        return (stack, top, lists, counts, jnp.maximum(most, top),
                examined + jnp.sum(live, dtype=jnp.int32))

    def more(state):  # stop when the stack is empty, or has overrun (flagged below)
        stack, top, *_, most, _ = state
        return (top > 0) & (most <= cap_cand)

    zero = jnp.zeros((), jnp.int32)
    state = (stack, n_cross, lists, jnp.stack([zero, zero, n_self, zero, zero]), n_cross, zero)
    _, _, lists, counts, most, examined = jax.lax.while_loop(more, body, state)
    n_far, n_far_b, n_near, n_near_b, n_wide = (counts[k] for k in range(5))
    far, near = lists[:cap_far], lists[cap_far:cap_far + cap_near]
    wide = lists[cap_far + cap_near:]
    # an overrun stack stops the walk: what it did not examine is reported as missing. The
    # near kinds share one capacity (the wide tiles have a buffer of their own of that size)
    needed = jnp.stack([(n_far + n_far_b) / cap_far, (n_near + n_near_b + n_wide) / cap_near,
                        most / cap_cand])
    far_slot, near_slot = jnp.arange(cap_far), jnp.arange(cap_near)
    return DualLists(far, far_slot < n_far, far_slot >= cap_far - n_far_b, near,
                     near_slot < n_near, near_slot >= cap_near - n_near_b, wide,
                     near_slot < n_wide, needed, jnp.any(needed > 1), examined)
