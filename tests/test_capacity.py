"""Explicit fixed-capacity machinery: the Problems record, the capacity caches, and what a run
configuration grows to after each problem."""
import jax
import jax.numpy as jnp
import pytest

from fmmjax import capacity, integrator, solver
from fmmjax.capacity import CapacityCache, Problems


def test_problems_merge_any_and_describe():
    none = Problems.none()
    assert not bool(none.any()) and none.describe() == "no problem"
    g = Problems(jnp.asarray(True), jnp.asarray(False), jnp.asarray(False))
    # a problem of an inactive step (where=False) is not counted
    assert not bool(none.merge(g, where=jnp.asarray(False)).any())
    both = none.merge(g).merge(Problems(jnp.asarray(False), jnp.asarray(False),
                                        jnp.asarray(True)))
    assert both.on_host() == Problems(True, False, True)
    assert "gravity" in both.describe() and "smoothing length" in both.describe()
    assert "neighbour list" not in both.describe()
    # an h outside its search and an unconverged h iteration are told apart
    outside = Problems(False, False, True).describe()
    unconverged = Problems(False, False, False, h_unconverged=True).describe()
    assert "outgrew" in outside and "converge" not in outside
    assert "converge" in unconverged and "outgrew" not in unconverged


def test_problems_is_a_pytree_through_scan_and_vmap():
    def step(carry, flag):
        return carry.merge(Problems(flag, ~flag, jnp.zeros((), bool)), where=flag), None

    out, _ = jax.lax.scan(step, Problems.none(), jnp.asarray([False, True, False]))
    assert out.on_host() == Problems(True, False, False)
    batched = jax.vmap(lambda f: Problems(f, f, f))(jnp.asarray([False, True]))
    assert batched.gravity_overflow.shape == (2,)
    assert batched.on_host() == Problems(True, True, True)  # any member


def test_capacity_cache_is_registered_and_cleared():
    cache = CapacityCache("test cache")
    try:
        cache.remember(("k", 1), 5)
        assert cache.get(("k", 1), None) == 5 and cache.get("other", 7) == 7 and len(cache) == 1
        assert cache in capacity.CACHES
        assert solver.LEARNED_CAPACITIES in capacity.CACHES
        assert integrator.LEARNED_RUN_CONFIGS in capacity.CACHES
        capacity.clear_caches()
        assert len(cache) == 0
    finally:
        capacity.CACHES.remove(cache)


@pytest.mark.parametrize("flags", [(True, False, False, False), (False, True, False, False),
                                   (False, False, True, False), (False, False, False, True),
                                   (True, True, True, True)])
def test_run_config_grows_only_what_overflowed(flags):
    cfg = integrator.RunConfig()
    grown = cfg.grown(Problems(*flags))
    assert (grown.gravity_capacity != cfg.gravity_capacity) == flags[0]
    nb, ng = cfg.neighbour_capacity, grown.neighbour_capacity
    # the search's tables grow on neighbour_overflow, the spill tier on its own flag, the
    # dense tier K never
    assert (ng.trial_per_leaf, ng.leaves_per_leaf, ng.walk) != (
        nb.trial_per_leaf, nb.leaves_per_leaf, nb.walk) if flags[1] else (
        ng.trial_per_leaf == nb.trial_per_leaf and ng.walk == nb.walk)
    assert ((ng.spill_per_row, ng.spill_fraction) != (nb.spill_per_row, nb.spill_fraction)
            ) == flags[3]
    assert ng.per_particle == nb.per_particle
    # an h outside its search gets more searches per evaluation, never a wider skin for the
    # rest of the run
    assert (grown.max_searches > cfg.max_searches) == flags[2]
    assert grown.search_factor == cfg.search_factor
    # an unconverged h iteration grows nothing (the driver stops with the message, rather
    # than redo an identical chunk)
    assert cfg.grown(Problems(False, False, False, h_unconverged=True)) == cfg
    if flags[0]:
        assert grown.gravity_capacity == cfg.gravity_capacity.grown(2)
    assert grown.walk == cfg.walk and grown.kernel == cfg.kernel
