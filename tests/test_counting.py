"""running_count equals jnp.cumsum exactly (integer and boolean inputs, either axis, edge sizes)."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp

from fmmjax.counting import running_count


@pytest.mark.parametrize("shape,axis", [((0,), 0), ((1,), 0), ((7,), 0), ((8193,), 0),
                                        ((8192, 5), 0), ((3, 513), 1), ((4, 1), 1)])
def test_equals_cumsum(shape, axis):
    rng = np.random.default_rng(sum(shape))
    flags = rng.random(shape) < 0.4
    counts = rng.integers(0, 5, shape)
    for x in (flags, counts):
        got = jax.jit(running_count, static_argnums=1)(jnp.asarray(x), axis)
        assert got.dtype == jnp.int32 and got.shape == x.shape
        np.testing.assert_array_equal(np.asarray(got), np.cumsum(x.astype(np.int64), axis=axis))
