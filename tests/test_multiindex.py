import numpy as np
import pytest

from fmmjax.multiindex import index_of, multi_indices, num_components, order_offset, tables


@pytest.mark.parametrize("order", range(0, 11))
def test_counts_and_layout(order):
    idx = multi_indices(order)
    assert len(idx) == num_components(order) == len(set(idx))
    for k in range(order + 1):
        level = [n for n in idx if sum(n) == k]
        assert len(level) == (k + 1) * (k + 2) // 2
        assert idx.index(level[0]) == order_offset(k)
        assert level == sorted(level, reverse=True)


def test_phantom_component_order():
    assert multi_indices(2)[4:10] == ((2, 0, 0), (1, 1, 0), (1, 0, 1), (0, 2, 0), (0, 1, 1),
                                       (0, 0, 2))
    # the layout is a prefix: positions do not depend on the maximal order
    assert index_of((1, 2, 0), 3) == index_of((1, 2, 0), 8)


def test_raise_index_and_factorial():
    t = tables(4)
    for j, n in enumerate(multi_indices(4)):
        for i in range(3):
            m = list(n)
            m[i] += 1
            expect = index_of(tuple(m), 5) if sum(m) <= 4 else -1
            assert t.raise_index[i, j] == expect
    assert t.factorial[index_of((2, 1, 1))] == 2 * 1 * 1
    assert tables(6).factorial[index_of((2, 1, 3))] == 2 * 1 * 6


def test_sum_pairs():
    t = tables(3)
    ia, ib, iab = t.sum_pairs(lambda a, b: True)
    ex = t.exponents
    assert np.all(ex[ia] + ex[ib] == ex[iab])
    assert len(ia) == 84  # pairs of multi-indices with |a| + |b| <= 3: C(3 + 6, 6)
    with pytest.raises(ValueError):
        tables(-1)
