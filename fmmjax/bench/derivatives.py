"""``python -m fmmjax bench derivatives``: cost of all Cartesian derivatives of G per order.

For each implementation of :func:`fmmjax.green.green_derivatives` (``DERIVATIVE_METHODS``), each
Green's function (Newtonian G = -1/r, and the spline-softened one with eps = 1) and each static
order k, a jitted ``vmap`` over ``n`` random separations r (n, 3) (normal about (3, 0, 0), seed 0)
computing every d^m G(r) with |m| <= k (``num_components(k)`` per separation) is timed by
:func:`fmmjax.bench.timing.time_call`: compile (``.lower().compile()``) apart, then the median of
``repeats`` calls after a warm-up, with ``block_until_ready``. The table gives nanoseconds per
separation and compile seconds, under the machine line. Ratios within one run are what to
compare (the machine is shared).
"""
from __future__ import annotations

import csv

import jax
import jax.numpy as jnp
import numpy as np

from ..green import DERIVATIVE_METHODS, green_derivatives
from ..lab.tables import markdown_table
from ..multiindex import num_components
from .timing import machine_line, time_call

__all__ = ["time_derivatives", "derivative_benchmark"]


def time_derivatives(method: str, order: int, r, green: str = "newtonian", eps=None,
                     repeats: int = 7):
    """(compile seconds, median run seconds) of all derivatives up to ``order`` at the rows of
    r (n, 3), one jitted vmapped call (:func:`fmmjax.bench.timing.time_call`)."""
    fn = jax.jit(jax.vmap(lambda x: green_derivatives(x, order, eps=eps, green=green,
                                                      method=method)))
    t = time_call(fn, r, repeats=repeats)
    return t.compile_s, t.run_s


JACFWD_MAX_ORDER = 6  # nested jacfwd holds 3^k components per separation: 8 GB at k = 8


def derivative_benchmark(max_order: int = 8, n: int = 20000, repeats: int = 7,
                         greens=(("newtonian", None), ("spline", 1.0)), csv_path=None) -> str:
    """The machine line and a markdown table, one row per Green's function (``greens``: pairs
    (green, eps)) and order 1..max_order: nanoseconds per separation and compile seconds of each
    method; also a CSV of the measurements at ``csv_path``. ``jacfwd`` is timed up to order
    JACFWD_MAX_ORDER only ("-" beyond)."""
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
    columns = [("green", "green"), ("order", "order"), ("components", "components")]
    columns += [(f"{m} ns/eval", f"{m} ns", ".0f") for m in DERIVATIVE_METHODS]
    columns += [(f"{m} compile s", f"{m} compile", ".2f") for m in DERIVATIVE_METHODS]
    table = []
    for green, _ in greens:
        for order in range(1, max_order + 1):
            cell = dict(green=green, order=order, components=num_components(order))
            for row in rows:
                if row["green"] == green and row["order"] == order:
                    cell[f"{row['method']} ns"] = row["ns_per_eval"]
                    cell[f"{row['method']} compile"] = row["compile_s"]
            table.append(cell)
    return (f"# Cost of d^n G for |n| <= order ({n} separations per call, median of "
            f"{repeats})\n\n{machine_line()}\n\n" + markdown_table(table, columns))


def main(argv=None) -> int:
    """CLI: ``python -m fmmjax bench derivatives [--max-order P] [--n N] [--repeats R]
    [--csv PATH]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m fmmjax bench derivatives",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-order", type=int, default=8,
                        help="highest derivative order k (default: 8)")
    parser.add_argument("--n", type=int, default=20000,
                        help="separations per call (default: 20000)")
    parser.add_argument("--repeats", type=int, default=7,
                        help="timed calls; the table gives their median (default: 7)")
    parser.add_argument("--csv", default=None, help="also write the table as CSV here")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    print(derivative_benchmark(max_order=args.max_order, n=args.n, repeats=args.repeats,
                               csv_path=args.csv))
    return 0
