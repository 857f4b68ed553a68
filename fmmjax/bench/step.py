"""``python -m fmmjax bench step``: time per SPH step of the neutron star, split into stages.

For each N: the neighbour lists (tree build with the search radii, leaf-pair walk, per-particle
lists), the density + h Newton iterations on them, the hydro forces (pressure + viscosity) on
them, the three together as one SPH evaluation (``sph.sph_forces``, as a step runs it), self-gravity
(``tree_gravity``: tree with moments, walk, M2L, L2P, P2P), and one full leapfrog step inside
``run_chunk`` (all of them plus the kick-drift-kick and the diagnostics), each jitted alone and
timed by :func:`fmmjax.bench.timing.time_call`: median of ``repeats`` calls after a warm-up with
``block_until_ready``, compile time separate, seconds; peak resident memory of the process so
far (``ru_maxrss``, MiB) in each table's title. The star: :func:`fmmjax.scenes.neutron_star`
(the paper's section 6, eq. 45: n = 1 polytrope, gamma = 2, R = 10 km, M = 1 M_sun), float64.

``--settle S``: time the state after S steps of the run instead of the initial one (the star's
first steps, from its unrelaxed start, search neighbours at nearly every step; a long run's
steps are those of a settled state, most of them on kept lists). ``--energy`` and
``--viscosity``: PHANTOM's energy equation and viscosity switch
(:func:`fmmjax.integrator.simulate`).
"""
from __future__ import annotations

import argparse
import dataclasses
import resource

import numpy as np

from .stages import print_stage_table
from .timing import time_call

CHUNK_STEPS = 32  # steps of the chunk whose time per step is reported


def _sized(run, cfg):
    """``run(cfg)`` -> (..., Problems), redone with grown capacities as simulate does."""
    for _ in range(8):
        *out, bad = run(cfg)
        if not any(bad.on_host()):
            return out, cfg
        cfg = cfg.grown(bad.on_host())
    raise RuntimeError("bench step: the lists could not be sized")


def step_table(n, *, walk="mutual", kernel="symmetric", order=3, theta=0.5, repeats=3,
               settle=0, energy="barotropic", viscosity="constant", search_factor=None,
               list_width=None):
    """Rows (stage, run s, compile s) of one SPH step of the neutron star of ``n`` particles,
    the lists sized first as :func:`fmmjax.simulate` would; with ``settle`` > 0 of the state
    after that many steps (in chunks of CHUNK_STEPS). ``search_factor`` (the lists' skin,
    ``RunConfig.search_factor``) and ``list_width`` (the dense per-particle list width K,
    ``NeighbourCapacity.per_particle``): None keeps the run's defaults."""
    import jax
    import jax.numpy as jnp

    from .. import integrator, scenes, sph
    from ..solver import tree_gravity
    from ..kernels import get_kernel

    star = scenes.neutron_star(n)
    cfg = integrator.RunConfig(walk=walk, kernel=get_kernel(kernel, order), energy=energy,
                               viscosity=viscosity)
    if search_factor is not None:
        cfg = dataclasses.replace(cfg, search_factor=search_factor)
    if list_width is not None:
        cfg = dataclasses.replace(cfg, neighbour_capacity=dataclasses.replace(
            cfg.neighbour_capacity, per_particle=list_width))
    x = jnp.asarray(star.positions)
    v = jnp.asarray(star.velocities)
    m = jnp.asarray(star.masses)
    h = jnp.asarray(star.h)
    params = jax.tree.map(jnp.asarray, star.params)
    th = jnp.asarray(theta)
    u0 = integrator.initial_energies(star) if energy == "adiabatic" else None
    (state, _), cfg = _sized(lambda c: integrator.initial_state(x, v, m, h, th, params, c, u0),
                             cfg)
    for _ in range(-(-settle // CHUNK_STEPS)):  # the run's first steps, as simulate runs them
        (state, _), cfg = _sized(lambda c: integrator.run_chunk(
            state, m, th, params, jnp.asarray(0.0), jnp.asarray(1e30), cfg=c,
            steps=CHUNK_STEPS), cfg)
    x, v, h = state.x, state.v, state.h
    rows = []

    def timed(name, fn, *args):
        """Time jax.jit(fn)(*args), append (name, run s, compile s); return the output."""
        t = time_call(fn, *args, repeats=repeats)
        rows.append((name, t.run_s, t.compile_s))
        return t.output

    from ..neighbours import neighbour_lists
    from ..tree import to_slots
    hs = h * cfg.search_factor
    tree, lists = timed("neighbour lists (tree, walk, lists)", lambda x, m, hs: neighbour_lists(
        x, m, hs, leaf_size=cfg.leaf_size, capacity=cfg.neighbour_capacity), x, m, hs)
    xs, ms = to_slots(x, tree), to_slots(m, tree)
    res = timed("density + h (Newton on the lists)", lambda xs, ms, hh, hs, sv, nl:
                sph.solve_density(xs, ms, sv, hh, hs, nl, h_fact=params.h_fact), xs, ms,
                to_slots(h, tree, 1.0), to_slots(hs, tree, 1.0), tree.valid, lists)
    vs = to_slots(v, tree)
    us = None if state.u is None else to_slots(state.u, tree)
    alphas = None if state.alpha is None else to_slots(state.alpha, tree)
    timed("hydro forces (on the lists)", lambda xs, vs, ms, sv, r, hh, o, nl, us, al:
          sph.hydro_list_accelerations(xs, vs, ms, sv, r, hh, o, nl, params, us, al),
          xs, vs, ms, tree.valid, res.rho, res.h, res.omega, lists, us, alphas)
    sphf = timed("SPH with a new search (sph_forces)",
                 lambda x, v, m, hh, u, al, a: sph.sph_forces(
                     x, v, m, hh, params, cfg.search_factor, leaf_size=cfg.leaf_size,
                     capacity=cfg.neighbour_capacity, u=u, alpha=al, acc_prev=a,
                     conductivity_speed="projected"), x, v, m, h, state.u, state.alpha,
                 state.acc)
    h_new = sphf.h
    timed(f"gravity ({walk}, {kernel} p={order}, theta={theta})", lambda x, m, hh, th:
          tree_gravity(x, m, hh, th, walk=cfg.walk, kernel=cfg.kernel, leaf_size=cfg.leaf_size,
                       capacity=cfg.gravity_capacity, mac=cfg.mac), x, m, h_new, th)

    def chunk(st, steps):
        return integrator.run_chunk(st, m, th, params, jnp.asarray(0.0), jnp.asarray(1e30),
                                    cfg=cfg, steps=steps)

    def with_searches(out, steps):
        """Name the last row with the neighbour searches its call of ``steps`` steps ran (a
        step on kept lists still searches when an h leaves its radius); time per step."""
        name, run_s, compile_s = rows[-1]
        searches = int(np.sum(np.asarray(out[1]["neighbour_searches"])))
        rows[-1] = (f"{name} ({searches} neighbour searches in {steps} "
                    f"step{'s' if steps > 1 else ''})",
                    run_s / steps, compile_s)

    with_searches(timed("full leapfrog step, cached neighbour lists", lambda st: chunk(st, 1),
                        state), 1)
    with_searches(timed("full leapfrog step, new neighbour search", lambda st: chunk(st, 1),
                        state._replace(neighbours=None)), 1)
    with_searches(timed(f"{CHUNK_STEPS} steps (run_chunk), per step",
                        lambda st: chunk(st, CHUNK_STEPS), state), CHUNK_STEPS)
    return rows


def main(argv=None):
    """``python -m fmmjax bench step [--n N ...] [--walk W] [--repeats R]``: one table per N."""
    p = argparse.ArgumentParser(prog="python -m fmmjax bench step", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 50000],
                   help="particle numbers of the neutron star, one table each "
                        "(default: 1000 10000 50000)")
    p.add_argument("--walk", choices=["mutual", "phantom"], default="mutual",
                   help="gravity walk (default: mutual)")
    p.add_argument("--kernel", choices=["symmetric", "stepwise"], default="symmetric",
                   help="gravity kernel (default: symmetric; the drift runs' phantom walk "
                        "uses stepwise, PHANTOM's)")
    p.add_argument("--order", type=int, default=3,
                   help="expansion order of the symmetric kernel (default: 3)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed calls per stage; the table gives their median (default: 3)")
    p.add_argument("--settle", type=int, default=0,
                   help="time the state after this many steps of the run (rounded up to "
                        f"chunks of {CHUNK_STEPS}; default: 0, the initial state)")
    p.add_argument("--energy", choices=["barotropic", "adiabatic"], default="barotropic",
                   help="equation of state / energy equation (default: barotropic)")
    p.add_argument("--viscosity", choices=["constant", "switch"], default="constant",
                   help="constant alpha or PHANTOM's switch (default: constant)")
    p.add_argument("--search-factor", type=float, default=None,
                   help="the SPH lists' search radius / h, their Verlet skin (default: the "
                        "run's, 1.15)")
    p.add_argument("--list-width", type=int, default=None,
                   help="dense per-particle neighbour list width K (default: the run's, 128; "
                        "a wider skin needs it wider, about as the cube of the factor)")
    a = p.parse_args(argv)  # first: --help and bad options answer before any work
    if a.settle < 0:
        p.error("--settle must be >= 0")
    if a.search_factor is not None and not 1.0 < a.search_factor <= 3.0:
        p.error("--search-factor must be in (1, 3]")
    if a.list_width is not None and a.list_width < 1:
        p.error("--list-width must be >= 1")
    import jax

    jax.config.update("jax_enable_x64", True)
    for n in a.n:
        rows = step_table(n, walk=a.walk, kernel=a.kernel, order=a.order, repeats=a.repeats,
                          settle=a.settle, energy=a.energy, viscosity=a.viscosity,
                          search_factor=a.search_factor, list_width=a.list_width)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        what = f", {a.walk} walk, {a.kernel} kernel"
        if a.settle:
            what += f", after {-(-a.settle // CHUNK_STEPS) * CHUNK_STEPS} steps"
        if (a.energy, a.viscosity) != ("barotropic", "constant"):
            what += f", {a.energy}, viscosity {a.viscosity}"
        if a.search_factor is not None or a.list_width is not None:
            what += f", search factor {a.search_factor or 'default'}, K {a.list_width or 'default'}"
        print_stage_table(f"neutron star N = {n}{what}; peak RSS so far {rss:.0f} MiB", rows)
    return 0


if __name__ == "__main__":
    main()
