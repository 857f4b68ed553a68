"""The tree solver behind :func:`fmmjax.gravity`: tree-code self-gravity on the balanced kd-tree, either walk, any kernel.

Pipeline (each stage a separate module): build the tree with the kernel's moments
(:mod:`fmmjax.tree`) -> interaction lists (:mod:`fmmjax.walks`: ``mutual_walk`` or
``phantom_walk``) -> far pairs by M2L (:mod:`fmmjax.kernels`) -> L2P -> near leaf pairs summed
directly with the softened pair interaction (:mod:`fmmjax.direct`).

Mutual walk: one mutual M2L per far pair feeds both nodes; the local expansions are evaluated
from every ancestor level directly (L2P at each particle from the node of each level containing
it). That is exactly equivalent to passing them down by L2L (an exact re-expansion), needs one
traced L2P instead of one unrolled L2L per level, and keeps the summed force on any cell the
cell-level mutual force, so Newton's third law holds to round-off. Near pairs are applied +-F.

Phantom walk: one-sided M2L into each leaf's expansion about its own centre of mass (no L2L),
one L2P per particle, one-sided near field: PHANTOM's scheme, whose momentum residual is the
subject of the paper.

Memory: far pairs, near pairs and the L2P of each level are processed in ``lax.scan`` chunks,
so the working set is O(N) plus O(chunk) -- no (pairs, S, S, 3) array is ever formed.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .capacity import CapacityCache
from .direct import pair_interaction_r2
from .kernels import Kernel, get_kernel
from .tree import (DEFAULT_LEAF_SIZE, Tree, TreeLayout, build_tree, from_slots, to_slots,
                   tree_layout)
from .validation import check_options, check_particles
from .walks import InteractionLists, WalkCapacity, mutual_walk, phantom_walk

__all__ = ["gravity", "checked_gravity", "tree_gravity", "GravityResult", "DEFAULT_CAPACITY",
           "LEARNED_CAPACITIES", "Slots", "slot_arrays", "interaction_lists", "far_field_locals",
           "evaluate_locals", "near_field", "near_chunk"]

# starting capacities; sized from N = 1e4 cube/Plummer/polytrope needs at theta = 0.5
DEFAULT_CAPACITY = {"mutual": WalkCapacity(64, 96, 128), "phantom": WalkCapacity(96, 96, 160)}
# capacities grown after an overflow, remembered per (walk, N, leaf size, kernel, mac) so that
# repeated calls (a time loop, a theta scan) do not overflow and recompute every time
LEARNED_CAPACITIES = CapacityCache("gravity list capacities per (walk, N, leaf_size, kernel, mac)")

MAX_RETRIES = 6


def _chunked(arrays, chunk: int):
    """Pad the leading axis of every array (all of length C) to a multiple of ``chunk`` with
    zeros (so padded validity masks are False) and reshape to (n_chunks, chunk, ...)."""
    c = arrays[0].shape[0]
    chunk = max(1, min(chunk, c))
    n_chunks = -(-c // chunk)
    pad = n_chunks * chunk - c
    out = []
    for a in arrays:
        a = jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)])
        out.append(a.reshape((n_chunks, chunk) + a.shape[1:]))
    return tuple(out)


def _far_locals(kernel: Kernel, com, moments, receiver, source, valid, mutual: bool, chunk: int):
    """Local coefficients (n_nodes, num_locals) of every node from the far pairs.

    receiver, source, valid: (C,) global node indices (level offsets added) and validity. With
    ``mutual`` each pair is one mutual M2L (both nodes receive, eq. 20); otherwise the receiver
    only gets the one-sided M2L about its own centre. The pairs are processed ``chunk`` at a time
    in a ``lax.scan`` so memory is O(chunk * num_derivatives), not O(C * num_derivatives)."""
    dtype = com.dtype
    unit = jnp.array([1.0, 0.0, 0.0], dtype)

    def pairs(local, xs):
        a, b, v = xs
        # unused list slots get a harmless unit separation (their results are masked out)
        sep = jnp.where(v[:, None], com[a] - com[b], unit)
        derivs = jax.vmap(kernel.derivatives)(sep)
        w = v[:, None].astype(dtype)
        if mutual:
            la, lb = jax.vmap(kernel.m2l_mutual)(derivs, moments[a], moments[b])
            return local.at[a].add(la * w).at[b].add(lb * w), None
        la = jax.vmap(kernel.m2l)(derivs, moments[b])
        return local.at[a].add(la * w), None

    def body(local, xs):  # lists are compacted: chunks past the requested count are skipped
        return jax.lax.cond(jnp.any(xs[2]), pairs, lambda c, _: (c, None), local, xs)

    init = jnp.zeros((com.shape[0], kernel.num_locals()), dtype)
    local, _ = jax.lax.scan(body, init, _chunked((receiver, source, valid), chunk))
    return local


def _near_field(x_slots, m_slots, h_slots, valid, near, near_valid, leaf_slots, mutual: bool,
                chunk: int):
    """Accelerations (n_pad, 3) and potentials (n_pad,) per slot from the near leaf pairs.

    Each pair (a, b) sums the S x S particle interactions of leaves a and b once with the
    symmetrised softened kernel (eq. 18). ``mutual``: applied as +-F to both leaves (a self pair
    a == b already holds both directions); otherwise to leaf a only. A ``lax.scan`` over chunks
    of pairs keeps memory at O(chunk S^2), never O(pairs S^2)."""
    s = leaf_slots
    n = x_slots.shape[0]
    dtype = x_slots.dtype
    diag = jnp.eye(s, dtype=bool)[None]

    def pairs(carry, xs):
        acc, pot = carry
        pair, pv = xs
        a, b = pair[:, 0], pair[:, 1]
        idx_a = a[:, None] * s + jnp.arange(s)[None, :]
        idx_b = b[:, None] * s + jnp.arange(s)[None, :]
        xa, xb = x_slots[idx_a], x_slots[idx_b]
        wa = jnp.where(valid[idx_a] & pv[:, None], m_slots[idx_a], 0.0)
        wb = jnp.where(valid[idx_b] & pv[:, None], m_slots[idx_b], 0.0)
        # component-wise (P, S, S) arrays: 1.7x faster on CPU than one (P, S, S, 3) array
        # with einsum contractions (ARCHITECTURE.md)
        dxs = [xa[:, :, None, k] - xb[:, None, :, k] for k in range(3)]
        r2 = dxs[0] * dxs[0] + dxs[1] * dxs[1] + dxs[2] * dxs[2]
        if h_slots is None:
            g, phi = pair_interaction_r2(r2)
        else:
            g, phi = pair_interaction_r2(r2, h_slots[idx_a][:, :, None],
                                         h_slots[idx_b][:, None, :])
        same = (a == b)[:, None, None]
        keep = ~(same & diag)
        g = jnp.where(keep, g, 0.0)
        phi = jnp.where(keep, phi, 0.0)
        gb = wb[:, None, :] * g
        acc = acc.at[idx_a].add(jnp.stack([-jnp.sum(gb * d, axis=2) for d in dxs], axis=-1))
        pot = pot.at[idx_a].add(jnp.sum(wb[:, None, :] * phi, axis=2))
        if mutual:
            wa_other = jnp.where(same[:, :, 0], 0.0, wa)  # a self pair holds both directions
            ga = wa_other[:, :, None] * g
            acc = acc.at[idx_b].add(jnp.stack([jnp.sum(ga * d, axis=1) for d in dxs], axis=-1))
            pot = pot.at[idx_b].add(jnp.sum(wa_other[:, :, None] * phi, axis=1))
        return (acc, pot), None

    def body(carry, xs):  # lists are compacted: chunks past the requested count are skipped
        return jax.lax.cond(jnp.any(xs[1]), pairs, lambda c, _: (c, None), carry, xs)

    init = (jnp.zeros((n, 3), dtype), jnp.zeros((n,), dtype))
    (acc, pot), _ = jax.lax.scan(body, init, _chunked((near, near_valid), chunk))
    return acc, pot


FAR_CHUNK = 8192   # far pairs per scan step
NEAR_CHUNK = 1024  # near leaf pairs per scan step (x S^2 particle pairs)
NEAR_CHUNK_INTERACTIONS = 1024 * 16 * 16  # particle pairs per near scan step, at most


def near_chunk(leaf_slots: int) -> int:
    """Near leaf pairs per scan step: NEAR_CHUNK, fewer for large leaves so that one step
    holds at most NEAR_CHUNK_INTERACTIONS particle pairs (a leaf of 1000 slots would otherwise
    make (1024, 1000, 1000) arrays, 8 GB each). Unchanged for leaves of <= 16 slots."""
    return max(1, min(NEAR_CHUNK, NEAR_CHUNK_INTERACTIONS // (leaf_slots * leaf_slots)))


class Slots(NamedTuple):
    """Particles in tree-slot order (n_pad,): positions (n_pad, 3), masses, softening lengths
    (None when Newtonian; padding slots get h = 1 and mass 0) and the leaf of each slot."""

    x: jax.Array
    m: jax.Array
    h: jax.Array | None
    valid: jax.Array
    leaf: jax.Array


def slot_arrays(positions, masses, h, tree: Tree, layout: TreeLayout) -> Slots:
    """Gather the particles into the tree's slot order (padding slots inert)."""
    h_slots = None
    if h is not None:
        h_slots = to_slots(jnp.broadcast_to(h, masses.shape).astype(positions.dtype), tree, 1.0)
    return Slots(to_slots(positions, tree), to_slots(masses, tree), h_slots, tree.valid,
                 jnp.arange(layout.n_pad) // layout.leaf_slots)


def _level_offsets(layout: TreeLayout):
    return [(1 << level) - 1 for level in range(layout.depth + 1)]


def interaction_lists(tree: Tree, layout: TreeLayout, theta, walk: str, capacity: WalkCapacity,
                      mac: str = "source") -> InteractionLists:
    """The walk stage: :func:`fmmjax.walks.mutual_walk` or :func:`fmmjax.walks.phantom_walk`."""
    if walk == "mutual":
        return mutual_walk(tree, layout, theta, capacity)
    return phantom_walk(tree, layout, theta, capacity, mac=mac)


def far_field_locals(tree: Tree, layout: TreeLayout, lists: InteractionLists, kernel: Kernel,
                     walk: str):
    """The M2L stage: local coefficients (n_nodes, num_locals) of every node (all levels
    concatenated, level l at offset 2^l - 1); for the phantom walk only the leaves receive."""
    offsets = _level_offsets(layout)
    mutual = walk == "mutual"
    recv_offsets = offsets if mutual else [offsets[layout.depth]] * (layout.depth + 1)
    receiver = jnp.concatenate([f[:, 0] + o for f, o in zip(lists.far, recv_offsets)])
    source = jnp.concatenate([f[:, 1] + o for f, o in zip(lists.far, offsets)])
    valid = jnp.concatenate(lists.far_valid)
    return _far_locals(kernel, jnp.concatenate(tree.com), jnp.concatenate(tree.moments),
                       receiver, source, valid, mutual, FAR_CHUNK)


def evaluate_locals(local, tree: Tree, layout: TreeLayout, slots: Slots, kernel: Kernel,
                    walk: str):
    """The L2P stage: far-field accelerations (n_pad, 3) and potentials (n_pad,) per slot.

    Mutual walk: the expansion of every ancestor of the slot's leaf (equivalent to an L2L pass),
    one level per scan step so memory stays O(n_pad num_locals). Phantom walk: the leaf's own."""
    offsets = _level_offsets(layout)
    depth = layout.depth
    com_all = jnp.concatenate(tree.com)

    def l2p_from(node):
        return jax.vmap(kernel.l2p)(local[node], slots.x - com_all[node])

    if walk != "mutual":
        return l2p_from(offsets[depth] + slots.leaf)
    nodes = jnp.stack([offsets[lv] + (slots.leaf >> (depth - lv)) for lv in range(depth + 1)])

    def level_step(carry, node):
        acc_l, phi_l = l2p_from(node)
        return (carry[0] + acc_l, carry[1] + phi_l), None

    dtype = slots.x.dtype
    init = (jnp.zeros((layout.n_pad, 3), dtype), jnp.zeros((layout.n_pad,), dtype))
    (acc, phi), _ = jax.lax.scan(level_step, init, nodes)
    return acc, phi


def near_field(slots: Slots, layout: TreeLayout, lists: InteractionLists, walk: str):
    """The P2P stage: near-field accelerations (n_pad, 3) and potentials (n_pad,) per slot."""
    return _near_field(slots.x, slots.m, slots.h, slots.valid, lists.near, lists.near_valid,
                       layout.leaf_slots, walk == "mutual", near_chunk(layout.leaf_slots))


class GravityResult(NamedTuple):
    """What :func:`tree_gravity` returns: accelerations (N, 3) and potentials (N,) (G = 1), and
    the state of its fixed-capacity lists: ``needed`` (3,) = requested / capacity of the far,
    near and candidate lists (largest over the levels), and ``overflow`` (bool scalar) = any
    needed > 1. When ``overflow`` is true, acc and phi are incomplete (interactions were
    dropped) and must be recomputed with ``capacity.grown_to(needed)``."""

    acc: jax.Array
    phi: jax.Array
    needed: jax.Array
    overflow: jax.Array


@functools.partial(jax.jit, static_argnames=("walk", "kernel", "leaf_size", "capacity", "mac"))
def tree_gravity(positions, masses, h, theta, *, walk: str, kernel: Kernel, leaf_size: int,
                 capacity: WalkCapacity, mac: str = "source") -> GravityResult:
    """One evaluation with fixed list capacities, for use inside a caller's own ``jit``,
    ``scan`` or ``vmap``: a :class:`GravityResult` (acc (N, 3), phi (N,), needed (3,), overflow).

    Nothing is validated and nothing is retried here (:func:`gravity` does both, outside jit).
    Like jax-md's ``did_buffer_overflow``, the caller must check ``overflow`` and, when it is
    set, redo the call with ``capacity=capacity.grown_to(needed)`` (a new static argument, so a
    recompile); an overflowed result is never to be used. A time loop carries the flag out of
    its scan (:func:`fmmjax.simulate` redoes the chunk), e.g.::

        res = tree_gravity(x, m, h, 0.5, walk="mutual", kernel=get_kernel("symmetric", 3),
                           leaf_size=10, capacity=DEFAULT_CAPACITY["mutual"])
        if res.overflow:   # outside jit
            capacity = DEFAULT_CAPACITY["mutual"].grown_to(res.needed)

    The stages, each a function of this module: build_tree -> interaction_lists ->
    far_field_locals (M2L) -> evaluate_locals (L2P) + near_field (P2P) -> from_slots.
    walk "mutual": mutual M2L per far pair, every ancestor's local expansion evaluated at each
    particle (equivalent to L2L), near pairs applied as +-F. walk "phantom": one-sided M2L into
    each leaf's expansion about its own centre, one L2P, one-sided near field (``mac`` selects
    the opening criterion, see :func:`fmmjax.walks.phantom_walk`).
    """
    n = positions.shape[0]
    layout = tree_layout(n, leaf_size)
    tree = build_tree(positions, masses, h, leaf_size=leaf_size,
                      multipole_order=kernel.multipole_order)
    lists = interaction_lists(tree, layout, theta, walk, capacity, mac)
    slots = slot_arrays(positions, masses, h, tree, layout)
    local = far_field_locals(tree, layout, lists, kernel, walk)
    acc_far, phi_far = evaluate_locals(local, tree, layout, slots, kernel, walk)
    acc_near, phi_near = near_field(slots, layout, lists, walk)
    acc = from_slots(acc_far + acc_near, tree, n)
    phi = from_slots(phi_far + phi_near, tree, n)
    return GravityResult(acc, phi, lists.needed, lists.overflow)


def gravity(positions, masses, h=None, *, theta=0.5, walk: str = "mutual",
            kernel: str = "symmetric", order: int = 3, leaf_size: int = DEFAULT_LEAF_SIZE,
            mac: str = "source", capacity: WalkCapacity | None = None):
    """Self-gravitational accelerations (N, 3) and potentials (N,) of N particles; G = 1.

    positions (N, 3), masses (N,) >= 0, h None (Newtonian) or (N,)/scalar M4 softening lengths
    (support 2h, symmetrised as in eq. 18); theta in [0, 1] (0: direct summation).
    ``walk``: "mutual" (Dehnen's symmetric walk: Newton's third law to round-off) or "phantom"
    (PHANTOM's leaf <- node walk, criteria (4)/(5); ``mac="pair"`` selects its later test
    theta^2 r^2 < (s_a + s_b)^2). ``kernel``: "symmetric" (total order ``order``, eq. 26-28) or
    "stepwise" (eq. 6-8; ``order`` ignored). Every walk works with every kernel.

    The computation runs in the dtype of ``positions`` (masses and h are cast to it).
    jit-able and differentiable in positions, masses and h. Interaction lists that overflow are
    rebuilt with more room (a recompile), up to MAX_RETRIES times; under an outer ``jit`` the
    retry is impossible and an overflow raises at run time instead. Pass ``capacity`` (from a
    previous overflow message) to avoid the retry.
    """
    # every check before the first jnp call (jnp.asarray itself compiles a conversion)
    check_options(leaf_size=leaf_size, walk=walk, mac=mac, kernel=kernel, order=order)
    check_particles(positions, masses, h, theta)
    k = get_kernel(kernel, order)
    positions = jnp.asarray(positions)
    # dtype follows the positions: float64 masses with float32 positions would otherwise
    # promote half the tree and fail inside a scan (measured: a carry dtype mismatch)
    masses = jnp.asarray(masses, positions.dtype)
    if h is not None:
        h = jnp.broadcast_to(jnp.asarray(h, positions.dtype), masses.shape)
    key = (walk, positions.shape[0], leaf_size, k, mac)
    if capacity is None:
        capacity = LEARNED_CAPACITIES.get(key, DEFAULT_CAPACITY[walk])
    for _ in range(MAX_RETRIES + 1):
        acc, phi, needed, overflow = tree_gravity(positions, masses, h, theta, walk=walk,
                                                  kernel=k, leaf_size=leaf_size,
                                                  capacity=capacity, mac=mac)
        if isinstance(overflow, jax.core.Tracer):
            def _raise(flag, need, capacity=capacity):
                if flag:
                    raise RuntimeError(
                        "fmmjax.gravity: interaction list overflow under an outer jit "
                        f"(far, near, candidate lists needed {[round(float(x), 2) for x in need]}"
                        f" x the capacity {capacity}); call with "
                        f"capacity={capacity.grown_to(need)}")
            jax.debug.callback(_raise, overflow, needed)
            return acc, phi
        if not bool(overflow):
            return acc, phi
        capacity = capacity.grown_to(np.asarray(needed))
        LEARNED_CAPACITIES.remember(key, capacity)
    raise RuntimeError(f"fmmjax.gravity: interaction lists still overflow at {capacity}")


def _gravity_with_checks(positions, masses, h=None, **kwargs):
    from jax.experimental import checkify

    checkify.check(jnp.all(jnp.isfinite(positions)), "fmmjax: positions contain NaN or inf")
    checkify.check(jnp.all(jnp.isfinite(masses) & (masses >= 0)),
                   "fmmjax: masses must be finite and >= 0")
    if h is not None:
        checkify.check(jnp.all(jnp.isfinite(h) & (h > 0)), "fmmjax: h must be finite and > 0")
    acc, phi = gravity(positions, masses, h, **kwargs)
    checkify.check(jnp.all(jnp.isfinite(acc)) & jnp.all(jnp.isfinite(phi)),
                   "fmmjax: gravity produced NaN or inf from finite input")
    return acc, phi


def checked_gravity(positions, masses, h=None, **kwargs):
    """:func:`gravity` with ``jax.experimental.checkify`` value checks that also work on
    traced values (inside ``jit``, ``scan``): positions finite, masses finite and >= 0, h finite
    and > 0, and the result finite. Returns (checkify.Error, (acc (N, 3), phi (N,))); call
    ``err.throw()`` (outside jit) or ``err.get()`` to see a failed check."""
    from jax.experimental import checkify

    return checkify.checkify(lambda x, m, hh: _gravity_with_checks(x, m, hh, **kwargs))(
        positions, masses, h)
