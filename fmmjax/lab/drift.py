"""The drift experiments of Potashov (2024), sections 5-6: a star's centre of mass under
PHANTOM's leaf <- node walk against the mutual walk.

A *run group* is one :func:`fmmjax.integrator.simulate_batch` call: one scene kind and N, one
walk and kernel, a batch of theta values x random realisations (seeds) integrated by one jitted,
vmapped program. :func:`run_group` saves its per-step diagnostics (``<tag>.npz``) and resumes
an interrupted group from its checkpoint.

Measurements (per run, from the per-step diagnostics):

- displacement d(t) = |X_com(t) - X_com(0)| (u_dist = 1 km for the star scenes);
- the per-step net force f = |sum_i m_i a_i| (the paper's f; F = max_t f, Fig. 5);
- the random walk with memory, eq. (36)-(38): a kick of random direction and magnitude uniform in
  [0, F] per step dt gives rms displacement (F/M) sqrt(dt/3) T^(3/2) (37) and rms velocity
  (F/M) sqrt(dt/3) T^(1/2) (38) -- :func:`random_walk_prediction`, and the same process drawn
  numerically, :func:`synthetic_kicks`;
- power laws (F ~ N^sigma, eq. 48; d ~ T^a) fitted by least squares in log-log with the
  coefficient covariance (``numpy.polyfit(..., cov=True)``), :func:`fit_power_law`.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import scenes as scene_lib
from ..integrator import simulate_batch

__all__ = ["RunGroup", "run_group", "displacement", "net_force", "run_summary", "list_census",
           "fit_power_law", "random_walk_prediction", "synthetic_kicks", "SCENES"]

SCENES = {"neutron_star": scene_lib.neutron_star, "white_dwarf": scene_lib.white_dwarf}


@dataclasses.dataclass(frozen=True)
class RunGroup:
    """One batch of runs: scene kind and N, walk, kernel (order for "symmetric"), the theta
    values and seeds (the batch is their product), end time t_end (code units)."""

    n: int
    t_end: float
    walk: str = "phantom"
    kernel: str = "stepwise"
    order: int = 3
    thetas: tuple = (0.5,)
    seeds: tuple = (0,)
    scene: str = "neutron_star"

    @property
    def members(self) -> list[tuple[float, int]]:
        return [(th, s) for th in self.thetas for s in self.seeds]

    @property
    def kernel_label(self) -> str:
        return "stepwise" if self.kernel == "stepwise" else f"p{self.order}"

    @property
    def tag(self) -> str:
        th = "-".join(f"{t:g}" for t in self.thetas)
        sd = "-".join(str(s) for s in self.seeds)
        return (f"{self.scene}_N{self.n}_{self.walk}_{self.kernel_label}_th{th}_s{sd}"
                f"_T{self.t_end:g}")


def run_group(group: RunGroup, out_dir, *, steps_per_chunk: int = 64, progress: bool = True,
              mesh=None) -> list[dict]:
    """Run (or load, or resume) a group. Returns one dict per member: the diagnostics arrays
    plus ``theta``, ``seed``, ``n``, ``walk``, ``kernel``, ``scene``, ``mass``, ``radius`` and
    ``wall_s`` (run time of the group, including compilation, shared by its members)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    done = out / f"{group.tag}.npz"
    if done.exists():
        saved = np.load(done, allow_pickle=False)
        meta = json.loads(str(saved["meta"]))
        return [dict({k[len(f"m{i}_"):]: saved[k] for k in saved.files
                      if k.startswith(f"m{i}_")}, **meta[i]) for i in range(len(meta))]
    make = SCENES[group.scene]
    scenes = [make(group.n, seed=s) for _, s in group.members]
    thetas = [th for th, _ in group.members]
    t0 = time.perf_counter()
    _, diags = simulate_batch(scenes, group.t_end, theta=thetas, walk=group.walk,
                              kernel=group.kernel, order=group.order,
                              steps_per_chunk=steps_per_chunk, mesh=mesh, progress=progress,
                              checkpoint=out / f"{group.tag}.partial.npz")
    wall = time.perf_counter() - t0
    meta = [dict(theta=th, seed=s, n=group.n, walk=group.walk, kernel=group.kernel_label,
                 scene=group.scene, mass=float(sc.meta.get("mass", sc.masses.sum())),
                 radius=float(sc.meta.get("radius", 0.0)), wall_s=wall)
            for (th, s), sc in zip(group.members, scenes)]
    np.savez(done, meta=json.dumps(meta),
             **{f"m{i}_{k}": v for i, d in enumerate(diags) for k, v in d.items()})
    partial = out / f"{group.tag}.partial.npz"
    if partial.exists():
        partial.unlink()
    return [dict(d, **mt) for d, mt in zip(diags, meta)]


def displacement(diag) -> np.ndarray:
    """|X_com(t) - X_com(0)| per step (steps,)."""
    return np.linalg.norm(diag["com"] - diag["com"][0], axis=1)


def net_force(diag) -> np.ndarray:
    """The paper's f = |sum_i m_i a_i| per step (steps,)."""
    return np.linalg.norm(diag["net_force"], axis=1)


def run_summary(run: dict) -> dict:
    """One table row: final displacement, its ratio to R, F = max f, median f, mean dt, the
    prediction of eq. (37) from this run's F, mean dt and T, steps, final |V_com|, and the
    coherence |sum_n f_n dt_n| / sum_n |f_n| dt_n of the net-force vectors (1: every kick in one
    direction; about 1/sqrt(steps) for the independent random kicks of eq. 36)."""
    d = displacement(run)
    f = net_force(run)[1:]
    dt = run["dt"][1:]
    T = float(run["t"][-1])
    mass = run["mass"]
    return dict(scene=run["scene"], n=int(run["n"]), walk=run["walk"], kernel=run["kernel"],
                theta=float(run["theta"]), seed=int(run["seed"]), T=T, steps=len(dt),
                mean_dt=float(dt.mean()), displacement=float(d[-1]),
                displacement_over_R=float(d[-1] / run["radius"]) if run["radius"] else np.nan,
                F_max=float(f.max()), f_median=float(np.median(f)),
                v_com=float(np.linalg.norm(run["com_velocity"][-1])),
                coherence=float(np.linalg.norm(run["net_force"][1:].T @ dt)
                                / max(float(net_force(run)[1:] @ dt), 1e-300)),
                eq37=float(random_walk_prediction(f.max(), mass, dt.mean(), T)[0]),
                wall_s=float(run["wall_s"]))


def list_census(scene, thetas, *, walk: str = "phantom", leaf_size: int = 10):
    """How the walk splits the initial scene's interactions: for each theta, (far pairs, near
    leaf pairs, all leaf pairs) of ``walk`` on the scene's tree with its h (criteria (4) and
    (5)). With the phantom walk a far pair is (leaf, node) and near pairs are (leaf, leaf); with
    the mutual walk (:func:`fmmjax.walks.dual_walk`) both are pairs of nodes of any level."""
    from .. import solver
    from ..tree import tree_layout
    from ..walks import WalkCapacity

    x = jnp.asarray(scene.positions)
    m = jnp.asarray(scene.masses, x.dtype)
    h = jnp.asarray(scene.h, x.dtype)
    n_leaves = 1 << tree_layout(scene.n, leaf_size).depth
    # room for everything (the mutual walk's pairs may also join nodes below the leaves)
    room = n_leaves if walk == "phantom" else 4 * n_leaves
    capacity = WalkCapacity(room, room, 2 * room)

    @jax.jit
    def counts(x, m, h, theta):  # one compiled walk for every theta (theta is traced)
        tree, layout = solver.walk_tree(x, m, h, walk=walk, kernel=None, leaf_size=leaf_size)
        lists = solver.interaction_lists(tree, layout, theta, walk, capacity,
                                         leaf_size=leaf_size)
        if walk == "mutual":  # cell-cell and cell-body far pairs, node and node-body near pairs
            return (jnp.sum(lists.far_valid) + jnp.sum(lists.far_body_valid),
                    jnp.sum(lists.near_valid) + jnp.sum(lists.near_body_valid), lists.overflow)
        return (jnp.sum(jnp.concatenate(lists.far_valid)), jnp.sum(lists.near_valid),
                lists.overflow)

    rows = []
    for th in thetas:
        far, near, overflow = counts(x, m, h, jnp.asarray(th, x.dtype))
        if bool(overflow):  # cannot happen with room for every pair; never count a cut list
            raise RuntimeError("list_census: interaction lists overflowed")
        rows.append((float(th), int(far), int(near), n_leaves * n_leaves))
    return rows


def fit_power_law(x, y):
    """Least-squares fit of log y = a log x + b. Returns (a, sigma_a, exp(b)); sigma_a from the
    coefficient covariance scaled by the residuals (needs at least 3 points; NaN with 2)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    if lx.size >= 4:
        coef, cov = np.polyfit(lx, ly, 1, cov=True)
        err = float(np.sqrt(cov[0, 0]))
    else:
        coef = np.polyfit(lx, ly, 1)
        if lx.size == 3:
            resid = ly - np.polyval(coef, lx)
            s2 = float(resid @ resid) / (lx.size - 2)
            err = float(np.sqrt(s2 / np.sum((lx - lx.mean()) ** 2)))
        else:
            err = float("nan")
    return float(coef[0]), err, float(np.exp(coef[1]))


def random_walk_prediction(F, M, dt, T):
    """rms centre-of-mass displacement and velocity after time T of kicks of random direction,
    magnitude uniform in [0, F], one per step dt, on a mass M.

    Returns (r_eq37, v_eq38, r_integrated): the paper's (37) r = (F/M) sqrt(dt/3) T^(3/2), its
    (38) v = (F/M) sqrt(dt/3) T^(1/2), and the displacement that integrating that velocity gives,
    <r^2> = D int_0^T int_0^T min(t, t') dt dt' = D T^3 / 3 with D = <v^2>/T = F^2 dt / (3 M^2),
    i.e. r = (F/M) sqrt(dt/9) T^(3/2): (37) is sqrt(3) larger (it takes <r^2> = <v^2> T^2)."""
    amp = F / M * np.sqrt(dt / 3.0)
    T = np.asarray(T, float)
    return amp * T**1.5, amp * T**0.5, amp / np.sqrt(3.0) * T**1.5


def synthetic_kicks(key, F, M, dt, steps: int, realisations: int = 2000):
    """Draw the process of eq. (36): each step dt a force of uniform random direction and
    magnitude uniform in [0, F] acts on the mass M (kick-drift). Returns (t (steps,),
    rms displacement (steps,), rms velocity (steps,)) over the realisations."""

    def one(k):
        def step(carry, kk):
            x, v = carry
            k1, k2 = jax.random.split(kk)
            d = jax.random.normal(k1, (3,))
            f = F * jax.random.uniform(k2) * d / jnp.linalg.norm(d)
            v = v + f / M * dt
            x = x + v * dt
            return (x, v), (x, v)

        zero = jnp.zeros(3)
        _, (xs, vs) = jax.lax.scan(step, (zero, zero), jax.random.split(k, steps))
        return xs, vs

    xs, vs = jax.jit(jax.vmap(one))(jax.random.split(key, realisations))
    r = np.sqrt(np.mean(np.sum(np.asarray(xs) ** 2, -1), 0))
    v = np.sqrt(np.mean(np.sum(np.asarray(vs) ** 2, -1), 0))
    return dt * np.arange(1, steps + 1), r, v
