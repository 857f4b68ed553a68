"""``python -m fmmjax bench derivatives``: cost of all Cartesian derivatives of G per order.

For each implementation of :func:`fmmjax.green.green_derivatives` and each static order, a
jitted ``vmap`` over ``n`` random separations is compiled (timed separately) and then run
``repeats`` times after a warm-up; the table gives the median time per separation. Ratios within
one run are what to compare (the machine is shared).
"""
from __future__ import annotations

import csv
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..green import DERIVATIVE_METHODS, green_derivatives
from ..multiindex import num_components

__all__ = ["time_derivatives", "derivative_benchmark"]


def time_derivatives(method: str, order: int, r, green: str = "newtonian", eps=None,
                     repeats: int = 7):
    """(compile seconds, median run seconds) for all derivatives up to ``order`` at rows of r."""
    fn = jax.jit(jax.vmap(lambda x: green_derivatives(x, order, eps=eps, green=green,
                                                      method=method)))
    t0 = time.perf_counter()
    compiled = fn.lower(r).compile()
    t_compile = time.perf_counter() - t0
    compiled(r).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        compiled(r).block_until_ready()
        times.append(time.perf_counter() - t0)
    return t_compile, float(np.median(times))


JACFWD_MAX_ORDER = 6  # nested jacfwd holds 3^k components per separation: 8 GB at k = 8


def derivative_benchmark(max_order: int = 8, n: int = 20000, repeats: int = 7,
                         greens=(("newtonian", None), ("spline", 1.0)), csv_path=None) -> str:
    """Markdown table: ns per separation and compile time, per method, order and softening.

    ``jacfwd`` is timed up to order JACFWD_MAX_ORDER only.
    """
    rng = np.random.default_rng(0)
    r = jnp.asarray(rng.normal(size=(n, 3)) + np.array([3.0, 0.0, 0.0]))
    rows = []
    for green, eps in greens:
        for order in range(1, max_order + 1):
            for method in DERIVATIVE_METHODS:
                if method == "jacfwd" and order > JACFWD_MAX_ORDER:
                    continue
                tc, tr = time_derivatives(method, order, r, green, eps, repeats)
                print(f"  {green} order {order} {method}: {1e9 * tr / n:.0f} ns/eval, "
                      f"compile {tc:.2f} s", flush=True)
                rows.append(dict(green=green, order=order, components=num_components(order),
                                 method=method, ns_per_eval=1e9 * tr / n, compile_s=tc))
    if csv_path:
        with open(csv_path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    lines = [f"# Cost of d^n G for |n| <= order ({n} separations per call, float64, "
             f"median of {repeats})\n",
             f"JAX {jax.__version__} on {jax.devices()[0].device_kind}, {platform.processor() or platform.machine()}, "
             f"{jax.device_count()} device(s)\n",
             "| green | order | components | " + " | ".join(f"{m} ns/eval" for m in DERIVATIVE_METHODS)
             + " | " + " | ".join(f"{m} compile s" for m in DERIVATIVE_METHODS) + " |",
             "|---|---|---|" + "---|" * (2 * len(DERIVATIVE_METHODS))]
    for green, _ in greens:
        for order in range(1, max_order + 1):
            sel = {row["method"]: row for row in rows if row["green"] == green and row["order"] == order}
            cost = [f"{sel[m]['ns_per_eval']:.0f}" if m in sel else "-" for m in DERIVATIVE_METHODS]
            comp = [f"{sel[m]['compile_s']:.2f}" if m in sel else "-" for m in DERIVATIVE_METHODS]
            lines.append(f"| {green} | {order} | {num_components(order)} | " + " | ".join(cost)
                         + " | " + " | ".join(comp) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    """CLI: ``python -m fmmjax bench derivatives [--max-order P] [--n N] [--repeats R]
    [--csv PATH]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m fmmjax bench derivatives",
                                     description=__doc__)
    parser.add_argument("--max-order", type=int, default=8)
    parser.add_argument("--n", type=int, default=20000, help="separations per call")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--csv", default=None, help="also write the table as CSV here")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    print(derivative_benchmark(max_order=args.max_order, n=args.n, repeats=args.repeats,
                               csv_path=args.csv))
    return 0
