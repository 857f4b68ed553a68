"""``python -m fmmjax pairs``: the paper's section 3-4 pair results as measured tables.

Every number printed is measured in the run; the only inputs are the paper's formulas
(eq. 6-8, 20, 33) and the kernels. Runs in float64 (the CLI enables it) and repeats the pair
symmetry check in float32 to report that floor.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import phantom_m2l
from ..expansion import centre_of_mass
from ..kernels import stepwise_kernel, symmetric_kernel
from .pairs import (convergence_in_p, dropped_source_order, fig2_configuration, fig2_eq33,
                    jitted_cell_field, jitted_fig2_leading_term, jitted_fig2_residual,
                    jitted_pair_force_residual, random_cluster_pair)
from .tables import markdown_table

__all__ = ["all_kernels", "pair_symmetry_rows", "phantom_formula_rows", "fig2_rows",
           "fig2_kernel_rows", "log_slope", "pair_report"]

FIG2_R = 10.0
FIG2_LS = (1.6, 0.8, 0.4, 0.2, 0.1, 0.05)
FIG2_RS = (5.0, 10.0, 20.0, 40.0, 80.0)


def all_kernels(max_order: int = 8):
    """The stepwise kernel and the symmetric kernels of order 1..max_order."""
    return [stepwise_kernel()] + [symmetric_kernel(p) for p in range(1, max_order + 1)]


def _label(k):
    return "stepwise" if k.name == "stepwise" else f"symmetric p={k.local_order}"


def log_slope(x, y):
    """Least-squares slope of log|y| against log x (numpy.polyfit)."""
    return float(np.polyfit(np.log(np.asarray(x)), np.log(np.abs(np.asarray(y))), 1)[0])


def pair_symmetry_rows(kernels, n_seeds: int = 16, dtype=jnp.float64):
    """Max and median over random cluster pairs of |F_A + F_B| / |F| (eq. 20)."""
    rows = []
    for k in kernels:
        fn = jitted_pair_force_residual(k)
        vals = []
        for seed in range(n_seeds):
            pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(seed),
                                                 separation=4.0 + seed % 5, dtype=dtype)
            vals.append(float(fn(pa, ma, pb, mb)[0]))
        rows.append(dict(kernel=_label(k), dtype=jnp.dtype(dtype).name,
                         max=max(vals), median=float(np.median(vals))))
    return rows


def phantom_formula_rows(seed: int = 1):
    """Stepwise kernel vs PHANTOM's literal eq. (6)-(8), vs the p = 5 series restricted to
    orders <= 2 (eq. 29-31), and PHANTOM HEAD's M2L vs symmetric p = 3."""
    pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(seed), separation=4.0)
    za, zb = centre_of_mass(pa, ma), centre_of_mass(pb, mb)
    r = za - zb
    quad = phantom_m2l.traceless_quadrupole(pb - zb, mb)
    fnode = phantom_m2l.fnode_v2025(r, jnp.sum(mb), quad)
    ref = jax.vmap(lambda d: phantom_m2l.fnode_l2p(fnode, d))(pa - za)
    step_acc, _ = jitted_cell_field(stepwise_kernel())(pa, ma, pb, mb)
    restricted = symmetric_kernel(5).restricted(2, 2, name="p5-restricted")
    res_acc, _ = jitted_cell_field(restricted)(pa, ma, pb, mb)
    head = phantom_m2l.m2l_head(r, jnp.sum(mb), phantom_m2l.second_moments(pb - zb, mb))
    head_acc = jax.vmap(lambda d: phantom_m2l.fnode_l2p(head, d))(pa - za)
    p3_acc, _ = jitted_cell_field(symmetric_kernel(3))(pa, ma, pb, mb)
    # potential at the receiver centre: HEAD keeps M and Q only; symmetric p = 3 adds the
    # octupole term L_0 <- -M_3 : d^3 G
    p3_centre = jitted_cell_field(symmetric_kernel(3))(za[None], jnp.ones(1), pb, mb)[1][0]

    def rel(a, b):
        return float(jnp.max(jnp.linalg.norm(a - b, axis=-1)) / jnp.max(jnp.linalg.norm(b, axis=-1)))

    return [
        dict(check="stepwise kernel vs PHANTOM compute_fnode, eq. (6)-(8)", rel_diff=rel(step_acc, ref)),
        dict(check="stepwise kernel vs p=5 series, orders <= 2 (eq. 29-31)", rel_diff=rel(step_acc, res_acc)),
        dict(check="PHANTOM HEAD compute_M2L vs symmetric p=3 (acceleration)", rel_diff=rel(head_acc, p3_acc)),
        dict(check="PHANTOM HEAD compute_M2L vs symmetric p=3 (potential at centre)",
             rel_diff=float(jnp.abs(head[3] - p3_centre) / jnp.abs(p3_centre))),
    ]


def fig2_rows(kernel, ls=FIG2_LS, r=FIG2_R, **config):
    """Measured net force of eq. (32) against eq. (33) and the leading term, over l at fixed r."""
    fn = jitted_fig2_residual(kernel)
    rows = []
    for l in ls:
        c = fig2_configuration(l, r, **config)
        f = np.asarray(fn(c))
        rows.append(dict(l=l, r=r, measured=float(np.linalg.norm(f)),
                         eq33=float(jnp.linalg.norm(fig2_eq33(c))),
                         leading=float(jnp.linalg.norm(jitted_fig2_leading_term(kernel)(c))),
                         f1=float(f[0]), f2=float(f[1]), f3=float(f[2])))
    return rows


def fig2_kernel_rows(kernels, l=0.4, r=FIG2_R, ls=FIG2_LS[1:], rs=FIG2_RS, **config):
    """Per kernel: residual at (l, r), the leading-term prediction, and fitted slopes in l, r."""
    rows = []
    for k in kernels:
        fn = jitted_fig2_residual(k)
        c = fig2_configuration(l, r, **config)
        meas = float(jnp.linalg.norm(fn(c)))
        pred = float(jnp.linalg.norm(jitted_fig2_leading_term(k)(c)))
        f_l = [float(jnp.linalg.norm(fn(fig2_configuration(x, r, **config)))) for x in ls]
        f_r = [float(jnp.linalg.norm(fn(fig2_configuration(l, x, **config)))) for x in rs]
        # drop points within 1000x of the float64 round-off of the pair force M_a M_b / r^2
        floor = 1e3 * float(jnp.finfo(jnp.float64).eps)
        keep_l = [(x, f) for x, f in zip(ls, f_l) if f > floor / r**2]
        keep_r = [(x, f) for x, f in zip(rs, f_r) if f > floor / x**2]
        q = dropped_source_order(k)
        rows.append(dict(kernel=_label(k), q=q, measured=meas, leading=pred,
                         ratio=meas / pred, slope_l=log_slope(*zip(*keep_l)),
                         slope_r=log_slope(*zip(*keep_r)), n_l=len(keep_l), n_r=len(keep_r),
                         expected_l=q, expected_r=-(q + 2)))
    return rows


# column specs (header, key, format spec) of the report's tables (fmmjax.lab.tables)
FIG2_COLUMNS = [("l", "l", "g"), ("r", "r", "g"), ("measured", "measured", ".4e"),
                ("eq33", "eq33", ".4e"), ("ratio", "ratio", ".5f"), ("f1", "f1", ".3e"),
                ("f2", "f2", ".3e"), ("f3", "f3", ".1e")]
FIG2_KERNEL_COLUMNS = ["kernel", "q", ("measured", "measured", ".3e"),
                       ("leading", "leading", ".3e"), ("ratio", "ratio", ".4f"),
                       ("slope_l", "slope_l", ".3f"), "expected_l", "n_l",
                       ("slope_r", "slope_r", ".3f"), "expected_r", "n_r"]
CONVERGENCE_COLUMNS = ["kernel", ("median", "median", ".3e"), ("p99", "p99", ".3e"),
                       ("max", "max", ".3e"), ("phi_rel_l2", "phi_rel_l2", ".3e")]


def pair_report(max_order: int = 8, n_seeds: int = 16) -> str:
    """The full markdown report printed by ``python -m fmmjax pairs``."""
    t0 = time.perf_counter()
    kernels = all_kernels(max_order)
    out = ["# fmmjax pair results (sections 3-4)\n",
           f"JAX {jax.__version__}, device {jax.devices()[0].device_kind}, float64 unless stated.\n"]

    out.append("## Section 3: mutual pairs of random clusters, |F_A + F_B| / |F|  (eq. 20)\n")
    out.append(f"{n_seeds} random pairs of 12-particle clusters, unequal masses, separation 4-8 "
               "cluster radii; each direction expanded on its own.\n")
    rows = pair_symmetry_rows(kernels, n_seeds) + pair_symmetry_rows(kernels, n_seeds, jnp.float32)
    out.append(markdown_table(rows, ["kernel", "dtype", ("median", "median", ".2e"),
                                     ("max", "max", ".2e")]))

    out.append("\n## PHANTOM's formulas against the kernels\n")
    out.append(markdown_table(phantom_formula_rows(), ["check", ("rel_diff", "rel_diff", ".2e")]))

    for k in (stepwise_kernel(), symmetric_kernel(3)):
        out.append(f"\n## Section 4, Fig. 2: net force of eq. (32), {_label(k)}, r = {FIG2_R}\n")
        out.append("M_alpha = M_beta = 1, M_b1/M_b2 = 0.5, x at 0.6 rad from the alpha-beta axis; "
                   "point-mass cells.\n")
        rows = fig2_rows(k)
        for row in rows:
            row["ratio"] = row["measured"] / row["eq33"]
        out.append(markdown_table(rows, FIG2_COLUMNS))
        out.append(f"\nslope in l: {log_slope([r['l'] for r in rows], [r['measured'] for r in rows]):.3f} "
                   "(eq. 33: 3)")

    out.append("\n## Fig. 2 residual for every kernel (the p = 3 claim of sections 4 and 7)\n")
    out.append("l = 0.4, r = 10; 'leading' = the first source multipole of order q that the kernel "
               "drops, acting on alpha's monopole (pairs.fig2_leading_term); slopes fitted over "
               f"l in {FIG2_LS[1:]} and r in {FIG2_RS}.\n")
    out.append(markdown_table(fig2_kernel_rows(kernels), FIG2_KERNEL_COLUMNS))
    out.append("\n(n_l, n_r: points used in each fit; points within 1000x of float64 round-off "
               "of the pair force are left out.)")

    out.append("\n## Convergence in p: one well-separated pair against direct summation\n")
    pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(7), n_a=64, n_b=64, separation=6.0)
    rows = convergence_in_p(kernels, pa, ma, pb, mb)
    for row in rows:
        row["kernel"] = row["kernel"] if row["order"] is None else f"symmetric p={row['order']}"
    out.append("64 + 64 particles in unit balls, centres 6 apart ((s_A + s_B)/r = 1/3).\n")
    out.append(markdown_table(rows, CONVERGENCE_COLUMNS))
    sym = [r for r in rows if r["order"] is not None]
    rate = np.exp(np.polyfit([r["order"] for r in sym], np.log([r["max"] for r in sym]), 1)[0])
    out.append(f"\ngeometric rate of the max error per order: {rate:.3f}")
    out.append("\nThe same pair in float32 (inputs cast; the exact sum in float64):\n")
    rows32 = convergence_in_p(kernels, *(x.astype(jnp.float32) for x in (pa, ma, pb, mb)),
                              reference=(pa, pb, mb))
    for row in rows32:
        row["kernel"] = row["kernel"] if row["order"] is None else f"symmetric p={row['order']}"
    out.append(markdown_table(rows32, CONVERGENCE_COLUMNS))
    out.append(f"\n(report took {time.perf_counter() - t0:.1f} s)")
    return "\n".join(out)


def main(argv=None) -> int:
    """CLI: ``python -m fmmjax pairs [--max-order P] [--seeds S] [--float32]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m fmmjax pairs", description=__doc__)
    parser.add_argument("--max-order", type=int, default=8, help="highest symmetric order p")
    parser.add_argument("--seeds", type=int, default=16, help="random cluster pairs per kernel")
    parser.add_argument("--float32", action="store_true",
                        help="leave JAX in its default float32 mode (float32 tables are "
                             "always included)")
    args = parser.parse_args(argv)
    # the CLI is an application, so it may choose the precision (library code never does)
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    print(pair_report(max_order=args.max_order, n_seeds=args.seeds))
    return 0
