"""``fmmjax.gravity``: self-gravity by the mutual FMM walk on the balanced kd-tree.

Pipeline (each stage a separate module): build the tree with the kernel's moments
(:mod:`fmmjax.tree`) -> mutual interaction lists (:mod:`fmmjax.walks`) -> one mutual M2L per far
pair (:mod:`fmmjax.kernels`) -> evaluation of every ancestor's local expansion at each particle
-> near leaf pairs summed once with the softened pair interaction (:mod:`fmmjax.direct`).

Local expansions are evaluated from every ancestor level directly (L2P at each particle from
the node of each level that contains it). This is exactly equivalent to passing them down by L2L
(an exact re-expansion) and needs one traced L2P instead of one L2L per level; the summed force
on any cell is still the cell-level mutual force, so Newton's third law holds to round-off.

Still to come (issue 3): PHANTOM's leaf <- node walk, blocked near field for N = 1e6, the
benchmark.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .direct import direct_gravity, pair_interaction
from .kernels import Kernel, get_kernel
from .tree import DEFAULT_LEAF_SIZE, build_tree, tree_layout
from .walks import WalkCapacity, mutual_walk

__all__ = ["gravity", "direct_gravity", "mutual_gravity"]

MAX_RETRIES = 6


def _check_inputs(positions, masses, h, theta):
    if positions.ndim != 2 or positions.shape[-1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {positions.shape}")
    if masses.shape != positions.shape[:1]:
        raise ValueError(f"masses must have shape ({positions.shape[0]},) to match positions, "
                         f"got {masses.shape}")
    if not jnp.issubdtype(positions.dtype, jnp.floating):
        raise TypeError(f"positions must be a floating-point array, got {positions.dtype}")
    if not jnp.issubdtype(masses.dtype, jnp.floating):
        raise TypeError(f"masses must be a floating-point array, got {masses.dtype}")
    if h is not None and jnp.shape(h) not in ((), masses.shape):
        raise ValueError(f"h must be a scalar or have shape {masses.shape}, got {jnp.shape(h)}")
    if not isinstance(positions, jax.core.Tracer):
        if not bool(jnp.all(jnp.isfinite(positions))):
            raise ValueError("positions contain NaN or inf")
        if not bool(jnp.all(jnp.isfinite(masses))) or bool(jnp.any(masses < 0)):
            raise ValueError("masses must be finite and >= 0")
        if h is not None and (not bool(jnp.all(jnp.isfinite(h))) or bool(jnp.any(jnp.asarray(h) <= 0))):
            raise ValueError("h must be finite and > 0")
    if not isinstance(theta, jax.core.Tracer) and not (0.0 <= float(theta) <= 1.0):
        raise ValueError(f"theta must lie in [0, 1], got {theta}")


def _near_field(x_slots, m_slots, h_slots, valid, near, near_valid, leaf_slots):
    """Accelerations and potentials per slot from the near leaf pairs, each pair once (+-)."""
    a, b = near[:, 0], near[:, 1]
    s = leaf_slots
    idx_a = a[:, None] * s + jnp.arange(s)[None, :]
    idx_b = b[:, None] * s + jnp.arange(s)[None, :]
    xa, xb = x_slots[idx_a], x_slots[idx_b]
    wa = jnp.where(valid[idx_a] & near_valid[:, None], m_slots[idx_a], 0.0)
    wb = jnp.where(valid[idx_b] & near_valid[:, None], m_slots[idx_b], 0.0)
    dx = xa[:, :, None, :] - xb[:, None, :, :]
    if h_slots is None:
        g, phi = pair_interaction(dx)
    else:
        g, phi = pair_interaction(dx, h_slots[idx_a][:, :, None], h_slots[idx_b][:, None, :])
    same = (a == b)[:, None, None]
    diag = jnp.eye(s, dtype=bool)[None]
    keep = ~(same & diag)
    g = jnp.where(keep, g, 0.0)
    phi = jnp.where(keep, phi, 0.0)
    acc_a = -jnp.einsum("pj,pij,pijk->pik", wb, g, dx)
    phi_a = jnp.einsum("pj,pij->pi", wb, phi)
    other = ~same[:, :, 0]  # a self pair already holds both directions
    acc_b = jnp.einsum("pi,pij,pijk->pjk", jnp.where(other, wa, 0.0), g, dx)
    phi_b = jnp.einsum("pi,pij->pj", jnp.where(other, wa, 0.0), phi)
    n = x_slots.shape[0]
    acc = jnp.zeros((n, 3), x_slots.dtype).at[idx_a].add(acc_a).at[idx_b].add(acc_b)
    pot = jnp.zeros((n,), x_slots.dtype).at[idx_a].add(phi_a).at[idx_b].add(phi_b)
    return acc, pot


@functools.partial(jax.jit, static_argnames=("kernel", "leaf_size", "capacity"))
def mutual_gravity(positions, masses, h, theta, *, kernel: Kernel, leaf_size: int,
                   capacity: WalkCapacity):
    """One evaluation with fixed list capacities: (acc (N, 3), phi (N,), needed, overflow)."""
    n = positions.shape[0]
    layout = tree_layout(n, leaf_size)
    tree = build_tree(positions, masses, h, leaf_size=leaf_size,
                      multipole_order=kernel.multipole_order)
    lists = mutual_walk(tree, layout, theta, capacity)
    dtype = positions.dtype
    # far field: one mutual M2L per far pair, all levels in one vmap
    offsets = [(1 << level) - 1 for level in range(layout.depth + 1)]
    com_all = jnp.concatenate(tree.com)
    mom_all = jnp.concatenate(tree.moments)
    ga = jnp.concatenate([f[:, 0] + o for f, o in zip(lists.far, offsets)])
    gb = jnp.concatenate([f[:, 1] + o for f, o in zip(lists.far, offsets)])
    fv = jnp.concatenate(lists.far_valid)
    # unused list slots get a harmless unit separation (their results are masked out)
    sep = jnp.where(fv[:, None], com_all[ga] - com_all[gb], jnp.array([1.0, 0.0, 0.0], dtype))
    derivs = jax.vmap(kernel.derivatives)(sep)
    la, lb = jax.vmap(kernel.m2l_mutual)(derivs, mom_all[ga], mom_all[gb])
    w = fv[:, None].astype(dtype)
    n_nodes = com_all.shape[0]
    local = jnp.zeros((n_nodes, kernel.num_locals()), dtype).at[ga].add(la * w).at[gb].add(lb * w)
    # evaluate every ancestor's expansion at each slot
    pad = layout.n_pad - n
    pos_pad = jnp.concatenate([positions, jnp.zeros((pad, 3), dtype)])
    m_pad = jnp.concatenate([masses, jnp.zeros((pad,), masses.dtype)])
    x_slots, m_slots = pos_pad[tree.perm], m_pad[tree.perm]
    leaf_of_slot = jnp.arange(layout.n_pad) // layout.leaf_slots
    node = jnp.stack([offsets[lv] + (leaf_of_slot >> (layout.depth - lv))
                      for lv in range(layout.depth + 1)])  # (levels, n_pad)
    offs = x_slots[None, :, :] - com_all[node]
    acc_far, phi_far = jax.vmap(jax.vmap(kernel.l2p))(local[node], offs)
    acc_slots = jnp.sum(acc_far, axis=0)
    phi_slots = jnp.sum(phi_far, axis=0)
    h_slots = None
    if h is not None:
        h_pad = jnp.concatenate([jnp.broadcast_to(h, (n,)).astype(dtype), jnp.ones((pad,), dtype)])
        h_slots = h_pad[tree.perm]
    acc_near, phi_near = _near_field(x_slots, m_slots, h_slots, tree.valid, lists.near,
                                     lists.near_valid, layout.leaf_slots)
    acc_slots = acc_slots + acc_near
    phi_slots = phi_slots + phi_near
    acc = jnp.zeros((layout.n_pad, 3), dtype).at[tree.perm].set(acc_slots)[:n]
    phi = jnp.zeros((layout.n_pad,), dtype).at[tree.perm].set(phi_slots)[:n]
    return acc, phi, lists.needed, lists.overflow


def gravity(positions, masses, h=None, *, theta=0.5, walk: str = "mutual",
            kernel: str = "symmetric", order: int = 3, leaf_size: int = DEFAULT_LEAF_SIZE,
            capacity: WalkCapacity | None = None):
    """Self-gravitational accelerations (N, 3) and potentials (N,) of N particles; G = 1.

    positions (N, 3), masses (N,) >= 0, h None (Newtonian) or (N,)/scalar M4 softening lengths
    (support 2h); theta in [0, 1] (0: direct summation); ``kernel`` "symmetric" (total order
    ``order``, eq. 26-28) or "stepwise" (eq. 6-8). Interaction lists that overflow are rebuilt
    with twice the room (recompiling), up to MAX_RETRIES times; called under an outer ``jit``
    the retry is impossible and an overflow raises at run time instead.
    Only ``walk="mutual"`` exists so far.
    """
    if walk != "mutual":
        raise NotImplementedError(f"walk={walk!r}: only 'mutual' is implemented so far")
    positions = jnp.asarray(positions)
    masses = jnp.asarray(masses)
    _check_inputs(positions, masses, h, theta)
    k = get_kernel(kernel, order)
    if h is not None:
        h = jnp.broadcast_to(jnp.asarray(h, positions.dtype), masses.shape)
    capacity = capacity or WalkCapacity()
    for _ in range(MAX_RETRIES + 1):
        acc, phi, needed, overflow = mutual_gravity(positions, masses, h, theta, kernel=k,
                                                    leaf_size=leaf_size, capacity=capacity)
        if isinstance(overflow, jax.core.Tracer):
            def _raise(flag, need):
                if flag:
                    raise RuntimeError(f"fmmjax.gravity: interaction list overflow (needed "
                                       f"{float(need):.2f}x the capacity {capacity}); call "
                                       "with a larger capacity=WalkCapacity(...)")
            jax.debug.callback(_raise, overflow, needed)
            return acc, phi
        if not bool(overflow):
            return acc, phi
        factor = max(2, int(jnp.ceil(needed)))
        capacity = capacity.grown(factor)
    raise RuntimeError(f"fmmjax.gravity: interaction lists still overflow at {capacity}")
