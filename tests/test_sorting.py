"""The packed single-integer-sort argsort equals jnp.argsort(stable=True), on every path."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp

from fmmjax.sorting import stable_argsort_bounded


@pytest.mark.parametrize("bound", [0, 7, 1023, 2**40, 2**62])  # int32, int64, fallback paths
def test_equals_the_stable_argsort(bound):
    rng = np.random.default_rng(bound % 97)
    n = 3001
    top = min(bound, 50)  # many ties; the largest key present too
    keys = rng.integers(0, top + 1, n)
    keys[rng.integers(0, n)] = min(bound, 2**31 - 1) if bound < 2**31 else top
    want = np.argsort(keys, kind="stable")
    got = jax.jit(stable_argsort_bounded, static_argnums=1)(jnp.asarray(keys), bound)
    np.testing.assert_array_equal(np.asarray(got), want)
    assert got.dtype == jnp.int32


def test_empty_and_single():
    assert stable_argsort_bounded(jnp.zeros((0,), jnp.int32), 5).shape == (0,)
    np.testing.assert_array_equal(stable_argsort_bounded(jnp.array([4]), 5), [0])
