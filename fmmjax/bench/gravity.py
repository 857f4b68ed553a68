"""``python -m fmmjax bench gravity``: accuracy, cost and memory of self-gravity solvers.

For each particle number N and distribution (:func:`plummer_sphere`, :func:`polytrope_n1`), every
method below computes the Newtonian (unsoftened) accelerations a_i and potentials Phi_i of all
N particles with G = 1 (Phi_i = -sum_(j != i) m_j / r_ij, a_i = -grad_i Phi_i), in float64:

* ``fmmjax.direct_gravity`` -- exact O(N^2) sum; its first result is the reference for all rows
  and is cached on disk (``exact_<dist>_N<n>_seed<s>.npz`` in the output folder);
* ``fmmjax.gravity(walk="phantom", kernel="stepwise")`` at theta in {0.3, 0.5, 0.7};
* ``fmmjax.gravity(walk="mutual")`` at theta in {0.3, 0.5, 0.7} with the stepwise kernel and the
  symmetric kernel of total order p = 2..6;
* pytreegrav's ``Field`` (Barnes-Hut octree, monopole, accelerations and potentials in one walk,
  zero softening, ``parallel=True``) at theta in {0.3, 0.5, 0.7, 1.0};
* jaxFMM's flexible-tree FMM (``jaxfmm.flex.setup`` + ``jaxfmm.flex.compile_evaluator``) on
  rungs (p, theta) of the ladder that ``jaxfmm.plan`` descends. jaxFMM solves the Laplace problem
  u_i = sum_j q_j / (4 pi r_ij), E = -grad u; with q = m, Phi = -4 pi u and a = -4 pi E.

Per row: per-particle relative force error e_i = |a_i - a_i^exact| / |a_i^exact| (median, 99th
percentile, max), RMS-normalised error sqrt(<|da|^2>) / sqrt(<|a|^2>), potential error
||Phi - Phi^exact|| / ||Phi^exact||, momentum residual |sum m_i a_i| / sum m_i |a_i|, run time
(median of ``repeats`` calls after a warm-up; JAX results waited for with ``block_until_ready``),
compile time (first call minus the median run; for numba the first call's extra time), and peak
resident memory (``ru_maxrss`` of a fresh process that runs only this row; the process loads the
particles and the reference from ``.npz`` files). A run time is always the cost of obtaining both
a and Phi at new positions, tree building included.

Outputs in ``--out``: ``gravity.csv`` (all rows), ``gravity.md`` (the tables), ``gravity.png``
(99th-percentile force error against run time, one panel per (N, distribution)) and ``logs/``
(one log per row). Ratios within one run are what to compare on a shared machine.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from importlib import metadata
from importlib import util as importlib_util

import numpy as np

__all__ = ["plummer_sphere", "polytrope_n1", "DISTRIBUTIONS", "force_errors", "gravity_benchmark",
           "main"]

FMMJAX_THETAS = (0.3, 0.5, 0.7)
TREE_THETAS = (0.3, 0.5, 0.7, 1.0)
SYMMETRIC_ORDERS = (2, 3, 4, 5, 6)
# rungs (p, theta) of jaxfmm.plan's float64 frontier ladder (jaxfmm/tune.py, AutoEvaluator):
# measured from ~1e-2 (p = 3) to ~1e-6 (p = 7) RMS force error on a Plummer sphere
JAXFMM_RUNGS = ((3, 0.85), (4, 0.85), (5, 0.7), (6, 0.7), (7, 0.55), (8, 0.4))
JAXFMM_N_MAX = 128  # plan()'s leaf size
PLUMMER_CUT = 30.0  # Plummer radii cut at 30 scale radii

QUICK = dict(n=[1000, 2000], thetas=[0.5], tree_thetas=[0.5], repeats=2,
             jaxfmm_rungs=[(3, 0.85), (5, 0.7)], jaxfmm_nmax=32)

METHOD_GROUPS = ("direct", "phantom", "mutual", "pytreegrav", "jaxfmm")


# --- distributions ------------------------------------------------------------------------------

def _isotropic(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def plummer_sphere(n: int, seed: int = 0, cut: float = PLUMMER_CUT):
    """Plummer sphere of unit scale radius and unit mass, truncated at ``cut`` scale radii.

    Radii are drawn by the inverse of the enclosed-mass fraction M(r) = r^3 / (1 + r^2)^(3/2),
    r = (u^(-2/3) - 1)^(-1/2), with u uniform in (0, M(cut)], so no radius exceeds ``cut``;
    directions are isotropic. Returns positions (n, 3) and equal masses (n,) summing to 1,
    both float64 (numpy), reproducible from ``seed``.
    """
    rng = np.random.default_rng(seed)
    u_max = cut**3 / (1.0 + cut**2) ** 1.5
    u = u_max * (1.0 - rng.random(n))  # (0, u_max]: u = 0 would put a particle at infinity
    r = 1.0 / np.sqrt(u ** (-2.0 / 3.0) - 1.0)
    return r[:, None] * _isotropic(rng, n), np.full(n, 1.0 / n)


def polytrope_n1(n: int, seed: int = 0, radius: float = 10.0, mass: float = 1.0):
    """n = 1 polytrope of radius ``radius`` and mass ``mass``: density rho ~ sin(xi) / xi,
    xi = pi r / R (the Lane-Emden n = 1 solution).

    Uniform random mass fractions u are stretch-mapped to radii by inverting the enclosed-mass
    fraction q(r) = (sin x - x cos x) / pi, x = pi r / R, numerically (``np.interp`` of x against
    q^(1/3), which is close to linear near the centre, on a grid of 20001 points); directions are
    isotropic. Returns positions (n, 3) and equal masses (n,) summing to ``mass``, float64.
    """
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, np.pi, 20001)
    q = (np.sin(x) - x * np.cos(x)) / np.pi
    q = np.maximum.accumulate(np.clip(q, 0.0, 1.0))  # round-off near x = 0 and x = pi
    u = rng.random(n)
    r = np.interp(np.cbrt(u), np.cbrt(q), x) * radius / np.pi
    return r[:, None] * _isotropic(rng, n), np.full(n, mass / n)


DISTRIBUTIONS = {"plummer": plummer_sphere, "polytrope": polytrope_n1}


# --- error measures -----------------------------------------------------------------------------

def force_errors(acc, phi, masses, acc_exact, phi_exact) -> dict:
    """Error measures of accelerations (N, 3) and potentials (N,) against the exact ones.

    ``med_err``, ``p99_err``, ``max_err``: statistics of e_i = |a_i - a_i^exact| / |a_i^exact|;
    ``rms_err`` = sqrt(<|a - a^exact|^2>) / sqrt(<|a^exact|^2>); ``pot_err`` =
    ||Phi - Phi^exact||_2 / ||Phi^exact||_2 (NaN without potentials); ``momentum`` =
    |sum m_i a_i| / sum m_i |a_i| (of ``acc`` itself, no reference needed).
    """
    acc = np.asarray(acc, np.float64)
    masses = np.asarray(masses, np.float64)
    out = dict(momentum=float(np.linalg.norm(masses @ acc)
                              / np.sum(masses * np.linalg.norm(acc, axis=1))))
    if acc_exact is None:
        return dict(out, med_err=math.nan, p99_err=math.nan, max_err=math.nan, rms_err=math.nan,
                    pot_err=math.nan)
    da = acc - acc_exact
    e = np.linalg.norm(da, axis=1) / np.linalg.norm(acc_exact, axis=1)
    out.update(med_err=float(np.median(e)), p99_err=float(np.percentile(e, 99)),
               max_err=float(np.max(e)),
               rms_err=float(np.sqrt(np.mean(np.sum(da**2, axis=1))
                                     / np.mean(np.sum(acc_exact**2, axis=1)))))
    out["pot_err"] = (math.nan if phi is None else
                      float(np.linalg.norm(np.asarray(phi, np.float64) - phi_exact)
                            / np.linalg.norm(phi_exact)))
    return out


# --- one row, run in a fresh process --------------------------------------------------------

def _rss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _jax_x64():
    import jax

    jax.config.update("jax_enable_x64", True)  # an application entry point, not library code
    return jax


def _device_info(jax):
    d = jax.devices()[0]
    return f"{d.platform}: {getattr(d, 'device_kind', d)} x{jax.device_count()}"


def _device_peak_mib(jax):
    try:
        stats = jax.devices()[0].memory_stats()
        return stats["peak_bytes_in_use"] / 2**20 if stats else None
    except Exception:
        return None


def _timed(call, repeats, block, warmups=1):
    """(first call seconds, result of the first call, median seconds of ``repeats`` calls after
    ``warmups`` calls (the first one timed), per-call extras). ``call`` returns (result, extra)."""
    t0 = time.perf_counter()
    res, _ = call()
    block(res)
    first = time.perf_counter() - t0
    for _ in range(warmups - 1):
        block(call()[0])
    times, extras = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r, extra = call()
        block(r)
        times.append(time.perf_counter() - t0)
        extras.append(extra)
    return first, res, (float(np.median(times)) if times else math.nan), extras


def _run_direct(spec, pos, m):
    jax = _jax_x64()
    import jax.numpy as jnp

    import fmmjax

    P, M = jnp.asarray(pos), jnp.asarray(m)
    base = _rss_mib()
    first, (acc, phi), run, _ = _timed(lambda: (fmmjax.direct_gravity(P, M), None),
                                       spec["repeats"], jax.block_until_ready)
    acc, phi = np.asarray(acc, np.float64), np.asarray(phi, np.float64)
    return dict(acc=acc, phi=phi, first_s=first, run_s=run, base_MiB=base,
                device=_device_info(jax), device_peak_MiB=_device_peak_mib(jax),
                note="the reference (errors 0 by construction); block 256")


def _run_fmmjax(spec, pos, m):
    jax = _jax_x64()
    import jax.numpy as jnp

    import fmmjax

    P, M = jnp.asarray(pos), jnp.asarray(m)
    base = _rss_mib()
    kw = dict(theta=spec["theta"], walk=spec["walk"], kernel=spec["kernel"])
    if spec["kernel"] == "symmetric":
        kw["order"] = spec["order"]
    # the first call is the user's first call (default list capacities, overflow retries and
    # their compiles included); the second, untimed, runs at the capacity gravity() settled on
    first, (acc, phi), run, _ = _timed(lambda: (fmmjax.gravity(P, M, **kw), None),
                                       spec["repeats"], jax.block_until_ready, warmups=2)
    return dict(acc=np.asarray(acc, np.float64), phi=np.asarray(phi, np.float64),
                first_s=first, run_s=run, base_MiB=base, device=_device_info(jax),
                device_peak_MiB=_device_peak_mib(jax), note="")


def _run_pytreegrav(spec, pos, m):
    import pytreegrav

    base = _rss_mib()
    soft = np.zeros_like(m)

    def call():
        field = pytreegrav.Field(pos, m, softening=soft, G=1.0, theta=spec["theta"],
                                 quadrupole=False, parallel=True)
        out = field.evaluate(potential=True, accel=True)
        return (out["accel"], out["potential"]), None

    first, (acc, phi), run, _ = _timed(call, spec["repeats"], lambda r: None)
    return dict(acc=np.asarray(acc, np.float64), phi=np.asarray(phi, np.float64),
                first_s=first, run_s=run, base_MiB=base, device="cpu (numba)",
                note=f"pytreegrav {metadata.version('pytreegrav')}, Field.evaluate, monopole, "
                     "group_size 8, fastmath")


def _run_jaxfmm(spec, pos, m):
    jax = _jax_x64()
    import jax.numpy as jnp
    import jaxfmm.flex as jf

    P, Q = jnp.asarray(pos), jnp.asarray(m)
    base = _rss_mib()
    p, theta, n_max = spec["order"], spec["theta"], spec["n_max"]
    levels = []

    def call():
        t0 = time.perf_counter()
        hier = jf.setup(P, p=p, theta=theta, N_max=n_max, s="auto")  # tree + lists at these x
        levels.append(len(hier["lvl_info"]))
        t1 = time.perf_counter()
        field = jf.compile_evaluator(hier, field=True)(Q)  # E = -grad u, u = sum q / (4 pi r)
        jax.block_until_ready(field)
        t2 = time.perf_counter()
        u = jf.compile_evaluator(hier, field=False)(Q)
        jax.block_until_ready(u)
        t3 = time.perf_counter()
        # gravity with G = 1 and q = m: Phi = -4 pi u, a = -grad Phi = -4 pi E
        return (-4.0 * jnp.pi * field, -4.0 * jnp.pi * u), (t1 - t0, t2 - t1, t3 - t2)

    first, (acc, phi), run, parts = _timed(call, spec["repeats"], jax.block_until_ready,
                                           warmups=2)
    med = np.median(np.array(parts), axis=0) if parts else [math.nan] * 3
    note = (f"jaxfmm {metadata.version('jaxfmm')}; N_max {n_max}, s auto, {levels[0]} levels"
            + (" (direct-only hierarchy)" if levels[0] == 1 else "")
            + f"; setup {med[0]:.3g} s + field {med[1]:.3g} s + potential {med[2]:.3g} s")
    return dict(acc=np.asarray(acc, np.float64), phi=np.asarray(phi, np.float64),
                first_s=first, run_s=run, acc_s=float(med[0] + med[1]), base_MiB=base,
                device=_device_info(jax), device_peak_MiB=_device_peak_mib(jax), note=note)


_RUNNERS = {"direct": _run_direct, "fmmjax": _run_fmmjax, "pytreegrav": _run_pytreegrav,
            "jaxfmm": _run_jaxfmm}


def _worker(spec_path: str) -> int:
    """Hidden ``--one SPEC.json``: run one row in this (fresh) process, write its result JSON."""
    with open(spec_path) as fh:
        spec = json.load(fh)
    scene = np.load(spec["scene"])
    pos, m = np.asarray(scene["pos"], np.float64), np.asarray(scene["m"], np.float64)
    exact_acc = exact_phi = None
    if spec["method"] != "direct" and os.path.exists(spec["exact"]):
        ex = np.load(spec["exact"])
        exact_acc, exact_phi = ex["acc"], ex["phi"]
    result = dict(status="ok")
    try:
        out = _RUNNERS[spec["method"]](spec, pos, m)
    except NotImplementedError as exc:
        result.update(status="not implemented", note=str(exc))
    except ImportError as exc:
        result.update(status="not installed", note=f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # reported in the table; the other rows still run
        result.update(status="error", note=f"{type(exc).__name__}: {exc}"[:300])
    else:
        acc, phi = out.pop("acc"), out.pop("phi")
        if spec["method"] == "direct":
            if spec.get("write_exact"):
                np.savez(spec["exact"], acc=acc, phi=phi, pos_sha1=spec["pos_sha1"])
            exact_acc, exact_phi = acc, phi
        result.update(out)
        result.update(force_errors(acc, phi, m, exact_acc, exact_phi))
        if exact_acc is None:
            result["note"] = (result.get("note") or "") + "; no exact reference"
        result.setdefault("acc_s", result["run_s"])
        result["compile_s"] = result["first_s"] - result["run_s"]
    result["peak_MiB"] = _rss_mib()
    with open(spec["result"], "w") as fh:
        json.dump(result, fh)
    return 0


# child entry: load this file as a standalone module, so a row's process imports only what its
# method needs (pytreegrav's peak memory then holds no JAX, and JAX rows no numba)
_CHILD = ("import importlib.util as u, sys; s = u.spec_from_file_location('_fmmjax_bench_gravity',"
          " sys.argv[1]); mod = u.module_from_spec(s); s.loader.exec_module(mod); "
          "sys.exit(mod._worker(sys.argv[3]))")


def _run_row(spec, out_dir, tag, timeout):
    os.makedirs(os.path.join(out_dir, "logs"), exist_ok=True)
    spec_path = os.path.join(out_dir, "logs", tag + ".json")
    spec["result"] = os.path.join(out_dir, "logs", tag + ".result.json")
    if os.path.exists(spec["result"]):
        os.remove(spec["result"])
    with open(spec_path, "w") as fh:
        json.dump(spec, fh)
    log_path = os.path.join(out_dir, "logs", tag + ".log")
    with open(log_path, "w") as log:
        try:
            proc = subprocess.run([sys.executable, "-c", _CHILD, os.path.abspath(__file__),
                                   "--one", spec_path], stdout=log, stderr=subprocess.STDOUT,
                                  timeout=timeout, check=False)
            rc = proc.returncode
        except subprocess.TimeoutExpired:
            return dict(status="timeout", note=f"over {timeout} s")
    if os.path.exists(spec["result"]):
        with open(spec["result"]) as fh:
            return json.load(fh)
    with open(log_path) as fh:
        tail = [ln.strip() for ln in fh.read().splitlines() if ln.strip()][-1:]
    return dict(status=f"crashed (rc {rc})", note=" ".join(tail)[:300])


# --- the benchmark --------------------------------------------------------------------------

def _rows_for(groups, thetas, tree_thetas, orders, rungs, n_max, repeats, direct_repeats,
              have):
    """The row specs of one (N, distribution), without the scene paths."""
    rows = []
    if "direct" in groups:
        rows.append(dict(method="direct", family="direct", label="fmmjax.direct_gravity",
                         walk="direct", kernel="exact", repeats=direct_repeats))
    for walk in ("phantom", "mutual"):
        if walk not in groups:
            continue
        for kernel, order in [("stepwise", None)] + ([("symmetric", p) for p in orders]
                                                     if walk == "mutual" else []):
            for th in thetas:
                rows.append(dict(method="fmmjax", family=f"fmmjax {walk} {kernel}",
                                 label="fmmjax.gravity", walk=walk, kernel=kernel, order=order,
                                 theta=th, repeats=repeats))
    for name, tag_thetas, extra in (("pytreegrav", tree_thetas, {}),
                                    ("jaxfmm", None, {"n_max": n_max})):
        if name not in groups:
            continue
        if name == "pytreegrav":
            params = [(None, th) for th in tag_thetas]
            walk, kernel = "Barnes-Hut octree", "monopole"
        else:
            params = list(rungs)
            walk, kernel = "flex FMM (plan ladder)", "spherical"
        for order, th in params:
            row = dict(method=name, family=name, label=name, walk=walk, kernel=kernel,
                       order=order, theta=th, repeats=repeats, **extra)
            if not have[name]:
                row["skip"] = f"{name} not installed (pip install {name})"
            rows.append(row)
    return rows


def _row_tag(dist, n, row):
    parts = [dist, f"N{n}", row["method"], row["walk"].split()[0], row["kernel"]]
    if row.get("order") is not None:
        parts.append(f"p{row['order']}")
    if row.get("theta") is not None:
        parts.append(f"t{row['theta']}")
    return "_".join(str(p) for p in parts).replace(" ", "-")


def _kernel_label(row):
    if row["method"] == "jaxfmm":
        return f"p={row['order']}"
    if row.get("order") is not None:
        return f"{row['kernel']} p={row['order']}"
    return row["kernel"]


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(pkg):
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "not installed"


def _machine_line(device):
    cores = os.cpu_count()
    try:
        cores = f"{len(os.sched_getaffinity(0))} of {cores}"
    except AttributeError:
        pass
    return (f"{_cpu_model()}, {cores} cores; JAX {_version('jax')} on {device}; "
            f"pytreegrav {_version('pytreegrav')}, numba {_version('numba')}, "
            f"jaxfmm {_version('jaxfmm')}; Python {platform.python_version()}")


def _fmt(x, spec=".2e"):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, spec)


COLUMNS = ["n", "dist", "method", "walk", "kernel", "order", "theta", "status", "med_err",
           "p99_err", "max_err", "rms_err", "pot_err", "momentum", "run_s", "acc_s", "compile_s",
           "first_s", "peak_MiB", "base_MiB", "device_peak_MiB", "repeats", "device", "note",
           "family"]


def _table(rows, n, dist, header):
    lines = [header, "",
             ("| method | walk | kernel/order | θ | median e | p99 e | max e | RMS err | Φ rel-L2 "
              "| momentum | run s | compile s | peak MiB | notes |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["n"] != n or r["dist"] != dist:
            continue
        note = r.get("note") or ""
        if r["status"] != "ok":
            note = r["status"] + (": " + note if note else "")
        ok = r["status"] == "ok"
        cells = [r["method"], r["walk"], _kernel_label(r), _fmt(r.get("theta"), "g")]
        cells += [_fmt(r.get(k)) if ok else "-" for k in
                  ("med_err", "p99_err", "max_err", "rms_err", "pot_err", "momentum")]
        cells += [_fmt(r.get("run_s"), ".3g") if ok else "-",
                  _fmt(r.get("compile_s"), ".3g") if ok else "-",
                  (_fmt(r.get("peak_MiB"), ".0f") + (f" (dev {r['device_peak_MiB']:.0f})"
                                                      if r.get("device_peak_MiB") else ""))
                  if ok and r.get("peak_MiB") else "-",
                  note.replace("|", "/")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


FAMILY_STYLE = {"fmmjax mutual symmetric": ("C0", "o"), "fmmjax mutual stepwise": ("C1", "s"),
                "fmmjax phantom stepwise": ("C3", "D"), "pytreegrav": ("C2", "^"),
                "jaxfmm": ("C4", "v")}


def _plot(rows, combos, path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = min(len(combos), 2)
    nrows = -(-len(combos) // cols)
    fig = Figure(figsize=(6.5 * cols, 4.8 * nrows))
    FigureCanvasAgg(fig)
    for i, (n, dist) in enumerate(combos):
        ax = fig.add_subplot(nrows, cols, i + 1)
        sel = [r for r in rows if r["n"] == n and r["dist"] == dist and r["status"] == "ok"]
        for fam, (colour, marker) in FAMILY_STYLE.items():
            pts = [r for r in sel if r["family"] == fam]
            if not pts:
                continue
            ax.scatter([r["run_s"] for r in pts], [max(r["p99_err"], 1e-17) for r in pts],
                       c=colour, marker=marker, label=fam, s=28)
            for r in pts:
                lab = (f"{r['theta']:g}" + (f"/p{r['order']}" if r.get("order") else ""))
                ax.annotate(lab, (r["run_s"], max(r["p99_err"], 1e-17)), fontsize=6,
                            xytext=(3, 2), textcoords="offset points", color=colour)
        for r in sel:
            if r["family"] == "direct":
                ax.axvline(r["run_s"], color="k", ls="--", lw=0.8, label="direct (exact)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("run time per call [s]")
        ax.set_ylabel("99th percentile |Δa|/|a|")
        ax.set_title(f"{dist}, N = {n}  (labels: θ/p)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def _sha1(*arrays):
    h = hashlib.sha1()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def gravity_benchmark(ns=(10000, 100000), dists=("plummer", "polytrope"), repeats=5,
                      out_dir="bench_out/gravity", thetas=FMMJAX_THETAS, tree_thetas=TREE_THETAS,
                      orders=SYMMETRIC_ORDERS, jaxfmm_rungs=JAXFMM_RUNGS,
                      jaxfmm_nmax=JAXFMM_N_MAX, methods=METHOD_GROUPS, seed=0,
                      direct_repeats=None, timeout=7200.0) -> str:
    """Run every row of the benchmark (each in its own process) and return the markdown tables;
    also writes gravity.csv, gravity.md and gravity.png into ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    have = {name: importlib_util.find_spec(name) is not None for name in ("pytreegrav", "jaxfmm")}
    direct_repeats = repeats if direct_repeats is None else direct_repeats
    plan = []
    for n in ns:
        for dist in dists:
            pos, m = DISTRIBUTIONS[dist](n, seed)
            scene = os.path.join(out_dir, f"scene_{dist}_N{n}_seed{seed}.npz")
            np.savez(scene, pos=pos, m=m)
            exact = os.path.join(out_dir, f"exact_{dist}_N{n}_seed{seed}.npz")
            sha = _sha1(pos, m)
            cached = False
            if os.path.exists(exact):
                with np.load(exact) as ex:
                    cached = str(ex["pos_sha1"]) == sha
            rows = _rows_for(methods, thetas, tree_thetas, orders, jaxfmm_rungs, jaxfmm_nmax,
                             repeats, direct_repeats, have)
            if not cached and "direct" not in methods:  # the reference, untimed
                rows.insert(0, dict(method="direct", family="direct",
                                    label="fmmjax.direct_gravity", walk="direct",
                                    kernel="exact", repeats=0, reference_only=True))
            for row in rows:
                row.update(n=n, dist=dist, scene=os.path.abspath(scene),
                           exact=os.path.abspath(exact), pos_sha1=sha,
                           write_exact=row["method"] == "direct" and not cached)
                plan.append(row)
    try:
        from tqdm import tqdm  # optional
        progress = tqdm(plan, desc="bench gravity", unit="row")
        say = progress.write
    except ImportError:
        progress, say = plan, print
    results = []
    for i, row in enumerate(progress):
        tag = _row_tag(row["dist"], row["n"], row)
        if "skip" in row:
            res = dict(status="not installed", note=row["skip"])
        else:
            res = _run_row(dict(row), out_dir, tag, timeout)
        merged = dict(row, **res)
        if merged["status"] != "ok":
            summary = f" {merged.get('note', '')}"
        elif row.get("reference_only"):
            summary = f" (reference only, {merged['first_s']:.3g} s)"
        else:
            summary = (f", p99 {merged['p99_err']:.2e}, run {merged['run_s']:.3g} s, compile "
                       f"{merged['compile_s']:.3g} s, peak {merged['peak_MiB']:.0f} MiB")
        say(f"[{i + 1}/{len(plan)}] {row['dist']} N={row['n']} {row['method']} {row['walk']} "
            f"{_kernel_label(row)} θ={row.get('theta')}: {merged['status']}{summary}")
        sys.stdout.flush()
        if not row.get("reference_only"):
            results.append(merged)
    device = next((r["device"] for r in results
                   if r.get("device") and r["method"] in ("direct", "fmmjax", "jaxfmm")),
                  "device unknown")
    machine = _machine_line(device)
    combos = [(n, d) for n in ns for d in dists]
    tables = []
    for n, dist in combos:
        rep = {r["method"]: r["repeats"] for r in results if r["n"] == n and r["dist"] == dist}
        header = (f"## {dist}, N = {n} (seed {seed}; float64; G = 1, no softening)\n\n"
                  f"{machine}\n\n"
                  f"Errors against fmmjax.direct_gravity (float64, all {n} targets). e = "
                  f"|Δa|/|a| per particle; run = median of {rep.get('fmmjax', repeats)} calls "
                  f"(direct: {rep.get('direct', direct_repeats)}) after the first call and, for "
                  "fmmjax.gravity and jaxFMM, one more untimed warm-up; a and Φ from positions, "
                  "tree included; compile = first call − run (fmmjax.gravity: list-capacity "
                  "retries included); peak = ru_maxrss of a fresh process per row (interpreter "
                  "and libraries included).")
        tables.append(_table(results, n, dist, header))
    text = "# python -m fmmjax bench gravity\n\n" + "\n\n".join(tables) + "\n"
    with open(os.path.join(out_dir, "gravity.md"), "w") as fh:
        fh.write(text)
    with open(os.path.join(out_dir, "gravity.csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in results:
            w.writerow({k: r.get(k) for k in COLUMNS})
    try:
        _plot(results, combos, os.path.join(out_dir, "gravity.png"))
    except Exception as exc:  # a plot must not lose the tables
        print(f"plot failed: {type(exc).__name__}: {exc}", file=sys.stderr)
    return text


def main(argv=None) -> int:
    """``python -m fmmjax bench gravity [options]`` (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m fmmjax bench gravity",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, nargs="+", default=[10000, 100000])
    parser.add_argument("--dists", nargs="+", choices=sorted(DISTRIBUTIONS),
                        default=["plummer", "polytrope"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--direct-repeats", type=int, default=None,
                        help="timed calls of the exact sum (default: --repeats)")
    parser.add_argument("--out", default="bench_out/gravity")
    parser.add_argument("--methods", nargs="+", choices=METHOD_GROUPS, default=list(METHOD_GROUPS))
    parser.add_argument("--thetas", type=float, nargs="+", default=list(FMMJAX_THETAS),
                        help="opening angles of the fmmjax rows")
    parser.add_argument("--tree-thetas", type=float, nargs="+", default=list(TREE_THETAS),
                        help="opening angles of the pytreegrav rows")
    parser.add_argument("--orders", type=int, nargs="+", default=list(SYMMETRIC_ORDERS),
                        help="orders of the symmetric-kernel rows")
    parser.add_argument("--jaxfmm-nmax", type=int, default=JAXFMM_N_MAX,
                        help="jaxFMM leaf size N_max (plan's is 128)")
    parser.add_argument("--jaxfmm-rungs", nargs="+", default=None, metavar="P,THETA",
                        help="jaxFMM (p, theta) rungs, e.g. 3,0.85 5,0.7 (default: the ladder)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=7200.0, help="seconds per row")
    parser.add_argument("--quick", action="store_true",
                        help="smoke test: N = 1000, 2000; θ = 0.5; 2 repeats; jaxFMM rungs "
                             "(3, 0.85) and (5, 0.7) with N_max 32 (overrides those options)")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        return _worker(args.one)
    rungs = JAXFMM_RUNGS
    if args.jaxfmm_rungs:
        rungs = [(int(p), float(t)) for p, t in (r.split(",") for r in args.jaxfmm_rungs)]
    if args.quick:
        args.n, args.thetas, args.tree_thetas = QUICK["n"], QUICK["thetas"], QUICK["tree_thetas"]
        args.repeats, rungs, args.jaxfmm_nmax = (QUICK["repeats"], QUICK["jaxfmm_rungs"],
                                                 QUICK["jaxfmm_nmax"])
    print(gravity_benchmark(ns=args.n, dists=args.dists, repeats=args.repeats, out_dir=args.out,
                            thetas=args.thetas, tree_thetas=args.tree_thetas, orders=args.orders,
                            jaxfmm_rungs=rungs, jaxfmm_nmax=args.jaxfmm_nmax,
                            methods=args.methods, seed=args.seed,
                            direct_repeats=args.direct_repeats, timeout=args.timeout))
    return 0


if __name__ == "__main__":
    sys.exit(main())
