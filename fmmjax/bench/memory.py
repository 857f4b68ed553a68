"""``python -m fmmjax bench memory``: peak memory and time of ``fmmjax.gravity`` at large N.

Each setting runs in a fresh process (so its peak resident memory is its own): the sample of
``bench gravity`` (``--dist``, seed 0, Newtonian, float64), then ``fmmjax.gravity`` (``--walk``,
mutual by default; ``--kernel``, Dehnen's symmetric kernel of total order P by default, or
PHANTOM's stepwise one; opening angle THETA, leaf size LEAF, the mutual walk's cell-body pairs
of total order Q) called twice; the table gives the first call (compile and any capacity retry
included) and the second, the peak resident memory of the process (``ru_maxrss``, GiB) after
each, XLA's compile of the program alone (seconds; from a persistent compilation cache if
the environment sets one), the list capacities the call ended with and whether the start had
to grow, XLA's memory plan of that program (``compiled.memory_analysis()``: temporaries,
GiB), and the force error on ``--sample`` particles drawn at random (seed 1) against direct
sums over all N particles (``fmmjax.direct.direct_field_at`` in blocks of 25 targets, as
``fmmjax.plan`` samples): e = |a - a_exact| / |a_exact|, median, p99, max. No exact sum over
all N is needed, so N = 1e6 takes minutes, not hours.
Issue 12's target: N = 1e6 within 4 GiB peak resident.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

COLUMNS = [("setting", "setting"), ("first call s", "first_s", ".3g"),
           ("second call s", "second_s", ".3g"), ("compile s", "compile_s", ".3g"),
           ("RSS after 1st (GiB)", "rss1_gib", ".2f"),
           ("RSS after 2nd (GiB)", "rss2_gib", ".2f"),
           ("XLA temporaries (GiB)", "temp_gib", ".2f"),
           ("capacity", "capacity"), ("grown", "grown"), ("median e", "med_err", ".1e"),
           ("p99 e", "p99_err", ".1e"), ("max e", "max_err", ".1e")]


def parse_setting(spec: str) -> tuple:
    """'P,THETA[,LEAF[,Q]]' -> (order, theta, leaf size (default 10), body order or None)."""
    parts = spec.split(",")
    try:
        if not 2 <= len(parts) <= 4:
            raise ValueError
        order, theta = int(parts[0]), float(parts[1])
        leaf = int(parts[2]) if len(parts) > 2 else 10
        body = int(parts[3]) if len(parts) > 3 else None
    except ValueError:
        raise ValueError(f"a setting is P,THETA[,LEAF[,Q]] (e.g. 5,0.5 or 5,0.5,16,3), "
                         f"got {spec!r}") from None
    if not (1 <= order and 0.0 <= theta <= 1.0 and leaf >= 1
            and (body is None or 1 <= body <= order)):
        raise ValueError(f"setting {spec!r}: need P >= 1, 0 <= THETA <= 1, LEAF >= 1, "
                         f"1 <= Q <= P")
    return order, theta, leaf, body


def measure(dist: str, n: int, order: int, theta: float, leaf: int, body, n_sample: int,
            walk: str = "mutual", kernel: str = "symmetric") -> dict:
    """One setting, in this process (call it in a fresh one): the row's fields."""
    import resource
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)  # an application entry point, not library code
    from .. import metrics, solver
    from ..kernels import get_kernel
    from ..plan import _exact_at
    from .gravity import sample

    def rss_gib():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux

    pos, m = sample(dist, n, 0)
    x, mass = jnp.asarray(pos), jnp.asarray(m)
    kw = dict(theta=theta, walk=walk, kernel=kernel, order=order, leaf_size=leaf,
              body_order=body)
    expansion = get_kernel(kernel, order)
    key = (walk, n, leaf, expansion, "source", "median")
    start = solver.starting_capacity(key, theta)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        acc, _ = solver.gravity(x, mass, **kw)
        jax.block_until_ready(acc)
        times.append((time.perf_counter() - t0, rss_gib()))
    used = solver.starting_capacity(key, theta)
    lowered = solver.tree_gravity.lower(x, mass, None, theta, walk=walk, kernel=expansion,
                                        leaf_size=leaf, capacity=used, body_order=body)
    t0 = time.perf_counter()
    compiled = lowered.compile()  # XLA's compile alone (the trace is the first call's)
    compile_s = time.perf_counter() - t0
    temp = compiled.memory_analysis().temp_size_in_bytes / 2**30
    idx = np.random.default_rng(1).choice(n, min(n_sample, n), replace=False)
    ref = _exact_at(x, mass, None, idx, block=25)  # (25, N, 3) per block: 0.6 GB at N = 1e6
    err = metrics.error_summary(metrics.relative_force_errors(np.asarray(acc)[idx], ref))
    return dict(first_s=times[0][0], second_s=times[1][0], compile_s=compile_s,
                rss1_gib=times[0][1],
                rss2_gib=times[1][1], temp_gib=temp,
                capacity=f"{used.far_per_node}/{used.near_per_leaf}/{used.candidates_per_node}",
                grown="no" if used == start else "yes", med_err=err["median"],
                p99_err=err["p99"], max_err=err["max"])


def main(argv=None) -> int:
    """``python -m fmmjax bench memory [--n N] [--dist D] [--walk W] [--kernel K]
    [--settings P,THETA[,LEAF[,Q]] ...] [--sample S] [--timeout T]``: one row per setting, each
    in a fresh process."""
    p = argparse.ArgumentParser(prog="python -m fmmjax bench memory", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1000000, help="particles (default: 1000000)")
    p.add_argument("--dist", choices=["plummer", "polytrope"], default="plummer",
                   help="particle distribution (default: plummer)")
    p.add_argument("--walk", choices=["mutual", "phantom"], default="mutual",
                   help="the tree walk (default: mutual)")
    p.add_argument("--kernel", choices=["symmetric", "stepwise"], default="symmetric",
                   help="symmetric of total order P, or PHANTOM's stepwise (P ignored; "
                        "default: symmetric)")
    p.add_argument("--settings", nargs="+", default=["3,0.5", "5,0.5", "5,0.4"],
                   help="P,THETA[,LEAF[,Q]] each (default: 3,0.5 5,0.5 5,0.4; leaf 10)")
    p.add_argument("--sample", type=int, default=2000,
                   help="particles whose error is measured against direct sums (default 2000)")
    p.add_argument("--timeout", type=float, default=1800, help="seconds per setting")
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:  # one setting in this (fresh) process; the parent reads the JSON line
        spec = json.loads(a.child)
        print("RESULT " + json.dumps(measure(**spec)))
        return 0
    try:  # every setting checked before any work
        settings = [parse_setting(s) for s in a.settings]
    except ValueError as exc:
        p.error(str(exc))
    if a.n < 1 or a.sample < 1:
        p.error("--n and --sample must be >= 1")
    if a.walk == "phantom" and any(body is not None for *_, body in settings):
        p.error("Q (cell-body pairs) is the mutual walk's; the phantom walk takes P,THETA[,LEAF]")
    from ..lab.tables import markdown_table
    from .timing import machine_line

    rows = []
    for spec_text, (order, theta, leaf, body) in zip(a.settings, settings):
        spec = dict(dist=a.dist, n=a.n, order=order, theta=theta, leaf=leaf, body=body,
                    n_sample=a.sample, walk=a.walk, kernel=a.kernel)
        label = (("stepwise" if a.kernel == "stepwise" else f"p {order}")
                 + f", theta {theta}, leaf {leaf}"
                 + ("" if body is None else f", cell-body p {body}"))
        try:
            out = subprocess.run([sys.executable, "-m", "fmmjax", "bench", "memory",
                                  "--child", json.dumps(spec)], capture_output=True,
                                 text=True, timeout=a.timeout, check=False)
            lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
            row = (json.loads(lines[-1][7:]) if lines else
                   dict(grown=f"crashed (rc {out.returncode}): "
                              f"{(out.stderr.strip().splitlines() or [''])[-1][:200]}"))
        except subprocess.TimeoutExpired:
            row = dict(grown=f"over {a.timeout:g} s")
        rows.append(dict(row, setting=label))
        print(f"{spec_text}: {row}", file=sys.stderr, flush=True)
    print(f"\n{a.dist} N = {a.n} (seed 0), Newtonian, float64, fmmjax.gravity {a.walk} walk; "
          f"error on {min(a.sample, a.n)} sampled particles against direct sums\n")
    print(machine_line("float64") + "\n")
    print(markdown_table(rows, COLUMNS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
