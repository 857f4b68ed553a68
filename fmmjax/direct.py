"""Direct summation with PHANTOM's M4 cubic-spline softening: the near field and the reference.

Pair interaction of receiver i with source j (the paper's eq. 18; Price & Monaghan 2007, MNRAS
374, 1347),
r_ij = x_i - x_j, q = r / h:

    a_i += -m_j G_ij r_ij / r,   G_ij = 1/2 [F(q_i)/h_i^2 + F(q_j)/h_j^2],
    Phi_i += m_j phi_ij,         phi_ij = 1/2 [phi~(q_i)/h_i + phi~(q_j)/h_j],

with F, phi~ the M4 force and potential kernels (:mod:`fmmjax.green`); both reduce to the
Newtonian 1/r^2 and -1/r beyond 2 max(h_i, h_j), and with no h the interaction is Newtonian
throughout. G_ij = G_ji, so pair forces are antisymmetric. The self pair contributes nothing
(PHANTOM's constant self-potential m_i phi~(0)/h_i is not included). No grad-h term: that
belongs to the SPH momentum equation.

:func:`direct_gravity` sums all pairs in blocks of targets (``jax.lax.map``), so memory is
O(N * block), never O(N^2).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .green import spline_force_kernel, spline_potential_kernel, squared_norm
from .validation import check_particles

__all__ = ["direct_field_at", "direct_gravity", "pair_interaction", "pair_interaction_r2"]


def pair_interaction(dx, h_i=None, h_j=None):
    """(G, phi) for separations dx (..., 3) = x_i - x_j: the acceleration of i is -m_j G dx
    (G = |a| / (m_j r)) and the potential m_j phi. Zero separation gives (0, 0) when unsoftened
    and (0, the softened value) otherwise; callers mask self pairs."""
    return pair_interaction_r2(squared_norm(dx), h_i, h_j)


def pair_interaction_r2(r2, h_i=None, h_j=None):
    """:func:`pair_interaction` from the squared separations r2 (...).

    1/r is sqrt(r^2) / r^2 (within an ulp of the correctly rounded value): XLA's CPU float64
    ``rsqrt`` costs 4.6 ns per element against 1.5 ns for a square root and a division, and
    the near field's tiles run 25% faster (ARCHITECTURE.md). Written so that XLA's simplifier
    cannot fold the products of 1/r into pow(r^2, -1.5) (12 ns per element)."""
    nonzero = r2 > 0
    r2_safe = jnp.where(nonzero, r2, 1.0)  # no inf * 0 in the gradient at r = 0
    inv_r = jnp.where(nonzero, jnp.sqrt(r2_safe) / r2_safe, 0.0)
    if h_i is None:
        return inv_r * inv_r * inv_r, -inv_r
    r_true = r2 * inv_r

    def side(h):
        # beyond the support (q >= 2) the kernel is exactly Newtonian: use 1/r^2 and -1/r
        # directly, since F(q)/h^2 = (1/q^2)/h^2 is 0/0 once h^2 underflows (measured: NaN
        # accelerations for h <= 1e-155 in float64)
        q = r_true / h
        newton = q >= 2.0
        # r = 0 (self pairs, masked by a zero weight, and coincident particles): no force,
        # also when h^2 underflows (a masked 0/0 would still poison the sums)
        f = jnp.where(newton, inv_r * inv_r,
                      jnp.where(nonzero, spline_force_kernel(q) / h**2, 0.0))
        p = jnp.where(newton, -inv_r, spline_potential_kernel(q) / h)
        return f, p

    f_i, p_i = side(h_i)
    f_j, p_j = side(h_j)
    return 0.5 * (f_i + f_j) * inv_r, 0.5 * (p_i + p_j)


def direct_field_at(targets, target_h, positions, masses, h, self_index=None):
    """Accelerations (B, 3) and potentials (B,) at ``targets`` (B, 3) from all sources.

    ``self_index`` (B,) marks which source is the target itself (excluded); None: no exclusion.
    """
    dx = targets[:, None, :] - positions[None, :, :]
    if h is None:
        g, phi = pair_interaction(dx)
    else:
        g, phi = pair_interaction(dx, target_h[:, None], h[None, :])
    w = jnp.broadcast_to(masses[None, :], g.shape)
    if self_index is not None:
        w = jnp.where(jnp.arange(positions.shape[0])[None, :] == self_index[:, None], 0.0, w)
    acc = -jnp.einsum("bj,bjk->bk", w * g, dx)
    return acc, jnp.sum(w * phi, axis=1)


@functools.partial(jax.jit, static_argnames=("block",))
def _direct(positions, masses, h, block):
    n = positions.shape[0]
    n_blocks = -(-n // block)
    pad = n_blocks * block - n
    idx = jnp.arange(n_blocks * block)
    tgt = jnp.concatenate([positions, jnp.zeros((pad, 3), positions.dtype)])
    tgt_h = None if h is None else jnp.concatenate([h, jnp.ones((pad,), h.dtype)])

    def one(args):
        if h is None:
            t, i = args
            th = None
        else:
            t, th, i = args
        return direct_field_at(t, th, positions, masses, h, self_index=i)

    blocks = (tgt.reshape(n_blocks, block, 3),) + (
        () if h is None else (tgt_h.reshape(n_blocks, block),)) + (idx.reshape(n_blocks, block),)
    acc, phi = jax.lax.map(one, blocks)
    return acc.reshape(-1, 3)[:n], phi.reshape(-1)[:n]


def direct_gravity(positions, masses, h=None, *, block: int = 256):
    """Exact O(N^2) self-gravity with the same softening as the FMM near field; G = 1.

    positions (N, 3), masses (N,), h None or (N,) (or a scalar) softening lengths.
    Returns accelerations (N, 3) and potentials (N,) (negative; self pair excluded), in the
    dtype of ``positions`` (masses and h are cast to it).
    Memory O(N * block). jit-able and differentiable in positions and masses.
    """
    check_particles(positions, masses, h)  # before jnp.asarray, which compiles a conversion
    positions = jnp.asarray(positions)
    masses = jnp.asarray(masses, positions.dtype)  # dtype follows the positions, as gravity
    if h is not None:
        h = jnp.broadcast_to(jnp.asarray(h, positions.dtype), masses.shape)
    return _direct(positions, masses, h, block=min(block, positions.shape[0]))
