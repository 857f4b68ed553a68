"""``python -m fmmjax sedov``: the Sedov-Taylor blast test of the energy equation and the
viscosity switch (:func:`fmmjax.scenes.sedov_blast`, hydro only, adiabatic).

A blast of energy E in a cold uniform medium of density rho_0 drives a shock at
R_s(t) = xi_0 (E t^2 / rho_0)^(1/5) (Sedov 1959; xi_0 = 1.15167 for gamma = 5/3, Kamm & Timmes
2007), with the strong-shock density jump (gamma + 1) / (gamma - 1) = 4 right behind it. Each
run goes to the time at which R_s = ``shock_fraction`` of the sphere's radius and reports the
measured shock radius (the radius of the largest mean density over radial bins of width
R / 40), the peak of that binned density, the relative error of the total energy
E_kin + E_therm (conserved exactly by the equations; the leapfrog's error), the largest
|sum m v| / sum m |v| and the wall time (compile included). SPH smears the shock over a few h,
so the binned peak stays well below 4 rho_0 at these particle numbers; the shock radius is the
check.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from .tables import markdown_table

SEDOV_COLUMNS = [("N", "n"), ("viscosity", "viscosity"), ("steps", "steps"),
                 ("t", "t", ".4f"), ("R_s analytic", "r_analytic", ".4f"),
                 ("R_s measured", "r_measured", ".4f"), ("rel. diff", "r_error", ".3f"),
                 ("peak rho / rho_0", "peak", ".3f"), ("|dE/E|", "energy_error", ".2e"),
                 ("momentum", "momentum", ".1e"), ("wall s", "wall_s", ".1f")]


def shock_radius(positions, rho, radius: float, bins: int = 40):
    """(radius of the largest mean density over ``bins`` equal radial bins out to
    ``radius``, that mean density): the shock of a blast wave. positions (N, 3), rho (N,)."""
    r = np.linalg.norm(np.asarray(positions), axis=1)
    edges = np.linspace(0.0, radius, bins + 1)
    which = np.digitize(r, edges) - 1
    inside = (which >= 0) & (which < bins)
    total = np.bincount(which[inside], weights=np.asarray(rho)[inside], minlength=bins)
    count = np.bincount(which[inside], minlength=bins)
    mean = np.where(count > 0, total / np.maximum(count, 1), 0.0)
    k = int(np.argmax(mean))
    return 0.5 * (edges[k] + edges[k + 1]), float(mean[k])


def sedov_run(n_particles: int, viscosity: str = "switch", shock_fraction: float = 0.6,
              steps_per_chunk: int = 128) -> dict:
    """One adiabatic blast of :func:`fmmjax.scenes.sedov_blast` to the time at which the
    analytic shock reaches ``shock_fraction`` of the radius; a row of :data:`SEDOV_COLUMNS`
    (lengths in units of the sphere's radius)."""
    from .. import integrator, scenes

    scene = scenes.sedov_blast(n_particles)
    meta = scene.meta
    r_analytic = shock_fraction * meta["radius"]
    t_end = float(np.sqrt((r_analytic / meta["xi0"]) ** 5 * meta["rho0"] / meta["energy"]))
    start = time.perf_counter()
    state, diag = integrator.simulate(scene, t_end, energy="adiabatic", viscosity=viscosity,
                                      progress=False, steps_per_chunk=steps_per_chunk)
    wall = time.perf_counter() - start
    h = np.asarray(state.h)
    rho = scene.masses * (scene.params.h_fact / h) ** 3  # the h-rho relation of eq. (40)
    r_measured, peak = shock_radius(state.x, rho, meta["radius"])
    energy = diag["e_kin"] + diag["e_therm"]
    speeds = np.linalg.norm(np.asarray(state.v), axis=1)
    momentum = float(np.linalg.norm(diag["momentum"][-1]) / max(np.sum(scene.masses * speeds),
                                                                 1e-300))
    return dict(n=scene.n, viscosity=viscosity, steps=len(diag["t"]) - 1, t=t_end,
                r_analytic=r_analytic, r_measured=r_measured,
                r_error=(r_measured - r_analytic) / r_analytic, peak=peak / meta["rho0"],
                energy_error=float(np.max(np.abs(energy - energy[0])) / energy[0]),
                momentum=momentum, wall_s=wall)


def main(argv=None):
    """``python -m fmmjax sedov [--n N ...] [--viscosity V ...] [--shock-fraction F]``."""
    p = argparse.ArgumentParser(prog="python -m fmmjax sedov", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[4000, 8000],
                   help="particle numbers requested (the lattice gives a few more; "
                        "default: 4000 8000)")
    p.add_argument("--viscosity", nargs="+", choices=["constant", "switch"],
                   default=["constant", "switch"],
                   help="constant alpha = 1 or PHANTOM's switch (default: both)")
    p.add_argument("--shock-fraction", type=float, default=0.6,
                   help="run until the analytic shock is at this fraction of the radius "
                        "(default: 0.6)")
    a = p.parse_args(argv)
    if not 0 < a.shock_fraction < 1:
        p.error("--shock-fraction must lie in (0, 1)")
    import jax

    jax.config.update("jax_enable_x64", True)
    from ..bench.timing import machine_line

    rows = [sedov_run(n, v, a.shock_fraction) for n in a.n for v in a.viscosity]
    print(f"\nSedov-Taylor blast, gamma = 5/3, E = 1, rho_0 = 1, R = 1 (hydro only, adiabatic)"
          f"\n\n{machine_line()}\n")
    print(markdown_table(rows, SEDOV_COLUMNS))
    return 0
