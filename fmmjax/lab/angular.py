"""``python -m fmmjax angular``: angular momentum as a measurement (issue: conserve angular
momentum too). For the neutron star at rest and in rigid rotation
(:func:`fmmjax.scenes.rotating_star`), under PHANTOM's walk (stepwise kernel), the mutual walk
(symmetric p = 3), both at theta = 0.5, the mutual walk with ``angular=True`` (each far pair's
forces the gradient of its truncated pair energy), and theta = 0 (direct summation):

* the torque residual of one gravity call at t = 0, |sum m x cross a| / sum m |x| |a|
  (:func:`fmmjax.metrics.torque_residual`), beside the momentum residual;
* over a run to ``t_end``: max_t |L(t) - L(0)| in units of M sqrt(G M R) (the star's natural
  angular momentum; the rotating star at omega = 0.3 has |L| ~ 0.26 of it) and, for the
  rotating star, relative to |L(0)|; max_t |P(t)| in units of M sqrt(G M / R).

Pairwise central forces (direct summation, SPH pressure and viscosity along r_ij) conserve L,
and the leapfrog with one global step keeps it, so theta = 0 is the round-off floor; a tree's
truncated cell-cell forces are not central and leak L, the mutual walk included (it keeps only
Newton's third law) unless ``angular=True``.
"""
from __future__ import annotations

import argparse

import numpy as np

CONFIGS = (("phantom", "stepwise", 0.5, False), ("mutual", "symmetric", 0.5, False),
           ("mutual", "symmetric", 0.5, True), ("mutual", "symmetric", 0.0, False))
COLUMNS = [("scene", "scene"), ("walk", "walk"), ("kernel", "kernel"), ("angular", "angular"),
           ("theta", "theta", ".2g"),
           ("N", "n"), ("T", "t_end", ".4g"), ("steps", "steps"),
           ("torque residual (t = 0)", "torque", ".2e"),
           ("momentum residual (t = 0)", "momentum", ".2e"),
           ("max |dL| / M sqrt(GMR)", "dl", ".2e"), ("max |dL| / |L(0)|", "dl_rel", ".2e"),
           ("max |P| / M sqrt(GM/R)", "p", ".2e")]


def angular_rows(n: int, t_end: float, omega: float = 0.3, seed: int = 0,
                 steps_per_chunk: int = 32) -> list[dict]:
    """One row per scene (at rest, rotating at ``omega``) and configuration (:data:`CONFIGS`)."""
    import jax.numpy as jnp

    from .. import gravity, scenes, simulate
    from ..metrics import momentum_residual, torque_residual

    rows = []
    for scene in (scenes.neutron_star(n, seed=seed),
                  scenes.rotating_star(n, omega=omega, seed=seed)):
        mass, radius = scene.meta["mass"], scene.meta["radius"]
        l_unit = mass * np.sqrt(mass * radius)
        p_unit = mass * np.sqrt(mass / radius)
        x, m, h = (jnp.asarray(a) for a in (scene.positions, scene.masses, scene.h))
        for walk, kernel, theta, angular in CONFIGS:
            acc, _ = gravity(x, m, h, theta=theta, walk=walk, kernel=kernel, order=3,
                             angular=angular)
            _, d = simulate(scene, t_end, walk=walk, kernel=kernel, order=3, theta=theta,
                            steps_per_chunk=steps_per_chunk, progress=False, angular=angular)
            dl = np.linalg.norm(d["angular_momentum"] - d["angular_momentum"][0], axis=1).max()
            l0 = np.linalg.norm(d["angular_momentum"][0])
            rows.append(dict(scene=scene.name, walk=walk, kernel=kernel, angular=angular,
                             theta=theta, n=scene.n,
                             t_end=t_end, steps=len(d["t"]) - 1,
                             torque=torque_residual(x, m, acc), momentum=momentum_residual(m, acc),
                             dl=dl / l_unit, dl_rel=dl / l0 if l0 > 0 else float("nan"),
                             p=np.linalg.norm(d["momentum"], axis=1).max() / p_unit))
    return rows


def main(argv=None) -> int:
    """``python -m fmmjax angular [--n N] [--t-end T] [--omega W]``: one table."""
    p = argparse.ArgumentParser(prog="python -m fmmjax angular", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1000, help="particles (default 1000)")
    p.add_argument("--t-end", type=float, default=200.0, help="end time in u_time (default 200)")
    p.add_argument("--omega", type=float, default=0.3,
                   help="rotation rate of the rotating star in sqrt(GM/R^3) (default 0.3)")
    a = p.parse_args(argv)
    if a.n < 2 or not a.t_end > 0 or not a.omega >= 0:
        p.error("need --n >= 2, --t-end > 0, --omega >= 0")
    import jax

    from ..bench.timing import machine_line
    from .tables import markdown_table

    jax.config.update("jax_enable_x64", True)
    rows = angular_rows(a.n, a.t_end, a.omega)
    print(machine_line() + "\n")
    print(markdown_table(rows, COLUMNS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
