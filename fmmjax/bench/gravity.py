"""``python -m fmmjax bench gravity``: accuracy, cost and memory of self-gravity solvers.

For each particle number N and distribution (``plummer``: :func:`fmmjax.scenes.plummer_positions`,
a Plummer (1911) sphere of unit scale radius and mass cut at 30 scale radii; ``polytrope``:
:func:`fmmjax.scenes.polytrope_n1_positions`, the n = 1 polytrope of R = 10, M = 1), every
method below computes the Newtonian (unsoftened) accelerations a_i and potentials Phi_i of all
N particles with G = 1 (Phi_i = -sum_(j != i) m_j / r_ij, a_i = -grad_i Phi_i), in float64:

* ``fmmjax.direct_gravity`` -- exact O(N^2) sum; its first result is the reference for all rows
  and is cached on disk (``exact_<dist>_N<n>_seed<s>.npz`` in the output folder);
* ``fmmjax.gravity(walk="phantom", kernel="stepwise")`` at theta in {0.3, 0.5, 0.7};
* ``fmmjax.gravity(walk="mutual")`` at theta in {0.3, 0.5, 0.7} with the stepwise kernel and the
  symmetric kernel of total order p = 2..6 (``--body-orders``: the symmetric rows again with
  their cell-body pairs at each lower order, ``body_order``);
* pytreegrav's ``Field`` (Barnes-Hut octree, monopole and quadrupole, ``--tree-kernels``,
  accelerations and potentials in one walk, zero softening, ``parallel=True``) at theta in
  {0.3, 0.5, 0.7, 1.0};
* jaxFMM's flexible-tree FMM (``jaxfmm.flex.setup`` + ``jaxfmm.flex.compile_evaluator``) on
  rungs (p, theta) of the ladder that ``jaxfmm.plan`` descends. jaxFMM solves the Laplace problem
  u_i = sum_j q_j / (4 pi r_ij), E = -grad u; with q = m, Phi = -4 pi u and a = -4 pi E.

Per row (:func:`fmmjax.metrics.force_error_stats`): per-particle relative force error
e_i = |a_i - a_i^exact| / |a_i^exact| (median, 99th percentile, max), RMS-normalised error
sqrt(<|da|^2>) / sqrt(<|a|^2>), potential error ||Phi - Phi^exact|| / ||Phi^exact||, momentum
residual |sum m_i a_i| / sum m_i |a_i| (the net force of Potashov 2024, eq. 35, normalised); run
time in seconds (:func:`fmmjax.bench.timing.time_call` with ``compile="first"``: median of
``repeats`` calls after a warm-up; JAX results waited for with ``block_until_ready``), compile
time (first call minus the median run; for numba the first call's extra time), and peak resident
memory in MiB (``ru_maxrss`` of a fresh process that runs only this row and imports only what its
method needs; the process loads the particles and the reference from ``.npz`` files). A run time
is always the cost of obtaining both a and Phi at new positions, tree building included.

Outputs in ``--out``: ``gravity.csv`` (all rows), ``gravity.md`` (the tables), ``gravity.png``
(99th-percentile force error against run time, one panel per (N, distribution)) and ``logs/``
(one log per row); every table starts with :func:`fmmjax.bench.timing.machine_line`. Ratios
within one run are what to compare on a shared machine.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import resource
import subprocess
import sys
import time
from importlib import metadata
from importlib import util as importlib_util

import numpy as np

# numpy-only modules: a row's process without JAX (pytreegrav, jaxFMM) imports exactly these
from .. import metrics
from ..lab.tables import markdown_table
from . import timing

__all__ = ["DISTRIBUTIONS", "sample", "gravity_benchmark", "main"]

FMMJAX_THETAS = (0.3, 0.5, 0.7)
TREE_THETAS = (0.3, 0.5, 0.7, 1.0)
SYMMETRIC_ORDERS = (2, 3, 4, 5, 6)
# rungs (p, theta) of jaxFMM's float64 frontier ladder (the one jaxfmm.plan and its
# AutoEvaluator descend): ~1e-2 (p = 3) to ~1e-6 (p = 7) RMS force error on a Plummer sphere
JAXFMM_RUNGS = ((3, 0.85), (4, 0.85), (5, 0.7), (6, 0.7), (7, 0.55), (8, 0.4))
JAXFMM_N_MAX = 128  # plan()'s leaf size

QUICK = dict(n=[1000, 2000], thetas=[0.5], tree_thetas=[0.5], repeats=2,
             jaxfmm_rungs=[(3, 0.85), (5, 0.7)], jaxfmm_nmax=32)

METHOD_GROUPS = ("direct", "phantom", "mutual", "pytreegrav", "jaxfmm")


# --- distributions ------------------------------------------------------------------------------

# name -> sampler in fmmjax.scenes, (n, seed) -> positions (n, 3), masses (n,); looked up when
# called, as fmmjax.scenes imports JAX and a row's process may not
DISTRIBUTIONS = {"plummer": "plummer_positions", "polytrope": "polytrope_n1_positions"}


def sample(dist: str, n: int, seed: int = 0):
    """Positions (n, 3) and masses (n,) (numpy float64) of distribution ``dist`` (a key of
    :data:`DISTRIBUTIONS`) from :mod:`fmmjax.scenes`."""
    from .. import scenes

    return getattr(scenes, DISTRIBUTIONS[dist])(n, seed)


# --- one row, run in a fresh process --------------------------------------------------------

def _rss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _jax_x64():
    import jax

    jax.config.update("jax_enable_x64", True)  # an application entry point, not library code
    return jax


def _device_peak_mib(jax):
    try:
        stats = jax.devices()[0].memory_stats()
        return stats["peak_bytes_in_use"] / 2**20 if stats else None
    except Exception:
        return None


def _timing_fields(t):
    """The row's timing columns from a :class:`fmmjax.bench.timing.Timing` (seconds)."""
    return dict(first_s=t.first_s, run_s=t.run_s, compile_s=t.compile_s)


def _run_direct(spec, pos, m):
    jax = _jax_x64()
    import jax.numpy as jnp

    import fmmjax

    P, M = jnp.asarray(pos), jnp.asarray(m)
    base = _rss_mib()
    t = timing.time_call(fmmjax.direct_gravity, P, M, compile="first", repeats=spec["repeats"])
    acc, phi = (np.asarray(a, np.float64) for a in t.output)
    return dict(acc=acc, phi=phi, base_MiB=base, device=timing.device_description(),
                device_peak_MiB=_device_peak_mib(jax),
                note="the reference (errors 0 by construction); block 256", **_timing_fields(t))


def _run_fmmjax(spec, pos, m):
    jax = _jax_x64()
    import jax.numpy as jnp

    import fmmjax

    P, M = jnp.asarray(pos), jnp.asarray(m)
    base = _rss_mib()
    kw = dict(theta=spec["theta"], walk=spec["walk"], kernel=spec["kernel"])
    if spec.get("leaf_size") is not None:
        kw["leaf_size"] = spec["leaf_size"]
    if spec["kernel"] == "symmetric":
        kw["order"] = spec["order"]
    if spec.get("body_order") is not None:
        kw["body_order"] = spec["body_order"]
    # the first call is the user's first call (default list capacities, overflow retries and
    # their compiles included); the second, untimed, runs at the capacity gravity() settled on
    t = timing.time_call(lambda: fmmjax.gravity(P, M, **kw), compile="first", warmups=2,
                         repeats=spec["repeats"])
    acc, phi = (np.asarray(a, np.float64) for a in t.output)
    return dict(acc=acc, phi=phi, base_MiB=base, device=timing.device_description(),
                device_peak_MiB=_device_peak_mib(jax), note="", **_timing_fields(t))


def pytreegrav_field(pos, m, theta, kernel="monopole"):
    """pytreegrav's accelerations (N, 3) and potentials (N,) in one ``Field`` walk: Barnes-Hut
    octree, ``kernel`` monopole or quadrupole, zero softening, ``parallel=True``, G = 1 (the
    potentials too, as ``fmmjax.gravity`` always returns them)."""
    import pytreegrav

    field = pytreegrav.Field(pos, m, softening=np.zeros_like(m), G=1.0, theta=theta,
                             quadrupole=kernel == "quadrupole", parallel=True)
    out = field.evaluate(potential=True, accel=True)
    return out["accel"], out["potential"]


def _run_pytreegrav(spec, pos, m):
    import pytreegrav  # noqa: F401  (not installed: this row reports it)

    base = _rss_mib()

    def call():
        return pytreegrav_field(pos, m, spec["theta"], spec["kernel"])

    t = timing.time_call(call, compile="first", repeats=spec["repeats"], block=timing.no_wait)
    acc, phi = (np.asarray(a, np.float64) for a in t.output)
    return dict(acc=acc, phi=phi, base_MiB=base, device="cpu (numba)",
                note=f"pytreegrav {metadata.version('pytreegrav')}, Field.evaluate, "
                     f"{spec['kernel']}, group_size 8, fastmath", **_timing_fields(t))


def _run_jaxfmm(spec, pos, m):
    jax = _jax_x64()
    import jax.numpy as jnp
    import jaxfmm.flex as jf

    P, Q = jnp.asarray(pos), jnp.asarray(m)
    base = _rss_mib()
    p, theta, n_max = spec["order"], spec["theta"], spec["n_max"]
    levels, parts = [], []  # per call: tree levels; (setup, field, potential) seconds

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
        parts.append((t1 - t0, t2 - t1, t3 - t2))
        # gravity with G = 1 and q = m: Phi = -4 pi u, a = -grad Phi = -4 pi E
        return -4.0 * jnp.pi * field, -4.0 * jnp.pi * u

    t = timing.time_call(call, compile="first", warmups=2, repeats=spec["repeats"])
    timed = parts[len(parts) - len(t.times):]  # the parts of the timed calls
    med = np.median(np.array(timed), axis=0) if timed else [math.nan] * 3
    note = (f"jaxfmm {metadata.version('jaxfmm')}; N_max {n_max}, s auto, {levels[0]} levels"
            + (" (direct-only hierarchy)" if levels[0] == 1 else "")
            + f"; setup {med[0]:.3g} s + field {med[1]:.3g} s + potential {med[2]:.3g} s")
    acc, phi = (np.asarray(a, np.float64) for a in t.output)
    return dict(acc=acc, phi=phi, acc_s=float(med[0] + med[1]), base_MiB=base,
                device=timing.device_description(), device_peak_MiB=_device_peak_mib(jax),
                note=note, **_timing_fields(t))


_RUNNERS = {"direct": _run_direct, "fmmjax": _run_fmmjax, "pytreegrav": _run_pytreegrav,
            "jaxfmm": _run_jaxfmm}
# rows whose process does not import the fmmjax package (whose __init__ loads all of fmmjax)
_BARE_METHODS = ("pytreegrav", "jaxfmm")


def _worker(spec_path: str) -> int:
    """Run one row in this (fresh) process: read the row's spec JSON, run it, write its result
    JSON (errors by :func:`fmmjax.metrics.force_error_stats`, times in s, memory in MiB)."""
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
        result.update(metrics.force_error_stats(acc, phi, m, exact_acc, exact_phi))
        if exact_acc is None:
            result["note"] = (result.get("note") or "") + "; no exact reference"
        result.setdefault("acc_s", result["run_s"])
    result["peak_MiB"] = _rss_mib()
    result["jax_imported"] = "jax" in sys.modules  # False for the pytreegrav rows
    with open(spec["result"], "w") as fh:
        json.dump(result, fh)
    return 0


# A row's process imports only what its method needs: pytreegrav's peak memory then holds no
# JAX, and neither pytreegrav's nor jaxFMM's holds fmmjax's solver. The fmmjax package's
# __init__ imports the whole library (and JAX), so for those rows the parent packages fmmjax and
# fmmjax.bench are entered as bare namespace modules over the same source tree; only this
# module, fmmjax.bench.timing, fmmjax.metrics and fmmjax.lab.tables (stdlib and numpy) are
# then loaded. argv: source root (the folder holding the fmmjax package), "bare" or "package",
# the row's spec JSON.
_CHILD = """\
import sys, types
root, bare, spec = sys.argv[1], sys.argv[2] == "bare", sys.argv[3]
sys.path.insert(0, root)
if bare:
    for name in ("fmmjax", "fmmjax.bench"):
        mod = types.ModuleType(name)
        mod.__path__ = [root + "/" + name.replace(".", "/")]
        sys.modules[name] = mod
from fmmjax.bench import gravity
sys.exit(gravity._worker(spec))
"""
_SOURCE_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _run_row(spec, out_dir, tag, timeout):
    os.makedirs(os.path.join(out_dir, "logs"), exist_ok=True)
    spec_path = os.path.join(out_dir, "logs", tag + ".json")
    spec["result"] = os.path.join(out_dir, "logs", tag + ".result.json")
    if os.path.exists(spec["result"]):
        os.remove(spec["result"])
    with open(spec_path, "w") as fh:
        json.dump(spec, fh)
    log_path = os.path.join(out_dir, "logs", tag + ".log")
    mode = "bare" if spec["method"] in _BARE_METHODS else "package"
    with open(log_path, "w") as log:
        try:
            proc = subprocess.run([sys.executable, "-c", _CHILD, _SOURCE_ROOT, mode,
                                   os.path.abspath(spec_path)], stdout=log,
                                  stderr=subprocess.STDOUT, timeout=timeout, check=False)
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
              have, leaf_sizes=(None,), tree_kernels=("monopole",), body_orders=(None,)):
    """The row specs of one (N, distribution), without the scene paths; the mutual rows once
    per leaf size in ``leaf_sizes`` (None: fmmjax.gravity's default), the pytreegrav rows
    once per kernel in ``tree_kernels`` (monopole, quadrupole)."""
    rows = []
    if "direct" in groups:
        rows.append(dict(method="direct", family="direct", label="fmmjax.direct_gravity",
                         walk="direct", kernel="exact", repeats=direct_repeats))
    for walk in ("phantom", "mutual"):
        if walk not in groups:
            continue
        for kernel, order in [("stepwise", None)] + ([("symmetric", p) for p in orders]
                                                     if walk == "mutual" else []):
            # the mutual symmetric rows once per body order below their order (None: theirs)
            bodies = ([None] + [q for q in body_orders if q is not None and q < order]
                      if walk == "mutual" and kernel == "symmetric" else [None])
            for leaf in (leaf_sizes if walk == "mutual" else (None,)):
                for body in dict.fromkeys(bodies):
                    for th in thetas:
                        rows.append(dict(method="fmmjax", family=f"fmmjax {walk} {kernel}",
                                         label="fmmjax.gravity", walk=walk, kernel=kernel,
                                         order=order, theta=th, repeats=repeats,
                                         leaf_size=leaf, body_order=body))
    for name, tag_thetas, extra in (("pytreegrav", tree_thetas, {}),
                                    ("jaxfmm", None, {"n_max": n_max})):
        if name not in groups:
            continue
        if name == "pytreegrav":
            params = [(None, th, k) for k in tree_kernels for th in tag_thetas]
            walk = "Barnes-Hut octree"
        else:
            params = [(p, th, "spherical") for p, th in rungs]
            walk = "flex FMM (plan ladder)"
        for order, th, kernel in params:
            family = name if kernel in ("monopole", "spherical") else f"{name} {kernel}"
            row = dict(method=name, family=family, label=name, walk=walk, kernel=kernel,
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
    if row.get("leaf_size") is not None:
        parts.append(f"L{row['leaf_size']}")
    if row.get("body_order") is not None:
        parts.append(f"q{row['body_order']}")
    return "_".join(str(p) for p in parts).replace(" ", "-")


def _kernel_label(row):
    if row["method"] == "jaxfmm":
        return f"p={row['order']}"
    if row.get("body_order") is not None:
        return f"{row['kernel']} p={row['order']}, cell-body p={row['body_order']}"
    if row.get("order") is not None:
        return f"{row['kernel']} p={row['order']}"
    return row["kernel"]


COLUMNS = ["n", "dist", "method", "walk", "kernel", "order", "theta", "leaf_size", "body_order",
           "status",
           "med_err", "p99_err", "max_err", "rms_err", "pot_err", "momentum", "run_s", "acc_s",
           "compile_s", "first_s", "peak_MiB", "base_MiB", "device_peak_MiB", "repeats", "device",
           "note", "family"]

TABLE_COLUMNS = [("method", "method"), ("walk", "walk"), ("kernel/order", "kernel_order"),
                 ("θ", "theta", "g"), ("median e", "med_err", ".2e"), ("p99 e", "p99_err", ".2e"),
                 ("max e", "max_err", ".2e"), ("RMS err", "rms_err", ".2e"),
                 ("Φ rel-L2", "pot_err", ".2e"), ("momentum", "momentum", ".2e"),
                 ("run s", "run_s", ".3g"), ("compile s", "compile_s", ".3g"),
                 ("peak MiB", "peak"), ("notes", "notes")]


def _number(x):
    """x, or None (a "-" cell) for a missing or NaN value."""
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def _table(rows, n, dist, header):
    """``header`` and the markdown table (TABLE_COLUMNS) of the rows of one (N, distribution);
    a row that did not run shows its status in the notes and "-" for every measure."""
    cells = []
    for r in rows:
        if r["n"] != n or r["dist"] != dist:
            continue
        ok = r["status"] == "ok"
        note = r.get("note") or ""
        if not ok:
            note = r["status"] + (": " + note if note else "")
        walk = r["walk"] + (f", leaf {r['leaf_size']}" if r.get("leaf_size") else "")
        cell = dict(method=r["method"], walk=walk, kernel_order=_kernel_label(r),
                    theta=_number(r.get("theta")), notes=note)
        if ok:
            cell.update({k: _number(r.get(k)) for k in ("med_err", "p99_err", "max_err",
                                                        "rms_err", "pot_err", "momentum",
                                                        "run_s", "compile_s")})
            if r.get("peak_MiB"):
                cell["peak"] = (f"{r['peak_MiB']:.0f}" + (f" (dev {r['device_peak_MiB']:.0f})"
                                                          if r.get("device_peak_MiB") else ""))
        cells.append(cell)
    return header + "\n\n" + markdown_table(cells, TABLE_COLUMNS)


FAMILY_STYLE = {"fmmjax mutual symmetric": ("C0", "o"), "fmmjax mutual stepwise": ("C1", "s"),
                "fmmjax phantom stepwise": ("C3", "D"), "pytreegrav": ("C2", "^"),
                "pytreegrav quadrupole": ("C5", "<"),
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
                lab = (f"{r['theta']:g}" + (f"/p{r['order']}" if r.get("order") else "")
                       + (f"/L{r['leaf_size']}" if r.get("leaf_size") else "")
                       + (f"/q{r['body_order']}" if r.get("body_order") else ""))
                ax.annotate(lab, (r["run_s"], max(r["p99_err"], 1e-17)), fontsize=6,
                            xytext=(3, 2), textcoords="offset points", color=colour)
        for r in sel:
            if r["family"] == "direct":
                ax.axvline(r["run_s"], color="k", ls="--", lw=0.8, label="direct (exact)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("run time per call [s]")
        ax.set_ylabel("99th percentile |Δa|/|a|")
        ax.set_title(f"{dist}, N = {n}  (labels: θ/p[/leaf size])")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def _sha1(*arrays):
    h = hashlib.sha1()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def exact_cache(out_dir: str, dist: str, pos, m, seed: int) -> tuple:
    """(path, sha1, cached) of the exact sum of this sample in ``out_dir``:
    ``exact_<dist>_N<n>_seed<s>.npz``, keyed by the SHA-1 of the positions and masses; cached
    is True when that file exists and was made from these very arrays."""
    path = os.path.join(out_dir, f"exact_{dist}_N{len(m)}_seed{seed}.npz")
    sha = _sha1(pos, m)
    cached = False
    if os.path.exists(path):
        with np.load(path) as ex:
            cached = str(ex["pos_sha1"]) == sha
    return path, sha, cached


def gravity_benchmark(ns=(10000, 100000), dists=("plummer", "polytrope"), repeats=5,
                      out_dir="bench_out/gravity", thetas=FMMJAX_THETAS, tree_thetas=TREE_THETAS,
                      orders=SYMMETRIC_ORDERS, jaxfmm_rungs=JAXFMM_RUNGS,
                      jaxfmm_nmax=JAXFMM_N_MAX, methods=METHOD_GROUPS, seed=0,
                      direct_repeats=None, timeout=7200.0, leaf_sizes=(None,),
                      tree_kernels=("monopole", "quadrupole"), body_orders=(None,)) -> str:
    """Run every row of the benchmark (each in its own process) and return the markdown tables;
    also writes gravity.csv, gravity.md and gravity.png into ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    have = {name: importlib_util.find_spec(name) is not None for name in ("pytreegrav", "jaxfmm")}
    direct_repeats = repeats if direct_repeats is None else direct_repeats
    plan = []
    for n in ns:
        for dist in dists:
            pos, m = sample(dist, n, seed)
            scene = os.path.join(out_dir, f"scene_{dist}_N{n}_seed{seed}.npz")
            np.savez(scene, pos=pos, m=m)
            exact, sha, cached = exact_cache(out_dir, dist, pos, m, seed)
            rows = _rows_for(methods, thetas, tree_thetas, orders, jaxfmm_rungs, jaxfmm_nmax,
                             repeats, direct_repeats, have, leaf_sizes, tree_kernels,
                             body_orders)
            if not cached and "direct" not in methods:  # the reference, untimed
                rows.insert(0, dict(method="direct", family="direct",
                                    label="fmmjax.direct_gravity", walk="direct",
                                    kernel="exact", repeats=0, reference_only=True))
            for row in rows:
                row.update(n=n, dist=dist, scene=os.path.abspath(scene),
                           exact=os.path.abspath(exact), pos_sha1=sha,
                           write_exact=row["method"] == "direct" and not cached)
                plan.append(row)
    from tqdm import tqdm  # a dependency of the package

    progress = tqdm(plan, desc="bench gravity", unit="row")
    say = progress.write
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
    machine = timing.machine_line(dtype="float64", device=device,
                                  packages=("pytreegrav", "numba", "jaxfmm"))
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
    parser.add_argument("--n", type=int, nargs="+", default=[10000, 100000],
                        help="particle numbers, one table each (default: 10000 100000)")
    parser.add_argument("--dists", nargs="+", choices=sorted(DISTRIBUTIONS),
                        default=["plummer", "polytrope"],
                        help="particle distributions (default: plummer polytrope)")
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed calls per row; the table gives their median (default: 5)")
    parser.add_argument("--direct-repeats", type=int, default=None,
                        help="timed calls of the exact sum (default: --repeats)")
    parser.add_argument("--out", default="bench_out/gravity",
                        help="folder of the cached exact sums, tables and figure (default: "
                             "bench_out/gravity)")
    parser.add_argument("--methods", nargs="+", choices=METHOD_GROUPS, default=list(METHOD_GROUPS),
                        help="row groups to run (default: all)")
    parser.add_argument("--thetas", type=float, nargs="+", default=list(FMMJAX_THETAS),
                        help="opening angles of the fmmjax rows")
    parser.add_argument("--tree-thetas", type=float, nargs="+", default=list(TREE_THETAS),
                        help="opening angles of the pytreegrav rows")
    parser.add_argument("--tree-kernels", nargs="+", choices=["monopole", "quadrupole"],
                        default=["monopole", "quadrupole"],
                        help="pytreegrav's expansions, one row each per opening angle "
                             "(default: both; its quadrupole is its fastest setting at "
                             "p99 <= 1e-3 on Plummer N = 1e5)")
    parser.add_argument("--orders", type=int, nargs="+", default=list(SYMMETRIC_ORDERS),
                        help="orders of the symmetric-kernel rows")
    parser.add_argument("--jaxfmm-nmax", type=int, default=JAXFMM_N_MAX,
                        help="jaxFMM leaf size N_max (plan's is 128)")
    parser.add_argument("--jaxfmm-rungs", nargs="+", default=None, metavar="P,THETA",
                        help="jaxFMM (p, theta) rungs, e.g. 3,0.85 5,0.7 (default: the ladder)")
    parser.add_argument("--leaf-sizes", type=int, nargs="+", default=None,
                        help="leaf sizes of the mutual-walk rows (default: fmmjax.gravity's, "
                             "10); one row per leaf size")
    parser.add_argument("--body-orders", type=int, nargs="+", default=None,
                        help="orders of the mutual walk's cell-body pairs (fmmjax.gravity's "
                             "body_order): each symmetric row also once per body order below "
                             "its order")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the particle sample (default: 0)")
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
                            direct_repeats=args.direct_repeats, timeout=args.timeout,
                            leaf_sizes=tuple(args.leaf_sizes or (None,)),
                            tree_kernels=tuple(args.tree_kernels),
                            body_orders=tuple(args.body_orders or (None,))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
