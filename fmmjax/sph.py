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

Neighbours come from the kd-tree as per-particle lists (:mod:`fmmjax.neighbours`): every j
with r_ij < 2 max(hs_i, hs_j) for search radii hs >= h, built once per evaluation and reused
by every Newton iteration (distances cached) and by the forces; the equation of state and the
sound speed are evaluated per particle. A list is valid only while every solved h_i <= hs_i;
the result reports it, and the search is redone with larger radii -- never silently
(:func:`sph_forces` inside the call, :func:`density` by a retry).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .neighbours import DEFAULT_NEIGHBOUR_CAPACITY, NeighbourCapacity, NeighbourList, neighbour_lists
from .green import squared_norm
from .sorting import ordered_by_group_and_key
from .tree import (DEFAULT_LEAF_SIZE, from_slots, permute_from_slots, permute_to_slots,
                   to_slots, tree_layout)
from .validation import check_density_inputs, check_hydro_inputs, check_options

__all__ = ["H_FACT", "SPHParams", "DensityResult", "TreeDensity", "TreeHydro", "SPHForces",
           "kernel_w", "kernel_dw", "neighbour_distances", "solve_density",
           "hydro_list_accelerations", "density_on_tree", "hydro_on_tree", "sph_forces",
           "sph_forces_cached", "NeighbourCache", "empty_neighbour_cache", "partner_displacements",
           "density", "hydro_accelerations", "sound_speed", "pressure",
           "adiabatic_pressure", "adiabatic_sound_speed", "pressure_and_sound_speed",
           "entropy_energy", "HydroRates",
           "velocity_gradients", "switch_alpha_loc", "switch_alpha_update", "softening_zeta",
           "CONDUCTIVITY_SPEEDS", "DEFAULT_NEIGHBOUR_CAPACITY"]

H_FACT = 1.2


class SPHParams(NamedTuple):
    """Physics parameters (traced): EOS P = K rho^gamma (barotropic runs; the adiabatic
    energy equation takes its initial u from this entropy), gamma, viscosity alpha_av (the
    constant alpha) and beta_av, h_fact; for the Cullen & Dehnen (2010) switch its bounds
    alpha_min, alpha_max (PHANTOM's ``alpha`` = 0 and ``alphamax`` = 1); alpha_u the
    artificial conductivity of the energy equation (PHANTOM's ``alphau`` = 1)."""

    K: float = 1.0
    gamma: float = 2.0
    alpha_av: float = 1.0
    beta_av: float = 2.0
    h_fact: float = H_FACT
    alpha_min: float = 0.0
    alpha_max: float = 1.0
    alpha_u: float = 1.0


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


def adiabatic_pressure(rho, u, gamma):
    """P = (gamma - 1) rho u: the ideal-gas equation of state of the energy equation."""
    return (gamma - 1.0) * rho * u


def adiabatic_sound_speed(u, gamma):
    """c_s = sqrt(gamma (gamma - 1) u) (adiabatic sound speed of the ideal gas)."""
    return jnp.sqrt(gamma * (gamma - 1.0) * jnp.maximum(u, 0.0))


def pressure_and_sound_speed(rho, u, params: SPHParams):
    """(P, c_s) per particle: barotropic K rho^gamma when ``u`` is None, else the ideal gas of
    the energy equation (:func:`adiabatic_pressure`, :func:`adiabatic_sound_speed`)."""
    if u is None:
        return pressure(rho, params), sound_speed(rho, params)
    return adiabatic_pressure(rho, u, params.gamma), adiabatic_sound_speed(u, params.gamma)


def entropy_energy(rho, params: SPHParams):
    """u = K rho^(gamma - 1) / (gamma - 1): the specific internal energy at which the ideal gas
    has the barotropic pressure K rho^gamma (the start of an adiabatic run from a polytrope)."""
    return params.K * rho ** (params.gamma - 1.0) / (params.gamma - 1.0)


class NeighbourDistances(NamedTuple):
    """The distances to each listed neighbour and its mass, 0 for unused entries, in the two
    tiers of a :class:`~fmmjax.neighbours.NeighbourList`: r, m (n_pad, K) and, for the spill
    rows spill_rows (R,), spill_r, spill_m (R, K_x); spill_live (R,): the spill rows in use
    (the used rows come first, :func:`~fmmjax.neighbours.neighbour_lists`)."""

    r: jax.Array
    m: jax.Array
    spill_rows: jax.Array
    spill_r: jax.Array
    spill_m: jax.Array
    spill_live: jax.Array


ROWS_PER_CHUNK = 1024  # target rows of one pass over the lists: (rows, K) temporaries in cache


def _row_chunk(n_rows: int) -> int:
    """Rows per chunk of a pass over (n_rows, K) lists: n_rows halved while above
    ROWS_PER_CHUNK and even (slot counts are leaves x leaf size with a power-of-two leaf
    count, so this divides them); n_rows itself when it cannot be halved."""
    b = n_rows
    while b > ROWS_PER_CHUNK and b % 2 == 0:
        b //= 2
    return b


def _over_row_chunks(block, *per_row):
    """``block(rows, *per_row)`` over the rows of the lists in chunks of :func:`_row_chunk`
    rows (a ``lax.map``): per_row arrays (n, K) (indices, flags, cached distances), rows the
    chunk's row numbers (B,); the outputs, each (B, ...) per chunk, concatenated to (n, ...).
    The same arithmetic per entry as one pass over all rows; at N = 1e4 (K = 128) a pass's
    (n, K) temporaries are 10 MB each, past the caches, where a chunk's are 1 MB
    (ARCHITECTURE.md, "SPH passes in row chunks")."""
    n = per_row[0].shape[0]
    b = _row_chunk(n)
    if b == n:
        return block(jnp.arange(n), *per_row)
    rows = jnp.arange(n).reshape(n // b, b)
    out = jax.lax.map(lambda a: block(*a),
                      (rows,) + tuple(a.reshape(n // b, b, *a.shape[1:]) for a in per_row))
    return jax.tree.map(lambda o: o.reshape(n, *o.shape[2:]), out)


SPILL_BATCH = 64  # spill rows per batch of a pass over the spill tier


def _over_spill_rows(block, rows, live, *per_row):
    """``block(rows_b, *per_row_b)`` over the spill rows ``rows`` (R,) in batches of
    SPILL_BATCH rows (a ``lax.scan``), per_row arrays (R, K_x); a batch with no ``live`` row
    (R,) bool -- the unused rows after the used ones -- is skipped (``lax.cond`` on the
    batch-wide predicate of :func:`fmmjax.solver.any_in_batch`) and gives zeros, which is what
    its masked entries give. The spill tier is sized for a start's transient (R = n_pad / 8
    rows of K_x = 192); a settled star fills a few of its rows (measured at N = 1e4: 0.15% of
    its entries), so a pass over all of it cost about as much as the dense tier's density
    sums. Outputs (R, ...)."""
    from .solver import _chunked, any_in_batch

    r = rows.shape[0]
    rows_b, live_b, *per_row_b = _chunked((rows, live) + per_row, SPILL_BATCH)
    shapes = jax.eval_shape(block, rows_b[0], *(a[0] for a in per_row_b))

    def one(carry, xs):
        rows_i, live_i, *rest = xs
        out = jax.lax.cond(any_in_batch(live_i), lambda: block(rows_i, *rest),
                           lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes))
        return carry, out

    _, out = jax.lax.scan(one, None, (rows_b, live_b, *per_row_b))
    return jax.tree.map(lambda o: o.reshape((-1,) + o.shape[2:])[:r], out)


def _row_sums(h, r, m_neighbours):
    """Per row: sum_j m_j w(q) and sum_j m_j (3 w + q w') with q = r / h (row's h)."""
    q = r / h[:, None]
    w, dw = kernel_w(q), kernel_dw(q)
    return jnp.sum(m_neighbours * w, axis=1), jnp.sum(m_neighbours * (3.0 * w + q * dw), axis=1)


def _density_sums(h, dist: NeighbourDistances, m_self):
    """Per slot: rho(h) = sum_j m_j W(r_ij, h_i) (self term m_i W(0, h_i) included) and its
    h-derivative sum_j m_j dW/dh with dW/dh = -(3 w + q w') / (pi h^4), from the cached
    neighbour distances and masses (both tiers; the spill rows' sums added to their slots)."""
    w_sum, dw_sum = _over_row_chunks(lambda rows, r, mm: _row_sums(h[rows], r, mm), dist.r,
                                     dist.m)
    w_spill, dw_spill = _over_spill_rows(lambda rows, r, mm: _row_sums(h[rows], r, mm),
                                         dist.spill_rows, dist.spill_live, dist.spill_r,
                                         dist.spill_m)
    w_sum = w_sum.at[dist.spill_rows].add(w_spill)
    dw_sum = dw_sum.at[dist.spill_rows].add(dw_spill)
    rho = (m_self + w_sum) / (jnp.pi * h**3)
    drho = -(3.0 * m_self + dw_sum) / (jnp.pi * h**4)
    return rho, drho


def neighbour_distances(x, m, lists: NeighbourList) -> NeighbourDistances:
    """The distances to each listed neighbour and its mass, 0 for unused entries, for both
    tiers of the lists: computed once per neighbour list, reused by every Newton iteration."""
    def block(rows, idx, ok):
        d = x[rows][:, None, :] - x[idx]
        r = jnp.sqrt(squared_norm(d))
        return jnp.where(ok, r, 0.0), jnp.where(ok, m[idx], 0.0)

    r, mm = _over_row_chunks(block, lists.index, lists.valid)
    live = jnp.any(lists.spill_valid, axis=1)
    r_spill, m_spill = _over_spill_rows(block, lists.spill_rows, live, lists.spill_index,
                                        lists.spill_valid)
    return NeighbourDistances(r, mm, lists.spill_rows, r_spill, m_spill, live)


class DensityResult(NamedTuple):
    """rho, h, omega (grad-h term) per slot (per particle once mapped back), converged flag;
    list_ok: every h <= h_search; iterations used."""

    rho: jax.Array
    h: jax.Array
    omega: jax.Array
    converged: jax.Array
    list_ok: jax.Array
    iterations: jax.Array


def softening_zeta(x, m, slot_valid, rho, h, lists: NeighbourList):
    """The gravitational grad-h term of adaptive softening (Price & Monaghan 2007, MNRAS 374,
    1347, eqs. 24-27), per slot (n_pad,):

        zeta_i = (dh/drho)_i sum_j m_j d phi(r_ij, h_i) / dh,   dh/drho = -h / (3 rho),

    with phi(r, h) = phi~(q) / h the M4 softened potential (the self term j = i included), so
    d phi / dh = -(phi~(q) + q F(q)) / h^2 (0 beyond q = 2). With it the softened gravity of
    particles whose h changes conserves energy (:func:`hydro_list_accelerations`'s ``zeta``)."""
    from .green import spline_force_kernel, spline_potential_kernel

    dist = neighbour_distances(x, m, lists)

    def rows(hh, r, mm):
        q = r / hh[:, None]
        dphidh = -(spline_potential_kernel(q) + q * spline_force_kernel(q)) / hh[:, None] ** 2
        return jnp.sum(jnp.where(mm > 0, mm * dphidh, 0.0), axis=1)

    total = _over_row_chunks(lambda rr, r, mm: rows(h[rr], r, mm), dist.r, dist.m)
    spill = _over_spill_rows(lambda rr, r, mm: rows(h[rr], r, mm), dist.spill_rows,
                             dist.spill_live, dist.spill_r, dist.spill_m)
    total = total.at[dist.spill_rows].add(spill)
    self_term = -spline_potential_kernel(jnp.zeros((), x.dtype)) / h**2  # phi~(0) = -7/5
    zeta = -h / (3.0 * rho) * (total + jnp.where(slot_valid, m, 0.0) * self_term)
    return jnp.where(slot_valid, zeta, 0.0)


def solve_density(x, m, slot_valid, h_guess, h_search, lists: NeighbourList, h_fact=H_FACT,
                  tol=1e-6, max_iter=50):
    """Newton-Raphson for h_i and rho_i (eq. 40) on fixed neighbour lists (per slot arrays).

    f(h) = rho_sum(h) - m (h_fact/h)^3, f' = drho_sum/dh + 3 m h_fact^3 / h^4 (the fixed-point step
    h_fact (m/rho_sum)^(1/3) where f' <= 0); a step is limited to a factor in [0.8, 1.2] (PHANTOM's
    safeguard). rho_i depends on h_i alone, so each particle iterates on its own: one whose h
    leaves its search radius is frozen at that h (its list is incomplete; iterating on could
    run h away, e.g. for a lone outer particle that sees only itself) and the others go on,
    until |dh| / h < tol for every real particle not frozen. The caller searches again from the
    frozen h, all of them at once (stopping every particle at the first one that left, as
    before the tenth session, needed one search per successive leaver: the N = 3e4 star's first
    evaluation used all six it was allowed, with the freeze four). The distances to the listed
    neighbours are computed once (:func:`neighbour_distances`); an iteration is one elementwise
    pass over (n_pad, K) and the spill rows (R, K_x). Padding slots keep h = 1 and rho = 1."""
    mm = jnp.where(slot_valid, m, 1.0)
    m_self = jnp.where(slot_valid, m, 0.0)
    dist = neighbour_distances(x, m, lists)

    def step(state):
        h, _, it, frozen = state
        rho, drho = _density_sums(h, dist, m_self)
        f = rho - mm * (h_fact / h) ** 3
        df = drho + 3.0 * mm * h_fact**3 / h**4
        # Newton where f' > 0 (always so near the root); where f' <= 0 (a guess far too large
        # for an edge particle) Newton would step the wrong way, so take the fixed-point step
        # h = h_fact (m / rho_sum)^(1/3), which always moves toward the root
        newton = h - f / jnp.where(df > 0, df, 1.0)
        fixed = h_fact * (mm / jnp.maximum(rho, jnp.finfo(x.dtype).tiny)) ** (1.0 / 3.0)
        h_new = jnp.clip(jnp.where(df > 0, newton, fixed), 0.8 * h, 1.2 * h)
        h_new = jnp.where(slot_valid & ~frozen, h_new, h)
        left = slot_valid & (h_new > h_search)  # sticky: a frozen h stays outside its radius
        change = jnp.max(jnp.where(slot_valid & ~left, jnp.abs(h_new - h) / h, 0.0))
        return h_new, change, it + 1, left

    def cond(state):
        _, change, it, _ = state
        return (change > tol) & (it < max_iter)

    h0 = jnp.where(slot_valid, h_guess, 1.0)
    init = (h0, jnp.asarray(jnp.inf, x.dtype), jnp.asarray(0, jnp.int32),
            jnp.zeros(h0.shape, bool))
    h, change, iterations, _ = jax.lax.while_loop(cond, step, init)
    rho, drho = _density_sums(h, dist, m_self)
    rho = jnp.where(slot_valid, rho, 1.0)
    # dh/drho = -h / (3 rho) for h = h_fact (m/rho)^(1/3)
    omega = 1.0 + h / (3.0 * rho) * drho
    list_ok = jnp.all(jnp.where(slot_valid, h <= h_search, True))
    return DensityResult(rho, h, jnp.where(slot_valid, omega, 1.0), change <= tol, list_ok,
                         iterations)


def _hydro_side(p, q, omega, rho, dw):
    """One particle's half of a pair's pressure + viscosity coefficient,
    (P + q) / (Omega rho^2) dW/dr: the same arithmetic for the row's particle and for the
    neighbour, so a pair's coefficient is bitwise the same in both particles' rows."""
    return (p + q) / (omega * rho**2) * dw


class HydroRates(NamedTuple):
    """What :func:`hydro_list_accelerations` returns per slot: accelerations (n_pad, 3), signal
    speeds (n_pad,) for the Courant condition, and du/dt (n_pad,) (None without an energy
    equation)."""

    acc: jax.Array
    vsig: jax.Array
    dudt: jax.Array | None


CONDUCTIVITY_SPEEDS = ("projected", "pressure")


def hydro_list_accelerations(x, v, m, slot_valid, rho, h, omega, lists: NeighbourList,
                             params: SPHParams, u=None, alpha=None,
                             conductivity_speed: str = "projected", zeta=None) -> HydroRates:
    """Pressure + viscosity accelerations (n_pad, 3), signal speeds (n_pad,) and, with ``u``,
    the energy equation's du/dt (n_pad,) per slot, gathered receiver by receiver over the
    neighbour lists (both tiers; every pair is evaluated in both particles' rows from the same
    operands by the same arithmetic, so a_ij m_i = -a_ji m_j up to the rounding of the row
    sums). The equation of state and the sound speed are evaluated per particle and gathered.

    ``u`` None: barotropic, P = K rho^gamma. ``u`` (n_pad,): the ideal gas P = (gamma - 1) rho u
    and PHANTOM's energy equation (Price et al. 2018, PASA 35, e031, eqs. 35, 40-42), with
    F_ij = dW/dr (<= 0) and v_r = v_ij . r_hat_ij,

        du_i/dt = sum_j m_j (P_i + q_i) / (Omega_i rho_i^2) v_r F_ij(h_i)        (PdV + shock)
                + sum_j m_j alpha_u v_sig^u (u_i - u_j) 1/2 [F_ij(h_i) / (Omega_i rho_i)
                                                           + F_ij(h_j) / (Omega_j rho_j)],

    v_sig^u = |v_r| (PHANTOM's choice with self-gravity, ``conductivity_speed="projected"``) or
    sqrt(|P_i - P_j| / rho_avg) (``"pressure"``, without gravity). The pair terms make
    sum_i m_i (v_i . a_i + du_i/dt) = 0: the hydro conserves total energy (tested).
    ``alpha`` None: the constant params.alpha_av; (n_pad,): each particle's own alpha (the
    viscosity switch) in its own half of the pair, v_sig,i = alpha_i c_i + beta |v_r|. The
    signal speed for the time step is max over the neighbours within 2 h_i of
    alpha_av c_i + beta |v_r| (constant alpha) or, with the switch, PHANTOM's
    max(c_i - beta v_r, 0) (its max(alpha, 1) factor is 1 for alpha <= alpha_max = 1), and at
    least c_i.

    ``zeta`` (n_pad,), from :func:`softening_zeta`: adds the gravitational grad-h term of
    adaptive softening to the accelerations (Price & Monaghan 2007, eq. 27; PHANTOM's
    ``gradsoft``), -sum_j m_j 1/2 [zeta_i F_ij(h_i) / Omega_i + zeta_j F_ij(h_j) / Omega_j]
    r_hat_ij, antisymmetric like the rest (the tree's softened forces are the other part)."""
    if conductivity_speed not in CONDUCTIVITY_SPEEDS:
        raise ValueError(f"conductivity_speed must be one of {CONDUCTIVITY_SPEEDS}, "
                         f"got {conductivity_speed!r}")
    p_all, c_all = pressure_and_sound_speed(rho, u, params)

    def block(rows, idx, ok):
        """(acc (B, 3), vsig (B,), dudt (B,) or None) of the rows ``rows`` (B,) from their
        entries (B, W)."""
        def mine(f):
            return f[rows][:, None]
        dxs = [mine(x[:, k]) - x[idx, k] for k in range(3)]
        r = jnp.sqrt(dxs[0] ** 2 + dxs[1] ** 2 + dxs[2] ** 2)
        live = ok & (r > 0)
        ra = jnp.where(live, r, 1.0)
        dvs = [mine(v[:, k]) - v[idx, k] for k in range(3)]
        vr = (dvs[0] * dxs[0] + dvs[1] * dxs[1] + dvs[2] * dxs[2]) / ra  # v_ij . r_hat
        approaching = vr < 0

        def side(p, c, rho_, om, hh, al):
            vsig = al * c + params.beta_av * jnp.abs(vr)
            q = jnp.where(approaching, -0.5 * rho_ * vsig * vr, 0.0)
            dw = kernel_dw(ra / hh) / (jnp.pi * hh**4)
            return _hydro_side(p, q, om, rho_, dw), vsig, dw

        h_i = mine(h)
        al_i = params.alpha_av if alpha is None else mine(alpha)
        al_j = params.alpha_av if alpha is None else alpha[idx]
        c_i, rho_i, om_i = mine(c_all), mine(rho), mine(omega)
        coeff_i, vsig_i, dw_i = side(mine(p_all), c_i, rho_i, om_i, h_i, al_i)
        coeff_j, _, dw_j = side(p_all[idx], c_all[idx], rho[idx], omega[idx], h[idx], al_j)
        pair = coeff_i + coeff_j
        if zeta is not None:  # gravity's grad-h term, 1/2 zeta F / Omega from each side
            pair = pair + 0.5 * (mine(zeta) * dw_i / om_i + zeta[idx] * dw_j / omega[idx])
        coeff = jnp.where(live, pair / ra, 0.0)  # times r_ij: the gradient
        mj = m[idx]
        acc = jnp.stack([-jnp.sum(mj * coeff * d, axis=1) for d in dxs], -1)
        if alpha is not None:  # PHANTOM's signal speed for the time step
            vsig_i = jnp.maximum(c_i - params.beta_av * vr, 0.0)
        # signal speed for the Courant condition (39): max over the neighbours within 2 h_i
        vsig = jnp.max(jnp.where(live & (r < 2.0 * h_i), vsig_i, 0.0), axis=1)
        if u is None:
            return acc, vsig, None
        # PdV work and shock heating: the row particle's own half of the pair coefficient
        heat = jnp.sum(jnp.where(live, mj * coeff_i * vr, 0.0), axis=1)
        if conductivity_speed == "projected":
            vsig_u = jnp.abs(vr)
        else:
            vsig_u = jnp.sqrt(jnp.abs(mine(p_all) - p_all[idx]) * 2.0 / (rho_i + rho[idx]))
        kern = 0.5 * (dw_i / (om_i * rho_i) + dw_j / (omega[idx] * rho[idx]))
        conduct = jnp.sum(jnp.where(live, mj * params.alpha_u * vsig_u * (mine(u) - u[idx])
                                    * kern, 0.0), axis=1)
        return acc, vsig, heat + conduct

    acc, vsig, dudt = _over_row_chunks(block, lists.index, lists.valid)
    acc_spill, vsig_spill, dudt_spill = _over_spill_rows(
        block, lists.spill_rows, jnp.any(lists.spill_valid, axis=1), lists.spill_index,
        lists.spill_valid)
    acc = acc.at[lists.spill_rows].add(acc_spill)
    vsig = jnp.maximum(vsig.at[lists.spill_rows].max(vsig_spill), c_all)
    if dudt is not None:
        dudt = jnp.where(slot_valid, dudt.at[lists.spill_rows].add(dudt_spill), 0.0)
    return HydroRates(jnp.where(slot_valid[:, None], acc, 0.0), vsig, dudt)


def velocity_gradients(x, v, a, m, slot_valid, rho, h, lists: NeighbourList):
    """The velocity and acceleration gradients (n_pad, 3, 3), [i, c, b] = d v_c / d x_b at
    particle i, by the exact linear gradient of PHANTOM's Cullen & Dehnen switch (Price et al.
    2018, section 2.2.9; dens.F90): with nabla_i W_ij = F_ij(h_i) r_hat_ij over the neighbours
    within 2 h_i,

        D_cb = sum_j m_j (v_j - v_i)_c (nabla_i W_ij)_b,  R_eb = sum_j m_j (x_j - x_i)_e
        (nabla_i W_ij)_b,   grad v = D R^-1,

    exact for a linear field (tested). Where R is singular (fewer than three neighbours out
    of a plane) the plain estimate D / rho_i is used, as PHANTOM does."""

    def block(rows, idx, ok):
        def mine(f):
            return f[rows][:, None]
        dxs = jnp.stack([x[idx, k] - mine(x[:, k]) for k in range(3)], -1)  # x_j - x_i
        r = jnp.sqrt(squared_norm(dxs))
        live = ok & (r > 0)
        ra = jnp.where(live, r, 1.0)
        hh = mine(h)
        # nabla_i W_ij = F (x_i - x_j) / r
        g = jnp.where(live, -m[idx] * kernel_dw(ra / hh) / (jnp.pi * hh**4) / ra, 0.0)
        dv = jnp.stack([v[idx, k] - mine(v[:, k]) for k in range(3)], -1)
        da = jnp.stack([a[idx, k] - mine(a[:, k]) for k in range(3)], -1)
        gx = g[..., None] * dxs  # m_j nabla_i W (B, W, 3)
        return (jnp.einsum("bwc,bwe->bce", dv, gx), jnp.einsum("bwc,bwe->bce", da, gx),
                jnp.einsum("bwc,bwe->bce", dxs, gx))

    d_v, d_a, r_mat = _over_row_chunks(block, lists.index, lists.valid)
    sv, sa, sr = _over_spill_rows(block, lists.spill_rows, jnp.any(lists.spill_valid, axis=1),
                                  lists.spill_index, lists.spill_valid)
    d_v = d_v.at[lists.spill_rows].add(sv)
    d_a = d_a.at[lists.spill_rows].add(sa)
    r_mat = r_mat.at[lists.spill_rows].add(sr)
    det = jnp.linalg.det(r_mat)
    scale = (jnp.trace(r_mat, axis1=1, axis2=2) / 3.0) ** 3
    good = slot_valid & (jnp.abs(det) > 1e-8 * jnp.abs(scale)) & (scale != 0)
    eye = jnp.eye(3, dtype=x.dtype)
    r_safe = jnp.where(good[:, None, None], r_mat, eye)
    r_inv = jnp.linalg.inv(r_safe)
    plain = 1.0 / jnp.where(slot_valid, rho, 1.0)[:, None, None]
    grad_v = jnp.where(good[:, None, None], d_v @ r_inv, d_v * plain)
    grad_a = jnp.where(good[:, None, None], d_a @ r_inv, d_a * plain)
    zero = jnp.zeros_like(grad_v)
    return (jnp.where(slot_valid[:, None, None], grad_v, zero),
            jnp.where(slot_valid[:, None, None], grad_a, zero))


def switch_alpha_loc(grad_v, grad_a, c, h, params: SPHParams):
    """The Cullen & Dehnen (2010) local viscosity alpha_loc (n,) as PHANTOM sets it
    (shock_capturing.f90): with d(div v)/dt = div a - sum_cb (dv_c/dx_b)(dv_b/dx_c) (the
    Lagrangian derivative of div v) and the limiter xi = max(-div v, 0)^2 /
    (max(-div v, 0)^2 + |curl v|^2) (1 where both vanish),

        alpha_loc = clip(10 h^2 xi max(-d(div v)/dt, 0) / c^2, alpha_min, alpha_max)

    (alpha_min where c^2 is below the dtype's epsilon). grad_v, grad_a (n, 3, 3) from
    :func:`velocity_gradients`, c sound speeds and h (n,)."""
    div_v = jnp.trace(grad_v, axis1=1, axis2=2)
    div_a = jnp.trace(grad_a, axis1=1, axis2=2)
    ddivv = div_a - jnp.einsum("ncb,nbc->n", grad_v, grad_v)
    curl = jnp.stack([grad_v[:, 2, 1] - grad_v[:, 1, 2], grad_v[:, 0, 2] - grad_v[:, 2, 0],
                      grad_v[:, 1, 0] - grad_v[:, 0, 1]], -1)
    fac = jnp.maximum(-div_v, 0.0) ** 2
    shear = jnp.sum(curl * curl, axis=-1)
    eps = jnp.finfo(grad_v.dtype).eps
    xi = jnp.where(fac + shear > eps, fac / jnp.where(fac + shear > eps, fac + shear, 1.0), 1.0)
    source = 10.0 * h**2 * xi * jnp.maximum(-ddivv, 0.0)
    c2 = c * c
    loc = jnp.clip(source / jnp.where(c2 > eps, c2, 1.0), params.alpha_min, params.alpha_max)
    return jnp.where(c2 > eps, loc, params.alpha_min)


def switch_alpha_update(alpha, alpha_loc, c, h, dt):
    """PHANTOM's step of each particle's viscosity alpha (step_leapfrog.f90): alpha jumps to
    alpha_loc where alpha < alpha_loc, else decays toward it on the time tau = h / (0.1 c_s),
    integrated implicitly: alpha <- (alpha + dt alpha_loc / tau) / (1 + dt / tau)."""
    decay = 0.1 * c / h
    decayed = (alpha + dt * alpha_loc * decay) / (1.0 + dt * decay)
    return jnp.where(alpha < alpha_loc, alpha_loc, decayed)


class TreeDensity(NamedTuple):
    """What :func:`density_on_tree` returns: the :class:`DensityResult` in particle order
    (rho, h, omega (N,), converged, list_ok, iterations), and the neighbour lists' needed (8,)
    and overflow. Unless converged & list_ok & ~overflow, the result is incomplete and must be
    redone."""

    density: DensityResult
    needed: jax.Array
    overflow: jax.Array


def _density_attempt(positions, masses, h_start, h_search, h_fact, leaf_size, capacity):
    """Tree and neighbour lists for the search radii h_search (N,), then the h solve from
    h_start: (tree, lists, slot positions, slot masses, DensityResult in slot order)."""
    tree, lists = neighbour_lists(positions, masses, h_search, leaf_size=leaf_size,
                                  capacity=capacity)
    x, m = to_slots(positions, tree), to_slots(masses, tree)
    res = solve_density(x, m, tree.valid, to_slots(h_start, tree, 1.0),
                        to_slots(h_search, tree, 1.0), lists, h_fact=h_fact)
    return tree, lists, x, m, res


def _in_particle_order(res: DensityResult, perm, n: int) -> DensityResult:
    """The per-slot fields of ``res`` back in particle order (``perm``: the slot order)."""
    return res._replace(rho=permute_from_slots(res.rho, perm, n),
                        h=permute_from_slots(res.h, perm, n),
                        omega=permute_from_slots(res.omega, perm, n))


@functools.partial(jax.jit, static_argnames=("leaf_size", "capacity"))
def density_on_tree(positions, masses, h_guess, search_factor, h_fact, *, leaf_size: int,
                    capacity: NeighbourCapacity) -> TreeDensity:
    """Density and h (eq. 40) with fixed capacities, for use inside a caller's ``jit``/``scan``:
    builds the tree with search radii h_search = search_factor * h_guess, its neighbour lists
    (:func:`fmmjax.neighbours.neighbour_lists`) and solves h and rho on them
    (:func:`solve_density`). positions (N, 3), masses (N,), h_guess (N,). Nothing is validated
    or retried here (:func:`density` does both); the caller checks the flags."""
    tree, lists, _, _, res = _density_attempt(positions, masses, h_guess,
                                              h_guess * search_factor, h_fact, leaf_size,
                                              capacity)
    return TreeDensity(_in_particle_order(res, tree.perm, positions.shape[0]), lists.needed,
                       lists.overflow)


def density(positions, masses, h_guess, *, h_fact: float = H_FACT, search_factor: float = 1.3,
            leaf_size: int = DEFAULT_LEAF_SIZE, capacity: NeighbourCapacity | None = None):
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
                        leaf_size: int = DEFAULT_LEAF_SIZE,
                        capacity: NeighbourCapacity | None = None):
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
    neighbour lists' needed (8,) and overflow (if set, the result is incomplete)."""

    acc: jax.Array
    vsig: jax.Array
    needed: jax.Array
    overflow: jax.Array


def _hydro_in_slots(perm, slot_valid, lists, positions, velocities, masses, rho, h, omega,
                    params, u=None, alpha=None, conductivity_speed="projected",
                    zeta=None) -> HydroRates:
    """:func:`hydro_list_accelerations` from particle-order inputs, in the slot order ``perm``
    of the lists; returns the :class:`HydroRates` per slot."""
    dtype = positions.dtype

    def slots(vals, fill):
        return None if vals is None else permute_to_slots(vals.astype(dtype), perm, fill)

    return hydro_list_accelerations(
        slots(positions, 0.0), slots(velocities, 0.0), slots(masses, 0.0), slot_valid,
        slots(rho, 1.0), slots(h, 1.0), slots(omega, 1.0), lists, params, slots(u, 0.0),
        slots(alpha, 0.0), conductivity_speed, zeta)


@functools.partial(jax.jit, static_argnames=("leaf_size", "capacity"))
def hydro_on_tree(positions, velocities, masses, rho, h, omega, params, *, leaf_size: int,
                  capacity: NeighbourCapacity) -> TreeHydro:
    """Pressure and viscosity accelerations with fixed capacities, for use inside a caller's
    ``jit``/``scan``: the tree built with the solved h, its neighbour lists and
    :func:`hydro_list_accelerations`. Nothing is validated or retried here
    (:func:`hydro_accelerations` does both); the caller checks ``overflow``."""
    n = positions.shape[0]
    tree, lists = neighbour_lists(positions, masses, h, leaf_size=leaf_size, capacity=capacity)
    acc, vsig, _ = _hydro_in_slots(tree.perm, tree.valid, lists, positions, velocities,
                                   masses, rho, h, omega, params)
    return TreeHydro(from_slots(acc, tree, n), from_slots(vsig, tree, n), lists.needed,
                     lists.overflow)


class SPHForces(NamedTuple):
    """What :func:`sph_forces` returns, in particle order: accelerations (N, 3), signal speeds
    (N,), rho, h, omega (N,); converged (the h iteration met its tolerance), list_ok (every
    solved h inside its search radius), the neighbour lists' needed (8,) and overflow, the
    number of neighbour searches used (1 unless an h outgrew its radius); du/dt (N,) with an
    energy equation and the switch's alpha_loc (N,) with per-particle alpha (else None)."""

    acc: jax.Array
    vsig: jax.Array
    rho: jax.Array
    h: jax.Array
    omega: jax.Array
    converged: jax.Array
    list_ok: jax.Array
    needed: jax.Array
    overflow: jax.Array
    searches: jax.Array
    dudt: jax.Array | None = None
    alpha_loc: jax.Array | None = None


@functools.partial(jax.jit, static_argnames=("leaf_size", "capacity", "max_searches",
                                             "conductivity_speed", "softening_grad_h"))
def sph_forces(positions, velocities, masses, h_guess, params: SPHParams, search_factor, *,
               leaf_size: int, capacity: NeighbourCapacity, max_searches: int = 6, u=None,
               alpha=None, acc_prev=None, conductivity_speed: str = "projected",
               softening_grad_h: bool = False) -> SPHForces:
    """Density + h, then pressure and viscosity forces, from ONE tree and ONE neighbour list
    per evaluation (PHANTOM's one ``getneigh`` per leaf serving density and force): the search
    of :func:`sph_forces_cached` from an empty cache (radii search_factor * h_guess, redone
    inside the call when an h leaves its radius or a list overflows, at most ``max_searches``
    searches; the flags say whether it settled). The hydro forces use the final lists: they
    hold every j with r < 2 max(h_i, h_j) because h <= h_search. positions, velocities (N, 3),
    masses, h_guess (N,); jit-able and vmap-able; nothing is validated here. ``u``, ``alpha``,
    ``acc_prev``, ``conductivity_speed``, ``softening_grad_h``: the energy equation, the
    viscosity switch and gravity's grad-h term, as in :func:`sph_forces_cached`."""
    empty = empty_neighbour_cache(positions.shape[0], leaf_size, capacity, positions.dtype)
    forces, _ = sph_forces_cached(positions, velocities, masses, h_guess, params,
                                  search_factor, empty, leaf_size=leaf_size, capacity=capacity,
                                  max_searches=max_searches, u=u, alpha=alpha,
                                  acc_prev=acc_prev, conductivity_speed=conductivity_speed,
                                  softening_grad_h=softening_grad_h)
    return forces


class NeighbourCache(NamedTuple):
    """Neighbour lists kept from one evaluation to the next (a Verlet list with a skin, as
    jax-md's ``partition``): the slot order they were built in (perm (n_pad,), slot_valid
    (n_pad,)), the lists (index, valid (n_pad, K)), the search radii h_search (N,) and the
    positions x_ref (N, 3) they were built at.

    Reuse is exact: a pair missing from the lists was at r_ref >= 2 max(hs_i, hs_j); with
    displacements d_k = |x_k - x_ref,k| since then, r >= r_ref - d_i - d_j, so the lists still
    hold every pair with r < 2 max(h_i, h_j) while, for the particle i of the pair with the
    larger h, 2 h_i + d_i + d_j <= 2 hs_i. It is enough that every i has
    h_i <= hs_i - (d_i + D_i) / 2 with D_i = max {d_j : h_j <= h_i}, the largest displacement
    among the particles of h at most its own (:func:`partner_displacements`; the fast particles
    of a star are its outer ones, of large h, so D_i of an inner particle leaves them out). The
    h solve on cached lists uses those radii with D from the h it starts from, and the solved h
    are checked against the radii with D from themselves; an h beyond either triggers a new
    search."""

    perm: jax.Array
    slot_valid: jax.Array
    index: jax.Array
    valid: jax.Array
    spill_rows: jax.Array
    spill_index: jax.Array
    spill_valid: jax.Array
    h_search: jax.Array
    x_ref: jax.Array

    def lists(self, needed=None, overflow=None) -> NeighbourList:
        """The cached lists as a :class:`~fmmjax.neighbours.NeighbourList`."""
        return NeighbourList(self.index, self.valid, self.spill_rows, self.spill_index,
                             self.spill_valid, None, needed, overflow)


def partner_displacements(h, d):
    """D_i = max {d_j : h_j <= h_i} (N,) for smoothing lengths h (N,) and displacements d
    (N,): the largest displacement among the particles whose h is at most h_i (ties
    included), the partner bound of the reuse rule of :class:`NeighbourCache`. One stable
    argsort as two integer sorts (:func:`fmmjax.sorting.ordered_by_group_and_key`)."""
    n = h.shape[0]
    order = ordered_by_group_and_key(jnp.arange(n, dtype=jnp.int32), h,
                                     jnp.zeros((n,), jnp.int32), 1)
    h_sorted = h[order]
    running = jax.lax.cummax(d[order])
    last = jnp.searchsorted(h_sorted, h, side="right") - 1  # the last j with h_j <= h_i
    return running[last]


def empty_neighbour_cache(n: int, leaf_size: int, capacity: NeighbourCapacity,
                          dtype=jnp.float64) -> NeighbourCache:
    """A cache that holds no lists (radii 0): the first evaluation searches.

    Returned through ``lax.optimization_barrier``: built inside a jit (``sph_forces``, a
    chunk's cache dropped for another capacity) it would be a constant, and XLA spent 1.4-4.2 s
    of an N = 5e4 compile folding a windowed count over its (R, K_x) spill mask."""
    layout = tree_layout(n, leaf_size)
    k, _, _, r_spill, k_spill = capacity.sizes(layout)
    n_pad = layout.n_pad
    perm = jnp.arange(n_pad, dtype=jnp.int32)
    return jax.lax.optimization_barrier(NeighbourCache(
        perm, perm < n, jnp.zeros((n_pad, k), jnp.int32), jnp.zeros((n_pad, k), bool),
        jnp.zeros((r_spill,), jnp.int32), jnp.zeros((r_spill, k_spill), jnp.int32),
        jnp.zeros((r_spill, k_spill), bool), jnp.zeros((n,), dtype), jnp.zeros((n, 3), dtype)))


@functools.partial(jax.jit, static_argnames=("leaf_size", "capacity", "max_searches",
                                             "conductivity_speed", "softening_grad_h"))
def sph_forces_cached(positions, velocities, masses, h_guess, params: SPHParams, search_factor,
                      cache: NeighbourCache, *, leaf_size: int, capacity: NeighbourCapacity,
                      max_searches: int = 6, u=None, alpha=None, acc_prev=None,
                      conductivity_speed: str = "projected", softening_grad_h: bool = False):
    """:func:`sph_forces` with neighbour lists carried between calls: (SPHForces, cache).

    The h solve first runs on the cached lists, within the radii that keep them exact
    (:class:`NeighbourCache`). Only if an h leaves those radii (or the cache is empty) is the
    tree rebuilt and the lists searched anew, with radii search_factor * h (search_factor - 1
    is the skin), at most ``max_searches`` times (a ``while_loop``: inside a scan a search costs
    only when it is needed). ``searches`` in the result counts the new searches (0: the cached
    lists served). The hydro forces use the final lists.

    ``u`` (N,): the energy equation (ideal gas, du/dt in the result; see
    :func:`hydro_list_accelerations`). ``alpha`` (N,): each particle's viscosity alpha (the
    switch), and then alpha_loc (N,) in the result from :func:`velocity_gradients` of the
    velocities and of ``acc_prev`` (N, 3), the accelerations of the previous evaluation, as
    PHANTOM's density pass uses them (:func:`switch_alpha_loc`). ``softening_grad_h``: add the
    gravitational grad-h term of softening with h (:func:`softening_zeta`; for runs whose
    gravity is softened with these h)."""
    n = positions.shape[0]
    h_fact = params.h_fact
    d = jnp.sqrt(jnp.sum((positions - cache.x_ref) ** 2, axis=1))
    # the radii within which the cached lists are exact (NeighbourCache), D from the h the
    # solve starts from; the solved h are checked against D from themselves below
    h_reach = cache.h_search - 0.5 * (d + partner_displacements(h_guess, d))

    def solve(c: NeighbourCache, h_start, h_search):
        lists = c.lists()  # the solve reads only the lists
        x, m = permute_to_slots(positions, c.perm), permute_to_slots(masses, c.perm)
        return solve_density(x, m, c.slot_valid, permute_to_slots(h_start, c.perm, 1.0),
                             permute_to_slots(h_search, c.perm, 1.0), lists, h_fact=h_fact)

    first = solve(cache, h_guess, h_reach)
    h_first = permute_from_slots(first.h, cache.perm, n)
    exact = jnp.all(h_first <= cache.h_search - 0.5 * (d + partner_displacements(h_first, d)))
    first = first._replace(list_ok=first.list_ok & exact)

    empty = jnp.all(cache.h_search == 0)  # no lists yet: the solve above had no neighbours
    sizes = capacity.sizes(tree_layout(n, leaf_size))
    # what a crowded particle's radius shrinks to hold: 0.8 k with k = 7/4 of the dense tier
    # (a typical list is ~0.75 K). Measured on the unrelaxed N = 1e4 star from its first guess
    # of h: k = K put 0.8 k at the median count (every step then shrank and regrew radii: 6
    # searches per step); k = 2 K made the trial table (T) overflow; 7/4 K settles in 5
    # searches, as the single-tier K = 224 did before
    k = min((7 * sizes[0]) // 4, sizes[0] + sizes[4])

    def radii_fixable(needed):
        """An overflow that other radii may cure: everything but the spill tiers (more long
        lists than spill rows, or more leaves with long trial lists than the trial spill
        holds, needs a larger capacity, not another search)."""
        return jnp.any(needed[:5] > 1) | (needed[6] > 1)

    def search(carry):
        searches, h_search, c, res, needed, _, count = carry
        overflow = radii_fixable(needed)
        h_stop = permute_from_slots(res.h, c.perm, n)
        # the first search of an empty cache starts from the guess (the solve without
        # neighbours only ran h up to its 1.2 step limit); later ones from where h stopped
        h_stop = jnp.where(empty & (searches == 0), h_guess, h_stop)
        # a first search sizes every radius afresh; a later one (after the solve left some
        # radii) grows only the radii that were left, so it cannot re-inflate the others
        # (a skin widening with each search, search_factor^(1 + searches), was tried in the
        # tenth session: the N = 400 star's edge lists then outgrew both tiers -- a spill
        # overflow and a redo -- where the plain skin fits)
        grown = jnp.where(searches == 0, search_factor * jnp.maximum(h_guess, h_stop),
                          jnp.where(h_stop >= h_search, search_factor * h_stop, h_search))
        # after an overflowing search (radii too large for the capacity, e.g. a first guess of
        # h far too large) the radii of the particles with too many neighbours shrink to hold
        # 0.8 k, and the solve restarts from the guess; what still overflows is reported
        shrunk = h_search * jnp.minimum(1.0, 0.8 * k / jnp.maximum(count, 1)) ** (1.0 / 3.0)
        h_search = jnp.where(overflow, shrunk, grown)
        h_start = jnp.where(overflow, jnp.minimum(h_guess, h_search), h_stop)
        tree, lists = neighbour_lists(positions, masses, h_search, leaf_size=leaf_size,
                                      capacity=capacity)
        new = NeighbourCache(tree.perm.astype(jnp.int32), tree.valid, lists.index, lists.valid,
                             lists.spill_rows, lists.spill_index, lists.spill_valid, h_search,
                             positions)
        return (searches + 1, h_search, new, solve(new, h_start, h_search), lists.needed,
                lists.overflow, permute_from_slots(lists.count, new.perm, n))

    def unsettled(carry):
        searches, _, _, res, needed, _, _ = carry
        return (searches < max_searches) & (~res.list_ok | radii_fixable(needed))

    init = (jnp.asarray(0, jnp.int32), h_reach, cache, first, jnp.zeros(8, jnp.float32),
            jnp.zeros((), bool), jnp.zeros((n,), jnp.int32))
    searches, _, cache, res, needed, overflow, _ = jax.lax.while_loop(unsettled, search, init)
    perm = cache.perm
    dens = _in_particle_order(res, perm, n)
    lists = cache.lists(needed, overflow)
    zeta = None
    if softening_grad_h:
        zeta = softening_zeta(permute_to_slots(positions, perm),
                              permute_to_slots(masses.astype(positions.dtype), perm),
                              cache.slot_valid, res.rho, res.h, lists)
    acc, vsig, dudt = _hydro_in_slots(perm, cache.slot_valid, lists, positions, velocities,
                                      masses, dens.rho, dens.h, dens.omega, params, u, alpha,
                                      conductivity_speed, zeta)
    alpha_loc = None
    if alpha is not None:
        dtype = positions.dtype
        prev = jnp.zeros_like(positions) if acc_prev is None else acc_prev.astype(dtype)
        grad_v, grad_a = velocity_gradients(
            permute_to_slots(positions, perm), permute_to_slots(velocities.astype(dtype), perm),
            permute_to_slots(prev, perm), permute_to_slots(masses.astype(dtype), perm),
            cache.slot_valid, res.rho, res.h, lists)
        _, c = pressure_and_sound_speed(dens.rho, u, params)
        alpha_loc = switch_alpha_loc(permute_from_slots(grad_v, perm, n),
                                     permute_from_slots(grad_a, perm, n), c, dens.h, params)
    out = SPHForces(permute_from_slots(acc, perm, n), permute_from_slots(vsig, perm, n),
                    dens.rho, dens.h, dens.omega, res.converged, res.list_ok, needed, overflow,
                    searches, None if dudt is None else permute_from_slots(dudt, perm, n),
                    alpha_loc)
    return out, cache
