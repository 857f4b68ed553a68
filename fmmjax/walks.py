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
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .tree import Tree, TreeLayout

__all__ = ["WalkCapacity", "InteractionLists", "MutualRules", "PhantomRules", "level_walk",
           "mutual_walk", "phantom_walk", "WALKS", "MACS", "R_KERN", "compact"]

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

    def grown(self, factor: int = 2) -> "WalkCapacity":
        """Every capacity multiplied by ``factor``."""
        return WalkCapacity(self.far_per_node * factor, self.near_per_leaf * factor,
                            self.candidates_per_node * factor)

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
    """far[l]: (C_l, 2) pairs at level l, far_valid[l]: (C_l,) bool; near: (P, 2) leaf pairs
    (a == b for a leaf's self interaction), near_valid: (P,); needed: the largest requested
    size / capacity ratio of each kind of list, (3,) for (far, near, candidates), over all
    levels (> 1 means overflow); overflow: bool.
    Mutual walk: both entries of a far pair are nodes of level l, each pair stands for both
    directions. Phantom walk: entry 0 is the receiving *leaf*, entry 1 the source node of level
    l; near pairs are (receiving leaf, source leaf), one direction only."""

    far: tuple
    far_valid: tuple
    near: jax.Array
    near_valid: jax.Array
    needed: jax.Array
    overflow: jax.Array


def compact(items, mask, capacity: int):
    """Pack items[mask] (K, ...) into a (capacity, ...) buffer: (buffer, valid, requested).

    Entries past the capacity are dropped here, but ``requested`` reports how many there were,
    so the caller can detect the overflow and retry."""
    pos = jnp.cumsum(mask.astype(jnp.int32)) - 1  # int32 even under x64: halves the memory
    requested = pos[-1] + 1 if mask.shape[0] else jnp.zeros((), jnp.int32)
    target = jnp.where(mask, pos, capacity)
    buf = jnp.zeros((capacity,) + items.shape[1:], items.dtype).at[target].set(items, mode="drop")
    valid = jnp.arange(capacity) < jnp.minimum(requested, capacity)
    return buf, valid, requested


def _lists(far, far_valid, near, near_valid, ratios) -> InteractionLists:
    needed = jnp.stack([jnp.max(jnp.stack([r for k, r in ratios if k == kind] or [jnp.zeros(())]))
                        for kind in range(3)])
    return InteractionLists(tuple(far), tuple(far_valid), near, near_valid, needed,
                            jnp.any(needed > 1))


class MutualRules:
    """The mutual walk's policy (Dehnen 2002): candidates are unordered pairs of cells of one
    level, starting from the root's self pair. ``classify`` accepts a pair of distinct non-empty
    cells as far when theta r > s_a + s_b and r > s_a + s_b + R_kern max(h_max^a, h_max^b) (the
    symmetric MAC and the smoothing-overlap test (5)) and splits the rest; ``children`` replaces
    a self pair by its two children's self pairs and their cross pair, any other pair by its
    four children pairs. Capacities scale with the nodes of the level."""

    children_per_pair = 4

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
        r = jnp.linalg.norm(com[a] - com[b], axis=1)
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
        r2 = jnp.sum((leaf_com[leaf] - com[node]) ** 2, axis=1)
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

    def near_capacity(self, capacity: WalkCapacity, layout: TreeLayout) -> int:
        return layout.nodes(layout.depth) * min(capacity.near_per_leaf,
                                                layout.nodes(layout.depth))

    def candidate_capacity(self, capacity: WalkCapacity, layout: TreeLayout, level: int) -> int:
        return layout.nodes(layout.depth) * min(capacity.candidates_per_node,
                                                layout.nodes(level))


def level_walk(tree: Tree, layout: TreeLayout, rules, capacity: WalkCapacity) -> InteractionLists:
    """The one level-synchronous walk loop (falcON's interactor: the walk asks its ``rules``).

    At every level l the candidate pairs are classified by ``rules.classify`` into accepted
    (-> the far list of level l) and split; at the leaf level the split pairs become the near
    list, above it ``rules.children`` gives the next level's candidates. Every list is
    compacted into its static capacity (``rules.*_capacity``) and reports what it needed."""
    cand, cand_valid = rules.start(layout)
    far, far_valid, ratios = [], [], []
    near = near_valid = None
    for level in range(layout.depth + 1):
        accept, split = rules.classify(tree, layout, level, cand, cand_valid)
        cap_far = rules.far_capacity(capacity, layout, level)
        buf, val, req = compact(cand, accept, cap_far)
        far.append(buf)
        far_valid.append(val)
        ratios.append((0, req / cap_far))
        if level == layout.depth:
            cap_near = rules.near_capacity(capacity, layout)
            near, near_valid, req = compact(cand, split, cap_near)
            ratios.append((1, req / cap_near))
            break
        kids, kid_ok = rules.children(cand, split)
        cap_next = rules.candidate_capacity(capacity, layout, level + 1)
        cand, cand_valid, req = compact(kids.reshape(-1, 2), kid_ok.reshape(-1), cap_next)
        ratios.append((2, req / cap_next))
    return _lists(far, far_valid, near, near_valid, ratios)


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
