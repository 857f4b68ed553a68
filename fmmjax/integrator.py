"""The jitted leapfrog loop: kick-drift-kick with a global step, every step (tree rebuild, walk,
density, forces) inside ``jax.lax.scan`` under ``jit``; a long run goes in chunks.

Step (PHANTOM's ``step_leapfrog``, reference notes section 11), dt from the previous forces:

    v_1/2 = v + dt/2 a,   x' = x + dt v_1/2,   v_pred = v_1/2 + dt/2 a,
    (a', h', rho') = derivatives(x', v_pred),    v' = v_1/2 + dt/2 a',

(and, for a relaxation, v' <- v' exp(-damping dt): the same factor for every particle, so a
zero total momentum stays zero). The next step is the global

    dt = min( C_cour min_i h_i / v_sig,i  (39),  C_force min_i sqrt(h_i / |a_i|) ),

C_cour = 0.3, C_force = 0.25, clipped so the run ends exactly at t_end.

Fixed-capacity lists inside the scan cannot be regrown, so every step reports overflow, a
neighbour search radius that the solved h outgrew, or an unconverged h iteration; the chunk
driver (:func:`simulate`) redoes the whole chunk from its saved start with more room. Nothing is
truncated or clamped silently.

Diagnostics per step (:data:`DIAGNOSTIC_NAMES`): t, dt, centre of mass and its velocity, total
momentum, the net force sum_i m_i a_i (the paper's f), kinetic, thermal (barotropic:
sum m K rho^(gamma-1) / (gamma - 1)) and potential (1/2 sum m Phi) energy.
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
from .gravity import DEFAULT_CAPACITY, tree_gravity
from .kernels import Kernel, get_kernel
from .scenes import Scene
from .validation import check_scene
from .walks import WalkCapacity

__all__ = ["RunConfig", "State", "DIAGNOSTIC_NAMES", "derivatives", "initial_state", "relax",
           "run_chunk", "simulate", "simulate_batch", "batch_mesh"]

DIAGNOSTIC_NAMES = ("t", "dt", "com", "com_velocity", "momentum", "net_force", "e_kin",
                    "e_therm", "e_pot")
C_COUR = 0.3
C_FORCE = 0.25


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
    neighbour_capacity: WalkCapacity = WalkCapacity(64, 64, 128)
    search_factor: float = 1.3
    c_cour: float = C_COUR
    c_force: float = C_FORCE


class State(NamedTuple):
    """Particle state after a completed step: time, positions, velocities, smoothing lengths
    (or softening lengths for gravity-only scenes), accelerations and the next step."""

    t: jax.Array
    x: jax.Array
    v: jax.Array
    h: jax.Array
    acc: jax.Array
    dt: jax.Array


class Derivs(NamedTuple):
    acc: jax.Array
    acc_gravity: jax.Array
    phi: jax.Array
    h: jax.Array
    rho: jax.Array
    vsig: jax.Array
    problems: jax.Array  # (3,) bool: gravity overflow, neighbour overflow, h search/convergence


def derivatives(x, v, m, h, theta, params: sph.SPHParams, cfg: RunConfig) -> Derivs:
    """All accelerations at positions x (N, 3) with velocities v (for the viscosity)."""
    dtype = x.dtype
    n = x.shape[0]
    acc = jnp.zeros((n, 3), dtype)
    rho = jnp.ones((n,), dtype)
    vsig = jnp.zeros((n,), dtype)
    nb_bad = jnp.zeros((), bool)
    h_bad = jnp.zeros((), bool)
    if cfg.hydro:
        rho, h, omega, converged, list_ok, _, _, nb_over = sph._density_jit(
            x, m, h, cfg.search_factor, params.h_fact, leaf_size=cfg.leaf_size,
            capacity=cfg.neighbour_capacity)
        acc_h, vsig, _, nb_over2 = sph._hydro_jit(x, v, m, rho, h, omega, params,
                                                  leaf_size=cfg.leaf_size,
                                                  capacity=cfg.neighbour_capacity)
        acc = acc + acc_h
        nb_bad = nb_over | nb_over2
        h_bad = ~(converged & list_ok)
    acc_g = jnp.zeros((n, 3), dtype)
    phi = jnp.zeros((n,), dtype)
    g_bad = jnp.zeros((), bool)
    if cfg.gravity:
        acc_g, phi, _, g_bad = tree_gravity(x, m, h, theta, walk=cfg.walk, kernel=cfg.kernel,
                                            leaf_size=cfg.leaf_size,
                                            capacity=cfg.gravity_capacity, mac=cfg.mac)
        acc = acc + acc_g
    return Derivs(acc, acc_g, phi, h, rho, vsig, jnp.stack([g_bad, nb_bad, h_bad]))


def _next_dt(d: Derivs, cfg: RunConfig):
    amag = jnp.linalg.norm(d.acc, axis=1)
    dt_force = cfg.c_force * jnp.min(jnp.sqrt(d.h / jnp.maximum(amag, 1e-300)))
    if cfg.hydro:
        return jnp.minimum(cfg.c_cour * jnp.min(d.h / d.vsig), dt_force)
    return dt_force


def _diagnostics(t, dt, x, v, m, d: Derivs, params: sph.SPHParams, hydro: bool):
    mtot = jnp.sum(m)
    e_therm = (jnp.sum(m * params.K * d.rho ** (params.gamma - 1.0)) / (params.gamma - 1.0)
               if hydro else jnp.zeros((), x.dtype))
    return dict(t=t, dt=dt, com=m @ x / mtot, com_velocity=m @ v / mtot, momentum=m @ v,
                net_force=m @ d.acc, e_kin=0.5 * jnp.sum(m * jnp.sum(v * v, axis=1)),
                e_therm=e_therm, e_pot=0.5 * jnp.sum(m * d.phi))


@functools.partial(jax.jit, static_argnames=("cfg",))
def initial_state(x, v, m, h, theta, params, cfg: RunConfig):
    """Forces at t = 0 and the first step: (State, diagnostics of t = 0, problems)."""
    d = derivatives(x, v, m, h, theta, params, cfg)
    dt = _next_dt(d, cfg)
    t0 = jnp.zeros((), x.dtype)
    return State(t0, x, v, d.h, d.acc, dt), _diagnostics(t0, dt, x, v, m, d, params,
                                                         cfg.hydro), d.problems


@functools.partial(jax.jit, static_argnames=("cfg", "steps"))
def run_chunk(state: State, m, theta, params, damping, t_end, *, cfg: RunConfig, steps: int):
    """``steps`` leapfrog steps in one ``lax.scan`` (steps past t_end have dt = 0 and change
    nothing). Returns (final State, per-step diagnostics (steps, ...), problems (3,) any)."""

    def step(carry, _):
        st, bad = carry
        dt = jnp.clip(jnp.minimum(st.dt, t_end - st.t), 0.0, None)
        v_half = st.v + 0.5 * dt * st.acc
        x_new = st.x + dt * v_half
        v_pred = v_half + 0.5 * dt * st.acc
        d = derivatives(x_new, v_pred, m, st.h, theta, params, cfg)
        v_new = (v_half + 0.5 * dt * d.acc) * jnp.exp(-damping * dt)
        active = dt > 0
        new = State(st.t + dt, x_new, v_new, d.h, d.acc, _next_dt(d, cfg))
        new = jax.tree.map(lambda a, b: jnp.where(active, a, b), new, st)
        diag = _diagnostics(new.t, dt, new.x, new.v, m, d, params, cfg.hydro)
        return (new, bad | (d.problems & active)), diag

    (final, bad), diags = jax.lax.scan(step, (state, jnp.zeros((3,), bool)), None, length=steps)
    return final, diags, bad


def _sized(run, cfg: RunConfig, what: str):
    """Call ``run(cfg)`` (returning a tuple whose last element is the problem flags, (3,) or
    (B, 3)) until no flag is set, growing ``cfg`` by :func:`_grow` after each problem (at most 8
    tries). Returns (run's outputs without the flags, the configuration that fitted)."""
    for _ in range(8):
        *out, bad = run(cfg)
        bad = np.asarray(bad).reshape(-1, 3).any(axis=0)
        if not bad.any():
            return out, cfg
        cfg = _grow(cfg, bad)
    raise RuntimeError(f"fmmjax.{what}; see RunConfig")


def _check_step_factors(c_cour, c_force):
    for name, c in (("c_cour", c_cour), ("c_force", c_force)):
        if not (np.isfinite(c) and c > 0):
            raise ValueError(f"{name} must be finite and > 0, got {c}")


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


# run configurations grown after a problem, remembered per (N, starting configuration) so the
# next run of the same shape starts with enough room instead of redoing its chunks again
_LEARNED_CONFIG: dict = {}


def _learned(cfg: RunConfig, n: int) -> RunConfig:
    return _LEARNED_CONFIG.get((n, cfg), cfg)


def _remember(start: RunConfig, n: int, cfg: RunConfig) -> None:
    if cfg != start:
        _LEARNED_CONFIG[(n, start)] = cfg


def _grow(cfg: RunConfig, bad) -> RunConfig:
    g, nb, hb = (bool(b) for b in bad)
    changes = {}
    if g:
        changes["gravity_capacity"] = cfg.gravity_capacity.grown(2)
    if nb:
        changes["neighbour_capacity"] = cfg.neighbour_capacity.grown(2)
    if hb:
        changes["search_factor"] = cfg.search_factor * 1.25
    return dataclasses.replace(cfg, **changes)


def simulate(scene: Scene, t_end: float, *, walk: str = "mutual", kernel: str = "symmetric",
             order: int = 3, theta: float = 0.5, leaf_size: int = 10, mac: str = "source",
             steps_per_chunk: int = 64, max_chunks: int | None = None, progress: bool = True,
             checkpoint: str | os.PathLike | None = None, c_cour: float = C_COUR,
             c_force: float = C_FORCE, dtype=jnp.float64):
    """Integrate ``scene`` to ``t_end``: returns (final State, diagnostics dict of per-step
    numpy arrays named as :data:`DIAGNOSTIC_NAMES`, row 0 = t = 0).

    The run goes in chunks of ``steps_per_chunk`` steps (one compiled scan); a chunk whose lists
    overflowed or whose h outgrew its neighbour search is redone from its start with more room.
    With ``checkpoint`` (a .npz path) the state and diagnostics are saved after every chunk and
    an existing checkpoint is resumed: the result is the same as an uninterrupted run.
    ``c_cour`` and ``c_force`` are the step factors of (39) and of the force criterion. A chunk
    that leaves non-finite values or does not advance t raises RuntimeError (never a silent
    endless loop)."""
    if not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be finite and > 0, got {t_end}")
    if scene.h is None:
        raise ValueError("the scene needs h (smoothing or softening lengths) for the time step")
    check_scene(scene)
    if not 0.0 <= theta <= 1.0:
        raise ValueError(f"theta must lie in [0, 1], got {theta}")
    _check_step_factors(c_cour, c_force)
    cfg = RunConfig(hydro=scene.hydro, gravity=scene.gravity, walk=walk,
                    kernel=get_kernel(kernel, order), leaf_size=leaf_size, mac=mac,
                    gravity_capacity=DEFAULT_CAPACITY[walk], c_cour=float(c_cour),
                    c_force=float(c_force))
    start_cfg = cfg
    cfg = _learned(start_cfg, scene.n)
    m = jnp.asarray(scene.masses, dtype)
    params = jax.tree.map(lambda p: jnp.asarray(p, dtype), scene.params)
    theta = jnp.asarray(theta, dtype)
    damping = jnp.asarray(scene.damping, dtype)
    t_end_arr = jnp.asarray(t_end, dtype)
    x0 = jnp.asarray(scene.positions, dtype)
    v0 = jnp.asarray(scene.velocities, dtype)
    h0 = jnp.asarray(scene.h, dtype)

    diags = None
    if checkpoint is not None and os.path.exists(checkpoint):
        saved = np.load(checkpoint, allow_pickle=False)
        state = State(*(jnp.asarray(saved[f"state_{f}"]) for f in State._fields))
        diags = {k: saved[f"diag_{k}"] for k in DIAGNOSTIC_NAMES}
    else:
        (state, diag0), cfg = _sized(
            lambda c: initial_state(x0, v0, m, h0, theta, params, c), cfg,
            "simulate: could not size the lists for the first step")
        diags = {k: np.asarray(v)[None] for k, v in diag0.items()}

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=float(t_end), initial=float(state.t), unit="t", desc=scene.name)
    chunks = 0
    while float(state.t) < t_end * (1 - 1e-12) and (max_chunks is None or chunks < max_chunks):
        (new_state, chunk_diag), cfg = _sized(
            lambda c: run_chunk(state, m, theta, params, damping, t_end_arr, cfg=c,
                                steps=steps_per_chunk), cfg,
            "simulate: lists kept overflowing")
        _remember(start_cfg, scene.n, cfg)
        _check_progress(state, new_state, t_end, "simulate")
        chunk_diag = _to_numpy(chunk_diag)
        keep = chunk_diag["dt"] > 0
        diags = {k: np.concatenate([diags[k], chunk_diag[k][keep]]) for k in DIAGNOSTIC_NAMES}
        if bar is not None:
            bar.update(float(new_state.t) - float(state.t))
        state = new_state
        chunks += 1
        if checkpoint is not None:
            np.savez(checkpoint, **{f"state_{f}": np.asarray(getattr(state, f))
                                    for f in State._fields},
                     **{f"diag_{k}": v for k, v in diags.items()})
    if bar is not None:
        bar.close()
    return state, diags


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


@functools.lru_cache(maxsize=None)
def _batched_programs(cfg: RunConfig, steps: int, mesh):
    """(initial, chunk) jitted programs vmapped over a leading batch axis of every argument but
    t_end; with a mesh, each device runs the vmapped program on its slice (``jax.shard_map``):
    the members never communicate, so the split changes nothing but where they run."""

    def initial(x, v, m, h, theta, params):
        return jax.vmap(functools.partial(initial_state, cfg=cfg))(x, v, m, h, theta, params)

    def chunk(state, m, theta, params, damping, t_end):
        member = functools.partial(run_chunk, cfg=cfg, steps=steps)
        return jax.vmap(member, in_axes=(0, 0, 0, 0, 0, None))(state, m, theta, params,
                                                               damping, t_end)

    if mesh is not None and mesh.size > 1:
        spec = jax.sharding.PartitionSpec("batch")
        initial = jax.shard_map(initial, mesh=mesh, in_specs=spec, out_specs=spec,
                                check_vma=False)
        chunk = jax.shard_map(chunk, mesh=mesh, in_specs=(spec,) * 5
                              + (jax.sharding.PartitionSpec(),), out_specs=spec,
                              check_vma=False)
    return jax.jit(initial), jax.jit(chunk)


def simulate_batch(scenes, t_end: float, *, theta=0.5, walk: str = "mutual",
                   kernel: str = "symmetric", order: int = 3, leaf_size: int = 10,
                   mac: str = "source", steps_per_chunk: int = 64, mesh=None,
                   progress: bool = True, checkpoint: str | os.PathLike | None = None,
                   max_chunks: int | None = None, c_cour: float = C_COUR,
                   c_force: float = C_FORCE, dtype=jnp.float64):
    """Integrate a batch of B scenes of equal N and equal physics switches to ``t_end`` in one
    jitted, vmapped computation. ``theta`` is a scalar or one value per scene (a theta scan:
    pass the same scene B times). With ``mesh`` (:func:`batch_mesh`) the batch is split over its
    devices; B is padded to a multiple of the device count by repeating the last member (the
    copies are dropped).

    Every member has its own global dt; the chunk loop runs until every member reached t_end
    (a member that has arrived takes dt = 0 steps, which change nothing and are dropped). If
    any member overflows a list or outgrows its search radius, the chunk is redone for all with
    more room. With ``checkpoint`` (a .npz path) the batch is saved after every chunk and an
    existing checkpoint is resumed, as in :func:`simulate`. Returns (final States stacked
    (B, ...), list of B diagnostics dicts as from :func:`simulate`)."""
    scenes = list(scenes)
    if not scenes:
        raise ValueError("simulate_batch needs at least one scene")
    if not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be finite and > 0, got {t_end}")
    first = scenes[0]
    for s in scenes:
        check_scene(s)
        if s.h is None:
            raise ValueError(f"scene {s.name!r} needs h for the time step")
        if s.n != first.n or s.hydro != first.hydro or s.gravity != first.gravity:
            raise ValueError("simulate_batch: every scene needs the same N and physics switches "
                             f"({first.name!r}: N={first.n}; {s.name!r}: N={s.n})")
    b = len(scenes)
    thetas = np.broadcast_to(np.asarray(theta, float), (b,))
    if np.any((thetas < 0) | (thetas > 1)):
        raise ValueError(f"theta must lie in [0, 1], got {thetas}")
    n_dev = 1 if mesh is None else mesh.size
    b_pad = -(-b // n_dev) * n_dev
    members = scenes + [scenes[-1]] * (b_pad - b)
    thetas = np.concatenate([thetas, np.full(b_pad - b, thetas[-1])])

    def stack(get):
        return jnp.asarray(np.stack([np.asarray(get(s), float) for s in members]), dtype)

    x0, v0 = stack(lambda s: s.positions), stack(lambda s: s.velocities)
    m, h0 = stack(lambda s: s.masses), stack(lambda s: np.broadcast_to(s.h, (s.n,)))
    params = jax.tree.map(lambda *p: jnp.asarray(np.asarray(p, float), dtype),
                          *[s.params for s in members])
    damping = stack(lambda s: s.damping)
    theta_arr = jnp.asarray(thetas, dtype)
    t_end_arr = jnp.asarray(t_end, dtype)
    if mesh is not None and mesh.size > 1:
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        x0, v0, m, h0, params, damping, theta_arr = jax.device_put(
            (x0, v0, m, h0, params, damping, theta_arr), sharding)
    _check_step_factors(c_cour, c_force)
    cfg = RunConfig(hydro=first.hydro, gravity=first.gravity, walk=walk,
                    kernel=get_kernel(kernel, order), leaf_size=leaf_size, mac=mac,
                    gravity_capacity=DEFAULT_CAPACITY[walk], c_cour=float(c_cour),
                    c_force=float(c_force))
    start_cfg = cfg
    cfg = _learned(start_cfg, first.n)

    if checkpoint is not None and os.path.exists(checkpoint):
        saved = np.load(checkpoint, allow_pickle=False)
        if saved["state_x"].shape != (b_pad,) + x0.shape[1:]:
            raise ValueError(f"checkpoint {checkpoint} holds another batch shape")
        state = State(*(jnp.asarray(saved[f"state_{f}"]) for f in State._fields))
        if mesh is not None and mesh.size > 1:
            state = jax.device_put(state, sharding)
        diags = [{k: saved[f"diag_{k}_{i}"] for k in DIAGNOSTIC_NAMES} for i in range(b)]
    else:
        (state, diag0), cfg = _sized(
            lambda c: _batched_programs(c, steps_per_chunk, mesh)[0](x0, v0, m, h0, theta_arr,
                                                                      params), cfg,
            "simulate_batch: could not size the lists for the first step")
        diag0 = _to_numpy(diag0)
        diags = [{k: diag0[k][i][None] for k in DIAGNOSTIC_NAMES} for i in range(b)]

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=float(t_end), unit="t", desc=f"batch of {b} x {first.name}")
    t_min = float(np.min(np.asarray(state.t)[:b]))
    if bar is not None:
        bar.update(t_min)
    chunks = 0
    while t_min < t_end * (1 - 1e-12) and (max_chunks is None or chunks < max_chunks):
        chunks += 1
        (new_state, chunk_diag), cfg = _sized(
            lambda c: _batched_programs(c, steps_per_chunk, mesh)[1](state, m, theta_arr, params,
                                                                      damping, t_end_arr), cfg,
            "simulate_batch: lists kept overflowing")
        _remember(start_cfg, first.n, cfg)
        _check_progress(jax.tree.map(lambda a: a[:b], state),
                        jax.tree.map(lambda a: a[:b], new_state), t_end, "simulate_batch")
        chunk_diag = _to_numpy(chunk_diag)
        for i in range(b):
            keep = chunk_diag["dt"][i] > 0
            diags[i] = {k: np.concatenate([diags[i][k], chunk_diag[k][i][keep]])
                        for k in DIAGNOSTIC_NAMES}
        state = new_state
        if checkpoint is not None:
            np.savez(checkpoint, **{f"state_{f}": np.asarray(getattr(state, f))
                                    for f in State._fields},
                     **{f"diag_{k}_{i}": d[k] for i, d in enumerate(diags) for k in d})
        t_new = float(np.min(np.asarray(state.t)[:b]))
        if bar is not None:
            bar.update(t_new - t_min)
        t_min = t_new
    if bar is not None:
        bar.close()
    state = jax.tree.map(lambda a: a[:b], state)
    return state, diags
