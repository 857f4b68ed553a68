"""PHANTOM's own far-field formulas, written out literally, as references for the kernels.

These are independent of :mod:`fmmjax.expansion`: explicit tensor formulas in r, n = r/|r| and
the quadrupole, exactly as PHANTOM evaluates them (Price et al. 2018, PASA 35, e031, on self-gravity;
the paper's eq. 6-8). Tests compare them with the generic series of :mod:`fmmjax.kernels`.

The "fnode" of a receiver centre is (a (3,), J (3, 3), H (3, 3, 3), phi): the acceleration, its
Jacobian d a_i / d x_j and Hessian d^2 a_i / d x_j d x_k, and the potential, so that for a
particle at offset delta from the centre a = a0 + J delta + 1/2 H : delta delta (eq. 8).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["traceless_quadrupole", "second_moments", "fnode_v2025", "fnode_v2025_autodiff",
           "m2l_head", "fnode_l2p"]


def second_moments(offsets, masses):
    """Raw second moments sum m d_j d_k (3, 3) about the cell centre (PHANTOM HEAD quads)."""
    return jnp.einsum("p,pj,pk->jk", masses, offsets, offsets)


def traceless_quadrupole(offsets, masses):
    """Q_ij = sum m (3 y_i y_j - y^2 delta_ij) (3, 3), eq. (7) ([v2025] quads)."""
    raw = second_moments(offsets, masses)
    return 3.0 * raw - jnp.trace(raw) * jnp.eye(3, dtype=raw.dtype)


def _eq6_acceleration(r, mass, quad):
    """Eq. (6): a_i = -M n_i / r^2 + r^-4 (n_k Q_ik - 5/2 n_i n_j n_k Q_jk)."""
    d = jnp.sqrt(r @ r)
    n = r / d
    qn = quad @ n
    return -mass * n / d**2 + (qn - 2.5 * n * (n @ qn)) / d**4


def fnode_v2025(r, mass, quad):
    """PHANTOM [v2025] ``compute_fnode``: (a, J, H, phi) at separation r = x_d - X_s from a
    source of mass M and traceless quadrupole Q (eq. 6-7), in the explicit closed forms."""
    d = jnp.sqrt(r @ r)
    n = r / d
    eye = jnp.eye(3, dtype=r.dtype)
    qn = quad @ n
    qnn = n @ qn
    a = -mass * n / d**2 + (qn - 2.5 * n * qnn) / d**4
    # monopole derivatives of M / r: D2_ij = (3 n_i n_j - delta_ij)/r^3,
    # D3_ijk = (-15 n_i n_j n_k + 3 (delta_ij n_k + delta_ik n_j + delta_jk n_i)) / r^4
    d2 = (3.0 * jnp.outer(n, n) - eye) / d**3
    sym_dn = (jnp.einsum("ij,k->ijk", eye, n) + jnp.einsum("ik,j->ijk", eye, n)
              + jnp.einsum("jk,i->ijk", eye, n))
    nnn = jnp.einsum("i,j,k->ijk", n, n, n)
    d3 = (-15.0 * nnn + 3.0 * sym_dn) / d**4
    jac = mass * d2 + (quad - 5.0 * jnp.outer(qn, n) - 5.0 * jnp.outer(n, qn)
                       - 2.5 * qnn * eye + 17.5 * qnn * jnp.outer(n, n)) / d**5
    sym_qn = (jnp.einsum("ij,k->ijk", quad, n) + jnp.einsum("ik,j->ijk", quad, n)
              + jnp.einsum("jk,i->ijk", quad, n))
    sym_nnqn = (jnp.einsum("i,j,k->ijk", n, n, qn) + jnp.einsum("i,k,j->ijk", n, n, qn)
                + jnp.einsum("j,k,i->ijk", n, n, qn))
    sym_dqn = (jnp.einsum("ij,k->ijk", eye, qn) + jnp.einsum("ik,j->ijk", eye, qn)
               + jnp.einsum("jk,i->ijk", eye, qn))
    hess = mass * d3 + (-5.0 * sym_qn + 35.0 * sym_nnqn - 5.0 * sym_dqn
                        - 157.5 * qnn * nnn + 17.5 * qnn * sym_dn) / d**6
    phi = -mass / d - 0.5 * qnn / d**3
    return a, jac, hess, phi


def fnode_v2025_autodiff(r, mass, quad):
    """The same (a, J, H) by differentiating eq. (6) with ``jax.jacfwd`` (no phi)."""
    acc = lambda x: _eq6_acceleration(x, mass, quad)  # noqa: E731
    return acc(r), jax.jacfwd(acc)(r), jax.jacfwd(jax.jacfwd(acc))(r)


def m2l_head(r, mass, raw_second_moments):
    """PHANTOM HEAD ``compute_M2L`` (reference 6.2): Dehnen-style, raw second moments Q.

    C1 = M D1 + 1/2 Q_jk D3_ijk, C2 = M D2, C3 = M D3, phi = -M/r - 1/2 Q_jk D2_jk, where
    D^k = d^k (1/r); returned as (a, J, H, phi) like :func:`fnode_v2025`.
    """
    inv = lambda x: 1.0 / jnp.sqrt(x @ x)  # noqa: E731
    d1 = jax.grad(inv)(r)
    d2 = jax.hessian(inv)(r)
    d3 = jax.jacfwd(jax.hessian(inv))(r)
    q = raw_second_moments
    a = mass * d1 + 0.5 * jnp.einsum("jk,ijk->i", q, d3)
    return a, mass * d2, mass * d3, -mass * inv(r) - 0.5 * jnp.einsum("jk,jk->", q, d2)


def fnode_l2p(fnode, delta):
    """Eq. (8): acceleration a + J delta + 1/2 H : delta delta at offset delta (3,)."""
    a, jac, hess = fnode[:3]
    return a + jac @ delta + 0.5 * jnp.einsum("ijk,j,k->i", hess, delta, delta)
