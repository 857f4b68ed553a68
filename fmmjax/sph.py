"""Smoothed-particle hydrodynamics on the gravity tree: density with h(rho), grad-h pressure
forces and artificial viscosity, as in PHANTOM (Price et al. 2018, PASA 35,
e031).

Kernel: the M4 cubic spline with support R_kern h = 2h,

    W(r, h) = w(q) / (pi h^3),  q = r / h,
    w(q) = 1 - 3/2 q^2 + 3/4 q^3 (q < 1),  1/4 (2 - q)^3 (1 <= q < 2),  0 otherwise.

Density and smoothing length are solved together (eq. 40):

    rho_i = sum_j m_j W(r_ij, h_i)   (self term included),   h_i = h_fact (m_i / rho_i)^(1/3),

by Newton-Raphson on f(h) = rho_sum(h) - m (h_fact / h)^3, every particle at once, under jit with
a convergence test. Omega_i = 1 - (dh/drho) sum_j m_j dW(r_ij, h_i)/dh is the grad-h term.

Accelerations (grad-h momentum equation with the barotropic EOS P = K rho^gamma, and the
artificial viscosity of PHANTOM with signal speed v_sig = alpha c_s + beta |v_ij . r_ij| (41)):

    a_i = - sum_j m_j [ (P_i + q_i) / (Omega_i rho_i^2) dW(r_ij, h_i)/dr
                      + (P_j + q_j) / (Omega_j rho_j^2) dW(r_ij, h_j)/dr ] r_ij / r,
    q_i = -1/2 rho_i v_sig,i (v_ij . r_ij / r)   when v_ij . r_ij < 0, else 0.

Every pair term is antisymmetric in (i, j), so SPH forces alone conserve momentum to round-off.

Neighbours come from the same kd-tree: the leaf pairs whose particles can lie within 2 h of each
other are the near list of the mutual walk at theta = 1 built with the search radii h_search
(test (5) with R_kern = 2). A neighbour list is valid only while every solved h_i <= h_search_i;
``density`` reports it, and the caller redoes the search with larger radii -- never silently.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .tree import DEFAULT_LEAF_SIZE, build_tree, from_slots, to_slots, tree_layout
from .validation import check_density_inputs, check_hydro_inputs, check_options
from .walks import WalkCapacity, mutual_walk

__all__ = ["H_FACT", "SPHParams", "DensityResult", "TreeDensity", "TreeHydro", "kernel_w",
           "kernel_dw", "neighbour_pairs", "solve_density", "hydro_pair_accelerations",
           "density_on_tree", "hydro_on_tree", "density", "hydro_accelerations", "sound_speed",
           "pressure", "DEFAULT_NEIGHBOUR_CAPACITY"]

DEFAULT_NEIGHBOUR_CAPACITY = WalkCapacity(64, 64, 128)  # near leaf pairs per leaf etc.

H_FACT = 1.2


class SPHParams(NamedTuple):
    """Physics parameters (traced): EOS P = K rho^gamma, viscosity alpha, beta, h_fact."""

    K: float = 1.0
    gamma: float = 2.0
    alpha_av: float = 1.0
    beta_av: float = 2.0
    h_fact: float = H_FACT


def kernel_w(q):
    """Dimensionless M4 kernel w(q) (W = w / (pi h^3)), support q < 2."""
    inner = 1.0 - 1.5 * q**2 + 0.75 * q**3
    outer = 0.25 * jnp.clip(2.0 - q, 0.0, None) ** 3
    return jnp.where(q < 1.0, inner, outer)


def kernel_dw(q):
    """dw/dq of the M4 kernel (dW/dr = dw/dq / (pi h^4))."""
    inner = -3.0 * q + 2.25 * q**2
    outer = -0.75 * jnp.clip(2.0 - q, 0.0, None) ** 2
    return jnp.where(q < 1.0, inner, outer)


def pressure(rho, params: SPHParams):
    return params.K * rho ** params.gamma


def sound_speed(rho, params: SPHParams):
    return jnp.sqrt(params.gamma * params.K * rho ** (params.gamma - 1.0))


def neighbour_pairs(tree, layout, capacity: WalkCapacity):
    """Leaf pairs (P, 2) (each unordered pair once, a == b for a leaf with itself), validity
    (P,), and the overflow flag/need of the list: the mutual walk at theta = 1, whose near list
    holds exactly the leaf pairs that fail r > s_a + s_b + 2 max(h_max^a, h_max^b)."""
    lists = mutual_walk(tree, layout, 1.0, capacity)
    return lists.near, lists.near_valid, lists.needed, lists.overflow


def _pair_blocks(pairs, valid, x, leaf_slots):
    """Slot indices (P, S) of both leaves of each pair and the separations (3 x (P, S, S)),
    dx = x_a[i] - x_b[j], with the radius r (P, S, S)."""
    s = leaf_slots
    a, b = pairs[:, 0], pairs[:, 1]
    idx_a = a[:, None] * s + jnp.arange(s)[None, :]
    idx_b = b[:, None] * s + jnp.arange(s)[None, :]
    xa, xb = x[idx_a], x[idx_b]
    dxs = [xa[:, :, None, k] - xb[:, None, :, k] for k in range(3)]
    r = jnp.sqrt(dxs[0] ** 2 + dxs[1] ** 2 + dxs[2] ** 2)
    return idx_a, idx_b, dxs, r


def _density_sums(h, x, m, slot_valid, pairs, pair_valid, leaf_slots):
    """Per slot: rho(h) = sum_j m_j W(r_ij, h_i) and its h-derivative sum_j m_j dW/dh."""
    idx_a, idx_b, _, r = _pair_blocks(pairs, pair_valid, x, leaf_slots)
    same = (pairs[:, 0] == pairs[:, 1])[:, None, None]
    mb = jnp.where(slot_valid[idx_b] & pair_valid[:, None], m[idx_b], 0.0)
    ma = jnp.where(slot_valid[idx_a] & pair_valid[:, None], m[idx_a], 0.0)

    def side(h_recv, r, m_src):
        # W and dW/dh = -(3 w + q w') / (pi h^4) for receiver smoothing lengths h_recv
        q = r / h_recv
        w, dw = kernel_w(q), kernel_dw(q)
        rho = m_src * w / (jnp.pi * h_recv**3)
        drho = -m_src * (3.0 * w + q * dw) / (jnp.pi * h_recv**4)
        return rho, drho

    ha = h[idx_a][:, :, None]
    hb = h[idx_b][:, None, :]
    rho_a, drho_a = side(ha, r, mb[:, None, :])
    rho_b, drho_b = side(hb, r, ma[:, :, None])
    # a self pair holds both orders of every particle pair and the i = j term once
    other = ~same
    rho_b = jnp.where(other, rho_b, 0.0)
    drho_b = jnp.where(other, drho_b, 0.0)
    n = x.shape[0]
    rho = jnp.zeros((n,), x.dtype).at[idx_a].add(rho_a.sum(2)).at[idx_b].add(rho_b.sum(1))
    drho = jnp.zeros((n,), x.dtype).at[idx_a].add(drho_a.sum(2)).at[idx_b].add(drho_b.sum(1))
    return rho, drho


class DensityResult(NamedTuple):
    """rho, h, omega (grad-h term) per slot (per particle once mapped back), converged flag;
    list_ok: every h <= h_search; iterations used."""

    rho: jax.Array
    h: jax.Array
    omega: jax.Array
    converged: jax.Array
    list_ok: jax.Array
    iterations: jax.Array


def solve_density(x, m, slot_valid, h_guess, h_search, pairs, pair_valid, leaf_slots,
                  h_fact=H_FACT, tol=1e-6, max_iter=50):
    """Newton-Raphson for h_i and rho_i on fixed neighbour pairs (per slot arrays).

    f(h) = rho_sum(h) - m (h_fact/h)^3, f' = drho_sum/dh + 3 m h_fact^3 / h^4 (the fixed-point step
    h_fact (m/rho_sum)^(1/3) where f' <= 0); a step is limited to a factor in [0.8, 1.2] (PHANTOM's
    safeguard); the iteration stops early once an h leaves its search radius and stops when |dh| / h < tol for every real
    particle. Padding slots keep h = 1 and rho = 1."""
    mm = jnp.where(slot_valid, m, 1.0)

    def step(state):
        h, _, it, _ = state
        rho, drho = _density_sums(h, x, m, slot_valid, pairs, pair_valid, leaf_slots)
        f = rho - mm * (h_fact / h) ** 3
        df = drho + 3.0 * mm * h_fact**3 / h**4
        # Newton where f' > 0 (always so near the root); where f' <= 0 (a guess far too large
        # for an edge particle) Newton would step the wrong way, so take the fixed-point step
        # h = h_fact (m / rho_sum)^(1/3), which always moves toward the root
        newton = h - f / jnp.where(df > 0, df, 1.0)
        fixed = h_fact * (mm / jnp.maximum(rho, jnp.finfo(x.dtype).tiny)) ** (1.0 / 3.0)
        h_new = jnp.clip(jnp.where(df > 0, newton, fixed), 0.8 * h, 1.2 * h)
        h_new = jnp.where(slot_valid, h_new, h)
        change = jnp.max(jnp.where(slot_valid, jnp.abs(h_new - h) / h, 0.0))
        outgrown = jnp.any(slot_valid & (h_new > h_search))
        return h_new, change, it + 1, outgrown

    def cond(state):
        # stop as soon as an h leaves its search radius: its neighbours are incomplete, the
        # caller redoes the search from this h (iterating on would run h away, e.g. for a lone
        # outer particle that sees only itself)
        _, change, it, outgrown = state
        return (change > tol) & (it < max_iter) & ~outgrown

    h0 = jnp.where(slot_valid, h_guess, 1.0)
    init = (h0, jnp.asarray(jnp.inf, x.dtype), jnp.asarray(0, jnp.int32),
            jnp.zeros((), bool))
    h, change, iterations, _ = jax.lax.while_loop(cond, step, init)
    rho, drho = _density_sums(h, x, m, slot_valid, pairs, pair_valid, leaf_slots)
    rho = jnp.where(slot_valid, rho, 1.0)
    # dh/drho = -h / (3 rho) for h = h_fact (m/rho)^(1/3)
    omega = 1.0 + h / (3.0 * rho) * drho
    list_ok = jnp.all(jnp.where(slot_valid, h <= h_search, True))
    return DensityResult(rho, h, jnp.where(slot_valid, omega, 1.0), change <= tol, list_ok,
                         iterations)


def hydro_pair_accelerations(x, v, m, slot_valid, rho, h, omega, pairs, pair_valid, leaf_slots,
                             params: SPHParams):
    """Pressure + viscosity accelerations (n_slots, 3) and the signal speed max_j v_sig,ij per
    slot (n_slots,), each leaf pair once and applied +-."""
    idx_a, idx_b, dxs, r = _pair_blocks(pairs, pair_valid, x, leaf_slots)
    same = (pairs[:, 0] == pairs[:, 1])[:, None, None]
    diag = jnp.eye(leaf_slots, dtype=bool)[None]
    live = (slot_valid[idx_a][:, :, None] & slot_valid[idx_b][:, None, :]
            & pair_valid[:, None, None] & ~(same & diag) & (r > 0))
    ra = jnp.where(live, r, 1.0)
    ha, hb = h[idx_a][:, :, None], h[idx_b][:, None, :]
    rho_a, rho_b = rho[idx_a][:, :, None], rho[idx_b][:, None, :]
    om_a, om_b = omega[idx_a][:, :, None], omega[idx_b][:, None, :]
    p_a, p_b = pressure(rho_a, params), pressure(rho_b, params)
    c_a, c_b = sound_speed(rho_a, params), sound_speed(rho_b, params)
    va, vb = v[idx_a], v[idx_b]
    dvs = [va[:, :, None, k] - vb[:, None, :, k] for k in range(3)]
    vr = (dvs[0] * dxs[0] + dvs[1] * dxs[1] + dvs[2] * dxs[2]) / ra  # v_ij . r_hat
    approaching = vr < 0
    vsig_a = params.alpha_av * c_a + params.beta_av * jnp.abs(vr)
    vsig_b = params.alpha_av * c_b + params.beta_av * jnp.abs(vr)
    q_a = jnp.where(approaching, -0.5 * rho_a * vsig_a * vr, 0.0)
    q_b = jnp.where(approaching, -0.5 * rho_b * vsig_b * vr, 0.0)
    dw_a = kernel_dw(ra / ha) / (jnp.pi * ha**4)
    dw_b = kernel_dw(ra / hb) / (jnp.pi * hb**4)
    coeff = ((p_a + q_a) / (om_a * rho_a**2) * dw_a + (p_b + q_b) / (om_b * rho_b**2) * dw_b)
    coeff = jnp.where(live, coeff / ra, 0.0)  # times r_ij gives the gradient direction
    mb = m[idx_b][:, None, :]
    ma = jnp.where(same, 0.0, m[idx_a][:, :, None])  # a self pair holds both directions
    n = x.shape[0]
    acc = jnp.zeros((n, 3), x.dtype)
    acc = acc.at[idx_a].add(jnp.stack([-jnp.sum(mb * coeff * d, axis=2) for d in dxs], -1))
    acc = acc.at[idx_b].add(jnp.stack([jnp.sum(ma * coeff * d, axis=1) for d in dxs], -1))
    # signal speed for the Courant condition (39): max over neighbours within 2h, both sides
    within_a = live & (r < 2.0 * ha)
    within_b = live & (r < 2.0 * hb)
    vs_a = jnp.max(jnp.where(within_a, vsig_a, 0.0), axis=2)
    vs_b = jnp.max(jnp.where(within_b, vsig_b, 0.0), axis=1)
    vsig = jnp.zeros((n,), x.dtype).at[idx_a].max(vs_a).at[idx_b].max(vs_b)
    vsig = jnp.maximum(vsig, sound_speed(rho, params))
    return acc, vsig


class TreeDensity(NamedTuple):
    """What :func:`density_on_tree` returns: the :class:`DensityResult` in particle order
    (rho, h, omega (N,), converged, list_ok, iterations), and the neighbour list's needed (3,)
    and overflow. Unless converged & list_ok & ~overflow, the result is incomplete and must be
    redone."""

    density: DensityResult
    needed: jax.Array
    overflow: jax.Array


@functools.partial(jax.jit, static_argnames=("leaf_size", "capacity"))
def density_on_tree(positions, masses, h_guess, search_factor, h_fact, *, leaf_size: int,
                    capacity: WalkCapacity) -> TreeDensity:
    """Density and h (eq. 40) with fixed capacities, for use inside a caller's ``jit``/``scan``:
    builds the tree with search radii h_search = search_factor * h_guess, takes the neighbour
    leaf pairs (:func:`neighbour_pairs`) and solves h and rho on them (:func:`solve_density`).
    positions (N, 3), masses (N,), h_guess (N,). Nothing is validated or retried here
    (:func:`density` does both); the caller checks the flags of the :class:`TreeDensity`."""
    n = positions.shape[0]
    layout = tree_layout(n, leaf_size)
    h_search = h_guess * search_factor
    tree = build_tree(positions, masses, h_search, leaf_size=leaf_size)
    pairs, pair_valid, needed, overflow = neighbour_pairs(tree, layout, capacity)
    x, m = to_slots(positions, tree), to_slots(masses, tree)
    res = solve_density(x, m, tree.valid, to_slots(h_guess, tree, 1.0),
                        to_slots(h_search, tree, 1.0), pairs, pair_valid, layout.leaf_slots,
                        h_fact=h_fact)
    in_order = res._replace(rho=from_slots(res.rho, tree, n), h=from_slots(res.h, tree, n),
                            omega=from_slots(res.omega, tree, n))
    return TreeDensity(in_order, needed, overflow)


def density(positions, masses, h_guess, *, h_fact: float = H_FACT, search_factor: float = 1.3,
            leaf_size: int = DEFAULT_LEAF_SIZE, capacity: WalkCapacity | None = None):
    """Densities rho (N,), smoothing lengths h (N,) with h = h_fact (m/rho)^(1/3) and the grad-h
    terms Omega (N,), from a first guess of h. Neighbour candidates are searched within
    2 * search_factor * h_guess; if a solved h exceeds that, or a list overflows, the search is
    redone with more room (a recompile for a list overflow); no result is clamped.

    Inputs are validated first (:func:`fmmjax.validation.check_density_inputs`: ValueError or
    TypeError naming the argument, before anything is compiled)."""
    check_density_inputs(positions, masses, h_guess, h_fact, search_factor)
    check_options(leaf_size=leaf_size)
    positions = jnp.asarray(positions)
    masses = jnp.asarray(masses, positions.dtype)
    h_guess = jnp.broadcast_to(jnp.asarray(h_guess, positions.dtype), masses.shape)
    capacity = capacity or DEFAULT_NEIGHBOUR_CAPACITY
    for _ in range(8):
        (rho, h, omega, converged, list_ok, iters), needed, overflow = density_on_tree(
            positions, masses, h_guess, search_factor, h_fact, leaf_size=leaf_size,
            capacity=capacity)
        if bool(overflow):
            capacity = capacity.grown_to(needed)
            continue
        if not bool(list_ok):
            h_guess = jnp.maximum(h_guess, h)
            continue
        if not bool(converged):
            raise RuntimeError(f"fmmjax.sph.density: h iteration did not converge in "
                               f"{int(iters)} Newton steps")
        return rho, h, omega
    raise RuntimeError("fmmjax.sph.density: neighbour search did not settle after 8 retries")


def hydro_accelerations(positions, velocities, masses, rho, h, omega, params: SPHParams, *,
                        leaf_size: int = DEFAULT_LEAF_SIZE, capacity: WalkCapacity | None = None):
    """Pressure and viscosity accelerations (N, 3) and signal speeds (N,) for given rho, h,
    Omega (from :func:`density`). Inputs are validated first
    (:func:`fmmjax.validation.check_hydro_inputs`, errors naming the argument)."""
    check_hydro_inputs(positions, velocities, masses, rho, h, omega, params)
    check_options(leaf_size=leaf_size)
    positions = jnp.asarray(positions)
    capacity = capacity or DEFAULT_NEIGHBOUR_CAPACITY
    for _ in range(8):
        acc, vsig, needed, overflow = hydro_on_tree(positions, jnp.asarray(velocities), masses,
                                                 rho, h, omega, params, leaf_size=leaf_size,
                                                 capacity=capacity)
        if not bool(overflow):
            return acc, vsig
        capacity = capacity.grown_to(needed)
    raise RuntimeError("fmmjax.sph.hydro_accelerations: neighbour lists still overflow")


class TreeHydro(NamedTuple):
    """What :func:`hydro_on_tree` returns: accelerations (N, 3), signal speeds (N,), and the
    neighbour list's needed (3,) and overflow (if set, the result is incomplete)."""

    acc: jax.Array
    vsig: jax.Array
    needed: jax.Array
    overflow: jax.Array


@functools.partial(jax.jit, static_argnames=("leaf_size", "capacity"))
def hydro_on_tree(positions, velocities, masses, rho, h, omega, params, *, leaf_size: int,
                  capacity: WalkCapacity) -> TreeHydro:
    """Pressure and viscosity accelerations with fixed capacities, for use inside a caller's
    ``jit``/``scan``: the tree built with the solved h, its neighbour leaf pairs and
    :func:`hydro_pair_accelerations`. Nothing is validated or retried here
    (:func:`hydro_accelerations` does both); the caller checks ``overflow``."""
    n = positions.shape[0]
    layout = tree_layout(n, leaf_size)
    tree = build_tree(positions, masses, h, leaf_size=leaf_size)
    pairs, pair_valid, needed, overflow = neighbour_pairs(tree, layout, capacity)
    dtype = positions.dtype

    def slots(vals, fill):
        return to_slots(vals.astype(dtype), tree, fill)

    acc, vsig = hydro_pair_accelerations(
        slots(positions, 0.0), slots(velocities, 0.0), slots(masses, 0.0), tree.valid,
        slots(rho, 1.0), slots(h, 1.0), slots(omega, 1.0), pairs, pair_valid,
        layout.leaf_slots, params)
    return TreeHydro(from_slots(acc, tree, n), from_slots(vsig, tree, n), needed, overflow)
