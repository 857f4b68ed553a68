"""The balanced kd-tree against brute force: partition, balance, median splits along the
longest axis, and every per-node quantity, for awkward N (1, 2, 3, primes, N < leaf size)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax.expansion import p2m
from fmmjax.tree import build_tree, tree_layout

from _shared import jit_build


@functools.lru_cache(maxsize=None)
def built(n, leaf_size, order, seed=0, with_h=True):
    rng = np.random.default_rng(seed + n)
    pos = rng.normal(size=(n, 3)) * np.array([3.0, 1.0, 0.5])
    mass = rng.uniform(0.5, 1.5, n)
    h = rng.uniform(0.1, 0.3, n) if with_h else None
    fn = jax.jit(functools.partial(build_tree, leaf_size=leaf_size, multipole_order=order))
    return pos, mass, h, fn(jnp.asarray(pos), jnp.asarray(mass), None if h is None else jnp.asarray(h))



CASES = [(1, 10), (2, 10), (3, 10), (7, 10), (10, 10), (11, 10), (37, 10), (101, 10), (257, 10),
         (3, 1), (13, 1), (64, 4), (97, 3)]


def test_layout():
    assert tree_layout(10, 10).depth == 0
    assert tree_layout(11, 10).depth == 1 and tree_layout(11, 10).n_pad == 12
    lay = tree_layout(1000, 10)
    assert lay.depth == 7 and lay.leaf_slots == 8 and lay.n_pad == 1024
    with pytest.raises(ValueError):
        tree_layout(0, 10)
    with pytest.raises(ValueError):
        tree_layout(5, 0)


@pytest.mark.parametrize("n,leaf_size", CASES)
def test_partition_balance_and_splits(n, leaf_size):
    pos, mass, h, tree = built(n, leaf_size, 3)
    lay = tree_layout(n, leaf_size)
    perm, valid = np.asarray(tree.perm), np.asarray(tree.valid)
    assert sorted(perm[valid].tolist()) == list(range(n))
    assert valid.sum() == n
    for level in range(lay.depth + 1):
        counts = np.asarray(tree.count[level])
        assert counts.sum() == n
        assert set(counts.tolist()) <= {n // 2**level, -(-n // 2**level)}
        assert counts.max() <= (leaf_size if level == lay.depth else n)
    for level in range(lay.depth):
        s = lay.slots(level)
        for k in range(lay.nodes(level)):
            sl = slice(k * s, (k + 1) * s)
            members = perm[sl][valid[sl]]
            if len(members) < 2:
                continue
            box = pos[members].max(0) - pos[members].min(0)
            axis = int(tree.split_axis[level][k])
            assert box[axis] == pytest.approx(box.max())
            left = perm[k * s: k * s + s // 2][valid[k * s: k * s + s // 2]]
            right = perm[k * s + s // 2: (k + 1) * s][valid[k * s + s // 2: (k + 1) * s]]
            assert len(left) == (len(members) + 1) // 2
            assert pos[left, axis].max() <= pos[right, axis].min()


@pytest.mark.parametrize("n,leaf_size", CASES)
def test_node_quantities_brute_force(n, leaf_size):
    order = 3
    pos, mass, h, tree = built(n, leaf_size, order)
    lay = tree_layout(n, leaf_size)
    perm, valid = np.asarray(tree.perm), np.asarray(tree.valid)
    for level in range(lay.depth + 1):
        s = lay.slots(level)
        for k in range(lay.nodes(level)):
            sl = slice(k * s, (k + 1) * s)
            idx = perm[sl][valid[sl]]
            if len(idx) == 0:
                assert float(tree.mass[level][k]) == 0 and float(tree.size[level][k]) == 0
                np.testing.assert_allclose(tree.moments[level][k], 0.0, atol=0)
                continue
            m = mass[idx].sum()
            com = mass[idx] @ pos[idx] / m
            np.testing.assert_allclose(tree.mass[level][k], m, rtol=1e-14)
            np.testing.assert_allclose(tree.com[level][k], com, rtol=1e-12, atol=1e-14)
            size = np.sqrt(((pos[idx] - com) ** 2).sum(1).max())
            np.testing.assert_allclose(tree.size[level][k], size, rtol=1e-10, atol=1e-14)
            np.testing.assert_allclose(tree.hmax[level][k], h[idx].max(), rtol=0)
            direct = p2m(jnp.asarray(pos[idx]), jnp.asarray(mass[idx]), jnp.asarray(com), order)
            np.testing.assert_allclose(tree.moments[level][k], direct, rtol=1e-10, atol=1e-12)


def test_vmap_matches_loop_and_no_recompile():
    rng = np.random.default_rng(5)
    batch = jnp.asarray(rng.normal(size=(3, 23, 3)))
    masses = jnp.ones((3, 23))
    fn = jax.jit(functools.partial(build_tree, leaf_size=4, multipole_order=2))
    vm = jax.vmap(fn)(batch, masses)
    for b in range(3):
        one = fn(batch[b], masses[b])
        np.testing.assert_array_equal(vm.perm[b], one.perm)
        np.testing.assert_allclose(vm.moments[0][b], one.moments[0], rtol=1e-13)
    size = fn._cache_size()
    fn(batch[0] * 2.0, masses[0] * 3.0)
    assert fn._cache_size() == size


def test_degenerate_positions():
    """All particles at one point, or on a line: still balanced, sizes zero / exact."""
    fn = jax.jit(functools.partial(build_tree, leaf_size=3))
    same = fn(jnp.ones((17, 3)), jnp.ones(17))
    assert float(jnp.max(same.size[-1])) == 0.0
    assert set(np.asarray(same.count[-1]).tolist()) <= {2, 3}
    line = jnp.stack([jnp.arange(16.0), jnp.zeros(16), jnp.zeros(16)], axis=1)
    t = fn(line, jnp.ones(16))
    assert np.all(np.asarray(t.split_axis[0]) == 0)
    np.testing.assert_allclose(t.size[0][0], 7.5)


def test_moment_depth_stores_the_levels_down_to_it():
    """moment_depth: the levels down to it have the full moments (the same as without it, up
    to the summation order); the deeper levels are not stored (their moment set is the mass)."""
    from fmmjax import scenes
    x, m = (jnp.asarray(a) for a in scenes.plummer_positions(300, 5))
    full = jit_build(x, m, leaf_size=1, multipole_order=3)
    cut = jit_build(x, m, leaf_size=1, multipole_order=3, moment_depth=4)
    assert len(full.moments) == len(full.mass) and len(cut.moments) == 5
    for a, b in zip(full.moments, cut.moments):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("n", [11, 1003])
def test_a_coarse_seed_at_the_same_positions_gives_the_same_tree(n):
    """The levels taken from a coarse tree's slot order (leaf size 10, as the SPH search's)
    are the splits the full-depth build makes there: bitwise the same tree (jitted; at N = 11
    also the eager build, bitwise the jitted one)."""
    rng = np.random.default_rng(n)
    x = jnp.asarray(rng.normal(size=(n, 3)) * np.array([3.0, 1.0, 0.5]))
    m = jnp.asarray(rng.uniform(0.5, 1.5, n))
    coarse = jit_build(x, m, leaf_size=10)
    for leaf_size in (1, 10):
        plain = jit_build(x, m, leaf_size=leaf_size, multipole_order=3)
        seeded = jit_build(x, m, leaf_size=leaf_size, multipole_order=3,
                           coarse_perm=coarse.perm, coarse_leaf_size=10)
        others = [seeded]
        if n == 11 and leaf_size == 1:
            others.append(build_tree(x, m, leaf_size=leaf_size, multipole_order=3))
        for other in others:
            for a, b in zip(jax.tree.leaves(plain._replace(split_axis=())),
                            jax.tree.leaves(other._replace(split_axis=()))):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_ties_on_the_split_axis_go_by_particle_index_and_seeds_agree():
    """On a lattice (many equal coordinates) each node's left child holds the first
    ceil(count / 2) of its particles ordered by (split coordinate, particle index), whatever
    the levels above did; so a coarse seed at the same positions still gives the same tree."""
    g = np.arange(7.0)
    x = np.stack(np.meshgrid(g, g, g * 0.5, indexing="ij"), -1).reshape(-1, 3)  # 343 points
    x = x[np.random.default_rng(0).permutation(len(x))]
    m = np.ones(len(x))
    for leaf_size in (1, 10):
        lay = tree_layout(len(x), leaf_size)
        tree = jit_build(jnp.asarray(x), jnp.asarray(m), leaf_size=leaf_size)
        perm, valid = np.asarray(tree.perm), np.asarray(tree.valid)
        split_axis = [np.asarray(a) for a in tree.split_axis]
        for level in range(lay.depth):
            s = lay.slots(level)
            for k in range(lay.nodes(level)):
                members = perm[k * s:(k + 1) * s][valid[k * s:(k + 1) * s]]
                axis = int(split_axis[level][k])
                ranked = members[np.lexsort((members, x[members, axis]))]
                left = perm[k * s:k * s + s // 2][valid[k * s:k * s + s // 2]]
                assert sorted(left.tolist()) == sorted(ranked[:(len(members) + 1) // 2].tolist())
    coarse = jit_build(jnp.asarray(x), jnp.asarray(m), leaf_size=10)
    plain = jit_build(jnp.asarray(x), jnp.asarray(m), leaf_size=1, multipole_order=2)
    seeded = jit_build(jnp.asarray(x), jnp.asarray(m), leaf_size=1, multipole_order=2,
                       coarse_perm=coarse.perm, coarse_leaf_size=10)
    for a, b in zip(jax.tree.leaves(plain._replace(split_axis=())),
                    jax.tree.leaves(seeded._replace(split_axis=()))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_stale_seed_gives_a_valid_tree_and_the_same_forces():
    """A coarse order made before the particles moved: every particle in one slot, per-node
    quantities from the current positions, and gravity as accurate (and as conserving) as
    with a fresh tree."""
    from fmmjax import direct_gravity, scenes
    from fmmjax.kernels import get_kernel
    from fmmjax.metrics import momentum_residual, relative_force_errors
    from fmmjax.solver import DEFAULT_CAPACITY, tree_gravity

    x0, m = (jnp.asarray(a) for a in scenes.polytrope_n1_positions(600, 1))
    x = x0 + 0.3 * jnp.asarray(np.random.default_rng(2).normal(size=x0.shape))
    stale = jit_build(x0, m, leaf_size=10).perm
    tree = jit_build(x, m, leaf_size=1, coarse_perm=stale, coarse_leaf_size=10)
    real = np.asarray(tree.perm)[np.asarray(tree.valid)]
    assert sorted(real.tolist()) == list(range(600))
    np.testing.assert_allclose(np.asarray(tree.com[0][0]), np.asarray(m @ x / m.sum()),
                               atol=1e-13)
    ref = np.asarray(direct_gravity(x, m)[0])
    kw = dict(walk="mutual", kernel=get_kernel("symmetric", 3), leaf_size=10,
              capacity=DEFAULT_CAPACITY["mutual"])
    fresh = tree_gravity(x, m, None, 0.5, **kw)
    seeded = tree_gravity(x, m, None, 0.5, coarse_perm=stale, **kw)
    assert not bool(seeded.overflow)
    e_fresh = relative_force_errors(np.asarray(fresh.acc), ref)
    e_seeded = relative_force_errors(np.asarray(seeded.acc), ref)
    assert np.percentile(e_seeded, 99) < 1.5 * np.percentile(e_fresh, 99)
    assert momentum_residual(m, seeded.acc) < 1e-15


def test_bottom_moments_in_chunks_equal_one_step_with_their_gradient(monkeypatch):
    """The bottom-level P2M runs in ``lax.map`` chunks of ``tree.P2M_CHUNK_SLOTS`` slots above
    that size (N = 1e6: the whole-set monomials were 0.9 GB). Forced down to 8 chunks (N = 700,
    leaf 10: 128 leaves of 6 slots, 16 leaves per chunk) the moments and the gradient of a
    weighted sum of them with respect to the positions equal the one-step ones to round-off."""
    from fmmjax import tree as tree_module

    rng = np.random.default_rng(4)
    pos, m = jnp.asarray(rng.normal(size=(700, 3))), jnp.asarray(rng.uniform(0.5, 1.5, 700))
    weights = jnp.asarray(rng.normal(size=(255, 10)))  # levels 0..7, p = 2 moments

    def results():  # new functions, so fresh traces that read the patched constant
        def moments(x):
            return jnp.concatenate(build_tree(x, m, leaf_size=10, multipole_order=2).moments)

        total = lambda x: jnp.sum(weights * moments(x))  # noqa: E731
        scans = str(jax.make_jaxpr(moments)(pos)).count("scan[")
        return (np.asarray(jax.jit(moments)(pos)), np.asarray(jax.jit(jax.grad(total))(pos)),
                scans)

    *whole, scans = results()
    monkeypatch.setattr(tree_module, "P2M_CHUNK_SLOTS", 160)
    *chunked, chunked_scans = results()
    assert chunked_scans == scans + 1  # the chunks' lax.map
    assert whole[0].shape == (255, 10)
    for a, b in zip(chunked, whole):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.max(np.abs(b)))


def test_halved_levels_keep_the_leaves_and_only_reorder_the_walk():
    """``halved_from`` (the mutual walk's full-depth tree below its near-field leaves): the
    levels above are the geometric tree's (counts and particle sets bitwise, centres, sizes
    and moments to round-off), each deeper node holds the first or second half of its
    parent's particles (split axis -1), a coarse seed gives bitwise the same tree, and the
    dual walk lists the same pairs (as cells and particles)."""
    from fmmjax import solver
    from fmmjax.walks import WalkCapacity

    n, leaf = 301, 10
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(n, 3)) * np.array([3.0, 1.0, 0.5]))
    m = jnp.asarray(rng.uniform(0.5, 1.5, n) / n)
    full, top = tree_layout(n, 1), tree_layout(n, leaf).depth
    kw = dict(leaf_size=1, multipole_order=3, moment_depth=top)
    geometric = jit_build(x, m, **kw)
    halved = jit_build(x, m, **kw, halved_from=top)
    seeded = jit_build(x, m, **kw, halved_from=top,
                       coarse_perm=jit_build(x, m, leaf_size=leaf).perm, coarse_leaf_size=leaf)
    for a, b in zip(jax.tree.leaves(halved._replace(split_axis=())),  # a seed's axes: -1
                    jax.tree.leaves(seeded._replace(split_axis=()))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for lv in range(top + 1):
        np.testing.assert_array_equal(halved.count[lv], geometric.count[lv])
        for field in ("mass", "com", "size", "moments"):
            np.testing.assert_allclose(getattr(halved, field)[lv], getattr(geometric, field)[lv],
                                       rtol=1e-13, atol=1e-15, err_msg=f"{field}[{lv}]")
    slots = full.slots(top)
    for g in range(1 << top):
        sl = slice(g * slots, (g + 1) * slots)
        assert set(np.asarray(halved.perm[sl])[np.asarray(halved.valid[sl])]) == \
            set(np.asarray(geometric.perm[sl])[np.asarray(geometric.valid[sl])])
    for lv in range(top, full.depth):
        assert np.all(np.asarray(halved.split_axis[lv]) == -1)
        parent, kids = np.asarray(halved.count[lv]), np.asarray(halved.count[lv + 1])
        np.testing.assert_array_equal(kids[0::2], (parent + 1) // 2)
        np.testing.assert_array_equal(kids[1::2], parent // 2)

    theta, cap = 0.5, WalkCapacity(400, 160, 16)
    layout = solver.gravity_layout(n, "mutual", leaf)
    walk = jax.jit(lambda tree: solver.interaction_lists(tree, layout, theta, "mutual", cap,
                                                         "source", leaf))

    def as_particles(tree, lists):  # the pairs, a single particle's node as -1 - its index
        perm, count = np.asarray(tree.perm), np.concatenate(tree.count)

        def name(g):
            if count[g] != 1:
                return int(g)
            level = int(np.log2(g + 1))
            return -1 - int(perm[(g + 1 - (1 << level)) * full.slots(level)])

        out = {}
        for kind in ("far_valid", "far_body_valid", "near_valid", "near_body_valid"):
            pairs = np.asarray(lists.far if kind.startswith("far") else lists.near)
            pairs = pairs[np.asarray(getattr(lists, kind))]
            out[kind] = sorted((name(a), name(b)) for a, b in pairs)
        return out

    assert as_particles(halved, walk(halved)) == as_particles(geometric, walk(geometric))
    with pytest.raises(ValueError, match="median"):  # a com tree's leaves sit at any level
        jit_build(x, m, leaf_size=1, layout=tree_layout(n, 1, split="com"), halved_from=top)
