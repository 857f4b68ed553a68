"""Tree walks that build fixed-capacity interaction lists inside ``jit`` (falcON's
``MutualInteractor`` role; the kernel that evaluates an accepted pair is separate).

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

__all__ = ["WalkCapacity", "InteractionLists", "mutual_walk", "R_KERN", "compact"]

R_KERN = 2.0  # support radius of the M4 cubic spline in units of h


@dataclasses.dataclass(frozen=True)
class WalkCapacity:
    """Static list capacities: far pairs per node at each level, near leaf pairs per leaf,
    candidate pairs per node. Multiplied by the number of nodes of the level."""

    far_per_node: int = 48
    near_per_leaf: int = 48
    candidates_per_node: int = 48

    def grown(self, factor: int = 2) -> "WalkCapacity":
        return WalkCapacity(self.far_per_node * factor, self.near_per_leaf * factor,
                            self.candidates_per_node * factor)


class InteractionLists(NamedTuple):
    """far[l]: (C_l, 2) node pairs at level l, far_valid[l]: (C_l,) bool; near: (P, 2) leaf
    pairs (a == b for a leaf's self interaction), near_valid: (P,); needed: the largest
    requested size / capacity ratio over all lists (> 1 means overflow); overflow: bool."""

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
    pos = jnp.cumsum(mask) - 1
    requested = jnp.sum(mask)
    target = jnp.where(mask, pos, capacity)
    buf = jnp.zeros((capacity,) + items.shape[1:], items.dtype).at[target].set(items, mode="drop")
    valid = jnp.arange(capacity) < jnp.minimum(requested, capacity)
    return buf, valid, requested


def mutual_walk(tree: Tree, layout: TreeLayout, theta, capacity: WalkCapacity = WalkCapacity(),
                r_kern: float = R_KERN) -> InteractionLists:
    """Build the mutual (symmetric) interaction lists of ``tree``; theta traced, rest static."""
    cand = jnp.zeros((1, 2), jnp.int32)
    cand_valid = jnp.ones((1,), bool)
    far, far_valid, ratios = [], [], []
    near = near_valid = None
    for level in range(layout.depth + 1):
        a, b = cand[:, 0], cand[:, 1]
        com, size, hmax, count = (tree.com[level], tree.size[level], tree.hmax[level],
                                  tree.count[level])
        same = a == b
        empty = (count[a] == 0) | (count[b] == 0)
        r = jnp.linalg.norm(com[a] - com[b], axis=1)
        reach = size[a] + size[b]
        separated = (theta * r > reach) & (r > reach + r_kern * jnp.maximum(hmax[a], hmax[b]))
        live = cand_valid & ~empty
        accept = live & ~same & separated
        split = live & ~accept
        cap_far = capacity.far_per_node * layout.nodes(level)
        buf, val, req = compact(cand, accept, cap_far)
        far.append(buf)
        far_valid.append(val)
        ratios.append(req / cap_far)
        if level == layout.depth:
            cap_near = capacity.near_per_leaf * layout.nodes(level)
            near, near_valid, req = compact(cand, split, cap_near)
            ratios.append(req / cap_near)
            break
        # children pairs: self pair -> (2a, 2a), (2a+1, 2a+1), (2a, 2a+1); otherwise 4 pairs
        ca, cb = 2 * a, 2 * b
        kids = jnp.stack([
            jnp.stack([ca, cb], 1),
            jnp.stack([ca + 1, cb + 1], 1),
            jnp.stack([ca, cb + 1], 1),
            jnp.stack([ca + 1, cb], 1),
        ], axis=1)  # (K, 4, 2)
        kid_ok = jnp.stack([split, split, split, split & ~same], axis=1)
        cap_next = capacity.candidates_per_node * layout.nodes(level + 1)
        cand, cand_valid, req = compact(kids.reshape(-1, 2), kid_ok.reshape(-1), cap_next)
        ratios.append(req / cap_next)
    needed = jnp.max(jnp.stack(ratios))
    return InteractionLists(tuple(far), tuple(far_valid), near, near_valid, needed, needed > 1)
