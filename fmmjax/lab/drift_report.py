"""``python -m fmmjax drift``: the drift experiments as a command -- runs, figures, tables.

Default (README's main job): the neutron star at N = 500 to T = 400 u_time under PHANTOM's
walk with theta = 0 and 0.5 (one vmapped batch) and under the mutual walk at theta = 0.5, both
with PHANTOM's stepwise kernel: Fig. 4's comparison plus the mutual walk, at a size this CPU
runs in minutes. The options make it a scan: several N (``--n 500 1000 2000``; report.md then
fits power laws across N), other theta values (``--theta``: the given values under every
walk), seeds, kernel, leaf size, opening criterion, step factors and a relaxation before the
run. ``--paper`` runs the scaled reproduction of sections 5-6 (Figs. 3-5, sigma, the T^(3/2)
law on an ensemble and on synthetic kicks, eq. 53's white dwarf, the walk x kernel table); its
sizes are printed with every table and are far below the paper's (N up to 2000 here, T = 400
u_time against 4e4): the results are the scaled runs, and the extrapolation to the paper's T
uses the fitted law, stated with its assumptions.

Units: G = 1, u_dist = 1 km, u_mass = 1 M_sun, u_time = 2.745e-6 s.

Everything is written under ``--out``: one self-describing netCDF file ``<tag>.nc`` per run
group (fmmjax.lab.drift.group_dataset; read them back with fmmjax.drift.load), resumed from
``<tag>.partial-<key>.npz`` if interrupted; a group whose file exists is loaded, not rerun,
if it was written with the same configuration, fmmjax version and float type (otherwise the
command stops, or with ``--on-mismatch recompute`` reruns it). ``runs.csv`` (one row per
run), ``series.csv`` (each run's d, |P| and energy error at <= 200 times spaced in log t:
``fmmjax.lab.drift.drift_series``), ``report.md`` and ``drift.png`` gather every group file
in the folder, from this call and earlier ones.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np

from ..integrator import C_COUR, C_FORCE, ENERGY_EQUATIONS, VISCOSITIES
from ..scenes import LATTICES, U_TIME_S
from ..tree import SPLITS
from .drift import (ON_MISMATCH, SCENES, RunFileError, RunGroup, StaleRunFile, displacement,
                    drift_series, fit_power_law, group_runs, growth_exponents, list_census,
                    load, net_force, random_walk_prediction, read_group, run_group,
                    run_summary, stale_reason, synthetic_kicks)
from .tables import markdown_table

PAPER_T = 4.0e4  # the paper's run length in u_time (section 6)

# the main job's theta values per walk when --theta is not given: the mutual walk only at
# 0.5 (at theta = 0 both walks are the direct sum); a given --theta runs under every walk
DEFAULT_THETAS = {"phantom": (0.0, 0.5), "mutual": (0.5,)}


def default_groups(ns, t_end: float, walks, kernel: str, order: int, thetas, seeds,
                   scene: str, **options) -> list[RunGroup]:
    """One group per (N, walk), N in ``ns`` (an int or a sequence). ``thetas``: the values for
    every walk, or None for :data:`DEFAULT_THETAS`. ``options``: further RunGroup fields
    (leaf_size, mac, c_cour, c_force, t_relax, lattice). Raises ValueError (from RunGroup) on bad
    values, before anything runs."""
    ns = [ns] if np.isscalar(ns) else list(ns)
    groups = []
    for n in ns:
        for walk in walks:
            th = DEFAULT_THETAS[walk] if thetas is None else tuple(thetas)
            groups.append(RunGroup(n=n, t_end=t_end, walk=walk, kernel=kernel, order=order,
                                   thetas=th, seeds=tuple(seeds), scene=scene, **options))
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


# the drift at scale (issue: "the drift at PHANTOM's scale"): each preset a list of groups; the
# theta = 0 runs (direct summation: the momentum floor) go to a tenth of the time
PRESET_T = {"scale-1e4": 2500.0, "scale-3e3": 1.0e4}


def preset_groups(name: str) -> list[RunGroup]:
    """The groups of a ``--preset``: ``scale-1e4`` (N = 1e4 to t = 2500: PHANTOM's walk at
    theta = 0.5 with the stepwise kernel, the mutual walk at theta = 0.5, theta = 0 to
    t = 250), ``scale-3e3`` (N = 3000 to t = 1e4, the same three, theta = 0 to t = 1e3),
    ``sigma`` (PHANTOM's walk at theta = 0.5 for N = 1e3, 3e3, 1e4, 3e4 to t = 400: the spread
    of the drift over a factor 30 in N, fitted across N in the report)."""
    if name == "sigma":
        return [RunGroup(n=n, t_end=PAPER_T_END, walk="phantom", thetas=(0.5,))
                for n in (1000, 3000, 10000, 30000)]
    if name not in PRESET_T:
        raise ValueError(f"unknown preset {name!r}; choose from {PRESETS}")
    n = 10000 if name == "scale-1e4" else 3000
    t = PRESET_T[name]
    return [RunGroup(n=n, t_end=t, walk="phantom", thetas=(0.5,)),
            RunGroup(n=n, t_end=t, walk="mutual", thetas=(0.5,)),
            RunGroup(n=n, t_end=t / 10, walk="phantom", thetas=(0.0,))]


PRESETS = ("scale-1e4", "scale-3e3", "sigma")


# column specs (header, key, format spec) for fmmjax.lab.tables.markdown_table: measured
# floats to 3 significant digits, counts and strings as they are
DIGITS = ".3g"
RUN_COLUMNS = [("scene", "scene"), ("N", "n"), ("walk", "walk"), ("kernel", "kernel"),
               ("theta", "theta", DIGITS), ("seed", "seed"), ("T", "T", DIGITS),
               ("steps", "steps"), ("mean dt", "mean_dt", DIGITS),
               ("d(T) [km]", "displacement", DIGITS), ("d/R", "displacement_over_R", DIGITS),
               ("F=max f", "F_max", DIGITS), ("median f", "f_median", DIGITS),
               ("eq.37 with F", "eq37", DIGITS), ("|V_com|(T)", "v_com", DIGITS),
               ("coherence", "coherence", DIGITS), ("group wall s", "wall_s", DIGITS),
               ("options", "options")]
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


def _positive(values):
    """``values`` with non-positive entries as NaN (gaps on a log axis, never a floor)."""
    values = np.asarray(values, float)
    return np.where(values > 0, values, np.nan)


def drift_figure(runs, path: Path) -> None:
    """drift.png: displacement (km) and f = |sum m a| (M_sun km / u_time^2) against t
    (u_time) for every run, log axes (zeros are gaps)."""
    def draw(plt):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
        for r in runs:
            lab = f"{r['walk']} {r['kernel']} theta={r['theta']:g} N={r['n']} seed={r['seed']}"
            ax1.semilogy(r["t"][1:], _positive(displacement(r)[1:]), label=lab)
            ax2.semilogy(r["t"][1:], _positive(net_force(r)[1:]), label=lab, lw=0.7)
        ax1.set(xlabel="t [u_time]", ylabel="|X_com(t) - X_com(0)| [km]",
                title="centre-of-mass displacement")
        ax2.set(xlabel="t [u_time]", ylabel="f = |sum m a| [M_sun km / u_time^2]",
                title="net force per step")
        ax1.legend(fontsize=6, ncol=1 + len(runs) // 12)
        return fig

    _figure(path, draw)


FIT_COLUMNS = [("scene", "scene"), ("walk", "walk"), ("kernel", "kernel"),
               ("theta", "theta", DIGITS), ("t_end", "t_end", DIGITS),
               ("options", "options"), ("N values", "ns"), ("runs", "runs"),
               ("d(T) ~ N^a: a", "a_d", DIGITS), ("+-", "a_d_err", ".2g"),
               ("F ~ N^sigma: sigma", "sigma", DIGITS), ("+-", "sigma_err", ".2g"),
               ("median f ~ N^b: b", "b_f", DIGITS), ("+-", "b_f_err", ".2g")]


def power_laws_across_n(rows) -> list[dict]:
    """Power laws across N (:func:`fmmjax.lab.drift.fit_power_law`, least squares in log-log)
    of run-table rows (:func:`fmmjax.lab.drift.run_summary`) that differ only in N and seed:
    for each (scene, walk, kernel, theta, t_end, options) with at least two distinct N, the
    exponents of the final displacement d(T), of F = max f (eq. 48's sigma) and of the median
    f against N, each with its error (from the residuals; NaN with two points; every seed is
    a point). An exponent whose values are not all positive and finite is None (not fitted)."""
    series = {}
    for r in rows:
        key = (r["scene"], r["walk"], r["kernel"], r["theta"], r["t_end"], r["options"])
        series.setdefault(key, []).append(r)
    fits = []
    for (scene, walk, kernel, theta, t_end, options), rs in series.items():
        ns = np.array([r["n"] for r in rs], float)
        if len(set(ns)) < 2:
            continue
        fit = dict(scene=scene, walk=walk, kernel=kernel, theta=theta, t_end=t_end,
                   options=options, ns=", ".join(str(int(n)) for n in sorted(set(ns))),
                   runs=len(rs))
        for name, key in (("a_d", "displacement"), ("sigma", "F_max"), ("b_f", "f_median")):
            y = np.array([r[key] for r in rs], float)
            if np.all(np.isfinite(y) & (y > 0)):
                fit[name], fit[f"{name}_err"], _ = fit_power_law(ns, y)
            else:
                fit[name] = fit[f"{name}_err"] = None
        fits.append(fit)
    return fits


GROWTH_COLUMNS = [("scene", "scene"), ("N", "n"), ("walk", "walk"), ("kernel", "kernel"),
                  ("theta", "theta", DIGITS), ("seed", "seed"), ("T", "T", DIGITS),
                  ("d(T) [km]", "d_T", DIGITS), ("a_d", "d", ".3f"), ("+-", "d_err", ".2g"),
                  ("|P|(T)", "P_T", DIGITS), ("a_P", "P", ".3f"), ("+-", "P_err", ".2g"),
                  ("dE(T)", "dE_T", DIGITS), ("a_dE", "dE", ".3f"), ("+-", "dE_err", ".2g")]
FILE_COLUMNS = [("file", "file"), ("runs", "runs"), ("fmmjax", "fmmjax_version"),
                ("JAX", "jax_version"), ("float", "dtype"), ("platform", "platform"),
                ("created (UTC)", "created")]


def folder_report(datasets, out: Path) -> str:
    """The part of report.md that gathers every group file of the folder (``datasets``, as
    from :func:`fmmjax.lab.drift.load`): drift.png, the run table, the power laws across N
    (:func:`power_laws_across_n`, where a series has two N or more) and the list of files with
    their fmmjax and JAX versions."""
    runs = [r for ds in datasets for r in group_runs(ds)]
    if not runs:
        return f"No run-group files in {out}/."
    drift_figure(runs, out / "drift.png")
    rows = [run_summary(r) for r in runs]
    lines = [f"### Every run in {out}/ ({len(rows)} runs in {len(datasets)} group files)", "",
             "Units: km, u_time = {:g} s, M_sun; f in M_sun km / u_time^2.".format(U_TIME_S),
             "", markdown_table(rows, RUN_COLUMNS), ""]
    growth = [dict({k: row[k] for k in ("scene", "n", "walk", "kernel", "theta", "seed", "T")},
                   **growth_exponents(r)) for row, r in zip(rows, runs)]
    lines += ["### Growth over the late window t >= T/10 (y ~ t^a, least squares in log-log; "
              "d = |X_com(t) - X_com(0)| km, |P| M_sun km / u_time, dE = |E - E(0)| / |E(0)|)",
              "", markdown_table(growth, GROWTH_COLUMNS), ""]
    fits = power_laws_across_n(rows)
    if fits:
        lines += ["### Power laws across N (least squares in log-log; error from the residuals, "
                  "nan with two points; '-': values not all > 0)", "",
                  markdown_table(fits, FIT_COLUMNS), ""]
    files = [dict(file=os.path.basename(ds.encoding.get("source", ds.attrs["tag"] + ".nc")),
                  runs=ds.sizes["run"], **{k: ds.attrs.get(k) for k in
                                          ("fmmjax_version", "jax_version", "dtype",
                                           "platform", "created")}) for ds in datasets]
    lines += ["### Group files", "", markdown_table(files, FILE_COLUMNS), ""]
    for key, what in (("fmmjax_version", "fmmjax versions"), ("dtype", "float types")):
        seen = sorted({str(f[key]) for f in files})
        if len(seen) > 1:
            lines += [f"Note: these files were written with different {what}: "
                      f"{', '.join(seen)}.", ""]
    return "\n".join(lines)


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
    lines += ["### Fig. 4 (scaled): theta = 0 against 0.5, and the mutual walk", "",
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


# the options that make a scan; None means "not given" (the default is in the help)
SCAN_DEFAULTS = dict(scene="neutron_star", n=[500], t_end=400.0, walk=["phantom", "mutual"],
                     kernel="stepwise", order=3, theta=None, seeds=[0], leaf_size=10,
                     mac="source", c_cour=C_COUR, c_force=C_FORCE, t_relax=0.0,
                     lattice="random", energy="barotropic", viscosity="constant",
                     softening_grad_h=None, split="median")


def phantom_scan_options() -> dict:
    """The scan options that ``--phantom`` sets: :data:`fmmjax.presets.PHANTOM` (walk and
    theta as one-element lists) and PHANTOM's close-packed lattice."""
    from ..presets import PHANTOM

    opt = {k: v for k, v in PHANTOM.items() if k not in ("walk", "theta")}
    return dict(opt, walk=[PHANTOM["walk"]], theta=[PHANTOM["theta"]], lattice="closepacked")


def parser() -> argparse.ArgumentParser:
    """The options of ``python -m fmmjax drift``."""
    p = argparse.ArgumentParser(prog="python -m fmmjax drift", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    u = f"u_time = {U_TIME_S:g} s"
    scan = p.add_argument_group("the runs (a scan: one group per N and walk; not with --paper)")
    scan.add_argument("--scene", choices=sorted(SCENES), default=None,
                      help="the star: neutron_star (n = 1 polytrope, gamma = 2, R = 10 km, "
                           "M = 1 M_sun) or white_dwarf (the same stretched 600x: R = 6000 km, "
                           "gamma = 5/3). Default: neutron_star")
    scan.add_argument("--n", type=int, nargs="+", default=None, metavar="N",
                      help="particle numbers, one set of groups each; two or more add power "
                           "laws across N to report.md. Default: 500")
    scan.add_argument("--t-end", type=float, default=None, metavar="T",
                      help=f"end time of every run in u_time ({u}). Default: 400")
    scan.add_argument("--walk", nargs="+", choices=["phantom", "mutual"], default=None,
                      help="tree walks, one group each: phantom (PHANTOM's leaf <- node walk) "
                           "and/or mutual (the mutual dual walk). Default: phantom mutual")
    scan.add_argument("--kernel", choices=["stepwise", "symmetric"], default=None,
                      help="far-field kernel: stepwise (PHANTOM's) or symmetric (with "
                           "--order). Default: stepwise")
    scan.add_argument("--order", type=int, default=None,
                      help="expansion order of the symmetric kernel (ignored by stepwise). "
                           "Default: 3")
    scan.add_argument("--theta", type=float, nargs="+", default=None,
                      help="opening angles in [0, 1] (0: direct summation), run under every "
                           "walk (one vmapped batch per group). Default: 0 and 0.5 for the "
                           "phantom walk, 0.5 for the mutual walk")
    scan.add_argument("--seeds", type=int, nargs="+", default=None,
                      help="realisations of the star (ints >= 0; the batch is theta x seeds). "
                           "Default: 0")
    scan.add_argument("--leaf-size", type=int, default=None,
                      help="particles per tree leaf (gravity tree). Default: 10")
    scan.add_argument("--mac", choices=["source", "pair"], default=None,
                      help="opening criterion of the phantom walk: source (theta r > s_b, "
                           "eq. 4) or pair (theta r > s_a + s_b); pair needs --walk phantom. "
                           "Default: source")
    scan.add_argument("--c-cour", type=float, default=None,
                      help=f"Courant factor C_cour of the step dt = C_cour min h / v_sig "
                           f"(eq. 39), > 0. Default: {C_COUR}")
    scan.add_argument("--c-force", type=float, default=None,
                      help=f"factor C_force of the force step C_force min sqrt(h / |a|), > 0. "
                           f"Default: {C_FORCE}")
    scan.add_argument("--t-relax", type=float, default=None,
                      help=f"damped relaxation of each realisation before the run, in u_time "
                           f"({u}; fmmjax.integrator.relax: mutual walk, theta 0.5, velocities "
                           f"damped at rate 1 / t_dyn, then the centre of mass recentred and "
                           f"the velocities zeroed); 0: none. Default: 0")
    scan.add_argument("--lattice", choices=LATTICES, default=None,
                      help="initial particles: random (seeded points, exactly N) or "
                           "closepacked (PHANTOM's setup: close-packed lattice stretch-mapped "
                           "to the profile, the fewest particles not below N, e.g. 1000 -> "
                           "1002; one realisation). Default: random")
    scan.add_argument("--energy", choices=ENERGY_EQUATIONS, default=None,
                      help="barotropic (P = K rho^gamma) or adiabatic (PHANTOM's energy "
                           "equation: PdV work, shock heating, artificial conductivity; u from "
                           "the entropy K at the first density). Default: barotropic")
    scan.add_argument("--viscosity", choices=VISCOSITIES, default=None,
                      help="constant (alpha = 1) or switch (PHANTOM's Cullen & Dehnen alpha "
                           "per particle in [0, 1]). Default: constant")
    scan.add_argument("--softening-grad-h", action="store_const", const=True, default=None,
                      help="add gravity's grad-h term of the adaptive softening (Price & "
                           "Monaghan 2007; PHANTOM's gradsoft). Default: off")
    scan.add_argument("--split", choices=SPLITS, default=None,
                      help="the gravity tree: median (balanced kd-tree) or com (PHANTOM's: "
                           "nodes of more than leaf-size particles split at their centre of "
                           "mass along the longest axis). Default: median")
    p.add_argument("--preset", choices=PRESETS, default=None,
                   help="a fixed set of groups at scale (not with --paper or scan options): "
                        "scale-1e4 = N 1e4 to t 2500 u_time (phantom and mutual at theta 0.5, "
                        "theta 0 to t 250); scale-3e3 = N 3000 to t 1e4 (theta 0 to 1e3); "
                        "sigma = phantom theta 0.5, N 1e3, 3e3, 1e4, 3e4 to t 400. Long: "
                        "see docs/results.md for the measured wall times")
    p.add_argument("--phantom", action="store_true",
                   help="every choice of PHANTOM's run (fmmjax.PHANTOM: its walk at theta "
                        "0.5 with the stepwise kernel, com tree, adiabatic, switch, grad-h "
                        "softening, C_cour 0.3, C_force 0.25) from its close-packed lattice; "
                        "with --n, --t-end (not with the options it sets)")
    p.add_argument("--paper", action="store_true",
                   help="the scaled reproduction of sections 5-6 instead (tens of minutes; its "
                        "runs are fixed: not with the options above)")
    p.add_argument("--paper-t-end", type=float, default=None,
                   help=f"end time of the --paper runs in u_time ({u}). Default: "
                        f"{PAPER_T_END:g}")
    p.add_argument("--out", default="drift_out",
                   help="output folder (group files, runs.csv, report.md, figures). Default: "
                        "drift_out")
    p.add_argument("--on-mismatch", choices=list(ON_MISMATCH), default="error",
                   help="a group file written with another configuration, fmmjax version or "
                        "float type: error (stop before running anything more) or recompute "
                        "(rerun the group and overwrite the file). Default: error")
    p.add_argument("--steps-per-chunk", type=int, default=64,
                   help="leapfrog steps per compiled chunk (speed and checkpoint interval, "
                        "not results). Default: 64")
    p.add_argument("--dry-run", action="store_true",
                   help="print the groups, their files and whether each would be loaded or "
                        "run, then stop (nothing is run or written)")
    p.add_argument("--devices", action="store_true",
                   help="split each batch over all JAX devices (jax.sharding)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _file_state(group: RunGroup, out: Path):
    """(path of the group's file, state): state None if there is no file, "" if the file
    stands for the group (it would be loaded), else why it does not (:func:`stale_reason`, or
    why it cannot be read)."""
    path = out / f"{group.tag}.nc"
    if not path.exists():
        return path, None
    try:
        return path, stale_reason(read_group(path), group) or ""
    except RunFileError as exc:
        return path, str(exc)


def _plan_line(group: RunGroup, out: Path, on_mismatch: str) -> str:
    """What run_group would do with ``group`` in ``out`` now (for --dry-run)."""
    path, state = _file_state(group, out)
    members = ", ".join(f"theta={th:g} seed={s}" for th, s in group.members)
    action = ("run" if state is None else "load" if state == "" else
              f"{'stop' if on_mismatch == 'error' else 'rerun'}: {state}")
    return f"{path}: {action} ({len(group.members)} runs: {members})"


def main(argv=None) -> int:
    """``python -m fmmjax drift [options]`` (see :func:`parser`): run or load the groups, then
    write runs.csv, report.md and the figures of every group file in --out. Returns 0, or 2
    (with a message) when a group file there does not match its group (--on-mismatch
    error)."""
    p = parser()
    args = p.parse_args(argv)
    given = [name for name in SCAN_DEFAULTS if getattr(args, name) is not None]
    if args.paper and given:
        p.error("--paper runs fixed groups; it takes none of "
                + ", ".join("--" + g.replace("_", "-") for g in given))
    if args.preset is not None and (given or args.paper):
        p.error(f"--preset {args.preset} runs fixed groups; it takes neither --paper nor "
                + ", ".join("--" + g.replace("_", "-") for g in given))
    if args.paper_t_end is not None and not args.paper:
        p.error("--paper-t-end needs --paper (the end time of a scan is --t-end)")
    if args.steps_per_chunk < 1:
        p.error(f"--steps-per-chunk must be >= 1, got {args.steps_per_chunk}")
    opt = {k: (SCAN_DEFAULTS[k] if getattr(args, k) is None else getattr(args, k))
           for k in SCAN_DEFAULTS}
    if args.phantom:
        if args.paper or args.preset is not None:
            p.error("--phantom sets the options of a scan: not with --paper or --preset")
        for name, value in phantom_scan_options().items():
            if getattr(args, name) is not None and getattr(args, name) != value:
                p.error(f"--phantom sets --{name.replace('_', '-')} {value}; "
                        f"got {getattr(args, name)}")
            opt[name] = value

    import jax

    jax.config.update("jax_enable_x64", True)  # the command runs in float64
    out = Path(args.out)
    try:
        if args.paper:
            by_figure = paper_groups(PAPER_T_END if args.paper_t_end is None
                                     else args.paper_t_end)
            groups = list({g.tag: g for gs in by_figure.values() for g in gs}.values())
        elif args.preset is not None:
            groups = preset_groups(args.preset)
        else:
            groups = default_groups(opt["n"], opt["t_end"], opt["walk"], opt["kernel"],
                                    opt["order"], opt["theta"], opt["seeds"], opt["scene"],
                                    leaf_size=opt["leaf_size"], mac=opt["mac"],
                                    c_cour=opt["c_cour"], c_force=opt["c_force"],
                                    t_relax=opt["t_relax"], lattice=opt["lattice"],
                                    energy=opt["energy"], viscosity=opt["viscosity"],
                                    softening_grad_h=bool(opt["softening_grad_h"]),
                                    split=opt["split"])
    except ValueError as exc:
        p.error(str(exc))
    if args.dry_run:
        for g in groups:
            print(_plan_line(g, out, args.on_mismatch))
        return 0
    if args.on_mismatch == "error":  # every group's file checked before anything runs
        stale = [(path, why) for path, why in (_file_state(g, out) for g in groups) if why]
        if stale:
            print("python -m fmmjax drift: group files that do not match their groups (not "
                  "reused; move or delete them, choose another --out, or pass --on-mismatch "
                  "recompute):\n" + "\n".join(f"  {path}: {why}" for path, why in stale),
                  file=sys.stderr)
            return 2

    from ..integrator import batch_mesh

    mesh = batch_mesh() if args.devices else None
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    kw = dict(progress=not args.no_progress, mesh=mesh, on_mismatch=args.on_mismatch,
              steps_per_chunk=args.steps_per_chunk)
    try:
        if args.paper:
            results, seen = {}, {}
            for name, gs in by_figure.items():
                results[name] = []
                for g in gs:
                    if g.tag not in seen:
                        print(f"[{name}] {g.tag}", flush=True)
                        seen[g.tag] = run_group(g, out, **kw)
                    results[name] += seen[g.tag]
            report = paper_report(results, out) + "\n"
        else:
            for g in groups:
                print(f"{g.tag}", flush=True)
                run_group(g, out, **kw)
            report = ""
    except StaleRunFile as exc:
        print(f"python -m fmmjax drift: {exc}", file=sys.stderr)
        return 2
    datasets = load(out)  # every group file in the folder, this call's and earlier ones
    report += folder_report(datasets, out)
    runs = [r for ds in datasets for r in group_runs(ds)]
    if runs:
        _write_csv(out / "runs.csv", [run_summary(r) for r in runs])
        _write_csv(out / "series.csv", [row for r in runs for row in drift_series(r)])
    wall = time.perf_counter() - t0
    text = (f"{report}\n\nfloat64, JAX {jax.__version__} on {jax.devices()[0].platform}; "
            f"wall time of this command {wall:.0f} s (runs loaded from {out} count 0).\n")
    (out / "report.md").write_text(text)
    print(text)
    print(f"figures, runs.csv and report.md are in {out}/")
    return 0
