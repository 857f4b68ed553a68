"""``python -m fmmjax factors``: the figure of docs/results.md "Which of PHANTOM's choices moves
the drift" -- the centre-of-mass displacement |X_com(t) - X_com(0)| (km, top row) and the
total momentum |P|(t) (M_sun km / u_time, bottom row) of each drift run group named on the
command line, one curve per run, on log axes.

Each ``LABEL=FILE`` is a group file of ``python -m fmmjax drift`` (any layout: only ``t``,
``com``, ``momentum`` and ``steps`` are read, so files of earlier layouts plot too); the
label names the factor switched in that run (e.g. ``"com tree=..._com.nc"``). One column of
panels per N (the N of each file's first run); a label keeps its colour in every panel.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def read_curves(path):
    """(n, [(t (S,), displacement (S,) km, |P| (S,))] per run) of a group file."""
    import numpy as np
    import xarray as xr

    from .drift import displacement

    ds = xr.load_dataset(path, engine="h5netcdf")
    curves = []
    for i in range(ds.sizes["run"]):
        k = int(ds["steps"].values[i]) + 1
        t = ds["t"].values[i, :k]
        com = ds["com"].values[i, :k]
        momentum = np.linalg.norm(ds["momentum"].values[i, :k], axis=1)
        curves.append((t, displacement({"com": com}), momentum))
    n = int(np.atleast_1d(ds["n"].values)[0]) if "n" in ds else int(ds.attrs.get("n", 0))
    return n, curves


def plot(entries, out) -> Path:
    """Write the figure of ``entries`` [(label, path)] to ``out`` (a .png); returns its path."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_n: dict = {}
    for label, path in entries:
        n, curves = read_curves(path)
        by_n.setdefault(n, []).append((label, curves))
    fig, axes = plt.subplots(2, len(by_n), figsize=(6.2 * len(by_n), 8.4), squeeze=False,
                             sharex="col")
    colours: dict = {}  # one colour per label in every panel, in the order given
    for label, _ in entries:
        colours.setdefault(label, f"C{len(colours) % 10}")
    for col, (n, groups) in enumerate(sorted(by_n.items())):
        top, bottom = axes[0, col], axes[1, col]
        for label, curves in groups:
            for r, (t, d, p) in enumerate(curves):
                keep = t > 0
                style = dict(color=colours[label], lw=1.2, alpha=0.9 if r == 0 else 0.5)
                top.loglog(t[keep], d[keep], label=label if r == 0 else None, **style)
                bottom.loglog(t[keep], np.maximum(p[keep], 1e-300), **style)
        top.set_title(f"N = {n}: PHANTOM's walk, theta 0.5")
        top.set_ylabel("|X_com(t) - X_com(0)| [km]")
        bottom.set_ylabel("|P|(t) [M_sun km / u_time]")
        bottom.set_xlabel("t [u_time]")
        for ax in (top, bottom):
            ax.grid(True, which="both", alpha=0.3)
        top.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m fmmjax factors", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="LABEL=FILE",
                   help="a label and a drift group file (.nc)")
    p.add_argument("--out", default="docs/figures/drift_factors.png",
                   help="the figure (default: docs/figures/drift_factors.png)")
    a = p.parse_args(argv)
    entries = []
    for item in a.runs:
        label, sep, path = item.partition("=")
        if not sep or not label or not Path(path).is_file():
            p.error(f"expected LABEL=FILE with an existing file, got {item!r}")
        entries.append((label, path))
    print(plot(entries, a.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
