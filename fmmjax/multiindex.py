"""Static multi-index tables for Cartesian Taylor expansions in three dimensions.

A multi-index n = (n_x, n_y, n_z) with |n| = n_x + n_y + n_z labels one independent component of
a symmetric Cartesian tensor of order |n| (the paper's notation, eq. 22). All components of all
orders 0..P are stored in one flat vector, order by order; inside an order the components are in
lexicographically *descending* order, which for order 2 is (xx, xy, xz, yy, yz, zz), PHANTOM's
order. Order k starts at offset k(k+1)(k+2)/6 and holds (k+1)(k+2)/2 components; orders 0..P
hold (P+1)(P+2)(P+3)/6 in all.

Everything here is plain numpy computed once per order (``functools.lru_cache``): the tables are
static shapes and static gather indices for the jitted code.
"""
from __future__ import annotations

import functools
from math import factorial

import jax.numpy as jnp
import numpy as np

__all__ = [
    "num_components",
    "order_offset",
    "multi_indices",
    "index_of",
    "MultiIndexTables",
    "tables",
    "group_terms",
    "sum_of_products",
]


def num_components(order: int) -> int:
    """Number of multi-indices with |n| <= order: C(order + 3, 3)."""
    return (order + 1) * (order + 2) * (order + 3) // 6


def order_offset(k: int) -> int:
    """Position of the first multi-index of total order k in the flat layout."""
    return k * (k + 1) * (k + 2) // 6


@functools.lru_cache(maxsize=None)
def multi_indices(order: int) -> tuple[tuple[int, int, int], ...]:
    """All multi-indices with |n| <= order, in the flat layout described in the module docstring."""
    out = []
    for k in range(order + 1):
        for a in range(k, -1, -1):
            for b in range(k - a, -1, -1):
                out.append((a, b, k - a - b))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _index_map(order: int) -> dict[tuple[int, int, int], int]:
    return {n: i for i, n in enumerate(multi_indices(order))}


def index_of(n: tuple[int, int, int], order: int | None = None) -> int:
    """Flat position of multi-index n (in the layout of any order >= |n|)."""
    return _index_map(sum(n) if order is None else order)[tuple(n)]


class MultiIndexTables:
    """Static tables for all multi-indices with |n| <= order.

    Attributes (numpy arrays, length ``size`` unless stated):
      exponents  (size, 3) int   the multi-indices n
      degree     (size,)   int   |n|
      factorial  (size,)   float n! = n_x! n_y! n_z!
      raise_index (3, size) int  position of n + e_i, or -1 where |n + e_i| > order
    """

    def __init__(self, order: int):
        if order < 0:
            raise ValueError(f"order must be >= 0, got {order}")
        self.order = order
        idx = multi_indices(order)
        self.size = len(idx)
        self.exponents = np.array(idx, dtype=np.int64).reshape(-1, 3)
        self.degree = self.exponents.sum(axis=1)
        self.factorial = np.array(
            [factorial(a) * factorial(b) * factorial(c) for a, b, c in idx], dtype=np.float64
        )
        imap = _index_map(order)
        self.raise_index = np.full((3, self.size), -1, dtype=np.int64)
        for j, n in enumerate(idx):
            for i in range(3):
                m = list(n)
                m[i] += 1
                self.raise_index[i, j] = imap.get(tuple(m), -1)

    def sum_pairs(self, rule) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All pairs (a, b) of multi-indices with rule(|a|, |b|) true and |a + b| <= order.

        Returns three int arrays (ia, ib, iab): the positions of a, b and a + b.
        """
        imap = _index_map(self.order)
        ia, ib, iab = [], [], []
        for ja, a in enumerate(multi_indices(self.order)):
            for jb, b in enumerate(multi_indices(self.order)):
                if sum(a) + sum(b) > self.order or not rule(sum(a), sum(b)):
                    continue
                ia.append(ja)
                ib.append(jb)
                iab.append(imap[(a[0] + b[0], a[1] + b[1], a[2] + b[2])])
        return (np.array(ia, dtype=np.int64), np.array(ib, dtype=np.int64),
                np.array(iab, dtype=np.int64))

    def monomial_plan(self) -> tuple[np.ndarray, np.ndarray]:
        """For every multi-index n != 0: (parent, axis) with n = parent + e_axis.

        Lets x^n be built from lower monomials by one multiplication each, in layout order.
        """
        imap = _index_map(self.order)
        parent = np.zeros(self.size, dtype=np.int64)
        axis = np.zeros(self.size, dtype=np.int64)
        for j, n in enumerate(multi_indices(self.order)):
            if j == 0:
                continue
            i = next(i for i in range(3) if n[i] > 0)
            m = list(n)
            m[i] -= 1
            parent[j] = imap[tuple(m)]
            axis[j] = i
        return parent, axis


@functools.lru_cache(maxsize=None)
def tables(order: int) -> MultiIndexTables:
    """Cached :class:`MultiIndexTables` for ``order``."""
    return MultiIndexTables(order)



def group_terms(group, n_groups: int, coef, first, second):
    """Static term lists per output position: a tuple over outputs of tuples (coef, i, j).

    Input to :func:`sum_of_products`; ``group[t]`` is the output position of term t.
    """
    out = [[] for _ in range(n_groups)]
    for g, c, i, j in zip(np.asarray(group), np.asarray(coef, dtype=float), np.asarray(first),
                          np.asarray(second)):
        if c != 0.0:
            out[int(g)].append((float(c), int(i), int(j)))
    return tuple(tuple(t) for t in out)


def sum_of_products(groups, a, b):
    """out[g] = sum over (c, i, j) in groups[g] of c * a[i] * b[j], for 1-D arrays a and b.

    The sum is unrolled into scalar operations at trace time, so under ``vmap`` XLA fuses it
    into one elementwise loop. Measured on the 2-core CPU (ARCHITECTURE.md): 4-8x faster than
    ``segment_sum`` and 30-100x faster than padded gathers for the M2L of p = 3..8.
    """
    a_s = [a[i] for i in range(a.shape[0])]
    b_s = [b[j] for j in range(b.shape[0])]
    zero = jnp.zeros((), dtype=jnp.result_type(a, b))
    out = []
    for terms in groups:
        acc = None
        for c, i, j in terms:
            t = a_s[i] * b_s[j]
            if c == -1.0:
                t = -t
            elif c != 1.0:
                t = c * t
            acc = t if acc is None else acc + t
        out.append(zero if acc is None else acc)
    return jnp.stack(out)
