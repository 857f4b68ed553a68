"""Per-particle SPH neighbour lists (fmmjax.neighbours) and their reuse between steps
(fmmjax.sph.sph_forces_cached) against brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax import scenes, sph
from fmmjax.neighbours import NeighbourCapacity, neighbour_lists
from fmmjax.walks import WalkCapacity

N = 250
LEAF = 10


@pytest.fixture(scope="module")
def star():
    """A small n = 1 star (edge particles with large h beside small-h interior ones) with its
    solved h."""
    s = scenes.neutron_star(N, seed=3)
    x, m = jnp.asarray(s.positions), jnp.asarray(s.masses)
    rho, h, omega = sph.density(x, m, jnp.asarray(s.h))
    return s, x, m, h


def jitted_lists(x, m, hs, capacity):
    """neighbour_lists under jit (one compiled program, and the same one for equal capacities:
    called eagerly, every op of the search is dispatched alone)."""
    return jax.jit(lambda x, m, hs: neighbour_lists(x, m, hs, leaf_size=LEAF,
                                                    capacity=capacity))(x, m, hs)


def brute_sets(x, hs):
    x = np.asarray(x)
    r = np.linalg.norm(x[:, None] - x[None], axis=-1)
    reach = 2.0 * np.maximum(hs[:, None], hs[None, :])
    inside = (r < reach) & ~np.eye(len(x), dtype=bool)
    return [set(np.flatnonzero(row)) for row in inside]


def lists_as_sets(tree, lists, n):
    """Both tiers of the lists as one set of particle indices per particle."""
    perm = np.asarray(tree.perm)
    index, valid = np.asarray(lists.index), np.asarray(lists.valid)
    slot_sets = [set(index[slot][valid[slot]].tolist()) for slot in range(len(perm))]
    spill_rows = np.asarray(lists.spill_rows)
    spill_index, spill_valid = np.asarray(lists.spill_index), np.asarray(lists.spill_valid)
    for row, slot in enumerate(spill_rows):
        extra = set(spill_index[row][spill_valid[row]].tolist())
        assert not extra & slot_sets[slot]  # a neighbour is in one tier only
        slot_sets[slot] |= extra
    out = [set() for _ in range(n)]
    for slot in range(len(perm)):
        if perm[slot] < n:
            out[perm[slot]] = {int(perm[j]) for j in slot_sets[slot]}
    return out


@pytest.mark.parametrize("capacity", [NeighbourCapacity(), NeighbourCapacity(
    per_particle=48, spill_fraction=1.0), NeighbourCapacity(trial_first=64,
                                                           trial_spill_fraction=1.0)],
    ids=["default", "most-lists-spill", "most-trial-lists-searched-again"])
def test_lists_are_exactly_the_pairs_within_reach(star, capacity):
    _, x, m, h = star
    hs = 1.2 * np.asarray(h)
    tree, lists = jitted_lists(x, m, jnp.asarray(hs), capacity)
    assert not bool(lists.overflow)
    if capacity.per_particle == 48:  # the spill tier is exercised
        assert np.sum(np.asarray(lists.spill_valid).any(1)) > N // 4
    if capacity.trial_first == 64:  # most leaves have more trial neighbours than T_1
        assert float(lists.needed[5]) * 32 > 16  # of the 32 leaves (R_L = all of them)
    got, want = lists_as_sets(tree, lists, N), brute_sets(x, hs)
    assert got == want
    assert all(i in got[j] for i in range(N) for j in got[i])  # symmetric membership
    counts = np.asarray(lists.count)[np.asarray(tree.valid)]
    assert counts.min() > 20 and np.all(counts == [len(s) for s in np.asarray(got, object)[
        np.asarray(tree.perm)[np.asarray(tree.valid)]]])


def test_tiered_searches_are_the_one_tier_lists_bitwise(star):
    """Leaves with more than C_1 source leaves or T_1 trial neighbours are searched again with
    all C and T_2 trials, those with more than T_2 a third time with all T: the lists (order
    included) are those of one tier (the default capacity at N = 250: C_1 = C, T_1 = T)."""
    _, x, m, h = star
    hs = 1.2 * h
    one = jitted_lists(x, m, hs, NeighbourCapacity())[1]
    capacity = NeighbourCapacity(sources_first=12, trial_first=64, trial_second=200,
                                 trial_spill_fraction=1.0, trial_third_fraction=1.0)
    tiered = jitted_lists(x, m, hs, capacity)[1]
    assert not bool(tiered.overflow) and 0 < float(tiered.needed[5]) <= 1  # leaves redone
    # some leaves have more than T_2 trials (of T = n_pad = 256): the third tier ran
    assert float(tiered.needed[4]) * 256 > 200
    for a, b in zip(one[:6], tiered[:6]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_short_lists_overflow_and_say_what_they_needed(star):
    _, x, m, h = star
    capacity = NeighbourCapacity(per_particle=16, trial_per_leaf=40, leaves_per_leaf=4,
                                 walk=WalkCapacity(64, 2, 128), spill_per_row=8,
                                 spill_fraction=1 / 64, trial_first=20,
                                 trial_spill_fraction=1 / 32)
    _, lists = jitted_lists(x, m, 1.2 * h, capacity)
    needed = np.asarray(lists.needed)
    # the walk's near list (first in the chain) is too short; a truncated list hides what
    # the lists after it need, so the rest show up as the capacities grow
    assert bool(lists.overflow) and needed[1] > 1
    seen = set(np.flatnonzero(needed > 1))
    for _ in range(4):  # grown to what was needed, the lists fit (a truncated list may hide
        if not bool(lists.overflow):  # what the next one needs, so it may take a few)
            break
        capacity = capacity.grown_to(np.asarray(lists.needed))
        _, lists = jitted_lists(x, m, 1.2 * h, capacity)
        seen |= set(np.flatnonzero(np.asarray(lists.needed) > 1))
    assert not bool(lists.overflow)
    # source leaves, trial lists, leaves searched again, particle lists and spill rows
    # each overflowed
    assert {3, 4, 5, 6, 7} <= seen


def test_cached_lists_give_the_fresh_result_and_search_only_when_needed(star):
    s, x, m, h = star
    params = jax.tree.map(jnp.asarray, s.params)
    rng = np.random.default_rng(0)
    v = jnp.asarray(rng.normal(scale=0.05, size=(N, 3)))
    cap = NeighbourCapacity()
    cache = sph.empty_neighbour_cache(N, LEAF, cap)
    first, cache = sph.sph_forces_cached(x, v, m, h, params, 1.1, cache, leaf_size=LEAF,
                                         capacity=cap)
    assert int(first.searches) == 1
    for shift, expect_search in ((1e-4, False), (0.3, True)):
        x2 = x + shift * jnp.asarray(rng.normal(size=(N, 3)))
        cached, new_cache = sph.sph_forces_cached(x2, v, m, first.h, params, 1.1, cache,
                                                  leaf_size=LEAF, capacity=cap)
        fresh = sph.sph_forces(x2, v, m, first.h, params, 1.1, leaf_size=LEAF, capacity=cap)
        assert (int(cached.searches) > 0) == expect_search
        assert bool(cached.list_ok) and bool(cached.converged) and not bool(cached.overflow)
        for a, b in ((cached.rho, fresh.rho), (cached.h, fresh.h), (cached.acc, fresh.acc)):
            scale = np.max(np.abs(np.asarray(b)))
            assert np.max(np.abs(np.asarray(a) - np.asarray(b))) < 1e-10 * scale
        # the SPH forces conserve momentum at round-off (each pair from identical operands)
        ma = np.asarray(m)[:, None] * np.asarray(cached.acc)
        assert np.linalg.norm(ma.sum(0)) / np.abs(ma).sum() < 1e-15


def test_partner_displacements_are_the_largest_among_smaller_h():
    rng = np.random.default_rng(4)
    h = rng.choice([0.1, 0.2, 0.3, 0.5], size=40) * rng.choice([1.0, 1.0, 1.5], size=40)
    d = rng.random(40)
    want = [max(d[j] for j in range(40) if h[j] <= h[i]) for i in range(40)]
    got = jax.jit(sph.partner_displacements)(jnp.asarray(h), jnp.asarray(d))
    np.testing.assert_array_equal(np.asarray(got), want)


def test_a_fast_outer_particle_does_not_make_the_others_search(star):
    """The reuse rule bounds the partner's displacement by the largest among the particles
    of smaller h (NeighbourCache): the particle of the largest h (an outer one) moved inwards
    by 0.15 of its h, every other by ~1e-4, is within the cached lists' reach (search radii
    1.1 h: a bound by the largest displacement of all would need d_i + d_max <= 0.2 h_i, which
    fails for the median particle), and the result is the fresh search's."""
    s, x, m, h = star
    params = jax.tree.map(jnp.asarray, s.params)
    v = jnp.zeros((N, 3))
    cap = NeighbourCapacity()
    cache = sph.empty_neighbour_cache(N, LEAF, cap)
    first, cache = sph.sph_forces_cached(x, v, m, h, params, 1.1, cache, leaf_size=LEAF,
                                         capacity=cap)
    h1 = np.asarray(first.h)
    outer = int(np.argmax(h1))
    rng = np.random.default_rng(5)
    step = 1e-4 * rng.normal(size=(N, 3))
    inwards = -np.asarray(x[outer]) / np.linalg.norm(np.asarray(x[outer]))
    step[outer] = 0.15 * h1[outer] * inwards
    x2 = x + jnp.asarray(step)
    assert 0.15 * h1[outer] > 0.2 * np.median(h1)  # beyond a global bound's skin
    cached, _ = sph.sph_forces_cached(x2, v, m, first.h, params, 1.1, cache, leaf_size=LEAF,
                                      capacity=cap)
    fresh = sph.sph_forces(x2, v, m, first.h, params, 1.1, leaf_size=LEAF, capacity=cap)
    assert int(cached.searches) == 0 and bool(cached.list_ok) and bool(cached.converged)
    for a, b in ((cached.rho, fresh.rho), (cached.h, fresh.h), (cached.acc, fresh.acc)):
        scale = np.max(np.abs(np.asarray(b)))
        assert np.max(np.abs(np.asarray(a) - np.asarray(b))) < 1e-10 * scale


def test_spill_rows_give_the_single_tier_forces(star):
    """Density, h and forces with most lists spilling past a narrow dense tier equal those of
    a dense tier wide enough for every list (only the order of the row sums differs), and the
    forces still conserve momentum at round-off."""
    s, x, m, h = star
    params = jax.tree.map(jnp.asarray, s.params)
    v = jnp.asarray(np.random.default_rng(1).normal(scale=0.05, size=(N, 3)))
    wide = NeighbourCapacity(per_particle=N, spill_fraction=1 / N)
    narrow = NeighbourCapacity(per_particle=32, spill_fraction=1.0)
    a = sph.sph_forces(x, v, m, h, params, 1.1, leaf_size=LEAF, capacity=wide)
    b = sph.sph_forces(x, v, m, h, params, 1.1, leaf_size=LEAF, capacity=narrow)
    for f in (a, b):
        assert bool(f.converged) and bool(f.list_ok) and not bool(f.overflow)
    for u, w in ((a.rho, b.rho), (a.h, b.h), (a.acc, b.acc), (a.vsig, b.vsig)):
        u, w = np.asarray(u), np.asarray(w)
        assert np.max(np.abs(u - w)) <= 1e-12 * np.max(np.abs(u))
    ma = np.asarray(m)[:, None] * np.asarray(b.acc)
    assert np.linalg.norm(ma.sum(0)) / np.abs(ma).sum() < 1e-15
