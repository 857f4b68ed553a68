"""fmmjax.gravity with both walks: direct summation at theta = 0, momentum at round-off for the
mutual walk (and not for PHANTOM's), errors falling with theta and p, every walk x kernel
combination, overflow handling, bad input, gradients."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax.direct import direct_gravity
from fmmjax.solver import gravity, tree_gravity
from fmmjax.kernels import get_kernel
from fmmjax.walks import WalkCapacity


def uniform_cube(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n, 3)), rng.uniform(0.5, 1.5, n) / n


def plummer(n, seed=1):
    rng = np.random.default_rng(seed)
    u = rng.uniform(1e-6, 1 - 1e-3, n)
    r = 1.0 / np.sqrt(u ** (-2.0 / 3.0) - 1.0)
    v = rng.normal(size=(n, 3))
    return r[:, None] * v / np.linalg.norm(v, axis=1, keepdims=True), np.full(n, 1.0 / n)


def polytrope_n1(n, radius=10.0, seed=2):
    """Equal-mass particles stretch-mapped to the n = 1 profile rho ~ sin(xi)/xi (xi = pi r/R)."""
    rng = np.random.default_rng(seed)
    xi = np.linspace(0, np.pi, 4001)
    mass_profile = np.sin(xi) - xi * np.cos(xi)  # enclosed mass ~ sin xi - xi cos xi
    r = np.interp(rng.uniform(0, mass_profile[-1], n), mass_profile, xi) * radius / np.pi
    v = rng.normal(size=(n, 3))
    return r[:, None] * v / np.linalg.norm(v, axis=1, keepdims=True), np.full(n, 1.0 / n)


# one capacity for the tests that must not overflow, so equal N and kernel share a compile
ROOMY = WalkCapacity(400, 160, 16)  # Plummer 2000 at theta 0.3 needs ~300 far per leaf


def rel_errors(acc, ref):
    return np.linalg.norm(np.asarray(acc) - ref, axis=1) / np.linalg.norm(ref, axis=1)


def momentum_residual(m, acc):
    acc = np.asarray(acc)
    return np.linalg.norm(m @ acc) / np.sum(m * np.linalg.norm(acc, axis=1))


@pytest.mark.parametrize("n", [1, 2, 131])  # one particle, one pair, 16 leaves (2^4 < N/10)
@pytest.mark.parametrize("softened", [False, True])
def test_theta_zero_is_direct_summation(n, softened):
    pos, m = uniform_cube(n, seed=n)
    h = np.full(n, 0.3) if softened else None
    acc, phi = gravity(pos, m, h, theta=0.0)
    ref_acc, ref_phi = direct_gravity(pos, m, h)
    scale = max(float(np.max(np.linalg.norm(ref_acc, axis=1))), 1e-300)
    assert float(np.max(np.abs(np.asarray(acc) - ref_acc))) <= 1e-13 * scale
    np.testing.assert_allclose(phi, ref_phi, rtol=1e-13, atol=1e-300)


@pytest.mark.parametrize("kernel", ["symmetric", "stepwise"])
@pytest.mark.parametrize("dist", [uniform_cube, pytest.param(plummer, marks=pytest.mark.slow),
                                  pytest.param(polytrope_n1, marks=pytest.mark.slow)],
                         ids=["cube", "plummer", "polytrope"])
def test_mutual_momentum_at_round_off(kernel, dist):
    """N = 2000: the same compiled programs as test_every_walk_kernel_combination (N = 2000
    shows the round-off as well as 1e4: the residual is a sum of pairwise cancellations)."""
    pos, m = dist(2000)
    acc, _ = gravity(pos, m, theta=0.5, kernel=kernel, order=3, capacity=ROOMY)
    assert momentum_residual(m, acc) < 1e-14


@pytest.mark.slow
def test_errors_fall_with_theta_and_order():
    pos, m = plummer(2000, seed=4)
    ref, _ = direct_gravity(pos, m)
    p99 = {}
    for order in (2, 4):
        for theta in (0.3, 0.6):
            acc, _ = gravity(pos, m, theta=theta, order=order, capacity=ROOMY)
            p99[order, theta] = np.percentile(rel_errors(acc, ref), 99)
    assert p99[2, 0.3] < p99[2, 0.6] and p99[4, 0.3] < p99[4, 0.6]
    assert p99[4, 0.3] < p99[2, 0.3] and p99[4, 0.6] < p99[2, 0.6]
    # measured with the dual walk: p = 2: 5.4e-3 / 5.6e-2, p = 4: 3.9e-4 / 1.1e-2 (theta 0.3 /
    # 0.6); the same-level walk it replaced summed the sparse outer leaves directly (p = 4,
    # theta 0.3: < 1e-4) at a higher cost (ARCHITECTURE.md, the mutual walk)
    assert p99[4, 0.3] < 6e-4


def test_cell_body_pairs_at_a_lower_order():
    """``body_order``: the mutual walk's cell-body pairs at total order q < p. Each is the
    mutual M2L of order q, so the momentum stays at round-off; its errors lie between those of
    the order-p and the order-q kernels (the cell-cell pairs keep order p); q = p is the
    default's program (bitwise); bad values are refused before any work. The sample and
    capacity of test_errors_fall_with_theta_and_order (the p = 2 and 4 programs shared)."""
    pos, m = plummer(2000, seed=4)
    ref, _ = direct_gravity(pos, m)
    acc = {q: np.asarray(gravity(pos, m, theta=0.6, order=4, capacity=ROOMY, body_order=q)[0])
           for q in (None, 4, 2)}
    acc["p2"] = np.asarray(gravity(pos, m, theta=0.6, order=2, capacity=ROOMY)[0])
    np.testing.assert_array_equal(acc[4], acc[None])
    med = {k: np.median(rel_errors(a, ref)) for k, a in acc.items()}
    assert med[None] < med[2] < med["p2"], med
    assert momentum_residual(m, acc[2]) < 1e-15
    for bad in (dict(order=4, body_order=5), dict(order=4, body_order=0),
                dict(order=4, body_order=2.0), dict(kernel="stepwise", body_order=2),
                dict(walk="phantom", order=4, body_order=2),
                dict(order=4, body_order=2, angular=True)):
        with pytest.raises(ValueError, match="body_order"):
            gravity(pos, m, theta=0.6, capacity=ROOMY, **bad)


@pytest.mark.slow
def test_overflow_is_detected_and_redone():
    pos, m = uniform_cube(200, seed=9)
    tiny = WalkCapacity(6, 6, 6)
    *_, needed, overflow = tree_gravity(jnp.asarray(pos), jnp.asarray(m), None, 0.5,
                                        walk="mutual", kernel=get_kernel("symmetric", 3),
                                        leaf_size=10, capacity=tiny)
    assert bool(overflow) and float(jnp.max(needed)) > 1
    acc_retry, _ = gravity(pos, m, theta=0.5, capacity=tiny)
    acc_default, _ = gravity(pos, m, theta=0.5, capacity=ROOMY)
    np.testing.assert_allclose(acc_retry, acc_default, rtol=1e-12, atol=1e-14)


@pytest.mark.slow
def test_under_outer_jit_and_gradient_of_energy():
    pos, m = uniform_cube(200, seed=3)
    pos, m = jnp.asarray(pos), jnp.asarray(m)
    f = jax.jit(lambda x: gravity(x, m, theta=0.4, order=3, capacity=ROOMY))
    acc, phi = f(pos)
    acc2, _ = gravity(pos, m, theta=0.4, order=3, capacity=ROOMY)
    np.testing.assert_allclose(acc, acc2, rtol=1e-13, atol=1e-15)
    energy = lambda x: 0.5 * m @ gravity(x, m, theta=0.4, order=3, capacity=ROOMY)[1]  # noqa: E731
    g = jax.grad(energy)(pos)
    err = rel_errors(-g / m[:, None], np.asarray(acc))
    ref, _ = direct_gravity(pos, m)
    force_err = rel_errors(acc, np.asarray(ref))
    assert np.median(err) < 10 * np.median(force_err) + 1e-12


@pytest.mark.parametrize("args,match", [
    ((np.array([[0.0, 0, 0], [np.nan, 0, 0]]), np.ones(2)), "NaN"),
    ((np.zeros((2, 3)), np.array([1.0, -1.0])), "masses"),
    ((np.zeros((2, 2)), np.ones(2)), "shape"),
    ((np.zeros((3, 3)), np.ones(2)), "match"),
    ((np.zeros((2, 3), dtype=np.int32), np.ones(2)), "floating"),
])
def test_bad_input(args, match):
    with pytest.raises((ValueError, TypeError), match=match):
        gravity(*args)


def test_bad_theta_and_h():
    pos, m = uniform_cube(5)
    with pytest.raises(ValueError, match="theta"):
        gravity(pos, m, theta=1.5)
    with pytest.raises(ValueError, match="h"):
        gravity(pos, m, h=-np.ones(5))
    with pytest.raises(ValueError, match="walk"):
        gravity(pos, m, walk="phantom-ish")
    with pytest.raises(ValueError, match="mac"):
        gravity(pos, m, walk="phantom", mac="sizes")
    with pytest.raises(ValueError, match="mac"):
        gravity(pos, m, walk="mutual", mac="pair")


PHANTOM_ROOMY = WalkCapacity(256, 256, 512)


@pytest.mark.parametrize("n", [3, 37, 131])
def test_phantom_theta_zero_is_direct_summation(n):
    pos, m = uniform_cube(n, seed=n)
    h = np.full(n, 0.3)
    acc, phi = gravity(pos, m, h, theta=0.0, walk="phantom", capacity=PHANTOM_ROOMY)
    ref_acc, ref_phi = direct_gravity(pos, m, h)
    scale = float(np.max(np.linalg.norm(ref_acc, axis=1)))
    assert float(np.max(np.abs(np.asarray(acc) - ref_acc))) <= 1e-13 * scale
    np.testing.assert_allclose(phi, ref_phi, rtol=1e-13)


@pytest.fixture(scope="module")
def plummer_2000():
    pos, m = plummer(2000, seed=5)
    ref, ref_phi = direct_gravity(pos, m)
    return pos, m, np.asarray(ref), np.asarray(ref_phi)


@pytest.mark.slow
@pytest.mark.parametrize("walk", ["mutual", "phantom"])
@pytest.mark.parametrize("kernel", ["stepwise", "symmetric"])
def test_every_walk_kernel_combination(plummer_2000, walk, kernel):
    """All four combinations run, converge as theta falls, and only the mutual walk conserves
    momentum. Measured here (p99 at theta 0.3 / 0.7): phantom 1.5e-4 / 7e-2, mutual (the dual
    walk) 1.4e-3 / 4.3e-2 for both kernels; phantom momentum residual 7e-8 / 1e-4, mutual
    5e-17. The phantom walk uses PHANTOM's later
    MAC here (criterion (4) alone does not converge in theta without softening, next test)."""
    pos, m, ref, ref_phi = plummer_2000
    cap = ROOMY if walk == "mutual" else PHANTOM_ROOMY
    mac = {"mac": "pair"} if walk == "phantom" else {}
    p99, mom = {}, {}
    for theta in (0.3, 0.7):
        acc, phi = gravity(pos, m, theta=theta, walk=walk, kernel=kernel, order=3, capacity=cap,
                           **mac)
        p99[theta] = np.percentile(rel_errors(acc, ref), 99)
        mom[theta] = momentum_residual(m, acc)
        assert np.linalg.norm(np.asarray(phi) - ref_phi) / np.linalg.norm(ref_phi) < 2e-3
    assert p99[0.3] < p99[0.7] < 0.5
    assert p99[0.3] < (2e-3 if walk == "mutual" else 1e-3)
    if walk == "mutual":
        assert max(mom.values()) < 1e-14
    else:  # PHANTOM's leaf <- node walk: Newton's third law fails at the truncation error
        assert min(mom.values()) > 1e-9
        assert mom[0.3] < mom[0.7]


@pytest.mark.slow
def test_phantom_pair_mac_is_stricter(plummer_2000):
    """PHANTOM's later test theta^2 r^2 < (s_a + s_b)^2 opens more nodes than criterion (4)
    (only s_b). Without softening, (4) and (5) accept a small node just outside a large leaf,
    where alpha's local expansion barely converges: measured p99 0.32-0.34 for theta 0.3-0.7
    (max 1.1), against 1.3e-2 with the pair test at theta 0.5."""
    pos, m, ref, _ = plummer_2000
    e = {mac: np.percentile(rel_errors(gravity(pos, m, theta=0.5, walk="phantom", mac=mac,
                                               capacity=PHANTOM_ROOMY)[0], ref), 99)
         for mac in ("source", "pair")}
    assert e["pair"] < 0.5 * e["source"]


@pytest.mark.slow
def test_phantom_gradient_and_outer_jit():
    pos, m = uniform_cube(200, seed=6)
    pos, m = jnp.asarray(pos), jnp.asarray(m)
    run = lambda x: gravity(x, m, theta=0.4, walk="phantom", capacity=PHANTOM_ROOMY)  # noqa: E731
    acc, _ = jax.jit(run)(pos)
    np.testing.assert_allclose(acc, run(pos)[0], rtol=1e-13, atol=1e-15)
    g = jax.grad(lambda x: 0.5 * m @ run(x)[1])(pos)
    ref, _ = direct_gravity(pos, m)
    assert np.median(rel_errors(-g / m[:, None], np.asarray(ref))) < 1e-2


def test_default_capacity_grows_with_the_particles_per_leaf():
    """Leaves of <= 10 particles start from DEFAULT_CAPACITY; larger mutual-walk leaves get far
    and near room per leaf in proportion (13 particles per leaf at N = 1e5, leaf size 16:
    256 -> 333 far, 80 -> 104 near); the phantom walk keeps its defaults."""
    from fmmjax.solver import DEFAULT_CAPACITY, default_capacity

    assert default_capacity("mutual", 2000, 10) == DEFAULT_CAPACITY["mutual"]
    assert default_capacity("mutual", 100000, 10) == DEFAULT_CAPACITY["mutual"]
    grown = default_capacity("mutual", 100000, 16)
    assert (grown.far_per_node, grown.near_per_leaf) == (333, 104)
    assert grown.candidates_per_node == DEFAULT_CAPACITY["mutual"].candidates_per_node
    assert default_capacity("phantom", 100000, 16) == DEFAULT_CAPACITY["phantom"]


def test_small_theta_starts_with_more_room_and_a_theta_scan_compiles_once():
    """Below theta 0.5 the mutual walk's far and near lists start 1.5, 2, 4 or 8 times larger
    (fixed steps: Plummer N = 1e5 needs 1.28 / 0.98 times the theta-0.5 start at theta 0.4,
    2.06 / 1.83 at 0.3; solver.theta_room); the phantom walk's start is unchanged. The start
    used is remembered, so a later call at a larger theta reuses the program."""
    from fmmjax.solver import (DEFAULT_CAPACITY, LEARNED_CAPACITIES, default_capacity,
                               theta_room)

    assert [theta_room(t) for t in (1.0, 0.5, 0.45, 0.4, 0.39, 0.36, 0.35, 0.25, 0.2, 0.0)] == [
        1, 1, 1.5, 1.5, 2, 2, 4, 4, 8, 8]
    base = DEFAULT_CAPACITY["mutual"]
    assert default_capacity("mutual", 2000, 10, 0.5) == base
    assert default_capacity("mutual", 2000, 10, 0.4) == WalkCapacity(
        3 * base.far_per_node // 2, 3 * base.near_per_leaf // 2, base.candidates_per_node)
    assert default_capacity("mutual", 2000, 10, 0.38) == WalkCapacity(
        2 * base.far_per_node, 2 * base.near_per_leaf, base.candidates_per_node)
    assert default_capacity("mutual", 100000, 16, 0.3).far_per_node == 1332  # 256 x 13 x 4 / 10
    assert default_capacity("phantom", 2000, 10, 0.1) == DEFAULT_CAPACITY["phantom"]
    pos, m = uniform_cube(150, seed=11)  # an N no other test uses: a fresh learned entry
    LEARNED_CAPACITIES.clear()
    compiled = tree_gravity._cache_size()
    small, _ = gravity(pos, m, theta=0.4, order=2)
    assert tree_gravity._cache_size() == compiled + 1
    for theta in (0.45, 0.5, 0.7):  # the same program: the start of theta 0.4 was remembered
        gravity(pos, m, theta=theta, order=2)
    assert tree_gravity._cache_size() == compiled + 1
    ref, _ = direct_gravity(pos, m)
    assert np.median(rel_errors(small, np.asarray(ref))) < 1e-3


@pytest.mark.parametrize("walk,order,theta,cap", [("mutual", 4, 0.6, ROOMY),
                                                  ("phantom", 3, 0.5, PHANTOM_ROOMY)])
def test_chunked_p2m_and_l2p_give_the_same_forces(monkeypatch, plummer_2000, walk, order,
                                                  theta, cap):
    """The tree's bottom-level P2M (``tree.P2M_CHUNK_SLOTS`` slots per step) and the L2P
    (``solver.L2P_CHUNK`` entries per step) run in chunks above those sizes (Plummer N = 1e6,
    p 5: their whole-set operands were the program's peak; 2.57 -> 2.17 GiB of temporaries)
    and in one step below them, where every other test runs. Forced down to several chunks
    (N = 2000: 8 P2M chunks, 4 L2P chunks, the last one padded) the forces and potentials
    equal the one-step ones to round-off (a chunk's program is compiled for its own shapes:
    at N = 1201 they differed by 3.6e-15 absolute; here, measured, they are bitwise equal, and
    the chunked program has the two extra loops). The one-step
    forces are ``gravity``'s program of test_errors_fall_with_theta_and_order (mutual, p 4)
    and of test_phantom_pair_mac_is_stricter (phantom), compiled once for both."""
    from fmmjax import solver, tree

    pos, m, ref, _ = plummer_2000
    whole = [np.asarray(a) for a in gravity(pos, m, theta=theta, walk=walk, order=order,
                                            capacity=cap)]
    monkeypatch.setattr(tree, "P2M_CHUNK_SLOTS", 256)
    monkeypatch.setattr(solver, "L2P_CHUNK", 600)
    # a fresh jit: tree_gravity's cache would return the one-step program
    fn = jax.jit(functools.partial(tree_gravity.__wrapped__, walk=walk,
                                   kernel=get_kernel("symmetric", order), leaf_size=10,
                                   capacity=cap))
    out = fn(jnp.asarray(pos), jnp.asarray(m), None, theta)
    assert not bool(out.overflow)
    chunked = np.asarray(out.acc), np.asarray(out.phi)
    scale = np.max(np.linalg.norm(whole[0], axis=1))
    assert np.max(np.abs(chunked[0] - whole[0])) < 1e-13 * scale
    assert np.max(np.abs(chunked[1] - whole[1])) < 1e-13 * np.max(np.abs(whole[1]))
    assert not np.array_equal(chunked[0], np.zeros_like(chunked[0]))
    assert np.median(rel_errors(chunked[0], ref)) < 1e-2  # and they are the forces


def test_row_chunks_read_from_the_list_equal_padded_chunks():
    """walks.scan_row_chunks (the M2L's, the angular correction's and the level walk's scan
    over a list, each chunk a dynamic slice of the list: no padded or per-column copy) against
    the padded chunks of solver._chunked it replaced: a scatter-add of per-pair values over 37
    pairs with random validity, in chunks of 8 (the last one the list's last 8 rows, 3 of them
    masked as the chunk before holds them), 37, 64 and 1, jitted and under vmap over two
    lists: the same sums bitwise, every valid pair counted once; an empty list leaves the
    carry as it is."""
    from fmmjax import solver
    from fmmjax.walks import scan_row_chunks

    rng = np.random.default_rng(11)
    pairs = jnp.asarray(rng.integers(0, 9, (2, 37, 2)), jnp.int32)
    valid = jnp.asarray(rng.random((2, 37)) < 0.7)
    weight = jnp.asarray(rng.normal(size=9))

    def add(local, a, b, v):
        return local.at[a, 0].add(jnp.where(v, weight[b], 0.0)).at[b, 1].add(v.astype(float)), None

    def padded(pairs, valid, chunk):
        local, _ = jax.lax.scan(lambda c, xs: add(c, *xs), jnp.zeros((9, 2)),
                                solver._chunked((pairs[:, 0], pairs[:, 1], valid), chunk))
        return local

    def sliced(pairs, valid, chunk):
        return scan_row_chunks(lambda c, xs: add(c, xs[0][:, 0], xs[0][:, 1], xs[1]),
                               jnp.zeros((9, 2)), pairs, valid, chunk)

    for chunk in (8, 37, 64, 1):
        want = jax.jit(padded, static_argnums=2)(pairs[0], valid[0], chunk)
        got = jax.jit(sliced, static_argnums=2)(pairs[0], valid[0], chunk)
        np.testing.assert_array_equal(got, want)
        counted = np.bincount(np.asarray(pairs[0, :, 1])[np.asarray(valid[0])], minlength=9)
        np.testing.assert_array_equal(got[:, 1], counted)
        batched = jax.vmap(lambda p, v: sliced(p, v, chunk))(pairs, valid)
        np.testing.assert_array_equal(batched[1], padded(pairs[1], valid[1], chunk))
    start = jnp.ones((9, 2))
    assert scan_row_chunks(None, start, pairs[0, :0], valid[0, :0], 8) is start


def test_chunked_l2p_values_and_gradients(monkeypatch):
    """solver._l2p_at in chunks (``L2P_CHUNK`` forced to 128 for 1000 entries: 8 chunks, the
    last padded) against one vmap: the same accelerations and potentials, and the same
    gradients with respect to the positions and the local coefficients."""
    from fmmjax import solver

    rng = np.random.default_rng(7)
    k = get_kernel("symmetric", 3)
    local = jnp.asarray(rng.normal(size=(6, k.num_locals())))
    centre = jnp.asarray(rng.normal(size=(6, 3)))
    node = jnp.asarray(rng.integers(0, 6, 1000))
    x = jnp.asarray(rng.normal(size=(1000, 3)))
    w = jnp.asarray(rng.normal(size=(1000, 3)))

    def results():  # a new function each time: a fresh trace reads the patched constant
        def total(x, local):
            acc, phi = solver._l2p_at(k, local, centre, node, x)
            return jnp.sum(w * acc) + jnp.sum(phi)

        values = jax.jit(lambda x, local: solver._l2p_at(k, local, centre, node, x))(x, local)
        return [np.asarray(a) for a in (*values, *jax.jit(jax.grad(total, (0, 1)))(x, local))]

    whole = results()
    monkeypatch.setattr(solver, "L2P_CHUNK", 128)
    chunked = results()
    for a, b in zip(chunked, whole):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.max(np.abs(b)))
    assert not np.array_equal(whole[3], np.zeros_like(whole[3]))


@pytest.mark.parametrize("walk,kernel", [("mutual", "symmetric"), ("phantom", "stepwise")])
def test_a_named_batch_axis_keeps_the_empty_chunk_skips_branches(walk, kernel):
    """Under ``vmap`` a ``lax.cond`` with a per-member predicate becomes a select that computes
    both branches: every chunk of the list capacity for every member. With the axis named
    ``solver.BATCH_AXIS`` (the batched chunk programs) the scans' predicates are batch-wide
    (a psum) and stay branches (checked on the traced program, nothing compiled here; that
    the members' forces are then still their own is test_lab_drift's
    test_batch_members_equal_single_runs, two members of another seed and theta)."""
    from fmmjax import scenes
    from fmmjax.solver import BATCH_AXIS, any_in_batch, default_capacity

    pos = [jnp.asarray(scenes.plummer(200, seed=s).positions) for s in (0, 1)]
    x, m = jnp.stack(pos), jnp.full((2, 200), 1 / 200)
    k = get_kernel(kernel, 3)
    cap = default_capacity(walk, 200, 10)

    def forces(x, m):
        return tree_gravity(x, m, None, 0.5, walk=walk, kernel=k, leaf_size=10, capacity=cap)[0]

    plain = str(jax.make_jaxpr(jax.vmap(forces))(x, m))
    named = str(jax.make_jaxpr(jax.vmap(forces, axis_name=BATCH_AXIS))(x, m))
    assert plain.count("cond[") == 0 and named.count("cond[") >= 2
    assert named.count("cond[") == named.count("psum")
    # the predicate itself: per member without the name, batch-wide with it
    valid = jnp.array([[True, False], [False, False]])
    np.testing.assert_array_equal(jax.vmap(any_in_batch)(valid), [True, False])
    np.testing.assert_array_equal(jax.vmap(any_in_batch, axis_name=BATCH_AXIS)(valid),
                                  [True, True])


def test_mutual_near_field_windows_equal_a_pair_by_pair_sum():
    """The mutual walk's P2P (each tile side read and added back as one window of its node's
    contiguous entries, the arrays padded by the widest tile) against a plain numpy sum over
    every listed pair's particles, softened, for each list kind (leaf pairs and self pairs,
    node-body pairs, wide tiles of 2 and 4 leaves); N = 301 so that the last nodes' windows
    reach past the last particle."""
    from fmmjax import solver, tree as tree_mod
    from fmmjax.direct import pair_interaction

    n, leaf, theta = 301, 10, 0.5
    pos, m = plummer(n, seed=3)
    h = np.random.default_rng(3).uniform(0.02, 0.2, n)
    x, mj, hj = jnp.asarray(pos), jnp.asarray(m), jnp.asarray(h)
    kern = get_kernel("symmetric", 3)
    layout = solver.gravity_layout(n, "mutual", leaf)

    @jax.jit
    def stages(x, m, h):
        tree, _ = solver.walk_tree(x, m, h, walk="mutual", kernel=kern, leaf_size=leaf)
        lists = solver.interaction_lists(tree, layout, theta, "mutual", ROOMY, "source", leaf)
        slots = solver.slot_arrays(x, m, h, tree, layout, "mutual")
        return lists, slots, solver.near_field(slots, layout, lists, "mutual", leaf)

    lists, slots, (acc, phi) = stages(x, mj, hj)
    assert not bool(lists.overflow)
    xs, ms = np.asarray(slots.x), np.asarray(slots.m)
    start, count = np.asarray(slots.start), np.asarray(slots.count)
    block = tree_mod.near_field_leaves(layout, leaf)[0]
    ref_acc, ref_phi = np.zeros((n, 3)), np.zeros(n)
    g_all, p_all = (np.asarray(v) for v in pair_interaction(
        slots.x[:, None] - slots.x[None], slots.h[:, None], slots.h[None]))
    kinds = {}
    for name, pairs, valid in (("near", lists.near, lists.near_valid),
                               ("node-body", lists.near, lists.near_body_valid),
                               ("wide", lists.near_wide, lists.near_wide_valid)):
        for a, b in np.asarray(pairs)[np.asarray(valid)]:
            ia = np.arange(start[a], start[a] + count[a])
            ib = np.arange(start[b], start[b] + count[b])
            kind = name if name != "wide" else f"wide {-(-count[b] // block)}"
            kinds[kind] = kinds.get(kind, 0) + 1
            g, p = g_all[np.ix_(ia, ib)], p_all[np.ix_(ia, ib)]
            if a == b:
                g, p = np.where(np.eye(len(ia), dtype=bool), 0.0, g), \
                    np.where(np.eye(len(ia), dtype=bool), 0.0, p)
            d = xs[ia][:, None] - xs[ib][None]
            ref_acc[ia] -= np.einsum("ij,ijk->ik", g * ms[ib][None], d)
            ref_phi[ia] += (p * ms[ib][None]).sum(1)
            if a != b:
                ref_acc[ib] += np.einsum("ij,ijk->jk", g * ms[ia][:, None], d)
                ref_phi[ib] += (p * ms[ia][:, None]).sum(0)
    assert {"near", "node-body", "wide 2", "wide 4"} <= set(kinds), kinds
    # the last node's windows run past the arrays' real entries
    assert max(start[a] + block for a in np.asarray(lists.near)[:, 0]) > n - block
    scale = np.abs(ref_acc).max()
    np.testing.assert_allclose(np.asarray(acc), ref_acc, rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(np.asarray(phi), ref_phi, rtol=1e-12,
                               atol=1e-13 * np.abs(ref_phi).max())
