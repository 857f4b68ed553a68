"""``python -m fmmjax bench momentum``: the momentum residual of one force evaluation against
theta and N, for PHANTOM's leaf <- node walk (both opening criteria) and the mutual walk.

Residual |sum_i m_i a_i| / sum_i m_i |a_i| (:func:`fmmjax.metrics.momentum_residual`: the net
force of Potashov 2024, eq. 35, normalised) of the accelerations a (N, 3) of
:func:`fmmjax.gravity` on the n = 1 polytrope of section 6
(:func:`fmmjax.scenes.polytrope_n1_positions`: R = 10, M = 1, equal masses, stretch-mapped,
seeded), Newtonian (h = None, G = 1), float64, with the stepwise kernel (PHANTOM's) and the
symmetric p = 3 kernel. The 99th percentile of the relative force error
|a_i - a_i^exact| / |a_i^exact| against direct summation
(:func:`fmmjax.metrics.relative_force_errors`) is printed beside it, so the residual can be
read against the accuracy that bought it. Beside it the torque residual
|sum_i m_i r_i x a_i| / sum_i m_i |r_i| |a_i| about the origin
(:func:`fmmjax.metrics.torque_residual`): pairwise central forces (direct summation) leave
round-off; a tree's truncated cell-cell interactions are not central, so every walk leaks
angular momentum, the mutual one included. ``--split`` gives the rows on either tree: the
balanced median kd-tree or PHANTOM's centre-of-mass tree (``split="com"``).
"""
from __future__ import annotations

import argparse

import numpy as np

from ..lab.tables import markdown_table
from ..metrics import error_summary, momentum_residual, relative_force_errors, torque_residual
from ..tree import SPLITS
from .timing import machine_line

CONFIGS = (("phantom", "source"), ("phantom", "pair"), ("mutual", "source"))
MAC_NAMES = {("phantom", "source"): "(4) theta r < s_b", ("phantom", "pair"): "theta r < s_a + s_b",
             ("mutual", "source"): "theta r > s_a + s_b"}
COLUMNS = [("N", "n"), ("tree", "split"), ("walk", "walk"), ("MAC", "mac_name"),
           ("kernel", "kernel"),
           ("theta", "theta"), ("momentum residual", "momentum", ".2e"),
           ("torque residual", "torque", ".2e"), ("p99 force error", "p99_err", ".2e")]


def residual_table(ns, thetas, kernels=("stepwise", "symmetric"), seed=0, splits=("median",)):
    """Rows (dicts: n, split, walk, mac, mac_name, kernel, theta, momentum, torque, p99_err),
    one per N, tree split, walk and opening criterion (:data:`CONFIGS`), kernel and theta."""
    import jax.numpy as jnp

    from .. import direct_gravity, gravity, scenes

    rows = []
    for n in ns:
        pos, m = scenes.polytrope_n1_positions(n, seed)
        pos, m = jnp.asarray(pos), jnp.asarray(m)
        ref = np.asarray(direct_gravity(pos, m)[0])
        for split in splits:
            for walk, mac in CONFIGS:
                for kernel in kernels:
                    for theta in thetas:
                        acc = np.asarray(gravity(pos, m, theta=theta, walk=walk, mac=mac,
                                                 kernel=kernel, order=3, split=split)[0])
                        p99 = error_summary(relative_force_errors(acc, ref))["p99"]
                        rows.append(dict(n=n, split=split, walk=walk, mac=mac,
                                         mac_name=MAC_NAMES[walk, mac], kernel=kernel,
                                         theta=theta, momentum=momentum_residual(m, acc),
                                         torque=torque_residual(pos, m, acc), p99_err=p99))
    return rows


def main(argv=None):
    """``python -m fmmjax bench momentum [--n N ...] [--theta T ...] [--split S ...]``."""
    p = argparse.ArgumentParser(prog="python -m fmmjax bench momentum", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 100000],
                   help="particle numbers of the polytrope (default: 1000 10000 100000)")
    p.add_argument("--theta", type=float, nargs="+", default=[0.3, 0.5, 0.7],
                   help="opening angles in [0, 1] (default: 0.3 0.5 0.7)")
    p.add_argument("--split", nargs="+", choices=SPLITS, default=["median", "com"],
                   help="the trees: median (balanced) and/or com (PHANTOM's centre-of-mass "
                        "split) (default: both)")
    a = p.parse_args(argv)  # first: --help and bad options answer before any work
    import jax

    jax.config.update("jax_enable_x64", True)
    rows = residual_table(a.n, a.theta, splits=a.split)
    print(f"n = 1 polytrope, Newtonian\n\n{machine_line()}\n")
    print(markdown_table(rows, COLUMNS))
    return 0


if __name__ == "__main__":
    main()
