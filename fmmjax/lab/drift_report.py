"""``python -m fmmjax drift``: the drift experiments as a command -- runs, figures, tables.

Default (README's main job): the neutron star at N = 500 to T = 400 u_time under PHANTOM's
walk with theta = 0 and 0.5 (one vmapped batch) and under the mutual walk at theta = 0.5, both
with PHANTOM's stepwise kernel: Fig. 4's comparison plus the mutual walk, at a size this CPU
runs in minutes. ``--paper`` runs the scaled reproduction of sections 5-6 (Figs. 3-5, sigma,
the T^(3/2) law on an ensemble and on synthetic kicks, eq. 53's white dwarf, the walk x kernel
table); its sizes are printed with every table and are far below the paper's (N up to 2000
here, T = 400 u_time against 4e4): the results are the scaled runs, and the extrapolation to the
paper's T uses the fitted law, stated with its assumptions.

Everything is written under ``--out``: one ``<tag>.npz`` per run group (resumed from
``<tag>.partial.npz`` if interrupted), ``runs.csv``, ``report.md`` and the figures (PNG).
"""
from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from .drift import (SCENES, RunGroup, displacement, fit_power_law, list_census, net_force,
                    random_walk_prediction, run_group, run_summary, synthetic_kicks)
from .tables import markdown_table

PAPER_T = 4.0e4  # the paper's run length in u_time (section 6)


def default_groups(n: int, t_end: float, walks, kernel: str, order: int, thetas, seeds,
                   scene: str) -> list[RunGroup]:
    """One group per walk; the mutual walk only at theta > 0 (at theta = 0 both walks are the
    direct sum)."""
    groups = []
    for walk in walks:
        th = tuple(thetas) if walk == "phantom" else tuple(t for t in thetas if t > 0) or (0.5,)
        groups.append(RunGroup(n=n, t_end=t_end, walk=walk, kernel=kernel, order=order,
                               thetas=th, seeds=tuple(seeds), scene=scene))
    return groups


PAPER_T_END = 400.0
PAPER_N = (500, 750, 1000, 1500, 2000)
PAPER_N_FIG4 = 1000
PAPER_ENSEMBLE = dict(n=500, seeds=tuple(range(8)))
PAPER_THETAS = (0.2, 0.3, 0.4, 0.5, 0.7)


def paper_groups(t_end: float = PAPER_T_END) -> dict[str, list[RunGroup]]:
    """The scaled reproduction, by figure (groups with equal tags are run once)."""
    fig3 = [RunGroup(n=n, t_end=t_end) for n in PAPER_N]
    fig4 = [RunGroup(n=PAPER_N_FIG4, t_end=t_end, thetas=(0.0, 0.5)),
            RunGroup(n=PAPER_N_FIG4, t_end=t_end, walk="mutual")]
    table = [RunGroup(n=PAPER_N_FIG4, t_end=t_end, walk=w, kernel=k, order=3)
             for w in ("phantom", "mutual") for k in ("stepwise", "symmetric")]
    ensemble = [RunGroup(n=PAPER_ENSEMBLE["n"], t_end=t_end, seeds=PAPER_ENSEMBLE["seeds"])]
    wd = [RunGroup(n=PAPER_N_FIG4, t_end=PAPER_T, scene="white_dwarf")]
    theta_scan = [RunGroup(n=PAPER_N[-1], t_end=t_end / 4, thetas=PAPER_THETAS)]
    return dict(fig3=fig3, fig4=fig4, table=table, ensemble=ensemble, white_dwarf=wd,
                theta_scan=theta_scan)


# column specs (header, key, format spec) for fmmjax.lab.tables.markdown_table: measured
# floats to 3 significant digits, counts and strings as they are
DIGITS = ".3g"
RUN_COLUMNS = [("scene", "scene"), ("N", "n"), ("walk", "walk"), ("kernel", "kernel"),
               ("theta", "theta", DIGITS), ("seed", "seed"), ("T", "T", DIGITS),
               ("steps", "steps"), ("mean dt", "mean_dt", DIGITS),
               ("d(T) [km]", "displacement", DIGITS), ("d/R", "displacement_over_R", DIGITS),
               ("F=max f", "F_max", DIGITS), ("median f", "f_median", DIGITS),
               ("eq.37 with F", "eq37", DIGITS), ("|V_com|(T)", "v_com", DIGITS),
               ("coherence", "coherence", DIGITS), ("group wall s", "wall_s", DIGITS)]
THETA_SCAN_COLUMNS = [("theta", "theta", DIGITS), ("steps", "steps"),
                      ("d(T) [km]", "displacement", DIGITS), ("F=max f", "F_max", DIGITS),
                      ("median f", "f_median", DIGITS), ("group wall s", "wall_s", DIGITS)]
CENSUS_COLUMNS = [("N", "n"), ("theta", "theta", DIGITS), ("far (leaf, node) pairs", "far"),
                  ("near leaf pairs", "near"),
                  ("near / all leaf pairs", "near_fraction", DIGITS)]
WALK_KERNEL_COLUMNS = [("walk", "walk"), ("kernel", "kernel"),
                       ("d(T) [km]", "displacement", DIGITS), ("F=max f", "F_max", DIGITS),
                       ("median f", "f_median", DIGITS), ("|V_com|(T)", "v_com", DIGITS),
                       ("group wall s", "wall_s", DIGITS)]


def _common_grid(runs, points=200):
    t_end = min(float(r["t"][-1]) for r in runs)
    t0 = max(float(r["t"][1]) for r in runs)
    return np.geomspace(t0, t_end, points)


def ensemble_law(runs):
    """rms over the runs of displacement and |V_com| on a common log time grid, and the
    exponents fitted over the last decade of time (t >= T/10)."""
    t = _common_grid(runs)
    d = np.array([np.interp(t, r["t"], displacement(r)) for r in runs])
    v = np.array([np.interp(t, r["t"], np.linalg.norm(r["com_velocity"] - r["com_velocity"][0],
                                                        axis=1)) for r in runs])
    d_rms, v_rms = np.sqrt(np.mean(d**2, 0)), np.sqrt(np.mean(v**2, 0))
    late = t >= t[-1] / 10
    return t, d_rms, v_rms, fit_power_law(t[late], d_rms[late]), fit_power_law(t[late],
                                                                                v_rms[late])


def early_exponents(t, d_rms, v_rms):
    """Exponents of rms displacement and velocity over the window T/100 <= t <= T/4."""
    win = (t >= t[-1] / 100) & (t <= t[-1] / 4)
    return fit_power_law(t[win], d_rms[win]), fit_power_law(t[win], v_rms[win])


def _figure(path, draw):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = draw(plt)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def default_report(runs, out: Path) -> str:
    """Figure (displacement and f against t for every run) and the run table."""
    def draw(plt):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
        for r in runs:
            lab = f"{r['walk']} {r['kernel']} theta={r['theta']:g} N={r['n']}"
            d = displacement(r)
            f = net_force(r)
            ax1.semilogy(r["t"][1:], np.maximum(d[1:], 1e-20), label=lab)
            ax2.semilogy(r["t"][1:], np.maximum(f[1:], 1e-30), label=lab, lw=0.7)
        ax1.set(xlabel="t [u_time]", ylabel="|X_com(t) - X_com(0)| [km]",
                title="centre-of-mass displacement")
        ax2.set(xlabel="t [u_time]", ylabel="f = |sum m a|", title="net force per step")
        ax1.legend(fontsize=7)
        return fig

    _figure(out / "drift.png", draw)
    rows = [run_summary(r) for r in runs]
    return markdown_table(rows, RUN_COLUMNS)


def paper_report(results: dict, out: Path) -> str:
    """Figures 3-5, the random-walk figure and every table of the scaled reproduction."""
    lines = []
    fig3 = results["fig3"]

    def draw3(plt):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
        for r in fig3:
            d = displacement(r)
            ax1.plot(r["t"], d, label=f"N={r['n']}")
            ax2.loglog(r["t"][1:], np.maximum(d[1:], 1e-20), label=f"N={r['n']}")
        t = np.geomspace(fig3[0]["t"][-1] / 10, fig3[0]["t"][-1], 10)
        ref = displacement(fig3[-1])[-1]
        ax2.loglog(t, ref * (t / t[-1]) ** 1.5, "k--", label="~T^{3/2}")
        ax1.set(xlabel="t [u_time]", ylabel="COM displacement [km]",
                title="Fig. 3 (scaled): phantom walk, stepwise kernel, theta = 0.5")
        ax2.set(xlabel="t [u_time]", ylabel="COM displacement [km]")
        ax1.legend(fontsize=8)
        return fig

    _figure(out / "fig3_displacement.png", draw3)
    lines += ["### Fig. 3 (scaled): centre-of-mass displacement, phantom walk, theta = 0.5", "",
              markdown_table([run_summary(r) for r in fig3], RUN_COLUMNS), ""]

    fig4 = results["fig4"]

    def draw4(plt):
        fig, ax = plt.subplots(figsize=(6, 4))
        for r in fig4:
            ax.semilogy(r["t"][1:], np.maximum(displacement(r)[1:], 1e-20),
                        label=f"{r['walk']} theta={r['theta']:g}")
        ax.set(xlabel="t [u_time]", ylabel="COM displacement [km]",
               title=f"Fig. 4 (scaled): N = {fig4[0]['n']}")
        ax.legend()
        return fig

    _figure(out / "fig4_theta.png", draw4)
    lines += [f"### Fig. 4 (scaled): theta = 0 against 0.5, and the mutual walk", "",
              markdown_table([run_summary(r) for r in fig4], RUN_COLUMNS), ""]

    # Fig. 5 and sigma
    ns = np.array([r["n"] for r in fig3], float)
    F = np.array([net_force(r)[1:].max() for r in fig3])
    fmed = np.array([np.median(net_force(r)[1:]) for r in fig3])
    sig, sig_err, _ = fit_power_law(ns, F)
    sig_med, sig_med_err, _ = fit_power_law(ns, fmed)

    def draw5(plt):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
        for r in fig3[:: max(1, len(fig3) // 3)][:3]:
            ax1.semilogy(r["t"][1:], net_force(r)[1:], lw=0.7, label=f"N={r['n']}")
        ax1.set(xlabel="t [u_time]", ylabel="f = |sum m a|", title="Fig. 5 (scaled)")
        ax1.legend()
        ax2.loglog(ns, F, "o", label=f"F = max f: sigma = {sig:.2f} +- {sig_err:.2f}")
        ax2.loglog(ns, fmed, "s", label=f"median f: {sig_med:.2f} +- {sig_med_err:.2f}")
        ax2.set(xlabel="N", ylabel="force", title="F ~ N^sigma (eq. 48)")
        ax2.legend(fontsize=8)
        return fig

    _figure(out / "fig5_net_force.png", draw5)
    lines += ["### Fig. 5 and eq. (48): F = max_t f against N", "",
              f"sigma (F = max f) = {sig:.3f} +- {sig_err:.3f}; sigma (median f) = "
              f"{sig_med:.3f} +- {sig_med_err:.3f} (least squares in log-log over N = "
              f"{', '.join(str(int(n)) for n in ns)}; the paper: sigma ~ 0.3).", ""]

    # random walk with memory: ensemble and synthetic kicks
    ens = results["ensemble"]
    t, d_rms, v_rms, (a_d, a_d_err, _), (a_v, a_v_err, _) = ensemble_law(ens)
    f_all = np.concatenate([net_force(r)[1:] for r in ens])
    dt_mean = float(np.mean(np.concatenate([r["dt"][1:] for r in ens])))
    mass = float(ens[0]["mass"])
    F_ens = float(np.mean([net_force(r)[1:].max() for r in ens]))
    F_eff = float(np.sqrt(3.0 * np.mean(f_all**2)))  # uniform [0, F] has <f^2> = F^2 / 3
    steps = int(round(t[-1] / dt_mean))
    import jax

    ts, r_syn, v_syn = synthetic_kicks(jax.random.PRNGKey(0), F_eff, mass, dt_mean, steps)
    late = ts >= ts[-1] / 10
    a_syn, a_syn_err, _ = fit_power_law(ts[late], r_syn[late])
    b_syn, b_syn_err, _ = fit_power_law(ts[late], v_syn[late])
    pred_r, pred_v, pred_r_int = random_walk_prediction(F_eff, mass, dt_mean, t)
    # the force autocorrelation: independent kicks (the assumption of eq. 36) have none
    fvec = np.concatenate([r["net_force"][1:] for r in ens[:1]])
    fc = fvec - fvec.mean(0)
    lag1 = float(np.sum(fc[1:] * fc[:-1]) / np.sum(fc * fc))

    def draw_rw(plt):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
        ax1.loglog(t, d_rms, label=f"SPH ensemble ({len(ens)} runs): T^{a_d:.2f}")
        ax1.loglog(ts, r_syn, "--", label=f"synthetic kicks: T^{a_syn:.2f}")
        ax1.loglog(t, pred_r, ":", label="eq. (37)")
        ax1.loglog(t, pred_r_int, "-.", label="integrated (37)/sqrt(3)")
        ax2.loglog(t, v_rms, label=f"SPH ensemble: T^{a_v:.2f}")
        ax2.loglog(ts, v_syn, "--", label=f"synthetic kicks: T^{b_syn:.2f}")
        ax2.loglog(t, pred_v, ":", label="eq. (38)")
        ax1.set(xlabel="T [u_time]", ylabel="rms COM displacement [km]",
                title=f"random walk with memory, N = {ens[0]['n']}")
        ax2.set(xlabel="T [u_time]", ylabel="rms COM velocity")
        ax1.legend(fontsize=8)
        ax2.legend(fontsize=8)
        return fig

    _figure(out / "random_walk.png", draw_rw)
    extrap = d_rms[-1] * (PAPER_T / t[-1]) ** a_d
    coherence = [run_summary(r)["coherence"] for r in ens]
    (e_d, e_d_err, _), (e_v, e_v_err, _) = early_exponents(t, d_rms, v_rms)
    e_win = f"{t[-1] / 100:.3g} <= t <= {t[-1] / 4:.3g}"
    lines += [f"### Eq. (37)-(38): the random walk with memory (N = {ens[0]['n']}, "
              f"{len(ens)} realisations, theta = 0.5, phantom walk, stepwise kernel)", "",
              "| quantity | SPH ensemble | synthetic kicks (F_eff, mean dt) | eq. (37)/(38) | "
              "integrated |",
              "|---|---|---|---|---|",
              f"| exponent of rms displacement (t >= T/10) | {a_d:.3f} +- {a_d_err:.3f} | "
              f"{a_syn:.3f} +- {a_syn_err:.3f} | 1.5 | 1.5 |",
              f"| exponent of rms COM velocity | {a_v:.3f} +- {a_v_err:.3f} | "
              f"{b_syn:.3f} +- {b_syn_err:.3f} | 0.5 | 0.5 |",
              f"| same, early window {e_win}: displacement | {e_d:.3f} +- {e_d_err:.3f} | | 1.5 "
              f"| 1.5 |",
              f"| same, early window: velocity | {e_v:.3f} +- {e_v_err:.3f} | | 0.5 | 0.5 |",
              f"| rms displacement at T = {t[-1]:.4g} [km] | {d_rms[-1]:.3g} | {r_syn[-1]:.3g} | "
              f"{pred_r[-1]:.3g} | {pred_r_int[-1]:.3g} |",
              f"| rms COM velocity at T | {v_rms[-1]:.3g} | {v_syn[-1]:.3g} | {pred_v[-1]:.3g} | "
              f"{pred_v[-1]:.3g} |",
              "", f"F_eff = sqrt(3 <f^2>) = {F_eff:.3g} (ensemble mean of max f: {F_ens:.3g}), "
              f"mean dt = {dt_mean:.3g}, M = {mass:g}; lag-1 autocorrelation of the net-force "
              f"vector (seed 0) = {lag1:.3f} (eq. 36 assumes independent kicks: 0); coherence "
              f"|sum f dt| / sum |f| dt over each run: {min(coherence):.2f}-{max(coherence):.2f} "
              f"(independent kicks: ~{1 / np.sqrt(np.mean([len(r['t']) for r in ens])):.2f}).",
              f"Extrapolation (assumption: the fitted law d ~ T^{a_d:.2f} holds from T = "
              f"{t[-1]:.4g} to the paper's 4e4 at this N): d(4e4) ~ {extrap:.3g} km.", ""]

    # white dwarf, eq. (53): the WD runs to the paper's T (its steps are long); the NS run at the
    # same N is extrapolated from its T with its own fitted late exponent and with T^(3/2)
    wd = results["white_dwarf"][0]
    ns_ref = [r for r in fig3 if r["n"] == wd["n"]][0]
    s_ns, s_wd = run_summary(ns_ref), run_summary(wd)
    d_ns = displacement(ns_ref)
    late_ns = ns_ref["t"] >= ns_ref["t"][-1] / 10
    a_ns, a_ns_err, _ = fit_power_law(ns_ref["t"][late_ns], d_ns[late_ns])
    scale = s_wd["T"] / s_ns["T"]
    ns_fit, ns_32 = s_ns["displacement"] * scale**a_ns, s_ns["displacement"] * scale**1.5
    lines += ["### Eq. (53): the white dwarf (the star stretched 600x, gamma = 5/3)", "",
              markdown_table([s_ns, s_wd], RUN_COLUMNS), "",
              f"The white dwarf ran to T = {s_wd['T']:g} in {s_wd['steps']} steps (mean dt "
              f"{s_wd['mean_dt']:.3g}); the neutron star at the same N is extrapolated from T = "
              f"{s_ns['T']:g} to {s_wd['T']:g} (assumption: its law holds over the gap): with its "
              f"fitted late exponent {a_ns:.2f} +- {a_ns_err:.2f}, d_NS = {ns_fit:.3g} km, ratio "
              f"NS/WD = {ns_fit / max(s_wd['displacement'], 1e-300):.3g}; with T^(3/2), d_NS = "
              f"{ns_32:.3g} km, ratio {ns_32 / max(s_wd['displacement'], 1e-300):.3g} (the paper, "
              f"eq. 53: ~600). F_NS / F_WD = {s_ns['F_max'] / max(s_wd['F_max'], 1e-300):.3g} "
              f"(eq. 48 at equal N: (R_WD/R_NS)^2 = 3.6e5).", ""]

    # theta scan (one vmapped batch)
    scan = [run_summary(r) for r in results["theta_scan"]]
    lines += [f"### The net force against theta (N = {scan[0]['n']}, T = {scan[0]['T']:g}, "
              "phantom walk, stepwise kernel; one vmapped batch)", "",
              markdown_table(scan, THETA_SCAN_COLUMNS), ""]

    census = []
    for n in (PAPER_N[0], PAPER_N[-1]):
        for th, far, near, total in list_census(SCENES["neutron_star"](n), PAPER_THETAS):
            census.append(dict(n=n, theta=th, far=far, near=near,
                               near_fraction=near / total))
    lines += ["### How the phantom walk splits the initial star (criteria (4) and (5))", "",
              markdown_table(census, CENSUS_COLUMNS), ""]

    # walk x kernel
    tab = [run_summary(r) for r in results["table"]]
    lines += [f"### Walk x kernel (N = {tab[0]['n']}, theta = 0.5, T = {tab[0]['T']:g})", "",
              markdown_table(tab, WALK_KERNEL_COLUMNS), ""]
    return "\n".join(lines)


def _write_csv(path, rows):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m fmmjax drift", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="neutron_star", choices=["neutron_star", "white_dwarf"])
    p.add_argument("--n", type=int, default=500)
    p.add_argument("--t-end", type=float, default=400.0)
    p.add_argument("--walk", nargs="+", default=["phantom", "mutual"],
                   choices=["phantom", "mutual"])
    p.add_argument("--kernel", default="stepwise", choices=["stepwise", "symmetric"])
    p.add_argument("--order", type=int, default=3)
    p.add_argument("--theta", type=float, nargs="+", default=[0.0, 0.5])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--out", default="drift_out")
    p.add_argument("--paper", action="store_true",
                   help="the scaled reproduction of sections 5-6 (tens of minutes)")
    p.add_argument("--paper-t-end", type=float, default=PAPER_T_END)
    p.add_argument("--devices", action="store_true",
                   help="split each batch over all JAX devices (jax.sharding)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from ..integrator import batch_mesh

    mesh = batch_mesh() if args.devices else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.paper:
        results, seen = {}, {}
        for name, groups in paper_groups(args.paper_t_end).items():
            results[name] = []
            for g in groups:
                if g.tag not in seen:
                    print(f"[{name}] {g.tag}", flush=True)
                    seen[g.tag] = run_group(g, out, progress=not args.no_progress, mesh=mesh)
                results[name] += seen[g.tag]
        report = paper_report(results, out)
        runs = [r for rs in seen.values() for r in rs]
    else:
        runs = []
        for g in default_groups(args.n, args.t_end, args.walk, args.kernel, args.order,
                                args.theta, args.seeds, args.scene):
            print(f"{g.tag}", flush=True)
            runs += run_group(g, out, progress=not args.no_progress, mesh=mesh)
        report = default_report(runs, out)
    _write_csv(out / "runs.csv", [run_summary(r) for r in runs])
    wall = time.perf_counter() - t0
    text = (f"{report}\n\nfloat64, JAX {jax.__version__} on {jax.devices()[0].platform}; "
            f"wall time of this command {wall:.0f} s (runs loaded from {out} count 0).\n")
    (out / "report.md").write_text(text)
    print(text)
    print(f"figures, runs.csv and report.md are in {out}/")
    return 0
