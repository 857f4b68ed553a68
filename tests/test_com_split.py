"""PHANTOM's centre-of-mass tree (``split="com"``): the leaves are exactly those of PHANTOM's
recursive rule (kdtree.F90: a node of more than minpart particles split at its centre of mass
along the longest side of its bounding box, x <= pivot to the left), a too-shallow layout is
reported and deepened, never cut, and every walk and kernel runs on it."""
import functools
import math

import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax import gravity, scenes, simulate
from fmmjax.direct import direct_gravity
from fmmjax.metrics import momentum_residual, relative_force_errors
from fmmjax.multiindex import multi_indices
from fmmjax.solver import LEARNED_CAPACITIES, gravity_layout
from fmmjax.tree import near_field_leaves, tree_layout

from _shared import jit_build


def phantom_leaves(x, m, minpart=10):
    """PHANTOM's recursive build in numpy: the leaves (sets of particle indices) and the
    deepest leaf level."""
    leaves, deepest, stack = set(), 0, [(np.arange(len(x)), 0)]
    while stack:
        idx, level = stack.pop()
        if len(idx) <= minpart:
            leaves.add(frozenset(idx.tolist()))
            deepest = max(deepest, level)
            continue
        xs = x[idx]
        axis = np.argmax(xs.max(0) - xs.min(0))
        pivot = m[idx] @ xs[:, axis] / m[idx].sum()
        left = xs[:, axis] <= pivot
        stack += [(idx[left], level + 1), (idx[~left], level + 1)]
    return leaves, deepest


def moments_about(x, m, centre, order):
    """M_n = sum m y^n / n! about ``centre`` for |n| <= order, in numpy (eq. 28)."""
    y = x - centre
    return np.array([np.sum(m * np.prod(y ** np.array(n), axis=1))
                     / (math.factorial(n[0]) * math.factorial(n[1]) * math.factorial(n[2]))
                     for n in multi_indices(order)])


@functools.lru_cache(maxsize=None)
def particles(n, seed=3):
    rng = np.random.default_rng(seed)
    x = rng.standard_t(3, size=(n, 3)) * np.array([2.0, 1.0, 0.7])  # heavy tails: deep branches
    return x, rng.uniform(0.5, 1.5, n)


def tree_leaves(tree, layout):
    perm, valid, s = np.asarray(tree.perm), np.asarray(tree.valid), layout.leaf_slots
    out = {frozenset(perm[k * s:(k + 1) * s][valid[k * s:(k + 1) * s]].tolist())
           for k in range(layout.nodes(layout.depth))}
    return out - {frozenset()}


@pytest.mark.parametrize("n", [1, 10, 11, 400])
def test_leaves_are_phantoms_and_a_shallow_layout_is_reported(n):
    x, m = particles(n)
    ref, deepest = phantom_leaves(x, m)
    layout = tree_layout(n, 10, split="com", depth=deepest)
    tree = jit_build(jnp.asarray(x), jnp.asarray(m), layout=layout, multipole_order=3)
    assert tree_leaves(tree, layout) == ref and float(tree.needed) <= 1
    assert np.asarray(tree.count[layout.depth]).max() <= 10
    # every node's particles are its two children's, and its quantities are its particles'
    perm, valid = np.asarray(tree.perm), np.asarray(tree.valid)
    for level in range(layout.depth + 1):
        s = layout.slots(level)
        for k in range(layout.nodes(level)):
            members = perm[k * s:(k + 1) * s][valid[k * s:(k + 1) * s]]
            assert int(tree.count[level][k]) == len(members)
            if len(members):
                com = m[members] @ x[members] / m[members].sum()
                np.testing.assert_allclose(np.asarray(tree.com[level][k]), com, atol=1e-12)
                size = np.linalg.norm(x[members] - com, axis=1).max()
                assert float(tree.size[level][k]) == pytest.approx(size, abs=1e-12)
                # moments about the centre of mass (P2M at the leaves, M2M above)
                direct = moments_about(x[members], m[members], com, 3)
                np.testing.assert_allclose(np.asarray(tree.moments[level][k]), direct,
                                           rtol=1e-10, atol=1e-12 * float(m[members].sum()))
            else:  # an empty node (a leaf carried down leaves its right sibling empty)
                assert np.all(np.asarray(tree.moments[level][k]) == 0.0)
    if deepest > 0 and 10 << (deepest - 1) >= n:  # one level short: the tree is flagged, and still a permutation
        short = tree_layout(n, 10, split="com", depth=deepest - 1)
        tree = jit_build(jnp.asarray(x), jnp.asarray(m), layout=short)
        assert float(tree.needed) > 1
        perm, valid = np.asarray(tree.perm), np.asarray(tree.valid)
        assert sorted(perm[valid].tolist()) == list(range(n))


def test_full_depth_tree_has_phantoms_leaves_at_its_com_levels():
    x, m = particles(400)
    ref, deepest = phantom_leaves(x, m)
    layout = gravity_layout(400, "mutual", 10, "com", deepest)
    assert layout.leaf_size == 1 and layout.com_depth == deepest
    assert near_field_leaves(layout, 10) == (10, deepest)
    tree = jit_build(jnp.asarray(x), jnp.asarray(m), leaf_size=1, layout=layout)
    assert float(tree.needed) <= 1
    assert np.asarray(tree.count[layout.depth]).max() == 1
    # PHANTOM's leaves are the nodes of <= 10 particles whose parent has more
    perm, valid = np.asarray(tree.perm), np.asarray(tree.valid)
    found = set()
    for level in range(deepest + 1):
        s, counts = layout.slots(level), np.asarray(tree.count[level])
        parents = np.asarray(tree.count[level - 1]) if level else np.array([401])
        for k in range(layout.nodes(level)):
            if 0 < counts[k] <= 10 < parents[k // 2]:
                found.add(frozenset(perm[k * s:(k + 1) * s][valid[k * s:(k + 1) * s]].tolist()))
    assert found == ref


@functools.lru_cache(maxsize=None)
def lattice_star():
    star = scenes.neutron_star(600, lattice="closepacked")  # PHANTOM's start: not symmetric
    return tuple(jnp.asarray(a) for a in (star.positions, star.masses, star.h))


@pytest.mark.parametrize("walk,kernel", [("phantom", "stepwise"), ("mutual", "symmetric")])
def test_gravity_on_the_com_tree(walk, kernel):
    x, m, h = lattice_star()
    exact, _ = direct_gravity(x, m, h)
    a0, _ = gravity(x, m, h, theta=0.0, walk=walk, kernel=kernel, split="com")
    assert float(jnp.max(relative_force_errors(a0, exact))) < 1e-12
    com, _ = gravity(x, m, h, theta=0.5, walk=walk, kernel=kernel, split="com")  # same program
    # the star's accuracy is the median tree's (measured N = 1e3: p99 2.5e-3 against 2.8e-3
    # phantom stepwise, 2.5e-3 against 3.5e-3 mutual p3; heavy-tailed sets are worse on the
    # com tree, ARCHITECTURE.md)
    assert np.percentile(np.asarray(relative_force_errors(com, exact)), 99) < 1e-2
    if walk == "mutual":
        assert momentum_residual(m, com) < 1e-15
    else:
        assert momentum_residual(m, com) > 1e-9


def test_a_too_shallow_start_is_deepened_and_remembered():
    x, m = particles(400)
    _, deepest = phantom_leaves(x, m)
    LEARNED_CAPACITIES.clear()
    args = (jnp.asarray(x), jnp.asarray(m), None)
    good, _ = gravity(*args, theta=0.6, walk="phantom", split="com", tree_depth=deepest)
    shallow, _ = gravity(*args, theta=0.6, walk="phantom", split="com", tree_depth=deepest - 1)
    np.testing.assert_allclose(np.asarray(shallow), np.asarray(good), rtol=1e-13, atol=0)
    learned = [v for k, v in LEARNED_CAPACITIES._store.items() if k[-1] == "com"]
    assert learned and learned[0][1] == deepest


def test_point_symmetric_start_has_no_net_force_on_the_com_tree():
    """The random polytrope is built in +-x pairs: PHANTOM's com split keeps the mirror
    symmetry (the pivot of a symmetric node is its centre), so even PHANTOM's one-sided walk
    leaves no net force, to round-off; the median split's ceil(c/2) breaks it (measured N = 1e3:
    1.6e-17 against 6.8e-6; a 1e-9 km perturbation gives 2e-14). The lattice star of the same
    program (test above) is not symmetric: its com-tree residual is > 1e-9."""
    star = scenes.neutron_star(730)  # the N of the lattice star above: one program
    x, m, h = (jnp.asarray(a) for a in (star.positions, star.masses, star.h))
    com, _ = gravity(x, m, h, theta=0.5, walk="phantom", kernel="stepwise", split="com")
    assert momentum_residual(m, com) < 1e-15


@pytest.mark.parametrize("kwargs,match", [(dict(split="kd"), "split must be"),
                                          (dict(tree_depth=5), "split='com' only"),
                                          (dict(split="com", tree_depth=-1), "tree_depth must")])
def test_bad_tree_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gravity(np.zeros((4, 3)) + np.arange(4)[:, None], np.ones(4), **kwargs)
    with pytest.raises(ValueError, match="leaves of minpart"):
        tree_layout(100, 4, split="com")
    with pytest.raises(ValueError, match="has room for 10 x 2"):
        tree_layout(100, 10, split="com", depth=3)


def test_a_run_on_the_com_tree_redoes_its_chunk_one_level_deeper():
    """A Plummer sphere needs one level more than the default (balanced depth + 1): the
    first chunk is redone with it, and the run goes on (PHANTOM's tree at every step)."""
    plummer = scenes.plummer(300, seed=3).replace(h=np.full(300, 0.05))
    _, deepest = phantom_leaves(np.asarray(plummer.positions), np.asarray(plummer.masses))
    problems = []
    state, diags = simulate(plummer, 0.5, walk="phantom", theta=0.5, split="com",
                            progress=False,
                            on_problem=lambda p, cfg: problems.append((p.on_host(), cfg)))
    assert problems and problems[0][0].tree_overflow and not problems[0][0].gravity_overflow
    assert problems[-1][1].tree_depth >= deepest > tree_layout(300, 10, split="com").depth
    assert float(state.t) == pytest.approx(0.5) and len(diags["t"]) > 3
