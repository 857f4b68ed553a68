"""PHANTOM's ``.ev`` files (global quantities against time), read and written in PHANTOM's layout.

A ``.ev`` file (Price et al. 2018, PASA 35, e031, the code's "evwrite" output) is text: one header
line, then one row per written step. The header is ``#`` followed by one 19-character label per
column, Fortran format ``(1x,'[',i2.2,1x,a11,']',2x)``: the column number in two digits and the
name right-justified in 11 characters, e.g. ``# [01        time]   [02        ekin]   ...``.
Every value is written ``1pe18.10`` (one digit before the point, ten after, right-justified in 18
characters), the values of a row separated by one blank; as gfortran does, an exponent of three
digits drops its ``E`` (``1.0000000000-100``) and non-finite values read ``NaN``,
``Infinity``, ``-Infinity``.

The columns fmmjax writes are those of PHANTOM's hydro + self-gravity build with the viscosity
switch (:data:`EV_COLUMNS`). All quantities are in code units (G = 1; the paper's star:
u_dist = 1 km, u_mass = 1 M_sun, u_time = 2.745e-6 s).

PHANTOM's ``epot`` counts each particle's softened self-energy, fmmjax's ``e_pot`` does not:
PHANTOM's is 1/2 sum_i m_i phi_i + :func:`self_potential_energy` (1/2 sum_i m_i^2 phi~(0) / h_i,
phi~(0) = -7/5 for the M4 kernel). Measured on the PHANTOM dump of the paper's star in
``tests/data`` (N = 1002, t = 0): fmmjax's direct sum with the dump's h gives -0.073532, the
self-energy -0.000409, their sum -0.073941 against the ``.ev`` file's -0.073940 (2e-5 apart:
PHANTOM's tree at tree_accuracy 0.5); without it the two differ by 0.55%.
"""
from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["EV_COLUMNS", "ZERO_COLUMNS", "read_ev", "write_ev", "ev_table_from_diagnostics",
           "self_potential_energy", "format_ev_header", "format_ev_value"]

EV_COLUMNS = ("time", "ekin", "etherm", "emag", "epot", "etot", "erad", "totmom", "angtot",
              "rho max", "rho ave", "dt", "totentrop", "rmsmach", "vrms", "xcom", "ycom", "zcom",
              "alpha max")
"""The columns of PHANTOM's ``.ev`` file for a hydro + self-gravity run with the viscosity switch
(PHANTOM v2026.0.1), in its order."""

ZERO_COLUMNS = ("emag", "erad", "totentrop", "rmsmach", "alpha max")
"""Columns fmmjax never computes: magnetic and radiation energy (no MHD, no radiation), the total
entropy sum and the rms Mach number (fmmjax's loop is barotropic), the maximum of a per-particle
viscosity switch (fmmjax's alpha is a fixed parameter)."""

_LABEL = re.compile(r"\[\s*(-?\d+)\s+([^\]]*?)\s*\]")
_FORTRAN_EXP3 = re.compile(r"(?<=\d)([+-]\d{3,})$")


def format_ev_header(columns) -> str:
    """The header line (no newline) of a ``.ev`` file with these column names, PHANTOM's
    ``'#'`` then ``(1x,'[',i2.2,1x,a11,']',2x)`` per column (names longer than 11 characters are
    cut to 11, as the Fortran ``a11`` does)."""
    return "#" + "".join(f" [{j:02d} {str(name)[:11]:>11}]  " for j, name in
                         enumerate(columns, start=1))


def format_ev_value(value: float) -> str:
    """One value as gfortran writes ``1pe18.10``: 18 characters, e.g. ``'  2.4949845675E-02'``;
    three-digit exponents drop the ``E`` (``'  1.0000000000-100'``); ``NaN``, ``Infinity``,
    ``-Infinity`` right-justified."""
    v = float(value)
    if math.isnan(v):
        text = "NaN"
    elif math.isinf(v):
        text = "Infinity" if v > 0 else "-Infinity"
    else:
        text = f"{v:.10E}"
        mantissa, exponent = text.split("E")
        if len(exponent) > 3:  # sign + three digits: Fortran's Ew.d drops the letter
            text = mantissa + exponent
    return text.rjust(18)


def _parse_value(token: str, path, lineno: int) -> float:
    t = token.replace("D", "E").replace("d", "E")
    if "E" not in t and "e" not in t:
        t = _FORTRAN_EXP3.sub(r"E\1", t)
    try:
        return float(t)
    except ValueError:
        raise ValueError(f"read_ev: {path}: line {lineno}: {token!r} is not a number") from None


def _header_labels(line: str):
    return [name for _, name in _LABEL.findall(line)]


def read_ev(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a ``.ev`` file written by PHANTOM or by :func:`write_ev`: a dict column name -> values
    (R,) float64, in the file's column order, R the number of rows (0 for a header-only file).

    Names come from the ``# [01 time] [02 ekin] ...`` header line, whatever its spacing; a name
    that repeats gets ``_2``, ``_3``, ... appended. Further ``#`` lines are skipped if they repeat
    the header (files joined with ``cat``) or carry no ``[NN name]`` labels (comments). Raises
    FileNotFoundError for a missing file and ValueError for a file without a header, a second
    header with other columns, or a row with the wrong number of values or a value that is not a
    number (naming the line)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"read_ev: path {str(path)!r} is not a file")
    labels = None
    rows = []
    with open(path, encoding="ascii", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            stripped = line.strip()
            if not stripped:
                continue
            if stripped.startswith("#"):
                found = _header_labels(stripped)
                if not found:
                    continue
                if labels is None:
                    labels = found
                elif found != labels:
                    raise ValueError(f"read_ev: {path}: line {lineno} is a second header with "
                                     f"other columns ({found} after {labels})")
                continue
            if labels is None:
                raise ValueError(f"read_ev: {path}: line {lineno} holds data before any "
                                 f"'# [01 time] ...' header line")
            tokens = stripped.split()
            if len(tokens) != len(labels):
                raise ValueError(f"read_ev: {path}: line {lineno} has {len(tokens)} values for "
                                 f"{len(labels)} columns")
            rows.append([_parse_value(t, path, lineno) for t in tokens])
    if labels is None:
        raise ValueError(f"read_ev: {path}: no '# [01 time] ...' header line")
    names, seen = [], {}
    for name in labels:
        seen[name] = seen.get(name, 0) + 1
        names.append(name if seen[name] == 1 else f"{name}_{seen[name]}")
    data = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(names))
    return {name: data[:, j].copy() for j, name in enumerate(names)}


def write_ev(path: str | os.PathLike, table: Mapping) -> tuple[str, ...]:
    """Write ``table`` as a ``.ev`` file in PHANTOM's layout with the columns :data:`EV_COLUMNS`
    in PHANTOM's order; returns the names of the columns written as 0 because ``table`` lacks
    them (PHANTOM's format has no "missing"; :data:`ZERO_COLUMNS` are those fmmjax never
    computes).

    ``table``: a mapping column name -> values (R,), R >= 1 rows the same for every column, in
    code units; ``"time"`` is required. Non-finite values are written as gfortran writes them.
    Raises ValueError (naming the key) for a name outside :data:`EV_COLUMNS`, a missing time, or
    values that are not one-dimensional real numbers of one length; FileNotFoundError if the
    directory of ``path`` does not exist. Nothing is written before the checks pass."""
    if not isinstance(table, Mapping):
        raise ValueError(f"write_ev: table must be a mapping of column name -> values, got "
                         f"{type(table).__name__}")
    unknown = [k for k in table if k not in EV_COLUMNS]
    if unknown:
        raise ValueError(f"write_ev: table has unknown columns {unknown}; the .ev columns are "
                         f"{list(EV_COLUMNS)}")
    if "time" not in table:
        raise ValueError("write_ev: table needs a 'time' column")
    arrays = {}
    for key, values in table.items():
        try:
            a = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"write_ev: table[{key!r}] is not an array of real numbers") from None
        if a.ndim != 1:
            raise ValueError(f"write_ev: table[{key!r}] must be one-dimensional (rows,), got "
                             f"shape {a.shape}")
        arrays[key] = a
    rows = arrays["time"].shape[0]
    if rows == 0:
        raise ValueError("write_ev: table['time'] has no rows")
    for key, a in arrays.items():
        if a.shape[0] != rows:
            raise ValueError(f"write_ev: table[{key!r}] has {a.shape[0]} rows, table['time'] "
                             f"has {rows}")
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"write_ev: the directory of path {str(path)!r} does not exist")
    zeros = tuple(c for c in EV_COLUMNS if c not in arrays)
    columns = np.stack([arrays.get(c, np.zeros(rows)) for c in EV_COLUMNS], axis=1)
    lines = [format_ev_header(EV_COLUMNS)]
    lines += [" ".join(format_ev_value(v) for v in row) for row in columns]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return zeros


def _series(diag, key, shape_tail, steps=None):
    if key not in diag:
        raise ValueError(f"ev_table_from_diagnostics: diag has no {key!r}")
    a = np.asarray(diag[key], dtype=np.float64)
    want = (steps,) + shape_tail if steps is not None else None
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or (
            steps is not None and a.shape[0] != steps):
        raise ValueError(f"ev_table_from_diagnostics: diag[{key!r}] has shape {a.shape}, "
                         f"expected {want or ('S',) + shape_tail}")
    return a


def self_potential_energy(masses, h) -> float:
    """The softened self-energy 1/2 sum_i m_i^2 phi~(0) / h_i of particles of masses (N,) and
    smoothing lengths h (N,) (M4 kernel, phi~(0) = -7/5,
    :func:`fmmjax.green.spline_potential_kernel`), in code units: what PHANTOM's ``epot`` adds to 1/2 sum_i m_i phi_i (the potential from the
    other particles, fmmjax's ``e_pot``). ValueError for unequal shapes or h <= 0."""
    from ..green import spline_potential_kernel

    m = np.asarray(masses, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    if m.ndim != 1 or m.shape != h.shape:
        raise ValueError(f"self_potential_energy: masses and h must be (N,) of one N, got "
                         f"{m.shape} and {h.shape}")
    if not np.all(h > 0):
        raise ValueError("self_potential_energy: h must be > 0")
    phi0 = float(spline_potential_kernel(np.zeros(())))
    return float(0.5 * np.sum(m * m * phi0 / h))


def ev_table_from_diagnostics(diag: Mapping, masses=None, rho=None) -> dict[str, np.ndarray]:
    """The ``.ev`` columns of fmmjax's per-step diagnostics (:func:`fmmjax.integrator.simulate`'s
    dict, S rows): a dict for :func:`write_ev` holding only the columns computed here.

    ``diag`` needs t, dt (S,), com (S, 3), momentum (S, 3), e_kin, e_therm, e_pot (S,); optional
    angular_momentum (S, 3), rho_max, rho_mean (S,). ``masses`` (N,), optional, the particle
    masses; ``rho`` (S, N), optional, the particle densities of every row.

    time = t, dt = dt, ekin, etherm, epot = e_kin, e_therm, e_pot (without the self-energy that
    PHANTOM's epot includes: :func:`self_potential_energy`), etot = ekin + etherm + epot
    (PHANTOM adds emag and erad, 0 here), totmom = |momentum|, xcom, ycom, zcom = com (the
    mass-weighted centre), angtot = |angular_momentum|, rho max, rho ave = rho_max, rho_mean or
    the max and the mean over particles of ``rho`` (PHANTOM's are over particles, unweighted),
    vrms = sqrt(2 e_kin / sum(masses)) when the masses are given and all equal (then it is
    PHANTOM's sqrt(sum_i v_i^2 / N); with unequal masses the diagnostics do not determine it).

    Not returned, so written as 0 by :func:`write_ev`: always :data:`ZERO_COLUMNS` (emag, erad,
    totentrop, rmsmach, alpha max); angtot without angular_momentum; rho max and rho ave without
    rho_max/rho_mean or ``rho``; vrms without equal ``masses``. ValueError (naming the key) for a
    missing key, a wrong shape, non-positive masses, or densities given both in ``diag`` and as
    ``rho``."""
    if not isinstance(diag, Mapping):
        raise ValueError(f"ev_table_from_diagnostics: diag must be a mapping, got "
                         f"{type(diag).__name__}")
    t = _series(diag, "t", ())
    steps = t.shape[0]
    table = dict(time=t, dt=_series(diag, "dt", (), steps))
    ekin = _series(diag, "e_kin", (), steps)
    etherm = _series(diag, "e_therm", (), steps)
    epot = _series(diag, "e_pot", (), steps)
    com = _series(diag, "com", (3,), steps)
    momentum = _series(diag, "momentum", (3,), steps)
    table.update(ekin=ekin, etherm=etherm, epot=epot, etot=ekin + etherm + epot,
                 totmom=np.linalg.norm(momentum, axis=1), xcom=com[:, 0], ycom=com[:, 1],
                 zcom=com[:, 2])
    if "angular_momentum" in diag:
        table["angtot"] = np.linalg.norm(_series(diag, "angular_momentum", (3,), steps), axis=1)
    m = None
    if masses is not None:
        m = np.asarray(masses, dtype=np.float64)
        if m.ndim != 1 or m.shape[0] == 0:
            raise ValueError(f"ev_table_from_diagnostics: masses must be (N,), got shape {m.shape}")
        if not np.all(np.isfinite(m) & (m > 0)):
            raise ValueError("ev_table_from_diagnostics: masses must be finite and positive")
    has_diag_rho = "rho_max" in diag or "rho_mean" in diag
    if rho is not None:
        if has_diag_rho:
            raise ValueError("ev_table_from_diagnostics: densities given twice (diag's "
                             "rho_max/rho_mean and rho); give one")
        r = np.asarray(rho, dtype=np.float64)
        if r.ndim != 2 or r.shape[0] != steps or (m is not None and r.shape[1] != m.shape[0]):
            raise ValueError(f"ev_table_from_diagnostics: rho must be (S, N) = ({steps}, "
                             f"{'N' if m is None else m.shape[0]}), got shape {r.shape}")
        table["rho max"] = r.max(axis=1)
        table["rho ave"] = r.mean(axis=1)
    else:
        if "rho_max" in diag:
            table["rho max"] = _series(diag, "rho_max", (), steps)
        if "rho_mean" in diag:
            table["rho ave"] = _series(diag, "rho_mean", (), steps)
    if m is not None and np.all(m == m[0]):
        table["vrms"] = np.sqrt(2.0 * ekin / m.sum())
    return {c: table[c] for c in EV_COLUMNS if c in table}
