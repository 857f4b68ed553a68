"""``python -m fmmjax compare A.ev B.ev ...``: PHANTOM's and fmmjax's runs side by side.

Reads ``.ev`` files (PHANTOM's, or fmmjax's from :func:`fmmjax.io.write_ev`) and draws on one
figure, one line per file, against time (code units):

- the centre-of-mass displacement |x_com(t) - x_com(0)| (from xcom, ycom, zcom; the paper's
  drift, eq. 36-38);
- the total linear momentum |P|(t) (totmom);
- the total angular momentum |L|(t) (angtot);
- the relative energy error |etot(t) - etot(0)| / |etot(0)|.

The axes are logarithmic; values of 0 (the displacement at t = 0, a column PHANTOM or fmmjax did
not compute) cannot be drawn there and leave gaps (a panel whose values are all 0 is drawn
linear). Prints a table: file, rows, t_end, final displacement, max totmom, max |dE/E|.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..io.ev import read_ev
from .tables import markdown_table

__all__ = ["REQUIRED_COLUMNS", "run_series", "summary_row", "compare_figure", "main"]

REQUIRED_COLUMNS = ("time", "etot", "totmom", "angtot", "xcom", "ycom", "zcom")

PANELS = (("displacement", "|x_com(t) - x_com(0)|"), ("totmom", "|P| (totmom)"),
          ("angtot", "|L| (angtot)"), ("rel_de", "|etot - etot(0)| / |etot(0)|"))


def run_series(table: dict, name: str = "table") -> dict:
    """The compared series (R,) of one ``.ev`` table (:func:`fmmjax.io.read_ev`): t, displacement
    |x_com - x_com[0]|, totmom, angtot, rel_de = |etot - etot[0]| / |etot[0]| (NaN where
    etot[0] = 0). ValueError naming ``name`` if a column of :data:`REQUIRED_COLUMNS` is missing
    or the table has no rows."""
    missing = [c for c in REQUIRED_COLUMNS if c not in table]
    if missing:
        raise ValueError(f"{name}: no {missing} columns (has {list(table)})")
    if len(table["time"]) == 0:
        raise ValueError(f"{name}: no rows")
    com = np.stack([np.asarray(table[c], dtype=np.float64) for c in ("xcom", "ycom", "zcom")],
                   axis=1)
    etot = np.asarray(table["etot"], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_de = (np.abs(etot - etot[0]) / abs(etot[0]) if etot[0] != 0
                  else np.full_like(etot, np.nan))
    return dict(t=np.asarray(table["time"], dtype=np.float64),
                displacement=np.linalg.norm(com - com[0], axis=1),
                totmom=np.abs(np.asarray(table["totmom"], dtype=np.float64)),
                angtot=np.abs(np.asarray(table["angtot"], dtype=np.float64)), rel_de=rel_de)


def _nanmax(a):
    return float(np.nanmax(a)) if np.any(np.isfinite(a)) else float("nan")


def summary_row(label: str, series: dict) -> dict:
    """One row of the printed table: file, rows, t_end, final displacement, max totmom,
    max |dE/E| (NaN if undefined)."""
    return {"file": label, "rows": int(series["t"].shape[0]), "t_end": float(series["t"][-1]),
            "final displacement": float(series["displacement"][-1]),
            "max totmom": _nanmax(series["totmom"]), "max |dE/E|": _nanmax(series["rel_de"])}


def compare_figure(runs, out) -> None:
    """Draw ``runs`` (a list of (label, :func:`run_series` dict)) as four panels on one figure
    and save it to ``out`` (PNG by its suffix). Uses matplotlib's Agg canvas directly (no global
    backend switch)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for ax, (key, title) in zip(axes, PANELS):
        ys = [np.asarray(s[key], dtype=np.float64) for _, s in runs]
        log = any(np.any(np.isfinite(y) & (y > 0)) for y in ys)
        for (label, s), y in zip(runs, ys):
            ax.plot(s["t"], np.where(y > 0, y, np.nan) if log else y, marker=".",
                    markersize=3, linewidth=1, label=label)
        if log:
            ax.set_yscale("log")
        else:
            ax.set_title("no positive values: linear axis", fontsize=9)
        ax.set_ylabel(title)
        ax.grid(True, alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("t (code units)")
    axes[0].legend(fontsize=8)
    fig.savefig(out, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m fmmjax compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", metavar="EV",
                   help=".ev files (PHANTOM's or fmmjax's, fmmjax.io.write_ev), one line each")
    p.add_argument("--out", default="compare.png", metavar="FIG.png",
                   help="where to save the figure (default: compare.png; its directory must "
                        "exist)")
    p.add_argument("--labels", nargs="+", metavar="LABEL",
                   help="a legend label per file, in order (default: the file names)")
    args = p.parse_args(argv)
    if args.labels is not None and len(args.labels) != len(args.files):
        p.error(f"--labels gives {len(args.labels)} labels for {len(args.files)} files")
    out = Path(args.out)
    labels = args.labels or [Path(f).name for f in args.files]
    try:
        if not out.parent.is_dir():
            raise FileNotFoundError(f"--out: the directory of {str(out)!r} does not exist")
        runs = [(label, run_series(read_ev(f), name=f)) for label, f in zip(labels, args.files)]
    except (FileNotFoundError, ValueError) as err:
        print(f"compare: {err}", file=sys.stderr)
        return 2
    rows = [summary_row(label, s) for label, s in runs]
    print(markdown_table(rows, [("file", "file"), ("rows", "rows"), ("t_end", "t_end", ".4g"),
                                ("final displacement", "final displacement", ".3e"),
                                ("max totmom", "max totmom", ".3e"),
                                ("max |dE/E|", "max |dE/E|", ".3e")]))
    compare_figure(runs, out)
    print(f"figure: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
