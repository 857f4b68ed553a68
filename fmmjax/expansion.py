"""Cartesian multipole algebra in the multi-index notation of the paper's eq. (21)-(28).

Conventions (G = 1, potentials negative, a = -grad Phi):

* separation r = z_A - z_B from the source centre z_B to the receiver centre z_A (both centres of
  mass); receiver offsets x = position - z_A, source offsets y = position - z_B;
* multipole moments about z_B:  M_m = sum_(y in B) m_y y^m / m!          (eq. 28 up to the sign
  (-1)^|m|, which we carry in the M2L instead);
* local (field-tensor) coefficients about z_A:
  L_k = sum_m (-1)^|m| M_m d^(k+m) G(r)   over the (|k|, |m|) pairs that the kernel keeps
  (eq. 21 with eq. 23: d/dy = -d/dr);
* potential Phi(x) = sum_k L_k x^k / k!, acceleration a_i(x) = -sum_n L_(n + e_i) x^n / n! (eq. 26).

Every function takes compact vectors in the flat multi-index layout of :mod:`fmmjax.multiindex`
and static orders; all are pure, jit-able and vmap-able. Shapes: moments (num_components(P),),
locals (num_components(K),), particle positions (n, 3), masses (n,).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .green import monomials
from .multiindex import (group_terms, index_of, multi_indices, num_components, sum_of_products,
                         tables)

__all__ = [
    "centre_of_mass",
    "p2m",
    "m2m",
    "m2l_plan",
    "m2l",
    "m2l_mutual",
    "l2l",
    "l2p",
    "local_potential",
    "harmonic_fold",
    "reduced_positions",
    "reduced_m2l_plan",
]


def centre_of_mass(positions, masses):
    """Centre of mass sum m x / sum m of (n, 3) positions and (n,) masses; shape (3,).

    A set of zero total mass returns the plain mean (it has no moments to expand).
    """
    mtot = jnp.sum(masses)
    weights = jnp.where(mtot > 0, masses / jnp.where(mtot > 0, mtot, 1.0),
                        1.0 / masses.shape[0])
    return weights @ positions


def p2m(positions, masses, centre, order: int):
    """P2M: moments M_m = sum_j m_j (x_j - centre)^m / m! for |m| <= order (eq. 28, 7)."""
    y = positions - centre
    mono = jax.vmap(lambda v: monomials(v, order, scaled=True))(y)
    return masses @ mono


@functools.lru_cache(maxsize=None)
def _m2m_plan(order: int):
    """M'_(k+j) = sum M_k d^j / j!: terms (1, k, j) per output k + j."""
    ia, ib, iab = tables(order).sum_pairs(lambda a, b: True)
    return group_terms(iab, num_components(order), np.ones(len(ia)), ia, ib)


@functools.lru_cache(maxsize=None)
def _l2l_plan(order: int):
    """L'_k = sum L_(k+j) d^j / j!: terms (1, k + j, j) per output k."""
    ia, ib, iab = tables(order).sum_pairs(lambda a, b: True)
    return group_terms(ia, num_components(order), np.ones(len(ia)), iab, ib)


def m2m(moments, shift, order: int):
    """M2M: moments about c re-centred on C, shift = c - C (child centre minus parent centre).

    M'_m = sum_(k <= m) M_k shift^(m-k) / (m-k)!  -- exact for the truncated moment set.
    """
    return sum_of_products(_m2m_plan(order), moments, monomials(shift, order, scaled=True))


def l2l(local, shift, order: int):
    """L2L: local coefficients about z re-centred on z' = z + shift (exact re-expansion).

    L'_k = sum_j L_(k+j) shift^j / j!.
    """
    return sum_of_products(_l2l_plan(order), local, monomials(shift, order, scaled=True))


@functools.lru_cache(maxsize=None)
def m2l_plan(local_order: int, multipole_order: int,
             allowed: frozenset[tuple[int, int]]) -> tuple:
    """Static M2L terms per local position k: (one-sided, mutual-second-side), each a tuple of
    term lists for :func:`fmmjax.multiindex.sum_of_products` over (moments, derivatives).

    One-sided: L_k = sum (-1)^|m| M_m d^(k+m) G. Second side of a mutual pair (section 3):
    L_B,k = (-1)^|k| sum M_A,m d^(k+m) G(r). ``allowed`` holds the kept order pairs (|k|, |m|);
    only |k| <= local_order and |m| <= multipole_order are considered.
    """
    t = tables(local_order + multipole_order)
    ik, im, ikm = t.sum_pairs(
        lambda a, b: a <= local_order and b <= multipole_order and (a, b) in allowed)
    sign_m = np.where(t.degree[im] % 2 == 0, 1.0, -1.0)
    sign_k = np.where(t.degree[ik] % 2 == 0, 1.0, -1.0)
    n = num_components(local_order)
    return group_terms(ik, n, sign_m, im, ikm), group_terms(ik, n, sign_k, im, ikm)


def m2l(derivs, moments, plan, local_order: int):
    """M2L: local coefficients at the receiver from source moments (eq. 27).

    derivs: d^n G(r) at r = z_A - z_B (from :func:`fmmjax.green.green_derivatives`).
    """
    return sum_of_products(plan[0], moments, derivs)


def m2l_mutual(derivs, moments_a, moments_b, plan, local_order: int):
    """Both directions of one cell pair from one set of derivatives at r = z_A - z_B.

    Returns (L_A, L_B): A's coefficients from B's moments and B's from A's. Uses
    d^n G(-r) = (-1)^|n| d^n G(r), so L_B,k = (-1)^|k| sum_m M_A,m d^(k+m) G(r).
    """
    return sum_of_products(plan[0], moments_b, derivs), sum_of_products(plan[1], moments_a, derivs)


@functools.lru_cache(maxsize=None)
def _gradient_plan(order: int):
    """(monomial positions |n| <= order-1, (3, .) positions of n + e_i in the local vector)."""
    t = tables(order)
    sel = np.nonzero(t.degree <= order - 1)[0]
    return sel, t.raise_index[:, sel]


def _dot_unrolled(a, b, positions_a, positions_b):
    """sum_t a[positions_a[t]] * b[positions_b[t]] (``a``, ``b``: sequences of scalars) as
    scalar products and additions unrolled at trace time (no dot): under ``vmap`` XLA fuses
    it into one elementwise loop. A
    ``vmap``-ped ``@`` of these sizes lowers to batched matrix-vector products that cost 3.6x
    (order 5) to 17x (order 3) as much on the 2-core CPU (ARCHITECTURE.md, twenty-second
    session)."""
    acc = None
    for i, j in zip(positions_a, positions_b):
        t = a[int(i)] * b[int(j)]
        acc = t if acc is None else acc + t
    return acc


def l2p(local, x, order: int):
    """L2P at offset x (3,) from the expansion centre: (acceleration (3,), potential scalar).

    Phi(x) = sum_k L_k x^k/k!; a_i(x) = -sum_n L_(n+e_i) x^n/n! = -d Phi / d x_i exactly
    (eq. 26, and eq. 8 for the stepwise kernel). ``local``: (num_components(order),).
    """
    mono = monomials(x, order, scaled=True)
    every = range(mono.shape[0])
    local_s, mono_s = list(local), list(mono)
    phi = _dot_unrolled(local_s, mono_s, every, every)
    if order == 0:
        return jnp.zeros(3, dtype=local.dtype), phi
    sel, raised = _gradient_plan(order)
    acc = jnp.stack([-_dot_unrolled(local_s, mono_s, raised[axis], sel) for axis in range(3)])
    return acc, phi


def local_potential(local, x, order: int):
    """Phi(x) of a local expansion (the potential part of :func:`l2p`)."""
    mono = monomials(x, order, scaled=True)
    every = range(mono.shape[0])
    return _dot_unrolled(list(local), list(mono), every, every)


# --- harmonic (reduced) M2L: the far field is Newtonian, so d^n G is traceless -------------
#
# For r != 0, d^(q + 2e_x) G + d^(q + 2e_y) G + d^(q + 2e_z) G = 0 (Laplace), so a component
# with n_z >= 2 is minus the sum of two with n_z lower by 2. Applied to the source index m of
# sum_(|m| = j) M_m d^(k+m) G, this folds the (j+1)(j+2)/2 moments of order j into 2j + 1
# "reduced" ones (m_z <= 1); applied to the receiver index k, the local coefficients with
# k_z >= 2 follow from those with k_z <= 1 (each (|k|, |m|) block of an M2L is traceless in k
# on its own, so this holds for any kernel's kept set). An order pair (i, j) then costs
# (2i + 1)(2j + 1) products instead of (i+1)(i+2)(j+1)(j+2)/4: at p = 5, 301 instead of 462
# per direction (Dehnen 2014 reduces to the same 2n + 1 components per order).


@functools.lru_cache(maxsize=None)
def harmonic_fold(order: int) -> np.ndarray:
    """(num_components(order), (order+1)^2) matrix F with sum_m M_m T_m = sum_r (M F)_r T_r
    for every tensor set T traceless in its index (reduced positions r: the multi-indices with
    n_z <= 1, in layout order), and T_full = T_reduced F^T. Entries are small integers."""
    reduced = reduced_positions(order)
    column = {int(i): c for c, i in enumerate(reduced)}

    @functools.lru_cache(maxsize=None)
    def coefficients(n):
        if n[2] <= 1:
            out = np.zeros(len(reduced))
            out[column[index_of(n)]] = 1.0
            return out
        return -(coefficients((n[0] + 2, n[1], n[2] - 2))
                 + coefficients((n[0], n[1] + 2, n[2] - 2)))

    return np.stack([coefficients(n) for n in multi_indices(order)])


@functools.lru_cache(maxsize=None)
def reduced_positions(order: int) -> np.ndarray:
    """Flat positions (order+1)^2 of the multi-indices with n_z <= 1 (|n| <= order)."""
    return np.array([i for i, n in enumerate(multi_indices(order)) if n[2] <= 1])


@functools.lru_cache(maxsize=None)
def reduced_m2l_plan(local_order: int, multipole_order: int,
                     allowed: frozenset[tuple[int, int]]) -> tuple:
    """:func:`m2l_plan` in reduced coordinates: terms per reduced local position over
    (reduced moments M F, derivatives), (one-sided, mutual second side). Valid for a Newtonian
    d^n G only (the trace identity). The dipole terms are kept even though the dipole about a
    centre of mass is zero (see :func:`fmmjax.solver._far_locals`)."""
    red_k, red_m = reduced_positions(local_order), reduced_positions(multipole_order)
    idx = multi_indices(local_order + multipole_order)
    out_k, in_m, in_d, sign_m, sign_k = [], [], [], [], []
    for ck, ik in enumerate(red_k):
        k = idx[ik]
        for cm, im in enumerate(red_m):
            m = idx[im]
            if (sum(k), sum(m)) not in allowed:
                continue
            out_k.append(ck)
            in_m.append(cm)
            in_d.append(index_of((k[0] + m[0], k[1] + m[1], k[2] + m[2])))
            sign_m.append(1.0 if sum(m) % 2 == 0 else -1.0)
            sign_k.append(1.0 if sum(k) % 2 == 0 else -1.0)
    n = len(red_k)
    return (group_terms(np.array(out_k), n, np.array(sign_m), np.array(in_m), np.array(in_d)),
            group_terms(np.array(out_k), n, np.array(sign_k), np.array(in_m), np.array(in_d)))
