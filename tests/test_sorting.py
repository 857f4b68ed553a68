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


@pytest.mark.parametrize("n_groups", [1, 4])
def test_group_key_order_equals_the_lexsort(n_groups):
    """Ties in the key (repeated values, +0 and -0, the padding's inf), negative keys, groups."""
    from fmmjax.sorting import ordered_by_group_and_key
    rng = np.random.default_rng(n_groups)
    n = 2048
    values = rng.permutation(n)
    key = rng.choice(np.array([-3.5, -1e-300, -0.0, 0.0, 1e-300, 2.0, np.inf]), n)
    key[: n // 2] = rng.normal(size=n // 2)
    group = np.sort(rng.integers(0, n_groups, n))
    want = values[np.lexsort((values, np.where(key == 0, 0.0, key), group))]
    got = jax.jit(ordered_by_group_and_key, static_argnums=3)(
        jnp.asarray(values), jnp.asarray(key), jnp.asarray(group), n_groups)
    np.testing.assert_array_equal(np.asarray(got), want)


def test_group_key_order_other_key_dtypes():
    """float16 keys (no packed path) and float32 keys give the lexsort's order too."""
    from fmmjax.sorting import ordered_by_group_and_key
    rng = np.random.default_rng(3)
    n = 257
    values = rng.permutation(n)
    group = np.sort(rng.integers(0, 3, n))
    for dtype in (np.float16, np.float32):
        key = rng.normal(size=n).round(1).astype(dtype)  # ties
        want = values[np.lexsort((values, key, group))]
        got = ordered_by_group_and_key(jnp.asarray(values), jnp.asarray(key), jnp.asarray(group), 3)
        np.testing.assert_array_equal(np.asarray(got), want)
