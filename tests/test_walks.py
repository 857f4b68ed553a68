"""fmmjax.walks.dual_walk, the mutual walk of gravity: every particle pair is met exactly once
(far or near), pair kinds are what they claim, nothing is dropped without a flag (leaf sizes
10 and 1; the stability suite's leaf-size cases cover others through fmmjax.gravity)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax import scenes
from fmmjax.tree import tree_layout
from fmmjax.walks import WIDE_LEAVES, WalkCapacity, dual_walk, phantom_walk

from _shared import jit_build

# one jitted walk for every test (theta traced), so equal N, leaf size and capacity share a
# compiled program
walk = jax.jit(dual_walk, static_argnums=(1, 3, 4))
# PHANTOM's walk jitted too: run eagerly it compiled every primitive on its own (measured, the
# two phantom-walk cases from an empty cache: 9.0-9.8 s each, with the eager tree build)
jit_phantom_walk = jax.jit(phantom_walk, static_argnums=(1, 3))
ROOMY = WalkCapacity(64, 64, 8)


def _members(tree, layout):
    """Particle indices of every heap node of the full-depth tree."""
    perm, valid = np.asarray(tree.perm), np.asarray(tree.valid)
    out = []
    for level in range(layout.depth + 1):
        width = layout.n_pad >> level
        for k in range(1 << level):
            slots = np.arange(k * width, (k + 1) * width)
            out.append(perm[slots][valid[slots]])
    return out


@pytest.mark.parametrize("n, leaf_size, theta, split", [(300, 10, 0.5, "median"),
                                                        (64, 1, 0.4, "median"),
                                                        (300, 10, 0.5, "com")])
def test_dual_walk_meets_every_pair_exactly_once(n, leaf_size, theta, split):
    """Also on PHANTOM's com tree with one particle 1e30 times heavier than the rest: a node's
    centre of mass then sits on that particle, and where it is the node's last along the
    split axis every particle goes left, so split nodes have empty right children (the walk
    keeps their children pairs on its stack as a sentinel that must never be met)."""
    x, m = scenes.plummer_positions(n, 3)
    if split == "com":
        m = np.full(n, 1e-30)
        m[0] = 1.0
    layout = tree_layout(n, 1, split=split, minpart=leaf_size)
    tree = jit_build(jnp.asarray(x), jnp.asarray(m), leaf_size=1, layout=layout)
    count = np.concatenate([np.asarray(c) for c in tree.count])
    if split == "com":  # the case this parametrisation is for: empty children of split nodes
        assert np.any((count[1::2] > 1) & (count[2::2] == 0))
    lists = walk(tree, layout, theta, ROOMY, leaf_size)
    assert not bool(lists.overflow)
    members = _members(tree, layout)
    block = tree_layout(n, leaf_size).leaf_slots
    met = np.zeros((n, n), int)
    kinds = {}
    for name, mask in [("far", lists.far_valid), ("far_body", lists.far_body_valid),
                       ("near", lists.near_valid), ("near_body", lists.near_body_valid),
                       ("near_wide", lists.near_wide_valid)]:
        buffer = {"far": lists.far, "near": lists.near, "near_wide": lists.near_wide}[
            name if name == "near_wide" else name.split("_")[0]]
        pairs = np.asarray(buffer)[np.asarray(mask)]
        assert np.all(pairs >= 0)  # never the sentinel
        kinds[name] = pairs
        for a, b in pairs:
            if a == b:
                met[np.ix_(members[a], members[a])] += 1
            else:
                met[np.ix_(members[a], members[b])] += 1
                met[np.ix_(members[b], members[a])] += 1
    np.fill_diagonal(met, 1)
    assert met.min() == 1 and met.max() == 1
    # cell-body pairs carry the single particle second; cell-cell pairs have none
    assert np.all(count[kinds["far_body"][:, 1]] == 1)
    assert np.all((count[kinds["far"]] > 1).all(axis=1))
    assert np.all(count[kinds["near_body"][:, 1]] == 1)
    # near pairs are of nodes no larger than a leaf's slots; far pairs are never self pairs
    for name in ("near", "near_body"):
        assert np.all(count[kinds[name]] <= block)
    assert np.all(kinds["far"][:, 0] != kinds["far"][:, 1])
    # wide near tiles: a leaf-sized node first, a node of <= WIDE_LEAVES leaves second, no
    # single particles, no self pairs; the Plummer case must actually make some
    wide = kinds["near_wide"]
    assert np.all(count[wide[:, 0]] <= block) and np.all(count[wide[:, 1]] <= WIDE_LEAVES * block)
    assert np.all(count[wide] > 1) and np.all(wide[:, 0] != wide[:, 1])
    if leaf_size > 1:
        assert len(wide) > 0
    # the flags and the counts agree with the buffers
    assert int(lists.examined) > 0
    assert not np.any(np.asarray(lists.far_valid) & np.asarray(lists.far_body_valid))


def test_a_capacity_below_one_row_is_refused():
    """A list capacity is a whole number of rows per node, at least one: zero, a negative, a
    fraction or a bool is refused when the capacity is made, before any walk."""
    for bad in ((0, 8, 8), (8, -1, 8), (8, 8, 2.5), (True, 8, 8)):
        with pytest.raises(ValueError, match="integer >= 1"):
            WalkCapacity(*bad)
    assert WalkCapacity(np.int64(3), 1, 1).far_per_node == 3


def test_dual_walk_flags_every_overflow():
    """Too little room in any list is reported (needed > 1), never silently cut."""
    n = 300  # the first case's N, leaf size and capacity: its compiled walk is reused
    x, m = scenes.plummer_positions(n, 3)
    layout = tree_layout(n, 1)
    tree = jit_build(jnp.asarray(x), jnp.asarray(m), leaf_size=1)
    roomy = walk(tree, layout, 0.5, ROOMY, 10)
    assert not bool(roomy.overflow)
    for cap, kind in [(WalkCapacity(1, 64, 8), 0), (WalkCapacity(64, 1, 8), 1)]:
        lists = walk(tree, layout, 0.5, cap, 10)
        assert bool(lists.overflow) and float(lists.needed[kind]) > 1
        # what the roomy walk found is what the cut walk asked for
        n_leaves = 1 << tree_layout(n, 10).depth
        found = (roomy.far_valid.sum() + roomy.far_body_valid.sum() if kind == 0
                 else roomy.near_valid.sum() + roomy.near_body_valid.sum()
                 + roomy.near_wide_valid.sum())
        assert round(float(lists.needed[kind]) * n_leaves) == int(found)


@pytest.mark.parametrize("split", ["median", "com"])
def test_phantom_walk_lists_near_pairs_receiver_by_receiver(split):
    """The phantom near field groups consecutive sources of one receiver into tiles
    (fmmjax.solver._near_field): the walk must list its valid near pairs first, sorted by
    receiving leaf (they all come from the leaf level, in candidate order)."""
    x, m = scenes.plummer_positions(400, seed=3)
    layout = tree_layout(400, 10, split=split)
    tree = jit_build(jnp.asarray(x), jnp.asarray(m), jnp.full(400, 0.05), layout=layout)
    lists = jit_phantom_walk(tree, layout, 0.5, WalkCapacity(96, 96, 192))
    assert not bool(lists.overflow)
    valid = np.asarray(lists.near_valid)
    k = int(valid.sum())
    assert k > 0 and valid[:k].all() and not valid[k:].any()
    receivers = np.asarray(lists.near)[:k, 0]
    assert np.all(np.diff(receivers) >= 0)
    # every leaf's self pair is there, so every receiver appears
    assert set(receivers) == set(range(layout.nodes(layout.depth))) - set(
        np.flatnonzero(np.asarray(tree.count[layout.depth]) == 0))


def test_phantom_walk_far_list_every_source_once_pooled_by_level_and_chunked(monkeypatch):
    """PHANTOM's walk gives every receiving leaf each particle exactly once, through its far
    nodes or its near leaves. The far pairs of all levels share one list (heap indices, a
    valid prefix, level after level, the order the M2L sums in); classifying a level's
    candidates in steps (``walks.LEVEL_CHUNK``, forced down to 48 here: 2 to 86 steps a
    level, the last one overlapping the one before, its rows taken already masked) gives the
    same lists bitwise, and so does packing the split candidates' children by their rank
    (``every_child_kept``) against compacting them one by one, also when the candidates
    overflow; the same steps leave the mutual level walk of the SPH neighbour search (four
    children, some masked) unchanged. Unused rows of the lists are zeros (node 0: every
    gather of an invalid entry stays in range; the leaf level's zeros are made from its
    candidates, ``walks._level_step``)."""
    from fmmjax import walks

    n = 400
    x, m = scenes.plummer_positions(n, seed=3)
    layout = tree_layout(n, 10)
    tree = jit_build(jnp.asarray(x), jnp.asarray(m), jnp.full(n, 0.05), layout=layout)
    cap = WalkCapacity(96, 96, 192)
    lists = jit_phantom_walk(tree, layout, 0.5, cap)
    assert not bool(lists.overflow)
    far, valid = np.asarray(lists.far), np.asarray(lists.far_valid)
    k = int(valid.sum())
    assert k > 0 and valid[:k].all() and not valid[k:].any()
    depth, first_leaf = layout.depth, (1 << layout.depth) - 1
    assert np.all((far[:k, 0] >= first_leaf) & (far[:k, 0] < 2 * first_leaf + 1))
    source_level = np.floor(np.log2(far[:k, 1] + 1)).astype(int)
    assert np.all(np.diff(source_level) >= 0) and source_level.min() > 0
    members = _members(tree, layout)
    got = {leaf: [] for leaf in range(layout.nodes(depth))}
    for a, b in far[:k]:
        got[a - first_leaf].append(members[b])
    near, near_valid = np.asarray(lists.near), np.asarray(lists.near_valid)
    assert not far[k:].any() and not near[~near_valid].any()  # unused rows: zeros, in range
    for a, b in near[near_valid]:
        got[a].append(members[first_leaf + b])
    for leaf, parts in got.items():
        if len(members[first_leaf + leaf]):
            np.testing.assert_array_equal(np.sort(np.concatenate(parts)), np.arange(n))
    mutual = jax.jit(lambda t: walks.mutual_walk(t, layout, 1.0, cap))
    mutual_lists = mutual(tree)
    monkeypatch.setattr(walks, "LEVEL_CHUNK", 48)
    # a new function: a new jit of phantom_walk itself would reuse the program traced above
    chunked = jax.jit(lambda t, th: phantom_walk(t, layout, th, cap))(tree, 0.5)
    mutual_chunked = jax.jit(lambda t: walks.mutual_walk(t, layout, 1.0, cap))(tree)
    for name in ("far", "far_valid", "near", "near_valid", "needed"):
        np.testing.assert_array_equal(getattr(mutual_chunked, name), getattr(mutual_lists, name))
    for name in ("far", "far_valid", "near", "near_valid", "needed"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(lists, name))
    short = WalkCapacity(96, 96, 6)  # the candidates overflow from level 3 on
    by_rank = jax.jit(lambda t, th: phantom_walk(t, layout, th, short))(tree, 0.5)
    assert bool(by_rank.overflow) and float(by_rank.needed[2]) > 1
    monkeypatch.setattr(walks.PhantomRules, "every_child_kept", False)
    one_by_one = jax.jit(lambda t, th: phantom_walk(t, layout, th, short))(tree, 0.5)
    for name in ("far", "far_valid", "near", "near_valid", "needed"):
        np.testing.assert_array_equal(getattr(one_by_one, name), getattr(by_rank, name))
