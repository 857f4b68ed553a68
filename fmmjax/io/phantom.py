"""PHANTOM dump files in and out, through sarracen (Harris & Tricco 2023, JOSS 8, 5263).

A PHANTOM dump (Price et al. 2018, PASA 35, e031; the format is described in PHANTOM's
documentation, "dumpfile") is a sequence of Fortran unformatted records: a capture pattern fixing
the default integer and real sizes, a 100-character file identifier, a header of tagged scalars
(16-character tags) in eight type blocks, then per-particle arrays, each a 16-character tag and
N values. sarracen reads it (``sarracen.read_phantom``) and writes it (``sarracen.write_phantom``);
this module maps it to and from :class:`fmmjax.scenes.Scene`.

Units: the dump carries udist, umass, utime (cgs) and all its quantities are in those code
units. fmmjax's code units have G = 1, so utime must equal sqrt(udist^3 / (G umass)), with G the
value PHANTOM uses (:data:`G_CGS`); the paper's star has udist = 1 km = 1e5 cm, umass = 1 M_sun =
1.9891e33 g, so utime = 2.745e-6 s.

sarracen is an optional dependency (``pip install "fmmjax[phantom]"``); it is imported when a
function here is called.
"""
from __future__ import annotations

import math
import os
import re
import warnings
from pathlib import Path

import numpy as np

from ..scenes import Scene
from ..sph import SPHParams

__all__ = ["G_CGS", "G_TOLERANCE", "PhantomDumps", "read_phantom", "write_phantom", "utime_for_g1",
           "UDIST_KM", "UMASS_SOLAR"]

G_CGS = 6.672041e-8
"""Newton's constant in cm^3 g^-1 s^-2 as PHANTOM's physical constants have it: with it,
sqrt(udist^3 / (G umass)) reproduces the utime of PHANTOM's dumps to the last bit (CODATA 2018's
6.67430e-8 differs by 3.4e-4)."""

G_TOLERANCE = 1e-3
"""Relative tolerance on utime / sqrt(udist^3 / (G umass)) - 1 for "G = 1 in code units"."""

_SARRACEN_INTERNAL = ("file_identifier", "iversion", "def_int_dtype", "def_real_dtype", "mass")
_ARRAY_NAMES = ("x", "y", "z", "vx", "vy", "vz", "u", "h")
_WRITABLE_DTYPES = (np.int8, np.int16, np.int32, np.int64, np.float32, np.float64)
_SUFFIX = re.compile(r"_\d{1,2}$")


def _sarracen():
    try:
        import sarracen
    except ImportError as err:  # sarracen 1.4.1 also needs scikit-learn, which it does not declare
        raise ImportError("fmmjax.io's PHANTOM dumps need sarracen and scikit-learn: "
                          "pip install 'fmmjax[phantom]'") from err
    return sarracen


def utime_for_g1(udist: float, umass: float) -> float:
    """The time unit (s) that makes G = 1 for length unit udist (cm) and mass unit umass (g):
    sqrt(udist^3 / (G umass)) with G = :data:`G_CGS`."""
    return math.sqrt(udist**3 / (G_CGS * umass))


def _units(params, path) -> dict:
    units = {k: (float(params[k]) if k in params else None)
             for k in ("udist", "umass", "utime", "umagfd")}
    if units["udist"] is None or units["umass"] is None or units["utime"] is None:
        units.update(utime_g1=None, utime_rel_diff=None, G_code=None, G_is_one=False)
        warnings.warn(f"read_phantom: {path}: the header lacks udist, umass or utime; G = 1 in "
                      f"code units cannot be checked", UserWarning, stacklevel=3)
        return units
    expected = utime_for_g1(units["udist"], units["umass"])
    rel = abs(units["utime"] / expected - 1.0)
    units.update(utime_g1=expected, utime_rel_diff=rel,
                 G_code=G_CGS * units["umass"] * units["utime"] ** 2 / units["udist"] ** 3,
                 G_is_one=bool(rel <= G_TOLERANCE))
    if not units["G_is_one"]:
        warnings.warn(f"read_phantom: {path}: utime = {units['utime']:.6e} s differs from "
                      f"sqrt(udist^3 / (G umass)) = {expected:.6e} s by {rel:.2e} (relative, "
                      f"tolerance {G_TOLERANCE:g}): G = {units['G_code']:.6g} in the dump's code "
                      f"units, while fmmjax's gravity has G = 1", UserWarning, stacklevel=3)
    return units


def read_phantom(path: str | os.PathLike, *, name: str | None = None,
                 K: float | None = None) -> Scene:
    """Read a PHANTOM full dump of SPH gas particles into a :class:`fmmjax.scenes.Scene`.

    Returns positions (N, 3), velocities (N, 3), masses (N,) (all ``massoftype``), h (N,)
    (PHANTOM stores h in 4-byte reals; here float64 of those), numpy float64, in the dump's code
    units; hydro and gravity on; ``name`` (default: the file name). ``params`` is an
    :class:`fmmjax.sph.SPHParams` with gamma and h_fact = hfact from the header, alpha_av = 1 and
    beta_av = 2 (PHANTOM's default alphamax and beta; the header's ``alpha`` is the switch's
    minimum and is kept in meta) and K:

    - ieos = 2 (adiabatic, P = (gamma - 1) rho u): fmmjax's loop is barotropic, P = K rho^gamma,
      so K is matched at the dump's state: per particle K_i = (gamma - 1) u_i / rho_i^(gamma - 1)
      with rho_i = m (hfact / h_i)^3 (PHANTOM's h(rho) relation); params.K is the median, and
      meta holds every K_i and their spread (a relaxed polytrope has one K, a shocked or unrelaxed
      star a spread).
    - ieos = 1 (isothermal, P = polyk rho): K = polyk, gamma = 1.
    - other ieos: ValueError unless ``K`` is given.

    ``K``, if given, is used for params.K whatever the ieos (the per-particle K of an ieos = 2
    dump is still in meta).

    ``meta``: source (path), file_identifier, time, ieos, gamma, hfact, tolh, polyk (PHANTOM
    writes 1.5 polyk as ``RK2``, a sphNG convention; None if absent), ``polyk_header`` (a
    ``polyk`` tag if the header has one), alpha_min (the header's alpha), u (N,) float64 (None if
    the dump has none), rho (N,) = m (hfact/h)^3, K_per_particle (N,) and K_spread (min, median,
    max, rel_std; ieos = 2 only), units (udist, umass, utime, umagfd; utime_g1 =
    sqrt(udist^3/(G umass)), utime_rel_diff, G_code = G umass utime^2 / udist^3 and G_is_one:
    whether utime matches G = 1 within :data:`G_TOLERANCE`; a UserWarning when it does not),
    columns (the other per-particle arrays, e.g. iorig, alpha, divv, poten, with their dtypes),
    header (every header entry as sarracen names it, for :func:`write_phantom`), n_inactive
    (particles with h <= 0, accreted or killed, that were dropped with a UserWarning).

    FileNotFoundError for a missing file; ValueError naming the file for one that is truncated
    or not a PHANTOM dump, for a dump with sink particles or particle
    types other than gas, without velocities (a small dump), or an ieos without a K."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"read_phantom: path {str(path)!r} is not a file")
    sarracen = _sarracen()
    try:
        frames = sarracen.read_phantom(str(path), separate_types="sinks", ignore_inactive=False)
    except (AssertionError, ValueError, EOFError, IndexError, KeyError, OSError) as err:
        # sarracen reports a cut or foreign file as a failed assertion or a short buffer
        raise ValueError(f"read_phantom: {path} is not a readable PHANTOM dump (truncated, or "
                         f"another format): {type(err).__name__}: {err}") from err
    if isinstance(frames, list):
        raise ValueError(f"read_phantom: {path} has {len(frames[1])} sink particles; fmmjax "
                         f"scenes hold SPH gas particles only")
    sdf = frames
    params = dict(sdf.params)
    if "itype" in sdf.columns and np.any(sdf["itype"].to_numpy() != 1):
        types = sorted(set(int(i) for i in sdf["itype"].to_numpy()))
        raise ValueError(f"read_phantom: {path} has particle types {types}; fmmjax scenes hold "
                         f"SPH gas particles (itype 1) only")
    missing = [c for c in ("x", "y", "z", "vx", "vy", "vz", "h") if c not in sdf.columns]
    if missing:
        raise ValueError(f"read_phantom: {path} has no {missing} arrays (a small dump?); a "
                         f"Scene needs positions, velocities and h")
    h_all = sdf["h"].to_numpy()
    active = h_all > 0
    n_inactive = int(np.count_nonzero(~active))
    if n_inactive:
        warnings.warn(f"read_phantom: {path}: {n_inactive} particles with h <= 0 (accreted or "
                      f"killed in PHANTOM) are not read", UserWarning, stacklevel=2)
        sdf = sdf[active]

    def col(c):
        return sdf[c].to_numpy(dtype=np.float64).copy()

    positions = np.stack([col("x"), col("y"), col("z")], axis=1)
    velocities = np.stack([col("vx"), col("vy"), col("vz")], axis=1)
    h = col("h")
    n = h.shape[0]
    masses = np.full(n, float(params["massoftype"]))
    u = col("u") if "u" in sdf.columns else None
    hfact = float(params["hfact"])
    gamma = float(params["gamma"])
    ieos = int(params["ieos"]) if "ieos" in params else None
    polyk = float(params["RK2"]) / 1.5 if "RK2" in params else None
    rho = masses * (hfact / h) ** 3
    meta = dict(source=str(path), file_identifier=params.get("file_identifier"),
                time=float(params.get("time", 0.0)), ieos=ieos, gamma=gamma, hfact=hfact,
                tolh=float(params["tolh"]) if "tolh" in params else None, polyk=polyk,
                polyk_header=float(params["polyk"]) if "polyk" in params else None,
                alpha_min=float(params["alpha"]) if "alpha" in params else None,
                u=u, rho=rho, K_per_particle=None, K_spread=None, units=_units(params, path),
                columns={c: sdf[c].to_numpy().copy() for c in sdf.columns
                         if c not in _ARRAY_NAMES},
                header={k: v for k, v in params.items() if k not in _SARRACEN_INTERNAL},
                n_inactive=n_inactive)
    if ieos == 2 and (u is not None or K is None):
        if u is None:
            raise ValueError(f"read_phantom: {path} has ieos = 2 (adiabatic) but no u array: "
                             f"pass K")
        if not gamma > 1.0:
            raise ValueError(f"read_phantom: {path} has ieos = 2 with gamma = {gamma}; the "
                             f"adiabatic EOS needs gamma > 1")
        k_i = (gamma - 1.0) * u / rho ** (gamma - 1.0)
        k_med = float(np.median(k_i))
        meta["K_per_particle"] = k_i
        meta["K_spread"] = dict(min=float(k_i.min()), median=k_med, max=float(k_i.max()),
                                rel_std=float(k_i.std() / abs(k_med)) if k_med else math.inf)
        k_eos = k_med
    elif ieos == 1:
        if polyk is None:
            raise ValueError(f"read_phantom: {path} has ieos = 1 (isothermal) but no RK2 "
                             f"(1.5 polyk) in its header")
        k_eos, gamma = polyk, 1.0
    else:
        k_eos = None
    if K is not None:
        k_eos = float(K)
    if k_eos is None:
        raise ValueError(f"read_phantom: {path} has ieos = {ieos}; fmmjax's EOS is barotropic "
                         f"P = K rho^gamma and read_phantom derives K for ieos 1 and 2 only: "
                         f"pass K")
    return Scene(name or path.name, positions, velocities, masses, h,
                 params=SPHParams(K=k_eos, gamma=gamma, h_fact=hfact), meta=meta)


def _vector(name, value, shape, dtype=np.float64):
    a = np.asarray(value)
    if a.shape != shape:
        raise ValueError(f"write_phantom: {name} must have shape {shape}, got {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise ValueError(f"write_phantom: {name} must hold real numbers, got dtype {a.dtype}")
    a = a.astype(dtype)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"write_phantom: {name} has non-finite values")
    return a


def _scalar(name, value, *, positive=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"write_phantom: {name} must be a real number, got {value!r}") from None
    if not math.isfinite(v) or (positive and not v > 0):
        raise ValueError(f"write_phantom: {name} must be finite{' and > 0' if positive else ''}, "
                         f"got {v}")
    return v


def _same(a, b) -> bool:
    if isinstance(a, (str, bytes)) or isinstance(b, (str, bytes)):
        return a == b
    a, b = float(a), float(b)
    return a == b or abs(a - b) <= 1e-12 * max(abs(a), abs(b))


def write_phantom(path: str | os.PathLike, positions, velocities, masses, h, *, time: float,
                  u=None, gamma: float, hfact: float, udist: float, umass: float,
                  utime: float | None = None, ieos: int = 2, polyk: float | None = None,
                  tolh: float | None = None, columns: dict | None = None,
                  header: dict | None = None, file_identifier: str | None = None) -> None:
    """Write SPH gas particles as a PHANTOM full dump (by ``sarracen.write_phantom``), readable by
    sarracen, by :func:`read_phantom` and, in layout, by PHANTOM.

    positions, velocities (N, 3), u (N,) (specific internal energy; required for ieos = 2), all
    written as 8-byte reals; h (N,) written as 4-byte reals as PHANTOM writes it (so h comes back
    rounded to float32); masses (N,) or a scalar: one value, since the format keeps one mass per
    particle type (``massoftype``). Code units: udist (cm) and umass (g); utime (s) defaults to
    sqrt(udist^3 / (G umass)) (:func:`utime_for_g1`) and, if given, must agree with it to
    :data:`G_TOLERANCE` (fmmjax's G = 1). Header: time, gamma, hfact, ieos, udist, umass, utime,
    umagfd = sqrt(4 pi umass / udist) / utime (PHANTOM's magnetic unit, unless ``header`` has
    one), RK2 = 1.5 polyk (PHANTOM's convention; required for ieos = 1), tolh if given, and
    massoftype; sarracen adds nparttot, ntypes, npartoftype (from N) and the other massoftype.

    ``columns``: further per-particle arrays {tag: (N,)} written with their dtype (int8..int64,
    float32, float64), e.g. iorig, alpha, divv, poten. ``header``: further header entries {tag:
    scalar}, e.g. ``read_phantom(...).meta["header"]`` to carry a dump's header over; an entry
    for a quantity the arguments set must agree with it (1e-12 relative), and the argument's
    value is written. Tags are ASCII of at most 16 characters; column tags may not end in
    ``_<digits>`` (sarracen's writer strips that suffix). ``file_identifier`` (<= 100
    characters; default ``"FT:Phantom:fmmjax: (hydro+grav)"``; its first letters "F" and "T"
    mark a full, tagged dump).

    Everything is validated before anything is written: ValueError naming the argument for a
    wrong shape or dtype, non-finite or non-positive values, unequal masses, a utime off G = 1,
    a missing u or polyk, or a bad tag; FileNotFoundError if the directory does not exist."""
    shape = np.shape(positions)
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"write_phantom: positions must have shape (N, 3), got {shape}")
    positions = _vector("positions", positions, shape)
    n = shape[0]
    if n == 0:
        raise ValueError("write_phantom: positions has no particles")
    velocities = _vector("velocities", velocities, (n, 3))
    h = _vector("h", h, (n,))
    if not np.all(h > 0):
        raise ValueError("write_phantom: h must be > 0 (PHANTOM reads h <= 0 as inactive)")
    h32 = h.astype(np.float32)
    if not np.all(np.isfinite(h32) & (h32 > 0)):
        raise ValueError("write_phantom: h does not fit a 4-byte real (PHANTOM's h)")
    m = np.asarray(masses, dtype=np.float64) if np.ndim(masses) else np.full(
        n, _scalar("masses", masses, positive=True))
    m = _vector("masses", m, (n,))
    if not np.all(m > 0):
        raise ValueError("write_phantom: masses must be > 0")
    if not np.all(m == m[0]):
        raise ValueError("write_phantom: masses must all be equal: a PHANTOM dump keeps one mass "
                         "per particle type (massoftype)")
    u = None if u is None else _vector("u", u, (n,))
    time = _scalar("time", time)
    gamma = _scalar("gamma", gamma, positive=True)
    hfact = _scalar("hfact", hfact, positive=True)
    udist = _scalar("udist", udist, positive=True)
    umass = _scalar("umass", umass, positive=True)
    expected = utime_for_g1(udist, umass)
    if utime is None:
        utime = expected
    else:
        utime = _scalar("utime", utime, positive=True)
        if abs(utime / expected - 1.0) > G_TOLERANCE:
            raise ValueError(f"write_phantom: utime = {utime:.6e} s does not give G = 1 with "
                             f"udist = {udist:g} cm, umass = {umass:g} g (sqrt(udist^3/(G umass))"
                             f" = {expected:.6e} s); fmmjax's code units have G = 1")
    if isinstance(ieos, bool) or not isinstance(ieos, (int, np.integer)):
        raise ValueError(f"write_phantom: ieos must be an integer, got {ieos!r}")
    ieos = int(ieos)
    if ieos == 2 and u is None:
        raise ValueError("write_phantom: ieos = 2 (adiabatic) needs u")
    if ieos == 2 and not gamma > 1.0:
        raise ValueError(f"write_phantom: ieos = 2 (adiabatic) needs gamma > 1, got {gamma}")
    if polyk is not None:
        polyk = _scalar("polyk", polyk)
    if tolh is not None:
        tolh = _scalar("tolh", tolh, positive=True)

    extra_cols = {}
    for tag, values in (columns or {}).items():
        if not isinstance(tag, str) or not tag.isascii() or not 0 < len(tag) <= 16:
            raise ValueError(f"write_phantom: columns tag {tag!r} must be ASCII, 1-16 characters")
        if tag in _ARRAY_NAMES:
            raise ValueError(f"write_phantom: columns[{tag!r}] is set by the arguments")
        if _SUFFIX.search(tag):
            raise ValueError(f"write_phantom: columns tag {tag!r} ends in _<digits>, which "
                             f"sarracen's writer strips")
        a = np.asarray(values)
        if a.shape != (n,) or a.dtype.type not in _WRITABLE_DTYPES:
            raise ValueError(f"write_phantom: columns[{tag!r}] must be (N,) = ({n},) of int8.."
                             f"int64, float32 or float64, got shape {a.shape}, dtype {a.dtype}")
        extra_cols[tag] = a
    params = {}
    for tag, value in (header or {}).items():
        if not isinstance(tag, str) or not tag.isascii() or not 0 < len(tag) <= 16:
            raise ValueError(f"write_phantom: header tag {tag!r} must be ASCII, 1-16 characters")
        if tag in _SARRACEN_INTERNAL:
            raise ValueError(f"write_phantom: header[{tag!r}] is sarracen's own entry, not a "
                             f"header tag" + (" (pass file_identifier)"
                                              if tag == "file_identifier" else ""))
        if not isinstance(value, (int, float, np.integer, np.floating)) or isinstance(value, bool):
            raise ValueError(f"write_phantom: header[{tag!r}] must be an int or float scalar, "
                             f"got {value!r}")
        params[tag] = value
    own = dict(time=np.float64(time), gamma=np.float64(gamma), hfact=np.float64(hfact),
               ieos=np.int32(ieos), udist=np.float64(udist), umass=np.float64(umass),
               utime=np.float64(utime), massoftype=np.float64(m[0]))
    if "umagfd" not in params:
        own["umagfd"] = np.float64(math.sqrt(4.0 * math.pi * umass / udist) / utime)
    if polyk is not None:
        own["RK2"] = np.float64(1.5 * polyk)
    if tolh is not None:
        own["tolh"] = np.float64(tolh)
    for tag, value in own.items():
        if tag in params and not _same(params[tag], value):
            raise ValueError(f"write_phantom: header[{tag!r}] = {params[tag]!r} disagrees with "
                             f"the argument's {value!r}")
        params[tag] = value
    if ieos == 1 and "RK2" not in params:
        raise ValueError("write_phantom: ieos = 1 (isothermal) needs polyk")
    if file_identifier is None:
        file_identifier = "FT:Phantom:fmmjax: (hydro+grav)"
    if not isinstance(file_identifier, str) or not file_identifier.isascii() \
            or len(file_identifier) > 100:
        raise ValueError("write_phantom: file_identifier must be ASCII of at most 100 characters")
    params["file_identifier"] = file_identifier
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"write_phantom: the directory of path {str(path)!r} does not "
                                f"exist")

    sarracen = _sarracen()
    import pandas as pd

    data = dict(x=positions[:, 0], y=positions[:, 1], z=positions[:, 2], vx=velocities[:, 0],
                vy=velocities[:, 1], vz=velocities[:, 2])
    if u is not None:
        data["u"] = u
    data["h"] = h32
    data.update(extra_cols)
    sdf = sarracen.SarracenDataFrame(pd.DataFrame(data), params=params)
    sarracen.write_phantom(str(path), sdf)


UDIST_KM = 1.0e5
"""cm per code length unit of fmmjax's star scenes (1 km)."""
UMASS_SOLAR = 1.9891e33
"""g per code mass unit of fmmjax's star scenes (1 M_sun as PHANTOM's physical constants have
it)."""


class PhantomDumps:
    """Writes the snapshots of a run as PHANTOM full dumps ``<prefix>_00000``,
    ``<prefix>_00001``, ... (PHANTOM's own naming), the callable that
    :func:`fmmjax.integrator.simulate` calls for ``save_times`` and the final state.

    ``scene`` gives the masses, the EOS (P = K rho^gamma) and the units: ``scene.meta["units"]``
    (udist, umass from :func:`read_phantom`) or, for fmmjax's own scenes, udist = 1 km,
    umass = 1 M_sun (:data:`UDIST_KM`, :data:`UMASS_SOLAR`; G = 1 gives utime = 2.745e-6 s).
    fmmjax's loop is barotropic, so a gamma > 1 scene is written as ieos = 2 with the specific
    internal energy of its EOS, u = K rho^(gamma - 1) / (gamma - 1), rho = m (h_fact / h)^3
    (computed from h rounded to the dump's 4-byte reals, so that :func:`read_phantom` gets K back
    to round-off); gamma = 1 as ieos = 1 with polyk = K. Only SPH scenes (hydro) are written.

    ``dumps(index, t, x, v, h)`` writes ``<prefix>_{index:05d}`` (x, v (N, 3); h (N,); t in
    code units) atomically (a temporary name, then ``os.replace``) and returns its path;
    ``paths`` lists what was written. Raises ValueError (not an SPH scene, unequal masses) or
    FileNotFoundError (no such directory) at construction, before a run starts."""

    def __init__(self, prefix: str | os.PathLike, scene: Scene):
        self.prefix = Path(prefix)
        if not self.prefix.parent.is_dir():
            raise FileNotFoundError(f"PhantomDumps: the directory of prefix {str(self.prefix)!r}"
                                    f" does not exist")
        if not self.prefix.name:
            raise ValueError(f"PhantomDumps: prefix {str(prefix)!r} has no file name part")
        if not scene.hydro:
            raise ValueError(f"PhantomDumps: scene {scene.name!r} is not an SPH scene; PHANTOM "
                             f"dumps hold gas particles with h from the density")
        masses = np.asarray(scene.masses, np.float64)
        if not np.all(masses == masses[0]):
            raise ValueError("PhantomDumps: a PHANTOM dump keeps one mass per particle type; "
                             f"scene {scene.name!r} has unequal masses")
        _sarracen()  # the phantom extra, checked before any work
        units = scene.meta.get("units") or {}
        self.udist = float(units.get("udist") or UDIST_KM)
        self.umass = float(units.get("umass") or UMASS_SOLAR)
        self.mass = float(masses[0])
        self.params = scene.params
        self.paths: list[Path] = []

    def path(self, index: int) -> Path:
        return self.prefix.with_name(f"{self.prefix.name}_{index:05d}")

    def __call__(self, index: int, t: float, x, v, h) -> Path:
        p = self.params
        gamma, K, hfact = float(p.gamma), float(p.K), float(p.h_fact)
        h32 = np.asarray(h, np.float64).astype(np.float32).astype(np.float64)
        kwargs = dict(gamma=gamma, hfact=hfact, udist=self.udist, umass=self.umass)
        if gamma > 1.0:
            rho = self.mass * (hfact / h32) ** 3
            kwargs.update(ieos=2, u=K * rho ** (gamma - 1.0) / (gamma - 1.0))
        else:
            kwargs.update(ieos=1, polyk=K)
        path = self.path(index)
        tmp = path.with_name(path.name + ".tmp")
        write_phantom(tmp, np.asarray(x), np.asarray(v), self.mass, h32, time=float(t), **kwargs)
        os.replace(tmp, path)
        self.paths.append(path)
        return path
