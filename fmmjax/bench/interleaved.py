"""``python -m fmmjax bench interleaved``: chosen gravity settings timed round-robin in one process.

``bench gravity`` runs every row in a fresh process (for its peak memory), so its rows see
different minutes of a shared machine: on the 2-core development machine the same
configuration measured 2.9 and 4.1 s in two rows of one run. Here each setting is called once
per round, ``--rounds`` rounds after ``--warmups`` untimed calls, so a drift of the machine's
speed hits every setting alike; the table gives the median and the minimum of the rounds
(seconds, ``time.perf_counter``, results waited for), beside the per-particle relative force
error e = |a - a_exact| / |a_exact| (:func:`fmmjax.metrics.force_error_stats`: median, p99,
max) and the momentum residual |sum m a| / sum m |a|.

Settings: ``--mutual LEAF,P,THETA[,Q]`` (``fmmjax.gravity``, mutual walk, symmetric kernel of
total order P, leaf size LEAF, cell-body pairs of total order Q <= P, ``body_order``; without Q
they are of order P) and ``--pytreegrav KERNEL,THETA`` (pytreegrav's ``Field``, monopole or
quadrupole, ``parallel=True``, zero softening; needs the ``bench`` extra). The sample and its
exact sum (``fmmjax.direct_gravity``, Newtonian, float64) are those of ``bench gravity``,
shared through its cache (``exact_<dist>_N<n>_seed<s>.npz`` in ``--out``; computed and saved
when absent or made from other positions).
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from .. import metrics
from ..lab.tables import markdown_table
from . import timing

COLUMNS = [("setting", "setting"), ("median e", "med_err", ".2e"), ("p99 e", "p99_err", ".2e"),
           ("max e", "max_err", ".2e"), ("momentum", "momentum", ".1e"),
           ("run s (median)", "run_s", ".3g"), ("run s (min)", "min_s", ".3g")]


def parse_mutual(spec: str) -> tuple:
    """'LEAF,P,THETA[,Q]' -> (leaf size, order, theta, body order or None); a clear error for
    anything else."""
    parts = spec.split(",")
    try:
        leaf, order, theta = int(parts[0]), int(parts[1]), float(parts[2])
        body = int(parts[3]) if len(parts) == 4 else None
    except (ValueError, IndexError):
        raise ValueError(f"--mutual takes LEAF,P,THETA[,Q] (e.g. 16,5,0.5 or 16,5,0.5,3), got "
                         f"{spec!r}") from None
    if (len(parts) not in (3, 4) or leaf < 1 or order < 1 or not 0.0 <= theta <= 1.0
            or (body is not None and not 1 <= body <= order)):
        raise ValueError(f"--mutual takes LEAF,P,THETA[,Q] with LEAF >= 1, P >= 1, "
                         f"0 <= THETA <= 1, 1 <= Q <= P, got {spec!r}")
    return leaf, order, theta, body


def parse_pytreegrav(spec: str) -> tuple:
    """'KERNEL,THETA' -> (monopole | quadrupole, theta); a clear error for anything else."""
    parts = spec.split(",")
    try:
        kernel, theta = parts[0], float(parts[1])
    except (ValueError, IndexError):
        raise ValueError(f"--pytreegrav takes KERNEL,THETA (e.g. quadrupole,0.5), got {spec!r}"
                         ) from None
    if len(parts) != 2 or kernel not in ("monopole", "quadrupole") or not 0.0 < theta <= 1.5:
        raise ValueError(f"--pytreegrav takes KERNEL,THETA with KERNEL monopole or quadrupole "
                         f"and 0 < THETA <= 1.5, got {spec!r}")
    return kernel, theta


def exact_reference(pos, m, out_dir: str, dist: str, seed: int):
    """Exact accelerations (N, 3) of ``bench gravity``'s cache for these positions, computed
    (``direct_gravity``) and saved there when absent or made from other positions."""
    import jax.numpy as jnp

    from ..direct import direct_gravity
    from .gravity import exact_cache

    path, sha, cached = exact_cache(out_dir, dist, pos, m, seed)
    if cached:
        with np.load(path) as ex:
            return np.asarray(ex["acc"])
    acc, phi = direct_gravity(jnp.asarray(pos), jnp.asarray(m))
    acc, phi = np.asarray(acc), np.asarray(phi)
    os.makedirs(out_dir, exist_ok=True)
    np.savez(path, acc=acc, phi=phi, pos_sha1=sha)
    return acc


def settings(mutual_specs, pytreegrav_specs, pos, m) -> dict:
    """name -> callable returning accelerations (N, 3) as numpy, one per setting."""
    import fmmjax

    from .gravity import pytreegrav_field

    calls = {}
    for leaf, order, theta, body in mutual_specs:
        def call(leaf=leaf, order=order, theta=theta, body=body):
            acc, _ = fmmjax.gravity(pos, m, theta=theta, walk="mutual", kernel="symmetric",
                                    order=order, leaf_size=leaf, body_order=body)
            return np.asarray(acc)  # waits for the result
        name = f"fmmjax mutual, leaf {leaf}, p {order}, theta {theta}"
        calls[name + ("" if body is None else f", cell-body p {body}")] = call
    if pytreegrav_specs:
        import pytreegrav  # noqa: F401  (not installed: the error before any timing)
    for kernel, theta in pytreegrav_specs:
        def call(kernel=kernel, theta=theta):
            return np.asarray(pytreegrav_field(pos, m, theta, kernel)[0])
        calls[f"pytreegrav {kernel}, theta {theta}"] = call
    return calls


def interleaved_table(calls: dict, exact, m, rounds: int = 5, warmups: int = 2) -> list:
    """Rows (dict per setting: errors, momentum, median and min of ``rounds`` round-robin
    calls) after ``warmups`` untimed calls of each."""
    rows = {}
    for name, call in calls.items():
        acc = call()
        for _ in range(warmups - 1):
            call()
        stats = metrics.force_error_stats(acc, None, m, exact, None)
        rows[name] = dict(setting=name, times=[], **stats)
    for _ in range(rounds):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            rows[name]["times"].append(time.perf_counter() - t0)
    for row in rows.values():
        row["run_s"] = float(np.median(row["times"]))
        row["min_s"] = float(min(row["times"]))
    return list(rows.values())


def main(argv=None):
    """``python -m fmmjax bench interleaved --n N --dist D --mutual L,P,T ... --pytreegrav K,T
    ...``: one table."""
    p = argparse.ArgumentParser(prog="python -m fmmjax bench interleaved", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=100000, help="particles (default: 100000)")
    p.add_argument("--dist", choices=["plummer", "polytrope"], default="plummer",
                   help="particle distribution (default: plummer)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sample (default: 0)")
    p.add_argument("--mutual", nargs="*", default=["16,5,0.5"], metavar="LEAF,P,THETA[,Q]",
                   help="fmmjax mutual-walk settings (default: 16,5,0.5)")
    p.add_argument("--pytreegrav", nargs="*", default=["quadrupole,0.5"], metavar="KERNEL,THETA",
                   help="pytreegrav settings (default: quadrupole,0.5)")
    p.add_argument("--rounds", type=int, default=5, help="timed rounds (default: 5)")
    p.add_argument("--warmups", type=int, default=2,
                   help="untimed calls of each setting first (default: 2)")
    p.add_argument("--out", default="bench_out/gravity",
                   help="bench gravity's folder of cached exact sums (default: bench_out/gravity)")
    a = p.parse_args(argv)  # first: --help and bad options answer before any work
    try:
        mutual = [parse_mutual(s) for s in a.mutual]
        trees = [parse_pytreegrav(s) for s in a.pytreegrav]
    except ValueError as exc:
        p.error(str(exc))
    if a.n < 2 or a.rounds < 1 or a.warmups < 1:
        p.error("--n must be >= 2, --rounds and --warmups >= 1")
    if not mutual and not trees:
        p.error("nothing to time: give --mutual or --pytreegrav settings")
    import jax

    jax.config.update("jax_enable_x64", True)  # an application entry point, not library code
    from .gravity import sample

    pos, m = sample(a.dist, a.n, a.seed)
    exact = exact_reference(pos, m, a.out, a.dist, a.seed)
    rows = interleaved_table(settings(mutual, trees, pos, m), exact, m, a.rounds, a.warmups)
    print(f"\n{a.dist} N = {a.n} (seed {a.seed}), Newtonian, float64; {a.rounds} rounds "
          f"round-robin after {a.warmups} untimed calls each\n\n{timing.machine_line()}\n")
    print(markdown_table(rows, COLUMNS))
    return 0
