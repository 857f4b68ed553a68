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


def test_packed_running_counts_equal_cumsum():
    """The dual walk's per-round count of its kinds (flag columns packed into the bit fields of
    one int32, counted in blocks): jnp.cumsum's integers for the five columns in 6-bit fields
    and blocks of 32 and the walk's six in 5-bit fields and blocks of 16, also with several
    flags in a row, an all-true block (a field's largest count, the block length), and a
    length that is not a multiple of the block (the plain count)."""
    from fmmjax.walks import _packed_running_counts

    rng = np.random.default_rng(0)
    for columns, block, bits in ((5, 32, 6), (6, 16, 5)):
        count = jax.jit(lambda f: _packed_running_counts(f, block=block, bits=bits))
        for rows, p in ((8192, 0.3), (96, 0.9), (100, 0.5)):
            flags = jnp.asarray(rng.random((rows, columns)) < p)
            if rows == 96:
                flags = flags.at[:block].set(True)
            out = count(flags)
            assert out.dtype == jnp.int32
            np.testing.assert_array_equal(out, np.cumsum(np.asarray(flags), axis=0))
