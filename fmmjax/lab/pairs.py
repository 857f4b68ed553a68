"""The paper's pair results (sections 3-4) as reusable measurements.

* :func:`pair_force_residual` -- section 3, eq. (20): a mutual pair of well-separated cells,
  each side expanded with the same kernel, exerts equal and opposite total forces.
* :func:`fig2_residual` -- section 4, eq. (32): leaf alpha sees the super-cell beta = beta1 u
  beta2 whole, while beta1 and beta2 each see alpha. The net force is the truncation error of
  beta's expansion relative to its children's. :func:`fig2_eq33` is the paper's leading-order
  formula (33) and :func:`fig2_leading_term` an independent leading-order prediction for any
  kernel: the first multipole of beta (built from the children's masses at the children's
  centres) that the kernel leaves out, acting on alpha's monopole,
      F_i ~= M_alpha (-1)^q sum_(|m| = q) M^beta_m d^(m + e_i) G(r),
  with q the lowest non-vanishing source order the kernel drops at the receiver centre
  (q = 3 for the stepwise kernel, q = max(p, 2) for the symmetric kernel of order p; the dipole
  about a centre of mass vanishes).
* :func:`convergence_in_p` -- force and potential error of each kernel (the symmetric one at
  p = 1..8) against direct summation for one well-separated pair (measures of
  :mod:`fmmjax.metrics`).

All take and return plain arrays; the configuration builders are jit-able in l and r.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..direct import direct_field_at
from ..expansion import centre_of_mass, p2m
from ..green import green_derivatives
from ..kernels import Kernel, cell_field, cell_force
from ..metrics import error_summary, potential_rel_l2, relative_force_errors
from ..multiindex import tables

__all__ = [
    "random_cluster_pair",
    "pair_force_residual",
    "fig2_configuration",
    "fig2_residual",
    "fig2_eq33",
    "fig2_leading_term",
    "dropped_source_order",
    "convergence_in_p",
]


def random_cluster_pair(key, n_a: int = 12, n_b: int = 12, separation: float = 5.0,
                        dtype=jnp.float64):
    """Two random clusters of unit-ish size (uniform in a ball of radius 1) whose centres are
    ``separation`` apart in a random direction; masses uniform in [0.5, 1.5).

    Returns (pos_a (n_a, 3), m_a (n_a,), pos_b (n_b, 3), m_b (n_b,)).
    """
    ks = jax.random.split(key, 6)

    def ball(k, n):
        k1, k2 = jax.random.split(k)
        v = jax.random.normal(k1, (n, 3), dtype)
        v = v / jnp.linalg.norm(v, axis=1, keepdims=True)
        return v * jax.random.uniform(k2, (n, 1), dtype) ** (1.0 / 3.0)

    direction = jax.random.normal(ks[0], (3,), dtype)
    direction = direction / jnp.linalg.norm(direction)
    pos_a = ball(ks[1], n_a) + separation * direction
    pos_b = ball(ks[2], n_b)
    m_a = jax.random.uniform(ks[3], (n_a,), dtype, 0.5, 1.5)
    m_b = jax.random.uniform(ks[4], (n_b,), dtype, 0.5, 1.5)
    return pos_a, m_a, pos_b, m_b


def _pad(cell, n):
    """Pad a (positions, masses) cell to n particles with zero-mass copies of its first one."""
    pos, m = cell
    extra = n - pos.shape[0]
    return (jnp.concatenate([pos, jnp.broadcast_to(pos[:1], (extra, 3))]),
            jnp.concatenate([m, jnp.zeros(extra, m.dtype)]))


def batched_cell_forces(kernel: Kernel, pairs):
    """Total forces (len(pairs), 3) for a list of (receiver cell, source cell) pairs.

    Cells are padded with zero-mass particles to a common size and the interactions run under
    one ``vmap``, so the (large, unrolled) kernel is traced and compiled once, not per pair.
    Zero-mass particles change no centre of mass, moment or total force.
    """
    n = max(max(rec[0].shape[0], src[0].shape[0]) for rec, src in pairs)
    rec = [_pad(r, n) for r, _ in pairs]
    src = [_pad(s_, n) for _, s_ in pairs]
    stack = lambda cells, i: jnp.stack([c[i] for c in cells])  # noqa: E731
    return jax.vmap(functools.partial(cell_force, kernel))(stack(rec, 0), stack(rec, 1),
                                                           stack(src, 0), stack(src, 1))


def pair_force_residual(kernel: Kernel, pos_a, m_a, pos_b, m_b):
    """(|F_A + F_B| / max(|F_A|, |F_B|), F_A, F_B) for a mutual pair (eq. 20).

    Each direction is computed on its own (P2M of the source, M2L at its own r, L2P on the
    receiver's particles), so the cancellation is a property of the expansion, not of a shared
    intermediate.
    """
    f_a, f_b = batched_cell_forces(kernel, [((pos_a, m_a), (pos_b, m_b)),
                                            ((pos_b, m_b), (pos_a, m_a))])
    scale = jnp.maximum(jnp.linalg.norm(f_a), jnp.linalg.norm(f_b))
    return jnp.linalg.norm(f_a + f_b) / scale, f_a, f_b


def fig2_configuration(l, r, angle=0.6, mass_ratio=0.5, m_alpha=1.0, m_beta=1.0,
                       child_size=0.0, alpha_size=0.0, n_alpha: int = 10, n_child: int = 10,
                       seed: int = 0, dtype=jnp.float64):
    """The Fig. 2 configuration with beta's centre of mass at the origin.

    beta1 (mass M_b1 = mass_ratio M_b2) sits at x = l (cos angle, sin angle, 0), beta2 at
    -x M_b1 / M_b2, alpha at (r, 0, 0): axis 1 joins the centres of alpha and beta, axis 2 lies
    in the plane of the three centres (the paper's frame). Each cell is a cluster of particles
    scattered with radius ``alpha_size`` / ``child_size`` about its centre and re-centred so its
    centre of mass is exact; size 0 makes coincident particles (a point mass).

    Returns ((pos_alpha, m_alpha), (pos_b1, m_b1), (pos_b2, m_b2)).
    """
    rng = np.random.default_rng(seed)

    def cluster(n, total, size, centre):
        off = rng.normal(size=(n, 3))
        off /= np.maximum(np.linalg.norm(off, axis=1, keepdims=True), 1e-300)
        off *= rng.uniform(size=(n, 1)) ** (1 / 3)
        w = rng.uniform(0.5, 1.5, n)
        w = w / w.sum()
        off = off - w @ off
        return (jnp.asarray(off, dtype) * size + centre, jnp.asarray(w * total, dtype))

    m_b2 = m_beta / (1.0 + mass_ratio)
    m_b1 = m_beta - m_b2
    x = l * jnp.array([np.cos(angle), np.sin(angle), 0.0], dtype)
    alpha = cluster(n_alpha, m_alpha, alpha_size, jnp.array([1.0, 0.0, 0.0], dtype) * r)
    beta1 = cluster(n_child, m_b1, child_size, x)
    beta2 = cluster(n_child, m_b2, child_size, -x * (m_b1 / m_b2))
    return alpha, beta1, beta2


def fig2_residual(kernel: Kernel, config):
    """Net force (3,) of eq. (32): F_(beta->alpha) + F_(alpha->beta1) + F_(alpha->beta2)."""
    alpha, beta1, beta2 = config
    beta = (jnp.concatenate([beta1[0], beta2[0]]), jnp.concatenate([beta1[1], beta2[1]]))
    forces = batched_cell_forces(kernel, [(alpha, beta), (beta1, alpha), (beta2, alpha)])
    return jnp.sum(forces, axis=0)


def fig2_eq33(config):
    """The paper's eq. (33) for the configuration: (F_1, F_2, 0) from the cells' masses and
    centres (x = beta1's centre relative to beta's, r along axis 1)."""
    (pa, ma), (p1, m1), (p2, m2) = config
    m_alpha, mb1, mb2 = jnp.sum(ma), jnp.sum(m1), jnp.sum(m2)
    m_beta = mb1 + mb2
    z1 = centre_of_mass(p1, m1)
    z2 = centre_of_mass(p2, m2)
    zb = (mb1 * z1 + mb2 * z2) / m_beta
    x = z1 - zb
    r = jnp.linalg.norm(centre_of_mass(pa, ma) - zb)
    mu = mb1 / mb2
    pref = m_alpha * m_beta * mu * (1.0 - mu) / r**5
    f1 = 2.0 * pref * (2 * x[0] ** 2 - 3 * x[1] ** 2) * x[0]
    f2 = 1.5 * pref * (x[1] ** 2 - 4 * x[0] ** 2) * x[1]
    return jnp.stack([f1, f2, jnp.zeros_like(f1)])


def dropped_source_order(kernel: Kernel) -> int:
    """Lowest non-vanishing source order q absent from the receiver-centre force (|n| = 0)."""
    kept = {b for a, b in kernel.allowed if a == 1}
    q = 0
    while q in kept or q == 1:  # the dipole about a centre of mass is zero
        q += 1
    return q


def fig2_leading_term(kernel: Kernel, config):
    """Independent leading-order prediction (3,) of :func:`fig2_residual` (module docstring).

    beta's moments of order q are those of two point masses at the children's centres of mass,
    contracted once with d^(q+1) G: no kernel, truncation set or L2P is involved.
    """
    q = dropped_source_order(kernel)
    (pa, ma), (p1, m1), (p2, m2) = config
    z1, z2 = centre_of_mass(p1, m1), centre_of_mass(p2, m2)
    masses = jnp.stack([jnp.sum(m1), jnp.sum(m2)])
    centres = jnp.stack([z1, z2])
    zb = centre_of_mass(centres, masses)
    moments = p2m(centres, masses, zb, q)
    derivs = green_derivatives(centre_of_mass(pa, ma) - zb, q + 1)
    t = tables(q + 1)
    sel = np.nonzero(t.degree[: len(moments)] == q)[0]
    return jnp.sum(ma) * (-1.0) ** q * (derivs[t.raise_index[:, sel]] @ moments[sel])


def convergence_in_p(kernels, pos_a, m_a, pos_b, m_b, reference=None):
    """Force and potential error of each kernel at A's particles (pos_a (n_a, 3)) due to the
    cell B (pos_b (n_b, 3), m_b (n_b,)), against direct summation (G = 1, no softening).

    ``reference`` = (pos_a, pos_b, m_b) in higher precision for the exact sum (default: the
    inputs themselves). Returns a list of dicts, one per kernel: ``kernel`` (name), ``order``
    (the symmetric kernel's p, else None), ``median``, ``p99``, ``max`` of the per-particle
    relative force error e_i = |a_i - a_i^exact| / |a_i^exact|
    (:func:`fmmjax.metrics.relative_force_errors`, :func:`fmmjax.metrics.error_summary`) and
    ``phi_rel_l2`` = ||Phi - Phi^exact||_2 / ||Phi^exact||_2
    (:func:`fmmjax.metrics.potential_rel_l2`), all computed in float64 (numpy).
    """
    ref_a, ref_b, ref_mb = reference or (pos_a, pos_b, m_b)
    exact_acc, exact_phi = jax.jit(direct_field_at, static_argnums=(1, 4))(ref_a, None, ref_b,
                                                                          ref_mb, None)
    rows = []
    for k in kernels:
        acc, phi = jitted_cell_field(k)(pos_a, m_a, pos_b, m_b)
        s = error_summary(relative_force_errors(acc, exact_acc))
        rows.append(dict(kernel=k.name, order=k.local_order if k.name == "symmetric" else None,
                         median=s["median"], p99=s["p99"], max=s["max"],
                         phi_rel_l2=potential_rel_l2(phi, exact_phi)))
    return rows


# --- compiled once per kernel and shared by the report, the tests and notebooks ------------

@functools.lru_cache(maxsize=None)
def jitted_fig2_residual(kernel: Kernel):
    """``jax.jit`` of :func:`fig2_residual` for one kernel (cached)."""
    return jax.jit(functools.partial(fig2_residual, kernel))


@functools.lru_cache(maxsize=None)
def jitted_fig2_leading_term(kernel: Kernel):
    """``jax.jit`` of :func:`fig2_leading_term` for one kernel (cached)."""
    return jax.jit(functools.partial(fig2_leading_term, kernel))


@functools.lru_cache(maxsize=None)
def jitted_pair_force_residual(kernel: Kernel):
    """``jax.jit`` of :func:`pair_force_residual` for one kernel (cached)."""
    return jax.jit(functools.partial(pair_force_residual, kernel))


@functools.lru_cache(maxsize=None)
def jitted_cell_field(kernel: Kernel):
    """``jax.jit`` of (pos_a, m_a, pos_b, m_b) -> cell_field(kernel, (pos_a, m_a), pos_b, m_b)."""
    return jax.jit(lambda pa, ma, pb, mb: cell_field(kernel, (pa, ma), pb, mb))
