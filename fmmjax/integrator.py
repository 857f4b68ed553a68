"""The jitted leapfrog loop: kick-drift-kick with a global step, every step (tree rebuild, walk,
density, forces) inside ``jax.lax.scan`` under ``jit``; a long run goes in chunks.

Step (PHANTOM's ``step_leapfrog``; Price et al. 2018, PASA 35, e031), dt from the
previous forces:

    v_1/2 = v + dt/2 a,   x' = x + dt v_1/2,   v_pred = v_1/2 + dt/2 a,
    (a', h', rho') = derivatives(x', v_pred),    v' = v_1/2 + dt/2 a',

(and, for a relaxation, v' <- v' exp(-damping dt): the same factor for every particle, so a
zero total momentum stays zero). The next step is the global

    dt = min( C_cour min_i h_i / v_sig,i  (39),  C_force min_i sqrt(h_i / |a_i|) ),

C_cour = 0.3, C_force = 0.25, clipped so the run ends exactly at t_end.

Fixed-capacity lists inside the scan cannot be regrown, so every step reports a
:class:`fmmjax.capacity.Problems` record (a list overflow, a neighbour search radius that the
solved h outgrew, or an unconverged h iteration); the one chunk driver behind :func:`simulate`
and :func:`simulate_batch` redoes the whole chunk from its saved start with more room
(:meth:`RunConfig.grown`). Nothing is truncated or clamped silently.

Diagnostics per step (:data:`DIAGNOSTIC_NAMES`): t, dt, centre of mass and its velocity, total
momentum sum m v, angular momentum sum m x cross v (about the origin), the net force
sum_i m_i a_i (the paper's f) and its gravity part alone (SPH forces cancel pairwise, so the
two differ by the hydro round-off), kinetic, thermal (barotropic: sum m K rho^(gamma-1) /
(gamma - 1); adiabatic: sum m u) and potential (1/2 sum m Phi, the other particles' potential)
energy, the softened self-energy e_self = 1/2 sum m^2 phi~(0) / h (0 without gravity; it
changes with h, and the total energy of softened gravity is e_kin + e_therm + e_pot + e_self,
Price & Monaghan 2007), the largest and the mean density (0 for
scenes without hydro), and the number of SPH neighbour searches the step made (0 when the
lists kept from the previous step served, :class:`fmmjax.sph.NeighbourCache`).
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import sph
from ._provenance import source_sha256
from .capacity import CapacityCache, Problems
from .green import spline_potential_kernel
from .kernels import Kernel, get_kernel
from .neighbours import DEFAULT_NEIGHBOUR_CAPACITY, NeighbourCapacity
from .scenes import Scene
from .solver import BATCH_AXIS, DEFAULT_CAPACITY, gravity_layout, tree_gravity
from .tree import tree_layout
from .validation import (check_options, check_scene, check_step_factors, check_t_end,
                         check_theta)
from .walks import WalkCapacity

__all__ = ["RunConfig", "State", "Derivs", "DIAGNOSTIC_NAMES", "derivatives", "initial_state",
           "unstarted_state", "batched_unstarted_state", "relax", "run_chunk", "run_config",
           "learned_config", "simulate", "simulate_batch", "batch_mesh", "batched_programs",
           "stack_scenes", "initial_energies", "LEARNED_RUN_CONFIGS", "BATCHED_PROGRAMS",
           "ENERGY_EQUATIONS", "VISCOSITIES", "step_factors"]

DIAGNOSTIC_NAMES = ("t", "dt", "com", "com_velocity", "momentum", "angular_momentum",
                    "net_force", "net_force_gravity", "e_kin", "e_therm", "e_pot", "e_self",
                    "rho_max",
                    "rho_mean", "neighbour_searches")
C_COUR = 0.3
C_FORCE = 0.25
ENERGY_EQUATIONS = ("barotropic", "adiabatic")
VISCOSITIES = ("constant", "switch")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Static choices of a run (hashable: a jit static argument)."""

    hydro: bool = True
    gravity: bool = True
    walk: str = "mutual"
    kernel: Kernel = get_kernel("symmetric", 3)
    leaf_size: int = 10
    mac: str = "source"
    gravity_capacity: WalkCapacity = DEFAULT_CAPACITY["mutual"]
    neighbour_capacity: NeighbourCapacity = DEFAULT_NEIGHBOUR_CAPACITY
    search_factor: float = 1.15  # SPH search radii / h: 0.15 is the neighbour lists' skin
    max_searches: int = 6        # neighbour searches allowed in one evaluation
    energy: str = "barotropic"   # or "adiabatic": PHANTOM's energy equation (ideal gas)
    viscosity: str = "constant"  # or "switch": PHANTOM's Cullen & Dehnen alpha per particle
    softening_grad_h: bool = False  # gravity's grad-h term of adaptive softening (PHANTOM's)
    split: str = "median"        # or "com": PHANTOM's centre-of-mass gravity tree
    tree_depth: int | None = None  # the com tree's levels (set for split "com")
    angular: bool = False        # the mutual walk's angular-momentum-conserving far field

    def grown(self, problems: Problems) -> "RunConfig":
        """The configuration for a redo after ``problems`` (host bools): the overflowed list
        capacities doubled (of the SPH lists only the part that overflowed: the search's tables
        or the spill tier), twice the searches per evaluation when an h was still outside its
        search after the last one, one more level of the com gravity tree when it needed more.

        An h that outgrows its search is a transient (an unrelaxed start): a skin grown for
        the rest of the run (search_factor x1.25 per redo until the tenth session; 1.15 -> 2.25
        after three redos of the N = 3e4 star's first chunk) lengthens every list of every
        later step and overflowed the spill tier there; more searches cost only in the steps
        that need them (a ``while_loop``)."""
        changes = {}
        if problems.tree_overflow:
            changes["tree_depth"] = self.tree_depth + 1
        if problems.gravity_overflow:
            changes["gravity_capacity"] = self.gravity_capacity.grown(2)
        if problems.neighbour_overflow or problems.neighbour_spill_overflow:
            changes["neighbour_capacity"] = self.neighbour_capacity.grown_parts(
                bool(problems.neighbour_overflow), bool(problems.neighbour_spill_overflow))
        if problems.h_search:
            changes["max_searches"] = 2 * self.max_searches
        return dataclasses.replace(self, **changes)


class State(NamedTuple):
    """Particle state after a completed step: time, positions, velocities, smoothing lengths
    (or softening lengths for gravity-only scenes), accelerations and the next step; for hydro
    scenes the SPH neighbour lists kept for the next step (:class:`fmmjax.sph.NeighbourCache`;
    None until a step made them, and replaced by an empty cache when its capacity differs from
    the run configuration's). With the energy equation: the specific internal energies u and
    their rates dudt (N,); with the viscosity switch: each particle's alpha (used by the last
    evaluation) and alpha_loc (N,) (the switch's target from it); else None."""

    t: jax.Array
    x: jax.Array
    v: jax.Array
    h: jax.Array
    acc: jax.Array
    dt: jax.Array
    neighbours: sph.NeighbourCache | None = None
    u: jax.Array | None = None
    dudt: jax.Array | None = None
    alpha: jax.Array | None = None
    alpha_loc: jax.Array | None = None


class Derivs(NamedTuple):
    acc: jax.Array
    acc_gravity: jax.Array
    phi: jax.Array
    h: jax.Array
    rho: jax.Array
    vsig: jax.Array
    problems: Problems
    neighbours: sph.NeighbourCache | None = None
    searches: jax.Array | None = None
    dudt: jax.Array | None = None
    alpha_loc: jax.Array | None = None


def _usable_cache(cache, n: int, cfg: RunConfig, dtype):
    """``cache`` if it fits the configuration's capacity and leaf size, else an empty one."""
    layout = tree_layout(n, cfg.leaf_size)
    k, _, _, r_spill, k_spill = cfg.neighbour_capacity.sizes(layout)
    if (cache is not None and cache.index.shape[-1] == k
            and cache.spill_index.shape[-2:] == (r_spill, k_spill)
            and cache.perm.shape[-1] == layout.n_pad):
        return cache
    return sph.empty_neighbour_cache(n, cfg.leaf_size, cfg.neighbour_capacity, dtype)


def derivatives(x, v, m, h, theta, params: sph.SPHParams, cfg: RunConfig,
                neighbours: sph.NeighbourCache | None = None, u=None, alpha=None,
                acc_prev=None) -> Derivs:
    """All accelerations at positions x (N, 3) with velocities v (for the viscosity).
    ``neighbours``: the SPH neighbour lists of the previous evaluation (reused while exact,
    :func:`fmmjax.sph.sph_forces_cached`); the updated lists are returned in the Derivs.
    ``u`` (N,): internal energies (``cfg.energy == "adiabatic"``; du/dt in the Derivs);
    ``alpha`` (N,) and ``acc_prev`` (N, 3), the previous accelerations (``cfg.viscosity ==
    "switch"``; alpha_loc in the Derivs)."""
    dtype = x.dtype
    n = x.shape[0]
    acc = jnp.zeros((n, 3), dtype)
    rho = jnp.ones((n,), dtype)
    vsig = jnp.zeros((n,), dtype)
    nb_bad = jnp.zeros((), bool)
    spill_bad = jnp.zeros((), bool)
    h_bad = h_unconverged = jnp.zeros((), bool)
    searches = jnp.zeros((), jnp.int32)
    dudt = alpha_loc = None
    if cfg.hydro:  # one tree and one neighbour list serve density, h and the hydro forces
        neighbours = _usable_cache(neighbours, n, cfg, dtype)
        f, neighbours = sph.sph_forces_cached(
            x, v, m, h, params, cfg.search_factor, neighbours, leaf_size=cfg.leaf_size,
            capacity=cfg.neighbour_capacity, max_searches=cfg.max_searches,
            u=u if cfg.energy == "adiabatic" else None,
            alpha=alpha if cfg.viscosity == "switch" else None, acc_prev=acc_prev,
            conductivity_speed="projected" if cfg.gravity else "pressure",
            softening_grad_h=cfg.softening_grad_h and cfg.gravity)
        searches = f.searches
        dudt, alpha_loc = f.dudt, f.alpha_loc
        rho, h = f.rho, f.h
        acc = acc + f.acc
        vsig = f.vsig
        nb_bad = jnp.any(f.needed[:6] > 1)      # the search's tables
        spill_bad = jnp.any(f.needed[6:] > 1)   # the lists' spill tier
        h_bad = ~f.list_ok
        h_unconverged = ~f.converged
    acc_g = jnp.zeros((n, 3), dtype)
    phi = jnp.zeros((n,), dtype)
    g_bad = jnp.zeros((), bool)
    if cfg.gravity:
        # hydro + mutual walk: the gravity tree's first levels are the SPH neighbour search's
        # tree (built at the last search). PHANTOM's walk keeps a tree built at the current
        # positions every step, as PHANTOM does: its kicks depend on which cells meet, and a
        # partition held over many steps would give them a memory PHANTOM's have not
        # (a com tree, PHANTOM's, is split here: it has its own layout)
        seeded = cfg.hydro and cfg.walk == "mutual" and cfg.split == "median"
        coarse = neighbours.perm if seeded else None
        acc_g, phi, g_needed, _ = tree_gravity(x, m, h, theta, walk=cfg.walk, kernel=cfg.kernel,
                                               leaf_size=cfg.leaf_size,
                                               capacity=cfg.gravity_capacity, mac=cfg.mac,
                                               coarse_perm=coarse, split=cfg.split,
                                               tree_depth=cfg.tree_depth, angular=cfg.angular)
        g_bad = jnp.any(g_needed[:3] > 1)
        tree_bad = g_needed[3] > 1
        acc = acc + acc_g
    else:
        tree_bad = jnp.zeros((), bool)
    return Derivs(acc, acc_g, phi, h, rho, vsig,
                  Problems(g_bad, nb_bad, h_bad, spill_bad, tree_bad, h_unconverged),
                  neighbours if cfg.hydro else None, searches, dudt, alpha_loc)


def step_factors(c_cour: float = C_COUR, c_force: float = C_FORCE, dtype=jnp.float64):
    """The step factors as the traced (2,) array that :func:`run_chunk` and
    :func:`initial_state` take: (c_cour of the Courant condition (39), c_force of the force
    criterion). Traced, so a scan over them runs one compiled program."""
    return jnp.asarray([c_cour, c_force], dtype)


def _next_dt(d: Derivs, cfg: RunConfig, factors):
    """The next global step: min(c_force min sqrt(h / |a|), c_cour min h / v_sig) (the
    Courant term (39) with hydro only); ``factors`` = :func:`step_factors`."""
    c_cour, c_force = factors[0], factors[1]
    amag = jnp.linalg.norm(d.acc, axis=1)
    dt_force = c_force * jnp.min(jnp.sqrt(d.h / jnp.maximum(amag, 1e-300)))
    if cfg.hydro:
        return jnp.minimum(c_cour * jnp.min(d.h / d.vsig), dt_force)
    return dt_force


def _diagnostics(t, dt, x, v, m, d: Derivs, params: sph.SPHParams, hydro: bool, u=None,
                 gravity: bool = True):
    mtot = jnp.sum(m)
    zero = jnp.zeros((), x.dtype)
    # the softened self-energy 1/2 sum m^2 phi~(0) / h (phi~(0) = -7/5): part of the energy of
    # softened gravity, which changes with h (Price & Monaghan 2007; PHANTOM's epot counts it)
    phi_self = spline_potential_kernel(zero)  # -7/5
    e_self = 0.5 * jnp.sum(m * m * phi_self / d.h) if gravity else zero
    if u is not None:  # the energy equation: sum m u
        e_therm = jnp.sum(m * u)
    elif hydro:
        e_therm = jnp.sum(m * params.K * d.rho ** (params.gamma - 1.0)) / (params.gamma - 1.0)
    else:
        e_therm = zero
    return dict(t=t, dt=dt, com=m @ x / mtot, com_velocity=m @ v / mtot, momentum=m @ v,
                angular_momentum=jnp.sum(m[:, None] * jnp.cross(x, v), axis=0),
                net_force=m @ d.acc, net_force_gravity=m @ d.acc_gravity,
                e_kin=0.5 * jnp.sum(m * jnp.sum(v * v, axis=1)),
                e_therm=e_therm, e_pot=0.5 * jnp.sum(m * d.phi), e_self=e_self,
                rho_max=jnp.max(d.rho) if hydro else zero,
                rho_mean=jnp.mean(d.rho) if hydro else zero,
                neighbour_searches=d.searches)


def _sound_speed(u, h, m, params: sph.SPHParams):
    """Per-particle sound speed of a state: from u (energy equation) or, barotropic, from the
    density m (h_fact / h)^3 that h was solved with (eq. 40)."""
    return sph.pressure_and_sound_speed(m * (params.h_fact / h) ** 3, u, params)[1]


def _thermo_start(n: int, dtype, cfg: RunConfig, u, alpha_min=0.0):
    """(u, dudt, alpha, alpha_loc) of an unstarted state: u as given (adiabatic), alpha =
    alpha_min (PHANTOM starts the switch from 0 and raises it after the first evaluation)."""
    if cfg.energy == "adiabatic":
        if u is None:
            raise ValueError("an adiabatic run needs the initial internal energies u")
        u = jnp.broadcast_to(jnp.asarray(u, dtype), (n,))
        dudt = jnp.zeros((n,), dtype)
    else:
        u = dudt = None
    if cfg.viscosity == "switch":
        alpha = jnp.broadcast_to(jnp.asarray(alpha_min, dtype), (n,))
        alpha_loc = jnp.zeros((n,), dtype)
    else:
        alpha = alpha_loc = None
    return u, dudt, alpha, alpha_loc


@functools.partial(jax.jit, static_argnames=("cfg",))
def initial_state(x, v, m, h, theta, params, cfg: RunConfig, u=None, factors=None):
    """Forces at t = 0 and the first step: (State, diagnostics of t = 0, Problems). ``u``
    (N,): the internal energies of an adiabatic run; ``factors``: :func:`step_factors`
    (default PHANTOM's C_COUR, C_FORCE)."""
    factors = step_factors(dtype=x.dtype) if factors is None else factors
    u, _, alpha, _ = _thermo_start(x.shape[0], x.dtype, cfg, u, params.alpha_min)
    d = derivatives(x, v, m, h, theta, params, cfg, u=u, alpha=alpha)
    dt = _next_dt(d, cfg, factors)
    t0 = jnp.zeros((), x.dtype)
    if alpha is not None:
        alpha = jnp.maximum(alpha, d.alpha_loc)
    state = State(t0, x, v, d.h, d.acc, dt, d.neighbours, u, d.dudt, alpha, d.alpha_loc)
    return state, _diagnostics(t0, dt, x, v, m, d, params, cfg.hydro, u,
                               cfg.gravity), d.problems


def unstarted_state(x, v, h, cfg: RunConfig, u=None, alpha_min=0.0) -> State:
    """The state at t = 0 before any force is known: positions x (N, 3), velocities v (N, 3),
    h (N,) the smoothing-length guess (or the softening), acc = 0, dt = 0 and an empty
    neighbour cache (hydro); u (N,) the internal energies (adiabatic runs) with du/dt = 0, and
    with the viscosity switch alpha = alpha_min, alpha_loc = 0. :func:`run_chunk` with
    ``start=True`` turns it into :func:`initial_state`'s state in its first step, inside the
    same compiled program as the steps that follow (one program per run configuration
    instead of two)."""
    x = jnp.asarray(x)
    dtype = x.dtype
    neighbours = (sph.empty_neighbour_cache(x.shape[0], cfg.leaf_size, cfg.neighbour_capacity,
                                            dtype) if cfg.hydro else None)
    thermo = _thermo_start(x.shape[0], dtype, cfg, u, alpha_min)
    return State(jnp.zeros((), dtype), x, jnp.asarray(v, dtype), jnp.asarray(h, dtype),
                 jnp.zeros_like(x), jnp.zeros((), dtype), neighbours, *thermo)


@functools.partial(jax.jit, static_argnames=("cfg", "steps"))
def run_chunk(state: State, m, theta, params, damping, t_end, start=False, factors=None, *,
              cfg: RunConfig, steps: int):
    """``steps`` leapfrog steps in one ``lax.scan`` (a step past t_end has dt = 0, changes
    nothing and, outside ``vmap``, computes nothing: a ``lax.cond``). With ``start`` (traced)
    the first step is the start of the run instead: from :func:`unstarted_state`, the forces,
    h and first dt at t (dt = 0: nothing moves), its diagnostics row that of t = 0 (with dt
    the first step's, as :func:`initial_state`'s).

    The energy equation's u goes with the velocities (PHANTOM's step_leapfrog): u_1/2 = u +
    dt/2 du/dt, u_pred = u_1/2 + dt/2 du/dt into the evaluation, u' = u_1/2 + dt/2 du'/dt. The
    switch's alpha is stepped before the evaluation from the last evaluation's alpha_loc
    (:func:`fmmjax.sph.switch_alpha_update`; at the start alpha = max(alpha, alpha_loc) after
    it, as PHANTOM's initial.F90), and alpha_loc uses the previous step's accelerations.
    ``factors`` (traced): the step factors (c_cour, c_force), :func:`step_factors` (default
    PHANTOM's). Returns (final State, per-step diagnostics (steps, ...), Problems of any active
    step)."""
    factors = step_factors(dtype=state.t.dtype) if factors is None else factors

    def step(carry, i):
        st, bad = carry
        starting = jnp.logical_and(start, i == 0)
        dt = jnp.where(starting, 0.0, jnp.clip(jnp.minimum(st.dt, t_end - st.t), 0.0, None))
        dt = dt.astype(st.t.dtype)

        def advance(st):
            v_half = st.v + 0.5 * dt * st.acc
            x_new = st.x + dt * v_half
            v_pred = v_half + 0.5 * dt * st.acc
            u_half = u_pred = alpha = None
            if st.u is not None:
                u_half = st.u + 0.5 * dt * st.dudt
                u_pred = u_half + 0.5 * dt * st.dudt
            if st.alpha is not None:
                alpha = sph.switch_alpha_update(st.alpha, st.alpha_loc,
                                                _sound_speed(st.u, st.h, m, params), st.h, dt)
            d = derivatives(x_new, v_pred, m, st.h, theta, params, cfg, st.neighbours,
                            u=u_pred, alpha=alpha, acc_prev=st.acc)
            v_new = (v_half + 0.5 * dt * d.acc) * jnp.exp(-damping * dt)
            u_new = None if st.u is None else u_half + 0.5 * dt * d.dudt
            if alpha is not None:
                alpha = jnp.where(starting, jnp.maximum(alpha, d.alpha_loc), alpha)
            new = State(st.t + dt, x_new, v_new, d.h, d.acc, _next_dt(d, cfg, factors),
                        d.neighbours, u_new, d.dudt, alpha, d.alpha_loc)
            diag = _diagnostics(new.t, jnp.where(starting, new.dt, dt), new.x, new.v, m, d,
                                params, cfg.hydro, u_new, cfg.gravity)
            return new, diag, d.problems

        shapes = jax.eval_shape(advance, st)

        def hold(st):  # a step past t_end: nothing computed (under vmap both branches run)
            zeros = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
            return st, zeros[1], zeros[2]

        new, diag, problems = jax.lax.cond((dt > 0) | starting, advance, hold, st)
        return (new, bad.merge(problems)), diag

    if cfg.hydro:  # a cache of another capacity (a redo with more room) is dropped
        state = state._replace(neighbours=_usable_cache(state.neighbours, state.x.shape[-2],
                                                        cfg, state.x.dtype))
    (final, bad), diags = jax.lax.scan(step, (state, Problems.none()), jnp.arange(steps))
    return final, diags, bad


def _check_progress(old: State, new: State, t_end: float, label: str):
    """A chunk must leave finite positions, velocities and next steps and, unless the run has
    ended, advance t: a NaN or zero dt would otherwise repeat no-op chunks forever."""
    t_old, t_new = np.asarray(old.t), np.asarray(new.t)
    finite = (np.isfinite(np.asarray(new.dt)) & np.all(np.isfinite(np.asarray(new.x)), axis=(-1, -2))
              & np.all(np.isfinite(np.asarray(new.v)), axis=(-1, -2)))
    stalled = (t_new <= t_old) & (t_new < t_end * (1 - 1e-12))
    bad = ~finite | stalled
    if np.any(bad):
        where = np.flatnonzero(np.atleast_1d(bad))
        raise RuntimeError(
            f"fmmjax.{label}: the run stopped at t = {np.atleast_1d(t_new)[where].tolist()} "
            f"(members {where.tolist()}): "
            + ("non-finite positions, velocities or dt" if np.any(~np.atleast_1d(finite))
               else "dt = 0, t did not advance"))


def _to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def _save_plan(save_times, dumps, t_end: float, scenes, label: str):
    """Validated (sorted save times (S,), one writer per member or None) for ``save_times`` and
    ``dumps``. A writer is called ``writer(index, t, x, v, h)``: a path prefix becomes
    :class:`fmmjax.io.PhantomDumps` (PHANTOM full dumps ``<prefix>_00000``, ...); a callable is
    used as it is. Raises ValueError (save times not finite, not in [0, t_end], repeated; save
    times without dumps; not one writer per member) before any work."""
    times = np.zeros(0)
    if save_times is not None:
        times = np.asarray(save_times, dtype=float).reshape(-1)
        if not np.all(np.isfinite(times)) or np.any(times < 0) or np.any(times > t_end):
            raise ValueError(f"{label}: save_times must be finite and in [0, t_end = {t_end}], "
                             f"got {times.tolist()}")
        times = np.sort(times)
        if np.any(np.diff(times) == 0):
            raise ValueError(f"{label}: save_times has repeated times {times.tolist()}")
        if dumps is None:
            raise ValueError(f"{label}: save_times needs dumps= (a path prefix for PHANTOM "
                             f"dumps, or a callable writer(index, t, x, v, h))")
    if dumps is None:
        return times, None
    if label == "simulate_batch":
        one = isinstance(dumps, (str, os.PathLike)) or callable(dumps)
        dumps = None if one else list(dumps)  # a generator is read once
        if dumps is None or len(dumps) != len(scenes):
            raise ValueError(f"{label}: dumps must be a sequence of {len(scenes)} path prefixes "
                             f"or callables, one per scene")
    else:
        dumps = [dumps]

    def writer(d, scene):
        if callable(d):
            return d
        if isinstance(d, (str, os.PathLike)):
            from .io import PhantomDumps
            return PhantomDumps(d, scene)
        raise ValueError(f"{label}: dumps entries must be path prefixes or callables, got {d!r}")

    return times, [writer(d, s) for d, s in zip(dumps, scenes)]


# run configurations grown after a problem, remembered per (N, starting configuration) so the
# next run of the same shape starts with enough room instead of redoing its chunks again
LEARNED_RUN_CONFIGS = CapacityCache("run configurations per (N, starting RunConfig)")
MAX_REDOS = 8  # a chunk (or the first step) is redone at most this often with more room


def learned_config(cfg: RunConfig, n: int) -> RunConfig:
    """The configuration a run of N particles that starts from ``cfg`` grew to before (or
    ``cfg``): what :func:`simulate` and :func:`simulate_batch` start from."""
    return LEARNED_RUN_CONFIGS.get((n, cfg), cfg)


def run_config(*, hydro: bool, gravity: bool, walk: str = "mutual", kernel: str = "symmetric",
               order: int = 3, leaf_size: int = 10, mac: str = "source",
               energy: str = "barotropic", viscosity: str = "constant",
               softening_grad_h: bool = False,
               split: str = "median", n: int | None = None, angular: bool = False
               ) -> RunConfig:
    """The starting :class:`RunConfig` of a run (default capacities for the walk; for
    ``split="com"`` the com tree's default depth for ``n`` particles). The step factors are
    not part of it: they are traced (:func:`step_factors`)."""
    depth = None
    if split == "com":
        if n is None:
            raise ValueError("run_config: split='com' needs n, the particle count")
        depth = gravity_layout(n, "phantom", leaf_size, "com").depth
    return RunConfig(hydro=hydro, gravity=gravity, walk=walk, kernel=get_kernel(kernel, order),
                     leaf_size=leaf_size, mac=mac, gravity_capacity=DEFAULT_CAPACITY[walk],
                     energy=energy,
                     viscosity=viscosity, softening_grad_h=bool(softening_grad_h),
                     split=split, tree_depth=depth, angular=bool(angular))


def _check_physics(scenes, energy: str, viscosity: str) -> None:
    """The energy equation and viscosity options: known names, and SPH scenes for either."""
    if energy not in ENERGY_EQUATIONS:
        raise ValueError(f"energy must be one of {ENERGY_EQUATIONS}, got {energy!r}")
    if viscosity not in VISCOSITIES:
        raise ValueError(f"viscosity must be one of {VISCOSITIES}, got {viscosity!r}")
    for s in scenes:
        if (energy, viscosity) != ("barotropic", "constant") and not s.hydro:
            raise ValueError(f"energy={energy!r} / viscosity={viscosity!r} need an SPH scene; "
                             f"{s.name!r} has hydro=False")
        if s.u is not None and energy != "adiabatic":
            raise ValueError(f"scene {s.name!r} has internal energies u, which only the "
                             "energy equation uses: pass energy='adiabatic'")


def initial_energies(scene: Scene, dtype=jnp.float64):
    """The internal energies u (N,) an adiabatic run of ``scene`` starts from: the scene's own
    ``u``, or (a barotropic scene, e.g. a polytrope) u = K rho^(gamma - 1) / (gamma - 1) with
    rho the SPH density of the initial positions (:func:`fmmjax.sph.density` from the scene's
    h): then (gamma - 1) rho u = K rho^gamma, so the first forces are the barotropic run's."""
    if scene.u is not None:
        return jnp.asarray(scene.u, dtype)
    params = jax.tree.map(lambda p: jnp.asarray(p, dtype), scene.params)
    rho, _, _ = sph.density(jnp.asarray(scene.positions, dtype),
                            jnp.asarray(scene.masses, dtype), jnp.asarray(scene.h, dtype),
                            h_fact=float(scene.params.h_fact))
    return sph.entropy_energy(rho, params)


def _check_run(scenes, t_end, theta, c_cour, c_force, options, energy="barotropic",
               viscosity="constant") -> None:
    """Every check of a run, before any array is made."""
    check_t_end(t_end)
    for s in scenes:
        check_scene(s)
        if s.h is None:
            raise ValueError(f"scene {s.name!r} needs h (smoothing or softening lengths) for "
                             "the time step")
    _check_physics(scenes, energy, viscosity)
    check_theta(theta)
    check_step_factors(c_cour, c_force)
    check_options(**options)


def _state_arrays(state: State) -> dict:
    """The State as flat named arrays (the neighbour cache's fields as neighbours_<field>;
    the optional fields only where set)."""
    out = {f: np.asarray(getattr(state, f)) for f in State._fields
           if f != "neighbours" and getattr(state, f) is not None}
    if state.neighbours is not None:
        out.update({f"neighbours_{f}": np.asarray(getattr(state.neighbours, f))
                    for f in sph.NeighbourCache._fields})
    return out


def _state_from_arrays(get, has) -> State:
    """Inverse of :func:`_state_arrays` (``get(name)`` an array, ``has(name)`` a bool)."""
    cache = None
    if has("neighbours_perm"):
        cache = sph.NeighbourCache(*(jnp.asarray(get(f"neighbours_{f}"))
                                     for f in sph.NeighbourCache._fields))
    optional = {f: jnp.asarray(get(f)) if has(f) else None for f in OPTIONAL_STATE_FIELDS}
    return State(*(jnp.asarray(get(f)) for f in State._fields
                   if f != "neighbours" and f not in OPTIONAL_STATE_FIELDS),
                 neighbours=cache, **optional)


OPTIONAL_STATE_FIELDS = ("u", "dudt", "alpha", "alpha_loc")


def run_identity(label: str, start_cfg: RunConfig, thetas, arrays, save_times=()) -> dict:
    """What a checkpoint must match to be resumed: the program, the starting configuration,
    theta per member, the float type, the fmmjax version and source digest
    (:func:`fmmjax._provenance.source_sha256`), a SHA-256 digest of the initial
    arrays (positions, velocities, masses, h, SPH parameters, damping) and the save times (they
    shorten steps). t_end is not part of it: a finished run may be continued to a later
    time."""
    import hashlib
    from importlib import metadata
    digest = hashlib.sha256()
    for a in jax.tree.leaves(arrays):
        a = np.ascontiguousarray(np.asarray(a))
        digest.update(str((a.dtype, a.shape)).encode())
        digest.update(a.tobytes())
    try:
        version = metadata.version("fmmjax")
    except metadata.PackageNotFoundError:  # pragma: no cover (an uninstalled checkout)
        version = "unknown"
    return dict(program=label, config=repr(start_cfg),
                theta=[float(t) for t in np.atleast_1d(np.asarray(thetas))],
                dtype=str(np.asarray(jax.tree.leaves(arrays)[0]).dtype),
                fmmjax_version=version, fmmjax_source_sha256=source_sha256(),
                initial_state_sha256=digest.hexdigest(),
                save_times=[float(t) for t in np.asarray(save_times, float).reshape(-1)])


def _save_checkpoint(path, state: State, diags, identity: dict | None = None) -> None:
    """Write state and per-member diagnostics to ``path`` atomically (a temporary file, then a
    rename), so an interrupted write never leaves a file that cannot be resumed; ``identity``
    (:func:`run_identity`) is stored beside them as JSON."""
    import json
    path = os.fspath(path)
    tmp = path + ".tmp.npz"  # np.savez keeps a name that ends in .npz as it is
    extra = {} if identity is None else {"run_identity": np.asarray(json.dumps(identity))}
    np.savez(tmp, **extra, **{f"state_{k}": a for k, a in _state_arrays(state).items()},
             **{f"diag_{k}_{i}": d[k] for i, d in enumerate(diags) for k in d})
    os.replace(tmp, path)


def _check_identity(path, saved, identity: dict | None) -> None:
    """Refuse to resume a checkpoint of another run (ValueError naming what differs)."""
    import json
    if identity is None:
        return
    if "run_identity" not in saved.files:
        raise ValueError(f"checkpoint {path} does not say which run it belongs to (written by "
                         "an older fmmjax); remove it to start afresh")
    stored = json.loads(str(saved["run_identity"]))
    differ = sorted(k for k in set(stored) | set(identity) if stored.get(k) != identity.get(k))
    if differ:
        details = "; ".join(f"{k}: checkpoint {stored.get(k)!r}, this run {identity.get(k)!r}"
                            for k in differ)
        raise ValueError(f"checkpoint {path} belongs to another run ({details}); remove it or "
                         "pass another checkpoint path")


def _drive(label: str, desc: str, n: int, n_members: int, start_cfg: RunConfig, t_end: float,
           start_state, chunk, *, batched: bool, checkpoint, progress: bool, max_chunks,
           on_problem, check_state=None, identity: dict | None = None,
           save_times=np.zeros(0), writers=None):
    """The one chunk driver of :func:`simulate` and :func:`simulate_batch`.

    ``start_state(cfg)`` -> the :func:`unstarted_state` and ``chunk(cfg, state, t_stop,
    start)`` -> (State, per-step diagnostics, Problems) is the jitted :func:`run_chunk` for a
    configuration (the first chunk starts the run: forces and first dt at t = 0 in its first
    step); with ``batched`` every array has a leading axis of the padded batch, of which the
    first ``n_members`` are real. The driver starts from the configuration learned for (N,
    start_cfg) and runs chunks until every member reached t_end (or ``max_chunks``): a chunk
    with any problem flag is redone from its start with
    ``cfg.grown(problems)`` (``on_problem(problems, grown_cfg)`` is told), at most MAX_REDOS
    times; a problem that grows nothing (an unconverged h iteration) raises RuntimeError at
    once, as a redo would repeat it bit for bit. Each chunk must advance t with finite values;
    with ``checkpoint`` the run is saved after each chunk and resumed from an existing file
    (``check_state`` vets its shape).

    ``chunk`` runs to its target time ``t_stop`` (traced, so no recompile): the next of the
    sorted ``save_times`` not yet reached, else t_end. On reaching a save time (relative
    tolerance 1e-12) each member's ``writers[i](index, t, x, v, h)`` is called, index = the save
    time's rank; when the run reaches t_end, the final state is written with index S (unless
    t_end is itself a save time). A resumed run writes the save times from its t on (the one at
    its t again: the write is idempotent). Returns (final State, one diagnostics dict per
    member)."""
    def sized(run, cfg, what):
        for _ in range(MAX_REDOS):
            *out, problems = run(cfg)
            problems = problems.on_host()
            if not any(problems):
                return out, cfg
            grown = cfg.grown(problems)
            if on_problem is not None:
                on_problem(problems, grown)
            if grown == cfg:  # nothing to grow (an unconverged h iteration): a redo repeats it
                raise RuntimeError(f"fmmjax.{label}: {problems.describe()}, which no larger "
                                   f"capacity cures; configuration {cfg}")
            cfg = grown
        raise RuntimeError(f"fmmjax.{label}: {what} after {MAX_REDOS} tries ("
                           f"{problems.describe()}); last configuration {cfg}")

    def members(tree):
        return [jax.tree.map(lambda a: a[i], tree) for i in range(n_members)] if batched \
            else [tree]

    def real(st):  # the state without the batch's padding copies
        return jax.tree.map(lambda a: a[:n_members], st) if batched else st

    cfg = learned_config(start_cfg, n)
    started = True
    if checkpoint is not None and os.path.exists(checkpoint):
        saved = np.load(checkpoint, allow_pickle=False)
        _check_identity(checkpoint, saved, identity)
        state = _state_from_arrays(lambda k: saved[f"state_{k}"],
                                   lambda k: f"state_{k}" in saved.files)
        if check_state is not None:
            state = check_state(state)
        diags = [{k: saved[f"diag_{k}_{i}"] for k in DIAGNOSTIC_NAMES} for i in range(n_members)]
    else:
        state, started = start_state(cfg), False
        diags = [None] * n_members  # row 0 (t = 0) comes from the first chunk's start step

    def t_min(st):
        return float(np.min(np.asarray(real(st).t)))

    def reached(t_now, t_target):
        return t_now >= t_target * (1 - 1e-12)

    def write(st, index):
        for i, (t, x, v, h) in enumerate(members(_to_numpy((st.t, st.x, st.v, st.h)))):
            writers[i](index, float(t), x, v, h)

    next_save = 0
    t_start = t_min(state)
    if writers is not None:  # save times already passed (a resumed run) are not written again
        while next_save < len(save_times) and save_times[next_save] < t_start * (1 - 1e-12):
            next_save += 1

    def write_reached(st):
        nonlocal next_save
        if writers is None:
            return
        t_now = t_min(st)
        while next_save < len(save_times) and reached(t_now, save_times[next_save]):
            write(st, next_save)
            next_save += 1

    if started:
        write_reached(state)

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=float(t_end), initial=t_min(state), unit="t", desc=desc)
    chunks = 0
    while (not started or t_min(state) < t_end * (1 - 1e-12)) and (
            max_chunks is None or chunks < max_chunks):
        t_stop = float(save_times[next_save]) if next_save < len(save_times) else t_end
        (new_state, chunk_diag), cfg = sized(
            lambda c: chunk(c, state, t_stop, not started), cfg,
            "lists kept overflowing" if started else "could not size the lists for the first "
                                                     "step")
        started = True
        if cfg != start_cfg:
            LEARNED_RUN_CONFIGS.remember((n, start_cfg), cfg)
        _check_progress(real(state), real(new_state), t_stop, label)
        for i, d in enumerate(members(_to_numpy(chunk_diag))):
            keep = d["dt"] > 0
            kept = {k: d[k][keep] for k in DIAGNOSTIC_NAMES}
            diags[i] = kept if diags[i] is None else {
                k: np.concatenate([diags[i][k], kept[k]]) for k in DIAGNOSTIC_NAMES}
        if bar is not None:
            bar.update(t_min(new_state) - t_min(state))
        state = new_state
        chunks += 1
        write_reached(state)
        if checkpoint is not None:
            _save_checkpoint(checkpoint, state, diags, identity)
    if bar is not None:
        bar.close()
    if writers is not None and reached(t_min(state), t_end) and not (
            len(save_times) and reached(save_times[-1], t_end)):
        write(state, len(save_times))
    return state, diags


def simulate(scene: Scene, t_end: float, *, walk: str = "mutual", kernel: str = "symmetric",
             order: int = 3, theta: float = 0.5, leaf_size: int = 10, mac: str = "source",
             steps_per_chunk: int = 64, max_chunks: int | None = None, progress: bool = True,
             checkpoint: str | os.PathLike | None = None, c_cour: float = C_COUR,
             c_force: float = C_FORCE, dtype=jnp.float64, on_problem=None,
             save_times=None, dumps=None, energy: str = "barotropic",
             viscosity: str = "constant", softening_grad_h: bool = False,
             split: str = "median", angular: bool = False):
    """Integrate ``scene`` to ``t_end``: returns (final State, diagnostics dict of per-step
    numpy arrays named as :data:`DIAGNOSTIC_NAMES`, row 0 = t = 0).

    ``energy``: "barotropic" (P = K rho^gamma) or "adiabatic" (PHANTOM's energy equation, P =
    (gamma - 1) rho u, u from the scene or :func:`initial_energies`); ``viscosity``:
    "constant" (alpha = params.alpha_av) or "switch" (PHANTOM's Cullen & Dehnen alpha per
    particle between params.alpha_min and alpha_max); ``softening_grad_h``: add gravity's
    grad-h term of the adaptive softening (Price & Monaghan 2007; PHANTOM's ``gradsoft``,
    :func:`fmmjax.sph.softening_zeta`), without which the softened potential energy is not
    conserved while h changes (SPH scenes with gravity); ``split``: the gravity tree, "median"
    (balanced) or "com" (PHANTOM's centre-of-mass split, rebuilt every step; a chunk that
    needs more levels is redone with one more); ``angular``: the mutual walk's far field made
    angular-momentum conserving (symmetric kernel; :func:`fmmjax.tree_gravity`).

    The run goes in chunks of ``steps_per_chunk`` steps (one compiled scan); a chunk whose lists
    overflowed or whose h outgrew its neighbour search is redone from its start with more room
    (``on_problem(problems, grown_config)``, if given, is called each time: a
    :class:`fmmjax.capacity.Problems` and the :class:`RunConfig` of the redo). With
    ``checkpoint`` (a path) the state and diagnostics are saved after every chunk (atomically)
    and an existing checkpoint is resumed: the result is the same as an uninterrupted run.
    ``c_cour`` and ``c_force`` are the step factors of (39) and of the force criterion. A chunk
    that leaves non-finite values or does not advance t raises RuntimeError (never a silent
    endless loop).

    ``save_times`` (code time units, in [0, t_end]) and ``dumps``: snapshots. ``dumps`` is a
    path prefix (PHANTOM full dumps ``<prefix>_00000``, ``_00001``, ... through
    :class:`fmmjax.io.PhantomDumps`, readable by sarracen and :func:`fmmjax.io.read_phantom`; an
    SPH scene, the ``phantom`` extra) or a callable ``writer(index, t, x, v, h)``. The save
    times get indices 0..S-1 in time order, and the final state at t_end index S (unless t_end
    is a save time). The step before a save time is shortened to land on it, as PHANTOM does
    for its dumps, so a run with save times differs from one without at round-off level of the
    integrator's step choice (save_times are part of a checkpoint's identity)."""
    _check_run([scene], t_end, theta, c_cour, c_force,
               dict(walk=walk, mac=mac, leaf_size=leaf_size, kernel=kernel, order=order,
                    split=split, angular=angular), energy, viscosity)
    save_times, writers = _save_plan(save_times, dumps, t_end, [scene], "simulate")
    start_cfg = run_config(hydro=scene.hydro, gravity=scene.gravity, walk=walk, kernel=kernel,
                           order=order, leaf_size=leaf_size, mac=mac,
                           energy=energy, viscosity=viscosity,
                           softening_grad_h=softening_grad_h, split=split, n=scene.n,
                           angular=angular)
    u0 = initial_energies(scene, dtype) if energy == "adiabatic" else None
    m = jnp.asarray(scene.masses, dtype)
    params = jax.tree.map(lambda p: jnp.asarray(p, dtype), scene.params)
    theta = jnp.asarray(theta, dtype)
    damping = jnp.asarray(scene.damping, dtype)
    factors = step_factors(c_cour, c_force, dtype)
    x0 = jnp.asarray(scene.positions, dtype)
    v0 = jnp.asarray(scene.velocities, dtype)
    h0 = jnp.asarray(scene.h, dtype)
    state, diags = _drive(
        "simulate", scene.name, scene.n, 1, start_cfg, t_end,
        lambda c: unstarted_state(x0, v0, h0, c, u0, params.alpha_min),
        lambda c, st, t_stop, start: run_chunk(st, m, theta, params, damping,
                                               jnp.asarray(t_stop, dtype), jnp.asarray(start),
                                               factors, cfg=c, steps=steps_per_chunk),
        batched=False, checkpoint=checkpoint, progress=progress, max_chunks=max_chunks,
        on_problem=on_problem, save_times=save_times, writers=writers,
        identity=run_identity("simulate", start_cfg, theta,
                              (x0, v0, m, h0, params, damping, u0, factors), save_times))
    return state, diags[0]


def relax(scene: Scene, t_relax: float, *, damping: float | None = None, theta: float = 0.5,
          **simulate_kwargs):
    """Damped relaxation toward equilibrium that does not move the centre of mass: integrate
    with every velocity damped by exp(-damping dt) (default rate 1 / t_dyn with
    t_dyn = sqrt(R^3 / (G M)) from the scene's meta or extent), always with the mutual walk
    (momentum conserved to round-off), then subtract the remaining centre-of-mass offset and set
    the velocities to zero. Returns (relaxed Scene, diagnostics of the relaxation run)."""
    if not scene.hydro:
        raise ValueError("relax is for SPH scenes (hydro=True)")
    radius = scene.meta.get("radius", float(np.max(np.linalg.norm(scene.positions, axis=1))))
    mass = float(np.sum(scene.masses))
    if damping is None:
        damping = 1.0 / np.sqrt(radius**3 / mass)
    simulate_kwargs = dict(simulate_kwargs, walk="mutual")
    state, diag = simulate(scene.replace(damping=float(damping)), t_relax, theta=theta,
                           **simulate_kwargs)
    x = np.asarray(state.x)
    m = scene.masses
    x = x - (m @ x) / m.sum()
    relaxed = scene.replace(positions=x, velocities=np.zeros_like(x), h=np.asarray(state.h),
                            damping=0.0, name=scene.name + " (relaxed)")
    return relaxed, diag


# --------------------------------------------------------------------------------------------
# batches: one compiled, vmapped program over runs of equal N (theta values, realisations)

def batch_mesh(devices=None):
    """A one-axis ``jax.sharding.Mesh`` named "batch" over ``devices`` (default: all)."""
    devices = jax.devices() if devices is None else list(devices)
    return jax.sharding.Mesh(np.asarray(devices), ("batch",))


BATCHED_PROGRAMS = CapacityCache("vmapped chunk programs per (RunConfig, steps, mesh)")


def batched_programs(cfg: RunConfig, steps: int, mesh=None):
    """The jitted chunk program ``chunk(state, m, theta, params, damping, t_end, start,
    factors)``: :func:`run_chunk` vmapped over a leading batch axis of every argument but
    t_end, start and the step factors (one pair for the batch)
    (the first chunk starts from :func:`batched_unstarted_state`); with a mesh, each device runs
    the vmapped program on its slice (``jax.shard_map``): the members never communicate, so the
    split changes nothing but where they run. Built once per (cfg, steps, mesh) and kept in
    :data:`BATCHED_PROGRAMS`."""
    key = (cfg, steps, mesh)
    programs = BATCHED_PROGRAMS.get(key, None)
    if programs is None:
        programs = _build_batched_programs(cfg, steps, mesh)
        BATCHED_PROGRAMS.remember(key, programs)
    return programs


def _build_batched_programs(cfg: RunConfig, steps: int, mesh):

    def chunk(state, m, theta, params, damping, t_end, start, factors):
        member = functools.partial(run_chunk, cfg=cfg, steps=steps)
        if state.x.shape[0] == 1:  # one member (per device): the single run's program
            first = lambda tree: jax.tree.map(lambda a: a[0], tree)  # noqa: E731
            out = member(*first((state, m, theta, params, damping)), t_end, start, factors)
            return jax.tree.map(lambda a: a[None], out)
        # the axis name makes the gravity scans skip empty chunks for the whole batch
        # (solver.any_in_batch): with per-member predicates every chunk was computed
        return jax.vmap(member, in_axes=(0, 0, 0, 0, 0, None, None, None),
                        axis_name=BATCH_AXIS)(state, m, theta, params, damping, t_end, start,
                                              factors)

    if mesh is not None and mesh.size > 1:
        spec, whole = jax.sharding.PartitionSpec("batch"), jax.sharding.PartitionSpec()
        chunk = jax.shard_map(chunk, mesh=mesh, in_specs=(spec,) * 5 + (whole,) * 3,
                              out_specs=spec, check_vma=False)
    return jax.jit(chunk)


def batched_unstarted_state(x, v, h, cfg: RunConfig, u=None, alpha_min=None) -> State:
    """:func:`unstarted_state` of each member, stacked: x, v (B, N, 3), h (B, N), u (B, N) or
    None, alpha_min (B,) or None (0)."""
    b = x.shape[0]
    alpha_min = jnp.zeros((b,), x.dtype) if alpha_min is None else alpha_min
    if u is None:
        return jax.vmap(lambda xi, vi, hi, ai: unstarted_state(xi, vi, hi, cfg, None, ai))(
            x, v, h, alpha_min)
    return jax.vmap(lambda xi, vi, hi, ui, ai: unstarted_state(xi, vi, hi, cfg, ui, ai))(
        x, v, h, u, alpha_min)


def simulate_batch(scenes, t_end: float, *, theta=0.5, walk: str = "mutual",
                   kernel: str = "symmetric", order: int = 3, leaf_size: int = 10,
                   mac: str = "source", steps_per_chunk: int = 64, mesh=None,
                   progress: bool = True, checkpoint: str | os.PathLike | None = None,
                   max_chunks: int | None = None, c_cour: float = C_COUR,
                   c_force: float = C_FORCE, dtype=jnp.float64, on_problem=None,
                   save_times=None, dumps=None, energy: str = "barotropic",
                   viscosity: str = "constant", softening_grad_h: bool = False,
                   split: str = "median", angular: bool = False):
    """Integrate a batch of B scenes of equal N and equal physics switches to ``t_end`` in one
    jitted, vmapped computation. ``theta`` is a scalar or one value per scene (a theta scan:
    pass the same scene B times). With ``mesh`` (:func:`batch_mesh`) the batch is split over its
    devices; B is padded to a multiple of the device count by repeating the last member (the
    copies are dropped).

    Every member has its own global dt; the chunk loop runs until every member reached t_end
    (a member that has arrived takes dt = 0 steps, which change nothing and are dropped). If
    any member overflows a list or outgrows its search radius, the chunk is redone for all with
    more room. ``checkpoint``, ``on_problem``, the step factors, ``save_times``, ``energy``,
    ``viscosity``, ``softening_grad_h``, ``split`` and ``angular`` as in :func:`simulate`;
    ``dumps`` is then one path prefix or writer per scene.
    Returns (final States stacked (B, ...), list of B diagnostics dicts as from
    :func:`simulate`)."""
    scenes = list(scenes)
    if not scenes:
        raise ValueError("simulate_batch needs at least one scene")
    _check_run(scenes, t_end, theta, c_cour, c_force,
               dict(walk=walk, mac=mac, leaf_size=leaf_size, kernel=kernel, order=order,
                    split=split, angular=angular), energy, viscosity)
    save_times, writers = _save_plan(save_times, dumps, t_end, scenes, "simulate_batch")
    first = scenes[0]
    for s in scenes:
        if s.n != first.n or s.hydro != first.hydro or s.gravity != first.gravity:
            raise ValueError("simulate_batch: every scene needs the same N and physics switches "
                             f"({first.name!r}: N={first.n}; {s.name!r}: N={s.n})")
    b = len(scenes)
    thetas = np.broadcast_to(np.asarray(theta, float), (b,))
    n_dev = 1 if mesh is None else mesh.size
    b_pad = -(-b // n_dev) * n_dev
    members = scenes + [scenes[-1]] * (b_pad - b)
    thetas = np.concatenate([thetas, np.full(b_pad - b, thetas[-1])])
    x0, v0, m, h0, params, damping = stack_scenes(members, dtype)
    u0 = (jnp.stack([initial_energies(s, dtype) for s in members]) if energy == "adiabatic"
          else None)
    theta_arr = jnp.asarray(thetas, dtype)
    factors = step_factors(c_cour, c_force, dtype)
    sharded = mesh is not None and mesh.size > 1
    if sharded:
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        x0, v0, m, h0, params, damping, theta_arr, u0 = jax.device_put(
            (x0, v0, m, h0, params, damping, theta_arr, u0), sharding)
    start_cfg = run_config(hydro=first.hydro, gravity=first.gravity, walk=walk, kernel=kernel,
                           order=order, leaf_size=leaf_size, mac=mac,
                           energy=energy, viscosity=viscosity,
                           softening_grad_h=softening_grad_h, split=split, n=first.n,
                           angular=angular)

    def start_state(cfg):
        state = batched_unstarted_state(x0, v0, h0, cfg, u0, params.alpha_min)
        return jax.device_put(state, sharding) if sharded else state

    def check_state(state):
        if state.x.shape != (b_pad,) + x0.shape[1:]:
            raise ValueError(f"checkpoint {checkpoint} holds another batch shape")
        return jax.device_put(state, sharding) if sharded else state

    state, diags = _drive(
        "simulate_batch", f"batch of {b} x {first.name}", first.n, b, start_cfg, t_end,
        start_state,
        lambda c, st, t_stop, start: batched_programs(c, steps_per_chunk, mesh)(
            st, m, theta_arr, params, damping, jnp.asarray(t_stop, dtype), jnp.asarray(start),
            factors),
        batched=True, checkpoint=checkpoint, progress=progress, max_chunks=max_chunks,
        on_problem=on_problem, check_state=check_state, save_times=save_times, writers=writers,
        identity=run_identity("simulate_batch", start_cfg, thetas[:b],
                              (x0[:b], v0[:b], m[:b], h0[:b], params, damping[:b],
                               None if u0 is None else u0[:b], factors), save_times))
    state = jax.tree.map(lambda a: a[:b], state)
    return state, diags


def stack_scenes(scenes, dtype=jnp.float64):
    """Scene arrays stacked along a leading batch axis, as :func:`batched_programs` takes them:
    (positions (B, N, 3), velocities (B, N, 3), masses (B, N), h (B, N), SPHParams of (B,)
    fields, damping (B,))."""
    def stack(get):
        return jnp.asarray(np.stack([np.asarray(get(s), float) for s in scenes]), dtype)

    params = jax.tree.map(lambda *p: jnp.asarray(np.asarray(p, float), dtype),
                          *[s.params for s in scenes])
    return (stack(lambda s: s.positions), stack(lambda s: s.velocities),
            stack(lambda s: s.masses), stack(lambda s: np.broadcast_to(s.h, (s.n,))), params,
            stack(lambda s: s.damping))
