"""The tree solver behind :func:`fmmjax.gravity`: tree-code self-gravity on the balanced kd-tree, either walk, any kernel.

Pipeline (each stage a function here): ``walk_tree`` builds the tree with the kernel's moments
(:mod:`fmmjax.tree`) -> ``interaction_lists`` (:mod:`fmmjax.walks`: ``dual_walk`` or
``phantom_walk``) -> ``far_field_locals`` (M2L, :mod:`fmmjax.kernels`) -> ``evaluate_locals``
(L2P) + ``near_field`` (direct sums) -> ``to_particle_order``.

Mutual walk: falcON's interactor on the full-depth tree (:func:`fmmjax.walks.dual_walk`); one
mutual M2L per cell-cell far pair feeds both nodes, a cell-body pair is a P2L for the cell and an
M2P for the particle; the local expansions are evaluated from every ancestor directly (L2P at
each particle from its node of each level). That is exactly equivalent to passing them down by
L2L (an exact re-expansion), needs one traced L2P instead of one unrolled L2L per level, and
keeps the summed force on any cell the cell-level mutual force, so Newton's third law holds to
round-off. Near pairs of nodes are tiles applied as +-F.

Phantom walk: one-sided M2L into each leaf's expansion about its own centre of mass (no L2L),
one L2P per particle, one-sided near field: PHANTOM's scheme, whose momentum residual is the
subject of the paper.

Memory: far pairs, near pairs and the L2P of each level are processed in ``lax.scan`` chunks,
so the working set is O(N) plus O(chunk) -- no (pairs, S, S, 3) array is ever formed.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .capacity import CapacityCache
from .direct import pair_interaction_r2
from . import expansion
from .kernels import Kernel, angular_corrections, get_kernel
from .multiindex import sum_of_products
from .tree import (DEFAULT_LEAF_SIZE, SPLITS, Tree, TreeLayout, build_tree, near_field_leaves,
                   to_slots, tree_layout)
from .validation import check_options, check_particles
from .walks import (ROW_WINDOWS, WIDE_LEAVES, WalkCapacity, compact, dual_walk, phantom_walk,
                    scan_row_chunks)

__all__ = ["gravity", "checked_gravity", "tree_gravity", "GravityResult", "DEFAULT_CAPACITY",
           "default_capacity", "LEARNED_CAPACITIES", "Slots", "slot_arrays", "to_particle_order",
           "walk_tree", "interaction_lists", "far_field_locals", "evaluate_locals", "near_field",
           "near_chunk"]

# starting capacities; sized from N = 1e4 cube/Plummer/polytrope needs at theta = 0.5 (the
# mutual walk's per near-field leaf: Plummer N = 2e4 needed 255 far, 77 near, 95 candidates)
DEFAULT_CAPACITY = {"mutual": WalkCapacity(256, 80, 96), "phantom": WalkCapacity(96, 96, 160)}
# capacities grown after an overflow, remembered per (walk, N, leaf size, kernel, mac) so that
# repeated calls (a time loop, a theta scan) do not overflow and recompute every time
LEARNED_CAPACITIES = CapacityCache("gravity (list capacities, com tree depth) per (walk, N, "
                                   "leaf_size, kernel, mac, split)")

MAX_RETRIES = 6
BATCH_AXIS = "fmmjax_members"  # vmap axis name under which empty chunks are skipped batch-wide
ANGULAR_CHUNK = 2048  # far pairs per step of the angular-momentum correction (an M2L + 2 grads)


def any_in_batch(valid) -> jax.Array:
    """``jnp.any(valid)`` (a bool scalar); traced inside a ``vmap`` whose ``axis_name`` is
    :data:`BATCH_AXIS`, whether any member of the batch has a valid entry (a ``psum`` over that
    axis, the same for every member).

    The pair scans below skip a chunk of compacted lists that holds no valid pair with
    ``lax.cond``. Under a plain ``vmap`` the predicate is per member, and a batched ``cond``
    becomes a ``select`` that computes the pairs of every chunk for every member, the empty
    capacity included; with the batch-wide predicate it stays a branch. A member whose chunk
    is empty while another's is not then runs the branch on its invalid pairs, whose
    contributions are zero (the same masking as in a partly filled chunk)."""
    found = jnp.any(valid)
    try:
        return jax.lax.psum(found.astype(jnp.int32), BATCH_AXIS) > 0
    except NameError:  # not inside such a vmap
        return found


def theta_room(theta) -> float:
    """The factor on the mutual walk's far and near starting capacities for the opening angle
    ``theta`` (a Python or NumPy scalar): 1 for theta >= 0.5, 1.5 down to 0.4, 2 down to
    1 / sqrt(8) = 0.354, 4 down to 0.25, 8 below (theta = 0 included). A few fixed steps, so
    that a scan over theta compiles one program per step, not one per theta. Measured needs
    (requested / the theta-independent default, Plummer N = 1e5, leaf 16: far / near): theta
    0.5 0.95 / 0.60, 0.45 1.09 / 0.76, 0.4 1.28 / 0.98, 0.35 1.58 / 1.31, 0.3 2.06 / 1.83, 0.2
    4.17 / 4.30; the n = 1 polytrope's near list 0.39 at 0.5, 1.56 at 0.3, 4.4 at 0.2. The
    step 1.5 (instead of 2) for 0.4 <= theta < 0.5 keeps Plummer N = 1e6, p 5, theta 0.4
    within 4 GiB (XLA's temporaries 2.87 -> 2.49 GiB; ARCHITECTURE.md, twenty-second
    session)."""
    theta = float(theta)
    if theta >= 0.5:
        return 1
    if theta >= 0.4:
        return 1.5
    if theta * theta >= 0.125:
        return 2
    return 4 if theta >= 0.25 else 8


def default_capacity(walk: str, n: int, leaf_size: int = DEFAULT_LEAF_SIZE,
                     theta=None) -> WalkCapacity:
    """The starting list capacities of ``walk`` for N particles: DEFAULT_CAPACITY, and for the
    mutual walk with leaves of more than 10 particles (ceil(N / 2^D) slots) its far and near
    capacities per leaf scaled by slots / 10, as the pairs per leaf grow with the particles in
    it (measured, Plummer N = 1e5, p 5, theta 0.5: 230 far pairs per leaf of 7 particles, 317
    per leaf of 13, which overflowed the 256 and cost a second compile). ``theta`` (a concrete
    scalar, or None for theta >= 0.5): the mutual walk's far and near capacities also times
    :func:`theta_room`, as the pairs grow at small theta (Plummer N = 1e5, p 5: the first call
    at theta 0.4 otherwise overflows and compiles twice)."""
    base = DEFAULT_CAPACITY[walk]
    if walk != "mutual":
        return base
    slots = max(tree_layout(n, leaf_size).leaf_slots, 10)
    room = 1 if theta is None else theta_room(theta)
    return WalkCapacity(math.ceil(base.far_per_node * slots * room / 10),
                        math.ceil(base.near_per_leaf * slots * room / 10),
                        base.candidates_per_node)


def starting_capacity(key: tuple, theta) -> WalkCapacity:
    """The list capacities :func:`gravity` starts from for ``key`` = (walk, N, leaf_size,
    kernel, mac, split) at ``theta`` (concrete, or a tracer under an outer jit: then the
    theta-independent start): the larger of what :data:`LEARNED_CAPACITIES` holds for the key
    and :func:`default_capacity`. After a call, the capacities it ran with."""
    walk, n, leaf_size = key[:3]
    start = default_capacity(walk, n, leaf_size,
                             None if isinstance(theta, jax.core.Tracer) else theta)
    learned = LEARNED_CAPACITIES.get(key, (None, None))[0]
    return start if learned is None else learned.at_least(start)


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


def _add_to_locals(local, node, values, first: int = 0):
    """``values`` (P, w) added to the coefficients first .. first + w - 1 of the rows ``node``
    (P,) of ``local``: one (n_nodes, n) array, or the mutual walk's pair (the cells'
    (upper, n), the single particles' below them (n_nodes - upper, 4): of those only the
    coefficients < 4, orders <= 1, are kept; :func:`far_field_locals`)."""
    width = values.shape[1]
    if not isinstance(local, tuple):
        if first == 0 and width == local.shape[1]:
            return local.at[node].add(values)
        return local.at[node, first:first + width].add(values)
    cells, deep = local
    upper = cells.shape[0]
    inside = node < upper
    cells = cells.at[jnp.where(inside, node, upper), first:first + width].add(values,
                                                                              mode="drop")
    low = min(width, deep.shape[1] - first)
    if low > 0:
        deep = deep.at[jnp.where(inside, deep.shape[0], node - upper), first:first + low].add(
            values[:, :low], mode="drop")
    return cells, deep


def _far_locals(kernel: Kernel, com, reduced_moments, pairs, valid, mutual: bool,
                chunk: int, local=None, cell_body: bool = False, upper: int | None = None,
                fold_monopole=None, cells_only: bool = False):
    """Reduced local coefficients (n_nodes, (K + 1)^2) of every node from the far pairs, added
    to ``local`` (zeros when None); :func:`far_field_locals` folds the moments and expands the
    result (:func:`fmmjax.expansion.harmonic_fold`: the far field is Newtonian, so each
    (|k|, |m|) block of the M2L needs only the (2|k| + 1)(2|m| + 1) components with k_z, m_z
    <= 1). The dipole terms are kept: about a centre of mass computed far from the origin the
    dipole is round-off of the coordinates, not of the cell (measured: dropping it gave
    |sum m a| / sum m |a| = 4e-10 for a 1e-4 cluster at 1e4), and Newton's third law needs the
    same terms on both sides.

    reduced_moments: (n_nodes, (P + 1)^2) moments M F, or with ``upper`` the pair (those of the
    first ``upper`` nodes, masses (n_nodes,) of all: the deeper nodes' moments are their mass
    alone). pairs: (C, 2) global node indices (level offsets added) of (receiver, source),
    valid: (C,) their validity. With ``mutual`` each pair is one mutual M2L
    (both nodes receive, eq. 20); otherwise the receiver only gets the one-sided M2L about its
    own centre. ``cell_body``: mutual pairs whose source is a single particle (its moments a
    monopole, its local expansion needed at its own position only): the cell's local from the
    particle's mass (P2L, source order 0) and the particle's orders |k| <= 1 from the cell's
    moments (M2P), the terms of the full mutual M2L that are not zero, so Newton's third law
    holds as for any pair. The pairs are processed ``chunk`` at a time in a ``lax.scan`` so
    memory is O(chunk * num_derivatives), not O(C * num_derivatives).

    ``upper`` (mutual walk): the nodes from index ``upper`` on are single particles whenever
    they are far partners, read to order 1 only, whose reduced moments are their mass times
    ``fold_monopole`` (the fold's first row); ``local`` is then the pair (locals of the
    first ``upper`` nodes (upper, (K + 1)^2), orders <= 1 of the others (n_nodes - upper, 4)),
    so that the scatter-adds of the cells' locals land in an array of the cells alone (at
    N = 1e5 4.7 MB instead of 75 MB). ``cells_only`` (with ``upper``): every node of the list
    is below ``upper`` (the mutual walk's cell-cell pairs, both nodes at most at the level of
    the near-field leaves), so the moments are read from the cells' rows and the locals added
    to them without the selects and the dropped scatter into the deeper nodes' array.

    A ``cell_body`` call may get a ``kernel`` of lower total order q than the one the moments
    and ``local`` were made for (:func:`far_field_locals`, ``body_order``): the first
    (q + 1)^2 reduced moments are those of orders <= q (the layout is order-major and the
    fold keeps each order), and its P2L adds to the first (q + 1)^2 local coefficients."""
    dtype = com.dtype
    unit = jnp.array([1.0, 0.0, 0.0], dtype)
    order_k, order_m = kernel.local_order, kernel.multipole_order
    n_locals = (order_k + 1) ** 2
    if cell_body:
        cell_side = kernel.restricted(order_k - 1, 0)    # P2L from a point mass
        body_side = kernel.restricted(0, order_m)        # M2P: orders |k| <= 1
        p2l_is_scaled_copy = all((k, 0) in kernel.allowed for k in range(order_k + 1))
        cell_plan = expansion.reduced_m2l_plan(cell_side.local_order, 0, cell_side.allowed)[0]
        body_plan = expansion.reduced_m2l_plan(body_side.local_order, order_m,
                                               body_side.allowed)[1]
        red_k = jnp.asarray(expansion.reduced_positions(order_k))
    else:
        plan_a, plan_b = expansion.reduced_m2l_plan(order_k, order_m, kernel.allowed)

    def moments_of(node):  # reduced moments (P, (P + 1)^2) of the nodes ``node``
        if upper is None:
            return reduced_moments[node]
        cells, mass = reduced_moments
        if cells_only:
            return cells[node]
        monopole = mass[node][:, None] * fold_monopole
        return jnp.where((node < upper)[:, None], cells[jnp.minimum(node, upper - 1)], monopole)

    def mass_of(node):  # (P, 1)
        if upper is None:
            return reduced_moments[node][:, :1]
        return reduced_moments[1][node][:, None]

    def interact(local, xs):
        pair, v = xs
        a, b = pair[:, 0], pair[:, 1]
        # unused list slots get a harmless unit separation (their results are masked out)
        sep = jnp.where(v[:, None], com[a] - com[b], unit)
        derivs = jax.vmap(kernel.derivatives)(sep)
        w = v[:, None].astype(dtype)
        if cell_body:
            mass_b = mass_of(b)
            if p2l_is_scaled_copy:  # L_k = m d^k G(r) for every local k (eq. 27, m = 0)
                la = mass_b * derivs[:, red_k]
            else:
                la = jax.vmap(lambda d, mb: sum_of_products(cell_plan, mb, d))(derivs, mass_b)
            lb = jax.vmap(lambda d, ma: sum_of_products(body_plan, ma, d))(
                derivs, moments_of(a)[:, :(order_m + 1) ** 2])
            return _add_to_locals(_add_to_locals(local, a, la * w), b, lb * w), None
        mb = moments_of(b)
        la = jax.vmap(lambda d, m: sum_of_products(plan_a, m, d))(derivs, mb)
        if mutual:
            lb = jax.vmap(lambda d, m: sum_of_products(plan_b, m, d))(derivs, moments_of(a))
            if cells_only:
                cells, deep = local
                return (cells.at[a].add(la * w).at[b].add(lb * w), deep), None
            return _add_to_locals(_add_to_locals(local, a, la * w), b, lb * w), None
        return _add_to_locals(local, a, la * w), None

    def body(local, xs):  # lists are compacted: chunks without a valid pair are skipped
        return jax.lax.cond(any_in_batch(xs[1]), interact, lambda c, _: (c, None), local, xs)

    if local is None:
        local = (jnp.zeros((com.shape[0], n_locals), dtype) if upper is None else
                 (jnp.zeros((upper, n_locals), dtype),
                  jnp.zeros((com.shape[0] - upper, min(4, n_locals)), dtype)))
    return scan_row_chunks(body, local, pairs, valid, chunk)


def _near_field(x_slots, m_slots, h_slots, valid, near, near_valid, leaf_slots, chunk: int,
                group: int = WIDE_LEAVES):
    """Accelerations (n_pad, 3) and potentials (n_pad,) per slot from the one-sided near leaf
    pairs of the phantom walk.

    Each pair (a, b) sums the S x S particle interactions on leaf a from leaf b with the
    symmetrised softened kernel (eq. 18). The walk lists the pairs receiver by receiver (its
    near pairs all come from the leaf level, in candidate order; tested), so up to ``group``
    consecutive sources of one receiver form one (S x group S) tile, summed as matrix
    products in coordinates relative to leaf a's first slot (:func:`_near_field_nodes`:
    a_i = sum_j G_ij m_j (y_j - y_i)), and each tile adds one (S, 4) block to its receiver
    (each leaf's S slots are one row of (n_leaves, S) views). Measured at N = 1e4 (star):
    one pair per tile with S separate element scatters and four reductions 0.16 s, one pair
    per tile as matrix products 0.12 s, four pairs per tile 0.075 s. A ``lax.scan`` over chunks
    of tiles keeps memory at O(chunk group S^2), never O(pairs S^2)."""
    s = leaf_slots
    n_leaves = x_slots.shape[0] // s
    dtype = x_slots.dtype
    x_leaf = x_slots.reshape(n_leaves, s, 3)
    m_leaf = m_slots.reshape(n_leaves, s)
    valid_leaf = valid.reshape(n_leaves, s)
    h_leaf = None if h_slots is None else h_slots.reshape(n_leaves, s)
    # tiles: the entries whose rank among their receiver's is a multiple of ``group`` start
    # one, (receiver a, first entry e0); at most capacity / group + n_leaves of them
    capacity = near.shape[0]
    receiver = near[:, 0]
    count = jax.ops.segment_sum(near_valid.astype(jnp.int32), receiver, n_leaves)
    first = jnp.cumsum(count) - count
    entry = jnp.arange(capacity, dtype=jnp.int32)
    starts = near_valid & ((entry - first[receiver]) % group == 0)
    tiles, tile_valid, _ = compact(jnp.stack([receiver, entry], axis=1), starts,
                                   min(capacity, capacity // group + n_leaves))
    lane = jnp.arange(group)
    diag = jnp.eye(s, dtype=bool)[None, :, None, :]  # (1, S, 1, S)

    def pairs(out, xs):
        tile, tv = xs
        a, e = tile[:, 0], tile[:, 1][:, None] + lane[None, :]        # (P,), (P, group)
        ok = (e < (first[a] + count[a])[:, None]) & tv[:, None]
        b = near[jnp.minimum(e, capacity - 1), 1]
        xa = x_leaf[a]
        origin = xa[:, :1, :]
        ya = xa - origin
        yb = (x_leaf[b] - origin[:, None]).reshape(-1, group * s, 3)
        wb = jnp.where(valid_leaf[b] & ok[:, :, None], m_leaf[b], 0.0).reshape(-1, group * s)
        # component-wise (P, S, group S) arrays: 1.7x faster on CPU than one (..., 3) array
        # with einsum contractions (ARCHITECTURE.md)
        dxs = [ya[:, :, None, k] - yb[:, None, :, k] for k in range(3)]
        r2 = dxs[0] * dxs[0] + dxs[1] * dxs[1] + dxs[2] * dxs[2]
        if h_leaf is None:
            g, phi = pair_interaction_r2(r2)
        else:
            g, phi = pair_interaction_r2(r2, h_leaf[a][:, :, None],
                                         h_leaf[b].reshape(-1, group * s)[:, None, :])
        self_pair = (b == a[:, None])[:, None, :, None]               # (P, 1, group, 1)
        keep = ~(self_pair & diag).reshape(-1, s, group * s)
        g = jnp.where(keep, g, 0.0)
        phi = jnp.where(keep, phi, 0.0)
        rhs = jnp.concatenate([wb[:, :, None] * yb, wb[:, :, None]], axis=2)
        t = jnp.einsum("pij,pjc->pic", g, rhs)
        p = jnp.einsum("pij,pj->pi", phi, wb)
        rows = jnp.concatenate([t[:, :, :3] - ya * t[:, :, 3:], p[:, :, None]], axis=2)
        return out.at[a].add(rows), None

    def body(out, xs):  # tiles are compacted: chunks past the last tile are skipped
        return jax.lax.cond(any_in_batch(xs[1]), pairs, lambda c, _: (c, None), out, xs)

    out = jnp.zeros((n_leaves, s, 4), dtype)
    out, _ = jax.lax.scan(body, out, _chunked((tiles, tile_valid), max(1, chunk // group)))
    out = out.reshape(n_leaves * s, 4)
    return out[:, :3], out[:, 3]


def _windows(values, starts, size: int):
    """The rows values[s : s + size] for each s of ``starts`` (P,): (P, size, ...), one
    windowed gather (XLA's gather with slice sizes (size, ...)) instead of P x size element
    gathers. Every window must lie inside ``values`` (a window that does not would be shifted
    back into range by ``dynamic_slice``): callers pad ``values`` at the end."""
    return jax.vmap(lambda s: jax.lax.dynamic_slice_in_dim(values, s, size, 0))(starts)


def _near_field_nodes(x, m, h, near, near_valid, start, count, block: int, chunk: int,
                      block_b: int | None = None, out=None):
    """Accelerations and potentials, rows (L, 4) = (ax, ay, az, phi), added to ``out`` from
    near pairs of nodes of the full-depth tree (:func:`fmmjax.walks.dual_walk`), applied as
    +-F (Newton's third law to round-off).

    x (L, 3), m (L,), h (L,) or None: the particles in the tree's order, where node g holds
    entries [start[g], start[g] + count[g]), at most ``block`` of them (``block_b`` for the
    second node of a pair: 1 for the node-body pairs), followed by at least
    max(block, block_b) rows of padding (any finite position, mass 0, h 1), so that every
    node's window of ``block`` entries lies inside the arrays. A pair (a, b) is one
    (block x block_b) tile of the symmetrised softened interaction (eq. 18) G_ij (and
    phi_ij), computed once and applied both ways, a self pair (a == b) once. The sums over a
    tile are matrix products in coordinates relative to the tile's first particle,

        a_i = -(y_i sum_j G_ij m_j - sum_j G_ij m_j y_j),   y = x - x_first,

    4x faster here than four separate reductions (which XLA's CPU backend fuses into four
    loops, each recomputing G); the relative round-off is eps |y| / |y_i - y_j| (the tile is a
    few leaf sizes across). A node's entries are contiguous, so each side is read as one
    window per pair and its (ax, ay, az, phi) rows are added back as one window per pair
    (lanes past the node's count add zeros to the entries after it): measured against one
    element gather and scatter per entry, bitwise the same sums (the same additions in the
    same order), Plummer N = 1e4 0.206 -> 0.186 s (min of 25 alternated calls), the n = 1
    polytrope 1e5 1.30 -> 1.18 s (ARCHITECTURE.md, twenty-third session)."""
    dtype = x.dtype
    block_b = block if block_b is None else block_b
    diag = jnp.eye(block, block_b, dtype=bool)[None]
    lane, lane_b = jnp.arange(block), jnp.arange(block_b)
    in_bounds = jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS

    def pairs(out, xs):
        pair, pv = xs
        a, b = pair[:, 0], pair[:, 1]
        start_a, start_b = start[a], start[b]
        ok_a = (lane[None, :] < count[a][:, None]) & pv[:, None]
        ok_b = (lane_b[None, :] < count[b][:, None]) & pv[:, None]
        xa, xb = _windows(x, start_a, block), _windows(x, start_b, block_b)
        origin = xa[:, :1, :]
        ya, yb = xa - origin, xb - origin
        same = a == b
        wa = jnp.where(ok_a & ~same[:, None], _windows(m, start_a, block), 0.0)  # a self
        wb = jnp.where(ok_b, _windows(m, start_b, block_b), 0.0)          # pair: one side
        dxs = [ya[:, :, None, k] - yb[:, None, :, k] for k in range(3)]
        r2 = dxs[0] * dxs[0] + dxs[1] * dxs[1] + dxs[2] * dxs[2]
        if h is None:
            g, phi = pair_interaction_r2(r2)
        else:
            g, phi = pair_interaction_r2(r2, _windows(h, start_a, block)[:, :, None],
                                         _windows(h, start_b, block_b)[:, None, :])
        keep = ~(same[:, None, None] & diag)
        g = jnp.where(keep, g, 0.0)
        phi = jnp.where(keep, phi, 0.0)
        # receivers a: sum_j G_ij [m_j y_j, m_j] and sum_j phi_ij m_j
        rhs_b = jnp.concatenate([wb[:, :, None] * yb, wb[:, :, None]], axis=2)
        ta = jnp.einsum("pij,pjc->pic", g, rhs_b)
        pa = jnp.einsum("pij,pj->pi", phi, wb)
        acc_a = ta[:, :, :3] - ya * ta[:, :, 3:]
        # receivers b: sum_i G_ij [m_i y_i, m_i] and sum_i phi_ij m_i, unrolled over the
        # block's rows i: XLA's CPU dot contracting G's middle axis costs 3-5x the a side's
        # (1.1 against 0.2 us per (10 x 40) tile, measured)
        rhs_a = jnp.concatenate([wa[:, :, None] * ya, wa[:, :, None]], axis=2)
        tb = sum(g[:, i, :, None] * rhs_a[:, i, None, :] for i in range(block))
        pb = sum(phi[:, i, :] * wa[:, i, None] for i in range(block))
        acc_b = tb[:, :, :3] - yb * tb[:, :, 3:]
        rows_a = jnp.where(ok_a[:, :, None], jnp.concatenate([acc_a, pa[:, :, None]], 2), 0.0)
        rows_b = jnp.where(ok_b[:, :, None], jnp.concatenate([acc_b, pb[:, :, None]], 2), 0.0)
        out = jax.lax.scatter_add(out, start_a[:, None], rows_a, ROW_WINDOWS, mode=in_bounds)
        out = jax.lax.scatter_add(out, start_b[:, None], rows_b, ROW_WINDOWS, mode=in_bounds)
        return out, None

    def body(out, xs):  # lists are compacted: chunks past the requested count are skipped
        return jax.lax.cond(any_in_batch(xs[1]), pairs, lambda c, _: (c, None), out, xs)

    if out is None:
        out = jnp.zeros((x.shape[0], 4), dtype)
    out, _ = jax.lax.scan(body, out, _chunked((near, near_valid), chunk))
    return out


FAR_CHUNK = 8192   # far pairs per scan step
NEAR_CHUNK = 1024  # near leaf pairs per scan step (x S^2 particle pairs)
NEAR_CHUNK_INTERACTIONS = 1024 * 16 * 16  # particle pairs per near scan step, at most


def near_chunk(leaf_slots: int) -> int:
    """Near leaf pairs per scan step: NEAR_CHUNK, fewer for large leaves so that one step
    holds at most NEAR_CHUNK_INTERACTIONS particle pairs (a leaf of 1000 slots would otherwise
    make (1024, 1000, 1000) arrays, 8 GB each). Unchanged for leaves of <= 16 slots."""
    return max(1, min(NEAR_CHUNK, NEAR_CHUNK_INTERACTIONS // (leaf_slots * leaf_slots)))


class Slots(NamedTuple):
    """The particles in the order of the walk's tree, with what the near field needs.

    Phantom walk (tree of ``leaf_size`` leaves): every slot (n_pad,), padding included
    (padding slots get mass 0 and h = 1). Mutual walk (full-depth tree): the N real particles
    in slot order, so that every node's particles are contiguous.
    x (L, 3), m (L,), h (L,) or None (Newtonian), valid (L,); slot (L,) the slot of the tree
    each entry occupies; order (L,) the particle index of each entry (>= N for padding);
    start (n_nodes,), count (n_nodes,): node g (heap index, node k of level l = 2^l - 1 + k)
    holds entries [start[g], start[g] + count[g]) (mutual walk; None for the phantom walk)."""

    x: jax.Array
    m: jax.Array
    h: jax.Array | None
    valid: jax.Array
    slot: jax.Array
    order: jax.Array
    start: jax.Array | None = None
    count: jax.Array | None = None


def slot_arrays(positions, masses, h, tree: Tree, layout: TreeLayout, walk: str = "phantom"
                ) -> Slots:
    """Gather the particles into the order of the walk's tree (see :class:`Slots`)."""
    n = positions.shape[0]
    hh = None if h is None else jnp.broadcast_to(h, masses.shape).astype(positions.dtype)
    if walk != "mutual":
        return Slots(to_slots(positions, tree), to_slots(masses, tree),
                     None if hh is None else to_slots(hh, tree, 1.0), tree.valid,
                     jnp.arange(layout.n_pad), tree.perm)
    # full-depth tree: the real slots in order (a node's real particles are contiguous here,
    # though not in the slots, where each child keeps its own padding)
    slot = jnp.nonzero(tree.valid, size=n)[0].astype(jnp.int32)
    order = tree.perm[slot]
    before = jnp.concatenate([jnp.zeros((1,), jnp.int32),
                              jnp.cumsum(tree.valid, dtype=jnp.int32)])
    start = jnp.concatenate([before[jnp.arange(layout.nodes(lv)) * layout.slots(lv)]
                             for lv in range(layout.depth + 1)])
    return Slots(positions[order], masses[order], None if hh is None else hh[order],
                 jnp.ones((n,), bool), slot, order, start, jnp.concatenate(tree.count))


def to_particle_order(values, slots: Slots, n: int):
    """Values (L, ...) in the order of :class:`Slots` back in particle order (N, ...)."""
    out = jnp.zeros((slots.order.shape[0],) + values.shape[1:], values.dtype)
    return out.at[slots.order].set(values, unique_indices=True)[:n]


def _level_offsets(layout: TreeLayout):
    return [(1 << level) - 1 for level in range(layout.depth + 1)]


def gravity_layout(n: int, walk: str, leaf_size: int = DEFAULT_LEAF_SIZE, split: str = "median",
                   tree_depth: int | None = None) -> TreeLayout:
    """The layout of ``walk``'s tree for N particles: leaves of ``leaf_size`` (phantom walk) or
    single particles (mutual walk, full depth), split at the median or, ``split="com"``, by
    PHANTOM's rule with minpart = ``leaf_size`` and ``tree_depth`` com levels
    (:func:`fmmjax.tree.tree_layout`)."""
    return tree_layout(n, 1 if walk == "mutual" else leaf_size, split=split, depth=tree_depth,
                       minpart=leaf_size)


def walk_tree(positions, masses, h, *, walk: str, kernel: Kernel | None, leaf_size: int,
              coarse_perm=None, coarse_leaf_size: int | None = None, split: str = "median",
              tree_depth: int | None = None):
    """The tree stage: (tree, layout) for ``walk``, with the moments ``kernel`` needs (none when
    it is None: a walk alone needs none). Phantom walk: the kd-tree of ``leaf_size`` leaves
    (PHANTOM's). Mutual walk: the full-depth kd-tree (one particle per leaf slot), whose nodes
    of at most ``leaf_size`` particles are the near field's leaves (the same median splits, so
    its first levels are the phantom walk's tree). ``coarse_perm``: the slot order of a tree
    of the same particles with leaves of ``coarse_leaf_size`` that gives the first levels
    (:func:`fmmjax.tree.build_tree`; a time step passes its SPH neighbour search's)."""
    layout = gravity_layout(positions.shape[0], walk, leaf_size, split, tree_depth)
    # below the near-field leaves only single particles are far partners: their mass suffices
    moment_depth = near_field_leaves(layout, leaf_size)[1] if walk == "mutual" else None
    # and their parts are only taken apart into particles: no geometry below the leaves
    halved_from = moment_depth if walk == "mutual" and split == "median" else None
    tree = build_tree(positions, masses, h, leaf_size=layout.leaf_size,
                      multipole_order=None if kernel is None else kernel.multipole_order,
                      moment_depth=moment_depth, coarse_perm=coarse_perm,
                      coarse_leaf_size=coarse_leaf_size, layout=layout,
                      halved_from=halved_from)
    return tree, layout


def interaction_lists(tree: Tree, layout: TreeLayout, theta, walk: str, capacity: WalkCapacity,
                      mac: str = "source", leaf_size: int = DEFAULT_LEAF_SIZE):
    """The walk stage: :func:`fmmjax.walks.dual_walk` (walk "mutual", near-field leaves of
    ``leaf_size`` particles) or :func:`fmmjax.walks.phantom_walk`."""
    if walk == "mutual":
        return dual_walk(tree, layout, theta, capacity, leaf_size)
    return phantom_walk(tree, layout, theta, capacity, mac=mac)


def _angular_locals(kernel: Kernel, com, moments, pairs, valid, local, chunk: int):
    """``local`` (n_nodes, num_locals), or the pair of :func:`far_field_locals`, with each
    mutual far pair's
    :func:`fmmjax.kernels.angular_corrections` added to both nodes' order-1 coefficients (a
    uniform acceleration c is phi -= c . y, and L2L passes it down exactly). Unused list slots
    get a unit separation and unit mass (their results are masked out)."""
    unit = jnp.array([1.0, 0.0, 0.0], com.dtype)

    def step(local, xs):
        pair, v = xs
        a, b = pair[:, 0], pair[:, 1]
        z_a = com[a]
        z_b = jnp.where(v[:, None], com[b], z_a - unit)
        m_a, m_b = moments[a], moments[b]
        safe = lambda mo: mo.at[:, 0].set(jnp.where(v, mo[:, 0], 1.0))  # noqa: E731
        c_a, c_b = jax.vmap(functools.partial(angular_corrections, kernel))(
            z_a, safe(m_a), z_b, safe(m_b))
        w = v[:, None].astype(com.dtype)
        local = _add_to_locals(local, a, -c_a * w, first=1)  # order 1: coefficients 1..3
        return _add_to_locals(local, b, -c_b * w, first=1), None

    def body(local, xs):
        return jax.lax.cond(any_in_batch(xs[1]), step, lambda c, _: (c, None), local, xs)

    return scan_row_chunks(body, local, pairs, valid, chunk)


def body_kernel(kernel: Kernel, body_order: int | None) -> Kernel:
    """The kernel of the mutual walk's cell-body pairs (a particle of a taken-apart leaf
    against a cell, :func:`fmmjax.walks.dual_walk`): ``kernel`` itself, or for
    ``body_order`` = q below its order Dehnen's symmetric kernel of total order q (eq. 26-28),
    whose moments and locals are the first (q + 1)^2 reduced components of the order-p ones.

    Why a lower order can pay (measured, Plummer, leaf 16, p 5, theta 0.5, float64): these
    pairs carry the forces of the sparse outskirts, a particle against the many small cells
    around it (at N = 1e5 1.77M cell-body pairs, 91% with the particle outside the 90th
    percentile radius), and the p99 of the per-particle force error is set by the cell-cell
    pairs: q = 3 moves it from 7.09e-4 to 7.16e-4 at N = 1e5 (1.03e-3 to 1.13e-3 at 2e4)
    while a cell-body pair costs about a third (187 against 576 ns at p 3 and 5,
    ARCHITECTURE.md, the mutual walk)."""
    if body_order is None or body_order == kernel.local_order:
        return kernel
    check_options(kernel=kernel.name, order=kernel.local_order, body_order=body_order)
    return get_kernel("symmetric", body_order)


def far_field_locals(tree: Tree, layout: TreeLayout, lists, kernel: Kernel, walk: str,
                     angular: bool = False, leaf_size: int = DEFAULT_LEAF_SIZE,
                     body_order: int | None = None):
    """The M2L stage: local coefficients of every node (heap order: level l at offset
    2^l - 1), (n_nodes, num_locals) for the phantom walk, and for the mutual walk the pair
    (the nodes' down to the near-field leaves (upper, num_locals), orders <= 1 of the deeper
    ones (n_nodes - upper, 4)). Mutual walk: one mutual M2L per far pair, both nodes receive;
    phantom walk: one-sided M2L, only the leaves receive. ``angular`` (mutual walk, symmetric
    kernel): every far pair's forces made the gradient of its truncated pair energy
    (:func:`_angular_locals`), which conserves angular momentum as well as linear.

    Mutual walk, below the level of the near-field leaves of ``leaf_size`` particles: only
    single particles are far partners (:func:`fmmjax.walks.dual_walk`), whose moments about
    themselves are their mass alone and whose locals are read to order 1 only
    (:func:`evaluate_locals`), so those nodes' moments are folded and their locals expanded
    as the monopole and orders <= 1 (the harmonic fold is the identity there; bitwise the
    full products, which at N = 1e5 cost 44 + 65 ms for the 94% of the nodes that are
    deeper), and neither their reduced moments nor their higher local components are
    materialised (at N = 1e6 two (2^21, 36) and (2^21, 56) float64 arrays, 1.5 GB).
    ``leaf_size`` must be the one the walk was given (:func:`interaction_lists`): with a
    larger one, near-field leaves that are far partners would be taken for single
    particles.

    ``body_order`` (mutual walk, symmetric kernel): the total order q <= p of the cell-body
    pairs' P2L + M2P (:func:`body_kernel`); None: the kernel's own. Each such pair is then
    the mutual M2L of total order q, so Newton's third law still holds term by term."""
    com, moments = jnp.concatenate(tree.com), jnp.concatenate(tree.moments)
    dtype = com.dtype
    fold = jnp.asarray(expansion.harmonic_fold(kernel.multipole_order), dtype)
    expand = jnp.asarray(expansion.harmonic_fold(kernel.local_order).T, dtype)
    if walk == "mutual":
        upper = min((2 << near_field_leaves(layout, leaf_size)[1]) - 1, com.shape[0])
        mass = jnp.concatenate(tree.mass)  # the deeper nodes' moment set (tree.moments stops)
        reduced = (moments[:upper] @ fold, mass)
        kw = dict(upper=upper, fold_monopole=fold[0])
        local = _far_locals(kernel, com, reduced, lists.far, lists.far_valid, True, FAR_CHUNK,
                            cells_only=True, **kw)
        local = _far_locals(body_kernel(kernel, body_order), com, reduced, lists.far,
                            lists.far_body_valid, True, FAR_CHUNK, local, cell_body=True, **kw)
        cells, deep = local  # deep: orders 0 and 1
        local = (cells @ expand, deep)
        if angular:  # every node's moments, the deeper ones' their mass
            moments = jnp.zeros((com.shape[0], moments.shape[1]), dtype).at[:upper].set(
                moments[:upper]).at[upper:, 0].set(mass[upper:])
            for valid in (lists.far_valid, lists.far_body_valid):
                local = _angular_locals(kernel, com, moments, lists.far, valid, local,
                                        ANGULAR_CHUNK)
        return local
    reduced = moments @ fold
    # the walk's far list holds every level's pairs one after another as a valid prefix (order
    # kept, so every receiver's sum runs in the same order): the scan skips the chunks past
    # the pairs (measured, N = 1e4 star: 178579 pairs in 33 of 64 chunks of 8192 -> 22)
    return _far_locals(kernel, com, reduced, lists.far, lists.far_valid, False,
                       FAR_CHUNK) @ expand


L2P_CHUNK = 65536  # particles per L2P scan step


def _l2p_at(kernel: Kernel, local, centre, node, x):
    """Accelerations (L, 3) and potentials (L,) at x (L, 3) of the local expansions
    local[node] (rows of (n, num_locals)) about centre[node] ((n, 3)): one L2P per entry.

    The gathered rows and the L2P's (L, 3, num_locals) operands are formed for at most
    ``L2P_CHUNK`` entries at a time (a ``lax.map`` over chunks, the last one padded; up to
    ``L2P_CHUNK`` entries: one vmap over all). At N = 1e6, p 5 the operands of one vmap over
    every particle were among the largest temporaries of the gravity program (three of
    0.8 GiB; ARCHITECTURE.md, twenty-second session)."""
    def l2p(node, x):
        return jax.vmap(kernel.l2p)(local[node], x - centre[node])

    n = node.shape[0]
    if n <= L2P_CHUNK:
        return l2p(node, x)
    # padding entries evaluate row 0 at offset 0, then dropped
    acc, phi = jax.lax.map(lambda a: l2p(*a), _chunked((node, x), L2P_CHUNK))
    return acc.reshape(-1, 3)[:n], phi.reshape(-1)[:n]


def evaluate_locals(local, tree: Tree, layout: TreeLayout, slots: Slots, kernel: Kernel,
                    walk: str, leaf_size: int = DEFAULT_LEAF_SIZE):
    """The L2P stage: far-field accelerations (L, 3) and potentials (L,) in slots' order, from
    the locals of :func:`far_field_locals` (for the mutual walk the pair of the cells' and
    the single particles' below the near-field leaves).

    Mutual walk: a down-pass (Dehnen 2002, Algorithm 2) from the root to the near-field leaves
    (the level D of ``leaf_size`` leaves), one level per scan step on a (2^D, num_locals) carry
    (each leaf's copy of its level-l ancestor's expansion, shifted by the exact L2L and added
    to), then one L2P per particle from its leaf's expansion. Below the leaves only single
    particles receive (cell-body pairs; nodes of 2-9 particles are never far partners,
    :func:`fmmjax.walks.dual_walk`), at their own centre: their orders 0 and 1 are the
    potential and minus the acceleration. Memory O(2^D num_locals + N). Phantom walk: the
    leaf's own expansion (no L2L)."""
    offsets = _level_offsets(layout)
    depth = layout.depth
    com_all = jnp.concatenate(tree.com)
    if walk != "mutual":
        node = offsets[depth] + slots.slot // layout.leaf_slots
        return _l2p_at(kernel, local, com_all, node, slots.x)
    top = min(near_field_leaves(layout, leaf_size)[1], depth)  # the near-field leaves' level
    lane = jnp.arange(1 << top)
    local, deep = local  # the cells' (upper, num_locals), the particles' below (.., 4)

    def down(carry, level):
        coeffs, centre = carry
        node = (1 << level) - 1 + (lane >> (top - level))
        new_centre = com_all[node]
        coeffs = jax.vmap(kernel.l2l)(coeffs, new_centre - centre) + local[node]
        return (coeffs, new_centre), None

    n_locals = local.shape[1]
    init = (jnp.zeros((1 << top, n_locals), local.dtype),
            jnp.broadcast_to(com_all[0], (1 << top, 3)))
    (coeffs, centre), _ = jax.lax.scan(down, init, jnp.arange(top + 1))
    acc, phi = _l2p_at(kernel, coeffs, centre, slots.slot >> (depth - top), slots.x)
    if depth > top:  # single particles below the leaves: L2P at offset 0
        # each level's rows gathered and added in turn (jnp.sum over a stacked leading axis
        # of 4 levels is a YNNPACK reduction: 30 ms of the L2P at N = 1e5, ARCHITECTURE.md)
        low = sum(deep[offsets[lv] - offsets[top + 1] + (slots.slot >> (depth - lv))][:, :4]
                  for lv in range(top + 1, depth + 1))
        acc, phi = acc - low[:, 1:], phi + low[:, 0]
    return acc, phi


def near_field(slots: Slots, layout: TreeLayout, lists, walk: str,
               leaf_size: int = DEFAULT_LEAF_SIZE):
    """The P2P stage: near-field accelerations (L, 3) and potentials (L,) in slots' order."""
    if walk == "mutual":
        block = near_field_leaves(layout, leaf_size)[0]
        n, pad, dtype = slots.x.shape[0], WIDE_LEAVES * block, slots.x.dtype
        # room after the last entry for every node's window of the widest tile
        x = jnp.concatenate([slots.x, jnp.zeros((pad, 3), dtype)])
        m = jnp.concatenate([slots.m, jnp.zeros((pad,), dtype)])
        h = None if slots.h is None else jnp.concatenate([slots.h, jnp.ones((pad,), dtype)])
        args = (x, m, h, lists.near)
        out = _near_field_nodes(*args, lists.near_valid, slots.start, slots.count, block,
                                near_chunk(block))
        out = _near_field_nodes(*args, lists.near_body_valid, slots.start, slots.count, block,
                                near_chunk(block) * block, block_b=1, out=out)
        # wide tiles in two widths, for second nodes of at most 2 and at most 4 leaves'
        # particles (the median tree's 2- and 4-leaf nodes): a 4-leaf-wide tile for a 2-leaf
        # node is half padding
        # (measured, N = 1e4 star: 69% of the wide pairs; 14.6M -> 9.5M slot pairs). The
        # pairs are packed by width into two lists (in list order, by a running count: an
        # argsort of the list took 16-50 ms of the N = 1e4 near field) so that each scan skips
        # the chunks past its last pair.
        wide, wide_valid = lists.near_wide, lists.near_wide_valid
        narrow = slots.count[wide[:, 1]] <= (WIDE_LEAVES // 2) * block
        for width, keep in ((WIDE_LEAVES // 2, narrow), (WIDE_LEAVES, ~narrow)):
            packed, packed_valid, _ = compact(wide, wide_valid & keep, wide.shape[0])
            out = _near_field_nodes(*args[:3], packed, packed_valid, slots.start, slots.count,
                                    block, max(1, near_chunk(block) // width),
                                    block_b=width * block, out=out)
        return out[:n, :3], out[:n, 3]
    return _near_field(slots.x, slots.m, slots.h, slots.valid, lists.near, lists.near_valid,
                       layout.leaf_slots, near_chunk(layout.leaf_slots))


class GravityResult(NamedTuple):
    """What :func:`tree_gravity` returns: accelerations (N, 3) and potentials (N,) (G = 1), and
    the state of its fixed-capacity lists: ``needed`` (4,) = requested / capacity of the far,
    near and candidate lists (largest over the levels) and, for a com-split tree, the largest
    child count / child slots of its splits; ``overflow`` (bool scalar) = any needed > 1. When
    ``overflow`` is true, acc and phi are incomplete (interactions were dropped, or the tree
    is not PHANTOM's) and must be recomputed with ``capacity.grown_to(needed)`` (and one more
    ``tree_depth`` when needed[3] > 1)."""

    acc: jax.Array
    phi: jax.Array
    needed: jax.Array
    overflow: jax.Array


@functools.partial(jax.jit, static_argnames=("walk", "kernel", "leaf_size", "capacity", "mac",
                                             "split", "tree_depth", "angular", "body_order"))
def tree_gravity(positions, masses, h, theta, *, walk: str, kernel: Kernel, leaf_size: int,
                 capacity: WalkCapacity, mac: str = "source", coarse_perm=None,
                 split: str = "median", tree_depth: int | None = None,
                 angular: bool = False, body_order: int | None = None) -> GravityResult:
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

    The stages, each a function of this module: walk_tree -> interaction_lists ->
    far_field_locals (M2L) -> evaluate_locals (L2P) + near_field (P2P) -> to_particle_order.
    walk "mutual": mutual M2L per far pair, every ancestor's local expansion evaluated at each
    particle (equivalent to L2L), near pairs applied as +-F. walk "phantom": one-sided M2L into
    each leaf's expansion about its own centre, one L2P, one-sided near field (``mac`` selects
    the opening criterion, see :func:`fmmjax.walks.phantom_walk`).

    ``coarse_perm`` (optional): the slot order of a kd-tree of the same particles with leaves
    of ``leaf_size`` (the SPH neighbour search's, :class:`fmmjax.sph.NeighbourCache`), whose
    nodes the tree takes instead of splitting those levels again: one tree per step serves
    SPH and gravity, as in PHANTOM. The result is valid for any such order (node centres,
    sizes and moments come from the current positions); an order made where the particles
    were a few steps ago gives slightly less compact nodes. At the same positions the tree is
    bitwise the unseeded one (tested).

    ``split="com"`` builds PHANTOM's tree instead (:func:`fmmjax.tree.tree_layout`: a node of
    more than ``leaf_size`` particles split at its centre of mass, ``tree_depth`` com levels,
    None: the balanced depth + 1; no ``coarse_perm``). When the tree needed more levels,
    ``needed[3] > 1`` and ``overflow`` is set: redo with ``tree_depth=`` one more (for the
    median split needed[3] is 0).

    ``angular=True`` (mutual walk, symmetric kernel): each far pair's forces are the gradient
    of its truncated pair energy (:func:`fmmjax.kernels.angular_corrections`), so the walk
    conserves angular momentum as well as linear (near pairs are exact central forces).

    ``body_order`` (mutual walk, symmetric kernel, not with ``angular``): the total order of
    the cell-body pairs, <= the kernel's (:func:`body_kernel`); None: the kernel's.
    """
    if body_order is not None:  # the phantom walk would ignore it; body_kernel checks the kernel
        check_options(walk=walk, order=kernel.local_order, angular=angular, body_order=body_order)
    n = positions.shape[0]
    tree, layout = walk_tree(positions, masses, h, walk=walk, kernel=kernel, leaf_size=leaf_size,
                             coarse_perm=coarse_perm,
                             coarse_leaf_size=None if coarse_perm is None else leaf_size,
                             split=split, tree_depth=tree_depth)
    lists = interaction_lists(tree, layout, theta, walk, capacity, mac, leaf_size)
    slots = slot_arrays(positions, masses, h, tree, layout, walk)
    local = far_field_locals(tree, layout, lists, kernel, walk, angular, leaf_size, body_order)
    acc_far, phi_far = evaluate_locals(local, tree, layout, slots, kernel, walk, leaf_size)
    acc_near, phi_near = near_field(slots, layout, lists, walk, leaf_size)
    acc = to_particle_order(acc_far + acc_near, slots, n)
    phi = to_particle_order(phi_far + phi_near, slots, n)
    needed = jnp.concatenate([lists.needed.astype(tree.needed.dtype), tree.needed[None]])
    return GravityResult(acc, phi, needed, lists.overflow | (tree.needed > 1))


def gravity(positions, masses, h=None, *, theta=0.5, walk: str = "mutual",
            kernel: str = "symmetric", order: int = 3, leaf_size: int = DEFAULT_LEAF_SIZE,
            mac: str = "source", capacity: WalkCapacity | None = None, split: str = "median",
            tree_depth: int | None = None, angular: bool = False,
            body_order: int | None = None):
    """Self-gravitational accelerations (N, 3) and potentials (N,) of N particles; G = 1.

    positions (N, 3), masses (N,) >= 0, h None (Newtonian) or (N,)/scalar M4 softening lengths
    (support 2h, symmetrised as in eq. 18); theta in [0, 1] (0: direct summation).
    ``walk``: "mutual" (Dehnen's symmetric walk: Newton's third law to round-off) or "phantom"
    (PHANTOM's leaf <- node walk, criteria (4)/(5); ``mac="pair"`` selects its later test
    theta^2 r^2 < (s_a + s_b)^2). ``kernel``: "symmetric" (total order ``order``, eq. 26-28) or
    "stepwise" (eq. 6-8; ``order`` ignored). Every walk works with every kernel.
    ``split``: "median" (the balanced kd-tree) or "com" (PHANTOM's: nodes of more than
    ``leaf_size`` particles split at their centre of mass along the longest axis;
    ``tree_depth`` its starting number of levels, None: the balanced depth + 1, deepened by
    one level per retry when the particles need more). Every walk works on either tree.
    ``angular=True`` (mutual walk, symmetric kernel): conserve angular momentum too (each far
    pair's forces are the gradient of its truncated pair energy; :func:`tree_gravity`).
    ``body_order`` (mutual walk, symmetric kernel, 1 <= body_order <= order, not with
    ``angular``): the total order of the cell-body pairs, a particle of a taken-apart sparse
    leaf against a cell (:func:`body_kernel`: on Plummer spheres those pairs cost much and
    move the p99 error little); None: ``order``.

    The computation runs in the dtype of ``positions`` (masses and h are cast to it).
    jit-able and differentiable in positions, masses and h. Interaction lists that overflow are
    rebuilt with more room (a recompile), up to MAX_RETRIES times; under an outer ``jit`` the
    retry is impossible and an overflow raises at run time instead. Pass ``capacity`` (from a
    previous overflow message) to avoid the retry. Without it the mutual walk starts from
    :func:`default_capacity` for this ``theta`` (more room below 0.5, :func:`theta_room`) or
    from what an earlier call with the same walk, N, leaf size, kernel, mac and split
    learned, whichever is larger, and remembers a start that was grown for a small theta.
    """
    # every check before the first jnp call (jnp.asarray itself compiles a conversion)
    check_options(leaf_size=leaf_size, walk=walk, mac=mac, kernel=kernel, order=order,
                  split=split, tree_depth=tree_depth, angular=angular,
                  body_order=body_order)
    check_particles(positions, masses, h, theta)
    k = get_kernel(kernel, order)
    if body_order == order:
        body_order = None  # the same program as without it
    positions = jnp.asarray(positions)
    # dtype follows the positions: float64 masses with float32 positions would otherwise
    # promote half the tree and fail inside a scan (measured: a carry dtype mismatch)
    masses = jnp.asarray(masses, positions.dtype)
    if h is not None:
        h = jnp.broadcast_to(jnp.asarray(h, positions.dtype), masses.shape)
    key = (walk, positions.shape[0], leaf_size, k, mac, split)  # angular changes no list size
    learned_capacity, learned_depth = LEARNED_CAPACITIES.get(key, (None, None))
    chosen_here = capacity is None
    if capacity is None:
        capacity = starting_capacity(key, theta)
    if split == "com" and tree_depth is None:
        tree_depth = (learned_depth if learned_depth is not None
                      else gravity_layout(positions.shape[0], "phantom", leaf_size, "com").depth)
    for _ in range(MAX_RETRIES + 1):
        acc, phi, needed, overflow = tree_gravity(positions, masses, h, theta, walk=walk,
                                                  kernel=k, leaf_size=leaf_size,
                                                  capacity=capacity, mac=mac, split=split,
                                                  tree_depth=tree_depth, angular=angular,
                                                  body_order=body_order)
        if isinstance(overflow, jax.core.Tracer):
            def _raise(flag, need, capacity=capacity, tree_depth=tree_depth):
                if flag:
                    raise RuntimeError(
                        "fmmjax.gravity: interaction list or tree overflow under an outer jit "
                        f"(far, near, candidate lists needed {[round(float(x), 2) for x in need]}"
                        f"[:3] x the capacity {capacity}; com tree {float(need[3]):.2f} x its "
                        f"slots at tree_depth {tree_depth}); call with "
                        f"capacity={capacity.grown_to(need)}"
                        + (f", tree_depth={tree_depth + 1}" if need[3] > 1 else ""))
            jax.debug.callback(_raise, overflow, needed)
            return acc, phi
        if not bool(overflow):
            if chosen_here and capacity != (learned_capacity or default_capacity(
                    walk, positions.shape[0], leaf_size)):
                # a start grown for a small theta serves the next call of any larger theta
                LEARNED_CAPACITIES.remember(key, (capacity, tree_depth))
            return acc, phi
        needed = np.asarray(needed)
        capacity = capacity.grown_to(needed[:3])
        if needed[3] > 1:
            tree_depth += 1
        LEARNED_CAPACITIES.remember(key, (capacity, tree_depth))
    raise RuntimeError(f"fmmjax.gravity: interaction lists still overflow at {capacity}"
                       + (f", tree_depth {tree_depth}" if split == "com" else ""))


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
