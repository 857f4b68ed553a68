"""``python -m fmmjax bench batch``: how to batch drift runs -- vmap at fixed N, and over N.

Table 1 (fixed N): time per leapfrog step of a vmapped batch of B neutron-star runs (one
program, :func:`fmmjax.integrator.simulate_batch`'s chunk) against B single runs one after the
other. The lists' ``lax.cond`` chunk skips are batch-wide (``solver.any_in_batch``): a chunk is
computed for every member when any member has a pair in it, so a member may do more work than
alone -- the ratio says whether batching pays on this machine. B = 1 runs the single run's
program.

Table 2 (over N): compile seconds and seconds per step for each N. A run over several N either
compiles once per N (cost: sum over N of compile + steps x t(N)) or pads every member to the
largest N in one program (cost at least: one compile + steps x B x t(N_max), since a padded
member does the work of N_max particles -- and SPH cannot pad with massless particles at all:
their density is zero and h = h_fact (m/rho)^(1/3) undefined, so padding would need masks in
every SPH sum). The table prints both for a run of ``--steps`` steps.

Each time (:func:`fmmjax.bench.timing.time_call`): median of ``--repeats`` calls of one compiled
chunk of ``--chunk`` steps after a warm-up, ``block_until_ready``, divided by the steps per
chunk; compile (``jax.jit(chunk).lower(...).compile()`` after ``jax.clear_caches()``) separately;
seconds. Scenes: :func:`fmmjax.scenes.neutron_star` (section 6, eq. 45), seeds 0..B-1, float64.
"""
from __future__ import annotations

import argparse
import sys

from ..lab.tables import markdown_table
from .timing import machine_line, time_call

TABLE1 = [("B", "b"), ("batch s/step", "batch", ".4f"), ("B single runs s/step", "singles", ".4f"),
          ("batch / singles", "ratio", ".2f"), ("compile s", "compile_s", ".1f")]
TABLE2 = [("N", "n"), ("compile s", "compile_s", ".1f"), ("s/step", "per_step", ".4f")]


def _chunk_timing(scenes, walk, kernel, theta, steps, repeats):
    """(compile s, run s per step) of one vmapped chunk over the given scenes (B = len)."""
    import jax
    import jax.numpy as jnp

    from .. import integrator

    # size the lists (and learn the configuration) with a short batch run
    integrator.simulate_batch(scenes, 1e-3, theta=theta, walk=walk, kernel=kernel,
                              steps_per_chunk=steps, progress=False)
    cfg = integrator.run_config(hydro=scenes[0].hydro, gravity=scenes[0].gravity, walk=walk,
                                kernel=kernel)
    cfg = integrator.learned_config(cfg, scenes[0].n)
    chunk = integrator.batched_programs(cfg, steps, None)
    b = len(scenes)
    x, v, m, h, params, _ = integrator.stack_scenes(scenes)
    th = jnp.full((b,), theta)
    damping = jnp.zeros((b,))
    t_end = jnp.asarray(1e9)
    start = jnp.asarray(False)
    factors = integrator.step_factors()
    state, _, _ = chunk(integrator.batched_unstarted_state(x, v, h, cfg), m, th, params,
                        damping, t_end, jnp.asarray(True), factors)
    jax.clear_caches()  # a true compile, not a hit of the program simulate_batch just ran
    t = time_call(chunk, state, m, th, params, damping, t_end, start, factors,
                  repeats=repeats)
    return t.compile_s, t.run_s / steps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m fmmjax bench batch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=500,
                   help="particles of the neutron star in table 1 (default: 500)")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 2, 4],
                   help="batch sizes B of table 1 (default: 1 2 4)")
    p.add_argument("--ns", type=int, nargs="+", default=[500, 1000, 2000],
                   help="particle numbers of table 2, one program each (default: 500 1000 "
                        "2000)")
    p.add_argument("--walk", choices=["phantom", "mutual"], default="phantom",
                   help="gravity walk (default: phantom)")
    p.add_argument("--kernel", choices=["stepwise", "symmetric"], default="stepwise",
                   help="far-field kernel (default: stepwise)")
    p.add_argument("--theta", type=float, default=0.5,
                   help="opening angle in [0, 1] (default: 0.5)")
    p.add_argument("--chunk", type=int, default=8,
                   help="leapfrog steps per compiled chunk (default: 8)")
    p.add_argument("--steps", type=int, default=1000,
                   help="run length in steps for table 2's totals (default: 1000)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed chunks; the table gives their median (default: 3)")
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from .. import scenes

    machine = machine_line()
    table1 = []
    single = None
    for b in args.batch:
        stars = [scenes.neutron_star(args.n, seed=s) for s in range(b)]
        c, t = _chunk_timing(stars, args.walk, args.kernel, args.theta, args.chunk, args.repeats)
        if b == 1:
            single = t
        ref = b * single if single is not None else float("nan")
        table1.append(dict(b=b, batch=t, singles=ref, ratio=t / ref, compile_s=c))
        print(f"  table 1, B = {b}: {t:.4f} s/step, compile {c:.1f} s", file=sys.stderr,
              flush=True)
    print(f"\nTable 1: vmapped batch at N = {args.n} ({args.walk}, {args.kernel}, theta "
          f"{args.theta}), seconds per step\n\n{machine}\n")
    print(markdown_table(table1, TABLE1), flush=True)

    rows = []
    for n in args.ns:
        c, t = _chunk_timing([scenes.neutron_star(n)], args.walk, args.kernel, args.theta,
                             args.chunk, args.repeats)
        rows.append((n, c, t))
        print(f"  table 2, N = {n}: {t:.4f} s/step, compile {c:.1f} s", file=sys.stderr,
              flush=True)
    print(f"\nTable 2: one program per N, {args.walk} {args.kernel} theta {args.theta}\n\n"
          f"{machine}\n")
    print(markdown_table([dict(n=n, compile_s=c, per_step=t) for n, c, t in rows], TABLE2))
    loop = sum(c + args.steps * t for _, c, t in rows)
    n_max = max(rows)
    padded = n_max[1] + args.steps * len(rows) * n_max[2]
    print(f"\nA run of {args.steps} steps at each N: compile once per N = {loop:.0f} s; padded to "
          f"N = {n_max[0]} in one program >= {padded:.0f} s (lower bound, see above). "
          f"{'compile-once-per-N' if loop < padded else 'padding'} is faster here.")
    return 0
