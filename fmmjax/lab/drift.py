"""The drift experiments of Potashov (2024), sections 5-6: a star's centre of mass under
PHANTOM's leaf <- node walk against the mutual walk.

A *run group* (:class:`RunGroup`) is one :func:`fmmjax.integrator.simulate_batch` call: one
scene kind and N, one walk, kernel, leaf size, opening criterion and pair of step factors, a
batch of theta values x random realisations (seeds) integrated by one jitted, vmapped program
(optionally after a damped relaxation of each realisation). :func:`run_group` writes the group
to one self-describing netCDF file ``<tag>.nc`` (:func:`group_dataset` describes its layout),
resumes an interrupted group from its checkpoint, and loads a finished group instead of
rerunning it only if the file was written with the same configuration, fmmjax version and
float type (otherwise it raises :class:`StaleRunFile`, or recomputes with a warning).
:func:`load` reads every group file of a folder back as :class:`xarray.Dataset` objects,
:func:`load_runs` as one dict per run (what the measurements below take).

Units: G = 1; the star scenes use u_dist = 1 km, u_mass = 1 M_sun, u_time = 2.745e-6 s
(:data:`fmmjax.scenes.U_TIME_S`).

Measurements (per run, from the per-step diagnostics):

- displacement d(t) = |X_com(t) - X_com(0)| (km);
- the per-step net force f = |sum_i m_i a_i| (the paper's f; F = max_t f, Fig. 5);
- the random walk with memory, eq. (36)-(38): a kick of random direction and magnitude uniform in
  [0, F] per step dt gives rms displacement (F/M) sqrt(dt/3) T^(3/2) (37) and rms velocity
  (F/M) sqrt(dt/3) T^(1/2) (38) -- :func:`random_walk_prediction`, and the same process drawn
  numerically, :func:`synthetic_kicks`;
- power laws (F ~ N^sigma, eq. 48; d ~ T^a) fitted by least squares in log-log with the
  coefficient covariance (``numpy.polyfit(..., cov=True)``), :func:`fit_power_law`.
"""
from __future__ import annotations

import dataclasses
import datetime
import glob
import hashlib
import importlib.metadata
import json
import math
import numbers
import os
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import scenes as scene_lib
from ..integrator import (C_COUR, C_FORCE, DIAGNOSTIC_NAMES, ENERGY_EQUATIONS, VISCOSITIES,
                          learned_config, relax, run_config, simulate_batch)
from ..validation import check_options, check_step_factors, check_t_end, check_theta

__all__ = ["RunGroup", "run_group", "load", "load_runs", "read_group", "group_runs",
           "group_dataset", "write_group", "stale_reason", "versions", "StaleRunFile",
           "RunFileError", "RunFileWarning", "UNITS", "FILE_FORMAT", "displacement",
           "net_force", "run_summary", "growth_exponents", "drift_series", "SERIES_COLUMNS",
           "list_census", "fit_power_law", "random_walk_prediction", "synthetic_kicks",
           "SCENES"]

SCENES = {"neutron_star": scene_lib.neutron_star, "white_dwarf": scene_lib.white_dwarf,
          "rotating_star": scene_lib.rotating_star}

# the value of the ``fmmjax_run_file`` attribute of every group file; a change of the layout
# changes it, and read_group refuses files of another layout
FILE_FORMAT = "fmmjax.lab.drift run group, layout 3"

# units of the per-step diagnostics (fmmjax.integrator.DIAGNOSTIC_NAMES) in the star scenes'
# code units (G = 1, u_dist = 1 km, u_mass = 1 M_sun, u_time = 2.745e-6 s)
UNITS = {"t": "u_time", "dt": "u_time", "com": "km", "com_velocity": "km / u_time",
         "momentum": "M_sun km / u_time", "net_force": "M_sun km / u_time^2",
         "e_kin": "M_sun km^2 / u_time^2", "e_therm": "M_sun km^2 / u_time^2",
         "e_pot": "M_sun km^2 / u_time^2", "e_self": "M_sun km^2 / u_time^2",
         "angular_momentum": "M_sun km^2 / u_time",
         "net_force_gravity": "M_sun km / u_time^2", "rho_max": "M_sun / km^3",
         "rho_mean": "M_sun / km^3", "neighbour_searches": "1"}
LONG_NAMES = {"t": "time after the step (step 0: t = 0)",
              "dt": "the step that led to this row (step 0: the first step to take)",
              "com": "centre of mass X_com = sum m x / M",
              "com_velocity": "centre-of-mass velocity V_com = sum m v / M",
              "momentum": "total momentum P = sum m v",
              "net_force": "net force f = sum m a (the paper's f is its norm)",
              "e_kin": "kinetic energy 1/2 sum m v^2",
              "e_therm": "thermal energy: sum m K rho^(gamma-1) / (gamma-1) (barotropic) or "
                         "sum m u (adiabatic)",
              "e_pot": "potential energy 1/2 sum m Phi",
              "e_self": "softened self-energy 1/2 sum m^2 phi~(0) / h",
              "angular_momentum": "total angular momentum L = sum m x cross v about the origin",
              "net_force_gravity": "net gravitational force sum m a_grav (SPH forces cancel "
                                   "pairwise)",
              "rho_max": "largest SPH density (0 without hydro)",
              "rho_mean": "mean SPH density over the particles (0 without hydro)",
              "neighbour_searches": "SPH neighbour searches of the step (0: the lists kept "
                                    "from the previous step served)"}
if set(UNITS) != set(DIAGNOSTIC_NAMES):  # a new diagnostic needs its units here
    raise ImportError(f"fmmjax.lab.drift.UNITS {sorted(UNITS)} does not match "
                      f"fmmjax.integrator.DIAGNOSTIC_NAMES {sorted(DIAGNOSTIC_NAMES)}")
VECTORS = ("com", "com_velocity", "momentum", "angular_momentum", "net_force",
           "net_force_gravity")
UNIT_SYSTEM = ("G = 1; u_dist = 1 km, u_mass = 1 M_sun, u_time = sqrt(u_dist^3 / (G u_mass)) "
               f"= {scene_lib.U_TIME_S} s (Potashov 2024, eq. 1)")


class RunFileError(ValueError):
    """A file that is not a readable run-group file of this layout."""


class StaleRunFile(RuntimeError):
    """A group file exists but was written with another configuration, fmmjax version or float
    type than the group asked for: it is not reused."""


class RunFileWarning(UserWarning):
    """A note about the files of an output folder: a group recomputed over a stale file, a
    checkpoint or file that is not used, a file in the old NPZ format."""


def _note(text: str) -> None:
    warnings.warn(text, RunFileWarning, stacklevel=3)


def _int_tuple(values, name, low):
    """``values`` (an int or a sequence of ints, each >= low) as a tuple of ints; ValueError
    naming ``name`` otherwise."""
    given = values
    values = tuple(values) if isinstance(values, (tuple, list, np.ndarray)) else (values,)
    if not values:
        raise ValueError(f"{name} needs at least one value")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
            raise ValueError(f"{name} must be made of ints >= {low}, got {given!r}")
    return tuple(int(v) for v in values)


@dataclasses.dataclass(frozen=True)
class RunGroup:
    """One batch of runs, its whole configuration.

    n: particles; t_end: end time (u_time); walk "phantom" | "mutual"; kernel "stepwise" |
    "symmetric" (with ``order``; ignored by "stepwise"); thetas: opening angles in [0, 1]
    (0: direct summation); seeds: realisations (ints >= 0) -- the batch is thetas x seeds;
    scene: a key of :data:`SCENES`; leaf_size: particles per tree leaf; mac: PHANTOM's opening
    criterion, "source" (theta r > s_b, eq. 4) or "pair" (theta r > s_a + s_b; phantom walk
    only); c_cour, c_force: the step factors of the Courant condition (39) and the force
    criterion; t_relax (u_time): 0, or the length of a damped relaxation
    (:func:`fmmjax.integrator.relax`) of each realisation before the run; lattice: "random"
    (the scene's seeded points) or "closepacked" (PHANTOM's setup,
    :func:`fmmjax.scenes.polytrope`: about n particles, the fewest not below n that the
    lattice gives -- the files record the real count; one realisation); energy: "barotropic"
    (P = K rho^gamma) or "adiabatic" (PHANTOM's energy equation, u from the entropy K at the
    first density); viscosity: "constant" (alpha_av) or "switch" (PHANTOM's Cullen & Dehnen
    alpha per particle); softening_grad_h: gravity's grad-h term of adaptive softening
    (PHANTOM's gradsoft); split: the gravity tree, "median" (balanced) or "com" (PHANTOM's
    centre-of-mass split) -- :func:`fmmjax.integrator.simulate`. Every field is checked here
    (ValueError), before any work."""

    n: int
    t_end: float
    walk: str = "phantom"
    kernel: str = "stepwise"
    order: int = 3
    thetas: tuple = (0.5,)
    seeds: tuple = (0,)
    scene: str = "neutron_star"
    leaf_size: int = 10
    mac: str = "source"
    c_cour: float = C_COUR
    c_force: float = C_FORCE
    t_relax: float = 0.0
    lattice: str = "random"
    energy: str = "barotropic"
    viscosity: str = "constant"
    softening_grad_h: bool = False
    split: str = "median"

    def __post_init__(self):
        _int_tuple(self.n, "n", 2)
        if self.scene not in SCENES:
            raise ValueError(f"scene must be one of {sorted(SCENES)}, got {self.scene!r}")
        if self.lattice not in scene_lib.LATTICES:
            raise ValueError(f"lattice must be one of {scene_lib.LATTICES}, got "
                             f"{self.lattice!r}")
        if self.energy not in ENERGY_EQUATIONS:
            raise ValueError(f"energy must be one of {ENERGY_EQUATIONS}, got {self.energy!r}")
        if not isinstance(self.softening_grad_h, bool):
            raise ValueError(f"softening_grad_h must be True or False, got "
                             f"{self.softening_grad_h!r}")
        if self.viscosity not in VISCOSITIES:
            raise ValueError(f"viscosity must be one of {VISCOSITIES}, got "
                             f"{self.viscosity!r}")
        check_t_end(self.t_end)
        check_options(leaf_size=self.leaf_size, walk=self.walk, mac=self.mac,
                      kernel=self.kernel, order=self.order, split=self.split)
        thetas = (tuple(self.thetas) if isinstance(self.thetas, (tuple, list, np.ndarray))
                  else (self.thetas,))
        if not thetas:
            raise ValueError("thetas needs at least one value")
        for th in thetas:
            if isinstance(th, bool) or not isinstance(th, numbers.Real):
                raise ValueError(f"thetas must be numbers in [0, 1], got {thetas!r}")
        check_theta(np.asarray(thetas, float))
        check_step_factors(self.c_cour, self.c_force)
        if not (isinstance(self.t_relax, numbers.Real) and math.isfinite(self.t_relax)
                and self.t_relax >= 0):
            raise ValueError(f"t_relax must be finite and >= 0, got {self.t_relax!r}")
        object.__setattr__(self, "n", int(self.n))
        object.__setattr__(self, "order", int(self.order))
        object.__setattr__(self, "thetas", tuple(float(t) for t in thetas))
        object.__setattr__(self, "seeds", _int_tuple(self.seeds, "seeds", 0))
        if self.lattice == "closepacked" and self.seeds != (0,):
            raise ValueError("the close-packed lattice has one realisation: seeds must be (0,)")
        for name in ("t_end", "c_cour", "c_force", "t_relax"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def members(self) -> list[tuple[float, int]]:
        """(theta, seed) of each run, in the batch's order."""
        return [(th, s) for th in self.thetas for s in self.seeds]

    @property
    def kernel_label(self) -> str:
        return "stepwise" if self.kernel == "stepwise" else f"p{self.order}"

    @property
    def options(self) -> dict:
        """The fields that differ from their defaults among leaf_size, mac, c_cour, c_force,
        t_relax, lattice, energy, viscosity, softening_grad_h and split."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name in ("leaf_size", "mac", "c_cour", "c_force", "t_relax", "lattice",
                              "energy", "viscosity", "softening_grad_h", "split")
                and getattr(self, f.name) != f.default}

    @property
    def options_label(self) -> str:
        """The non-default options as text ("-" if none), e.g. "leaf_size=16 mac=pair"."""
        return " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                        for k, v in self.options.items()) or "-"

    @property
    def tag(self) -> str:
        """The file name stem: ``<scene>_N<n>_<walk>_<kernel>_th<thetas>_s<seeds>_T<t_end>``,
        then one suffix per non-default option (``_L<leaf_size>``, ``_macpair``,
        ``_cc<c_cour>``, ``_cf<c_force>``, ``_relax<t_relax>``, ``_closepacked``,
        ``_adiabatic``, ``_switch``, ``_gradh``, ``_com``). Numbers are written with 6
        significant digits: two configurations can share a tag, which is why the file
        stores, and :func:`run_group` compares, the whole configuration."""
        th = "-".join(f"{t:g}" for t in self.thetas)
        sd = "-".join(str(s) for s in self.seeds)
        tag = (f"{self.scene}_N{self.n}_{self.walk}_{self.kernel_label}_th{th}_s{sd}"
               f"_T{self.t_end:g}")
        short = dict(leaf_size="L", mac="mac", c_cour="cc", c_force="cf", t_relax="relax",
                     lattice="", energy="", viscosity="", split="")
        for k, v in self.options.items():
            if k == "softening_grad_h":
                tag += "_gradh"
            else:
                tag += f"_{short[k]}{v:g}" if isinstance(v, float) else f"_{short[k]}{v}"
        return tag

    def config(self) -> dict:
        """Every field, JSON-ready (tuples as lists): what the group file stores and
        :func:`run_group` compares."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_config(cls, config) -> "RunGroup":
        """The group of a stored configuration (a dict or its JSON text); unknown fields are
        an error (a file of a newer layout)."""
        cfg = json.loads(config) if isinstance(config, str) else dict(config)
        known = {f.name for f in dataclasses.fields(cls)}
        if set(cfg) - known:
            raise ValueError(f"unknown RunGroup fields {sorted(set(cfg) - known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})


def versions() -> dict:
    """The versions a group file records: fmmjax (``fmmjax.__version__``, else the installed
    distribution's), the SHA-256 of fmmjax's source (``fmmjax_source``: a development
    checkout's code changes without its version), jax, jaxlib."""
    import fmmjax
    from .._provenance import source_sha256

    version = getattr(fmmjax, "__version__", None)
    if version is None:
        version = importlib.metadata.version("fmmjax")
    try:
        import jaxlib

        jaxlib_version = getattr(jaxlib, "__version__", None) or importlib.metadata.version(
            "jaxlib")
    except ImportError:  # jax without a separate jaxlib
        jaxlib_version = "-"
    return dict(fmmjax=str(version), fmmjax_source=source_sha256(), jax=jax.__version__,
                jaxlib=str(jaxlib_version))


def _run_dtype() -> str:
    """The float type a run made now has: float64 where JAX's x64 mode is on, else float32
    (simulate_batch asks for float64, which JAX then truncates)."""
    return str(np.dtype(jax.dtypes.canonicalize_dtype(jnp.float64)))


def group_dataset(group: RunGroup, diags, scenes, wall_s: float, *, dtype: str | None = None,
                  steps_per_chunk: int | None = None, devices: int = 1, final_config=None,
                  redos=()):
    """The group as an :class:`xarray.Dataset` (what :func:`write_group` writes).

    Dimensions ``run`` (B members, in :attr:`RunGroup.members` order), ``step`` (the longest
    run's steps + 1; row 0 is t = 0) and ``xyz`` (3). Variables: every per-step diagnostic of
    :data:`fmmjax.integrator.DIAGNOSTIC_NAMES`, (run, step) or (run, step, xyz) for the
    vectors, with ``units`` (:data:`UNITS`) and ``long_name`` attributes; a run with fewer steps
    is padded with NaN (integer diagnostics, the search counts, are stored as float64 so that
    their padding is NaN too); ``steps`` (run,): the leapfrog steps of each run (rows 0..steps are
    real); ``wall_s`` (run,): the group's wall time in seconds, compilation included.
    Per-run coordinates: theta, seed, n, walk, kernel (label: "stepwise" or "p<order>"),
    order, scene, mass (M_sun), radius (km), t_end and t_relax (u_time), leaf_size, mac,
    c_cour, c_force and group (the tag). Global attributes: ``config`` (the group's JSON,
    :meth:`RunGroup.config`), ``tag``, ``fmmjax_version``, ``jax_version``,
    ``jaxlib_version``, ``created`` (UTC, ISO 8601), ``dtype``, ``platform``, ``devices``,
    ``steps_per_chunk``, ``units`` and ``fmmjax_run_file`` (:data:`FILE_FORMAT`); with
    ``final_config`` (the :class:`fmmjax.integrator.RunConfig` the run ended with: capacities,
    searches, tree depth it grew to) ``run_config`` as JSON, and ``redos``: JSON list of what
    each redone chunk reported (:meth:`fmmjax.capacity.Problems.describe`; [] for none; a resumed
    run: those of the process that finished it).

    ``diags``: one dict per member of per-step numpy arrays (as from simulate_batch);
    ``scenes``: the member scenes (their ``meta`` gives mass and radius)."""
    import xarray as xr

    b = len(group.members)
    if len(diags) != b or len(scenes) != b:
        raise ValueError(f"group_dataset: {b} members, got {len(diags)} diagnostics and "
                         f"{len(scenes)} scenes")
    rows = [len(d["t"]) for d in diags]
    width = max(rows)
    data = {}
    for name in DIAGNOSTIC_NAMES:
        arrays = [np.asarray(d[name]) for d in diags]
        vector = name in VECTORS
        shape = (width, 3) if vector else (width,)
        for a, r in zip(arrays, rows):
            if a.shape != (r,) + shape[1:]:
                raise ValueError(f"group_dataset: diagnostic {name!r} has shape {a.shape}, "
                                 f"expected {(r,) + shape[1:]}")
        dt = np.result_type(*arrays)
        if not np.issubdtype(dt, np.floating):  # counts (searches): exact in float64, and
            dt = np.float64                      # the padding stays NaN, not a cast of NaN
        padded = np.full((b,) + shape, np.nan, dt)
        for i, (a, r) in enumerate(zip(arrays, rows)):
            padded[i, :r] = a
        data[name] = (("run", "step", "xyz") if vector else ("run", "step"), padded,
                      dict(units=UNITS[name], long_name=LONG_NAMES[name]))
    data["steps"] = ("run", np.asarray(rows, np.int64) - 1,
                     dict(units="1", long_name="leapfrog steps of the run: entries step = "
                          "0..steps are real, later ones NaN padding"))
    data["wall_s"] = ("run", np.full(b, float(wall_s)),
                      dict(units="s", long_name="wall time of the whole group (one batch), "
                           "compilation included"))
    per_run = dict(
        theta=(np.asarray([th for th, _ in group.members], float), "1", "opening angle"),
        seed=(np.asarray([s for _, s in group.members], np.int64), "1",
              "realisation of the scene"),
        n=(np.asarray([len(sc.masses) for sc in scenes], np.int64), "1", "particles"),
        walk=(np.asarray([group.walk] * b), None, "tree walk"),
        kernel=(np.asarray([group.kernel_label] * b), None, "far-field kernel"),
        order=(np.full(b, group.order, np.int64), "1", "order of the symmetric kernel"),
        scene=(np.asarray([group.scene] * b), None, "scene"),
        mass=(np.asarray([float(sc.meta.get("mass", np.sum(sc.masses))) for sc in scenes]),
              "M_sun", "total mass"),
        radius=(np.asarray([float(sc.meta.get("radius", 0.0)) for sc in scenes]), "km",
                "radius of the star (0: none given)"),
        t_end=(np.full(b, group.t_end), "u_time", "end time"),
        leaf_size=(np.full(b, group.leaf_size, np.int64), "1", "particles per tree leaf"),
        mac=(np.asarray([group.mac] * b), None, "opening criterion of the phantom walk"),
        c_cour=(np.full(b, group.c_cour), "1", "Courant factor of eq. (39)"),
        c_force=(np.full(b, group.c_force), "1", "factor of the force step criterion"),
        t_relax=(np.full(b, group.t_relax), "u_time",
                 "damped relaxation before the run (0: none)"),
        group=(np.asarray([group.tag] * b), None, "run group (file stem)"))
    coords = {"run": np.arange(b), "step": np.arange(width), "xyz": np.asarray(["x", "y", "z"])}
    for name, (values, units, long_name) in per_run.items():
        attrs = dict(long_name=long_name) if units is None else dict(units=units,
                                                                      long_name=long_name)
        coords[name] = ("run", values, attrs)
    v = versions()
    attrs = dict(title=f"fmmjax drift run group {group.tag}", fmmjax_run_file=FILE_FORMAT,
                 tag=group.tag, config=json.dumps(group.config()), fmmjax_version=v["fmmjax"],
                 fmmjax_source_sha256=v["fmmjax_source"], jax_version=v["jax"],
                 jaxlib_version=v["jaxlib"],
                 created=datetime.datetime.now(datetime.timezone.utc).isoformat(
                     timespec="seconds"),
                 dtype=dtype or str(np.asarray(diags[0]["t"]).dtype),
                 platform=jax.devices()[0].platform, devices=int(devices),
                 steps_per_chunk=-1 if steps_per_chunk is None else int(steps_per_chunk),
                 units=UNIT_SYSTEM,
                 source="Potashov (2024), Keldysh Institute Preprint 43, sections 5-6",
                 redos=json.dumps(list(redos)))
    if final_config is not None:
        attrs["run_config"] = json.dumps(dataclasses.asdict(final_config), default=str)
    return xr.Dataset(data, coords=coords, attrs=attrs)


def write_group(ds, path) -> Path:
    """Write a group Dataset to ``path`` as netCDF-4 (engine h5netcdf), atomically: a
    temporary file beside it, then a rename, so an interrupted write never leaves a file that
    looks finished. Returns the path."""
    path = Path(path)
    tmp = path.with_name(path.name + ".writing")
    try:
        ds.to_netcdf(tmp, engine="h5netcdf")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


REQUIRED_ATTRS = ("fmmjax_run_file", "tag", "config", "fmmjax_version", "dtype")


def read_group(path):
    """One group file as an :class:`xarray.Dataset`, read into memory (the file is closed).
    Raises :class:`RunFileError` if it cannot be read or is not a group file of this layout."""
    import xarray as xr

    path = Path(path)
    try:
        ds = xr.load_dataset(path, engine="h5netcdf")
    except Exception as exc:  # noqa: BLE001 -- any reader failure is an unreadable file
        raise RunFileError(f"{path}: cannot be read as netCDF ({type(exc).__name__}: "
                           f"{exc})") from exc
    if ds.attrs.get("fmmjax_run_file") != FILE_FORMAT:
        raise RunFileError(f"{path}: not a run-group file of layout {FILE_FORMAT!r} (its "
                           f"fmmjax_run_file attribute: {ds.attrs.get('fmmjax_run_file')!r})")
    missing = [a for a in REQUIRED_ATTRS if a not in ds.attrs]
    missing += [v for v in DIAGNOSTIC_NAMES + ("steps", "wall_s") if v not in ds]
    if missing:
        raise RunFileError(f"{path}: lacks {missing}")
    if np.any(np.asarray(ds["steps"]) > ds.sizes["step"] - 1):
        raise RunFileError(f"{path}: steps exceed the step dimension")
    return ds


def group_runs(ds) -> list[dict]:
    """One dict per run of a group Dataset: each diagnostic trimmed to its real rows (steps +
    1, row 0 is t = 0; numpy arrays), and the run's theta, seed, n, walk, kernel, order,
    scene, mass, radius, t_end, leaf_size, mac, c_cour, c_force, t_relax, wall_s, plus
    ``group`` (tag), ``options`` (:attr:`RunGroup.options_label`), ``fmmjax_version`` and
    ``file`` (the file's name, None for a Dataset not read from a file)."""
    group = RunGroup.from_config(ds.attrs["config"])
    source = ds.encoding.get("source")
    runs = []
    for i in range(ds.sizes["run"]):
        k = int(ds["steps"].values[i]) + 1
        run = {name: ds[name].values[i, :k] for name in DIAGNOSTIC_NAMES}
        for name in ("theta", "mass", "radius", "t_end", "c_cour", "c_force", "t_relax",
                     "wall_s"):
            run[name] = float(ds[name].values[i])
        for name in ("seed", "n", "order", "leaf_size"):
            run[name] = int(ds[name].values[i])
        for name in ("walk", "kernel", "scene", "mac", "group"):
            run[name] = str(ds[name].values[i])
        run.update(options=group.options_label, fmmjax_version=ds.attrs["fmmjax_version"],
                   file=None if source is None else os.path.basename(source))
        runs.append(run)
    return runs


def stale_reason(ds, group: RunGroup, dtype: str | None = None) -> str | None:
    """Why a group file may not stand for ``group`` now: None if its configuration, fmmjax
    version and float type (``dtype``, default: what a run would have now) are this group's
    and this installation's, else the differences as text."""
    dtype = _run_dtype() if dtype is None else dtype
    reasons = []
    try:
        stored = json.loads(ds.attrs["config"])
    except (KeyError, json.JSONDecodeError):
        stored = None
    want = group.config()
    if stored != want:
        if isinstance(stored, dict):
            diff = {k: (stored.get(k), want.get(k)) for k in sorted(set(stored) | set(want))
                    if stored.get(k) != want.get(k)}
            reasons.append("configuration differs (field: (file, asked)) "
                           + ", ".join(f"{k}: {a!r} != {b!r}" for k, (a, b) in diff.items()))
        else:
            reasons.append("no readable configuration")
    mine = versions()
    if ds.attrs.get("fmmjax_version") != mine["fmmjax"]:
        reasons.append(f"written by fmmjax {ds.attrs.get('fmmjax_version')}, this is "
                       f"{mine['fmmjax']}")
    elif ds.attrs.get("fmmjax_source_sha256") != mine["fmmjax_source"]:
        reasons.append(f"written by other fmmjax source code (SHA-256 "
                       f"{str(ds.attrs.get('fmmjax_source_sha256'))[:12]}, this is "
                       f"{mine['fmmjax_source'][:12]})")
    if ds.attrs.get("dtype") != dtype:
        reasons.append(f"float type {ds.attrs.get('dtype')}, a run now would be {dtype}")
    return "; ".join(reasons) or None


def _checkpoint(group: RunGroup, out: Path, dtype: str) -> Path:
    """The checkpoint of an unfinished group, keyed by its configuration, fmmjax version and
    source digest and float type (a checkpoint of another is never resumed)."""
    v = versions()
    key = json.dumps([group.config(), v["fmmjax"], v["fmmjax_source"], dtype], sort_keys=True)
    return out / f"{group.tag}.partial-{hashlib.sha1(key.encode()).hexdigest()[:10]}.npz"


def _group_scenes(group: RunGroup, *, steps_per_chunk: int, progress: bool) -> list:
    """The member scenes: one per seed (relaxed for t_relax first, if > 0), in member order."""
    make = SCENES[group.scene]
    by_seed = {}
    for s in group.seeds:
        scene = make(group.n, seed=s, lattice=group.lattice)
        if group.t_relax > 0:
            scene, _ = relax(scene, group.t_relax, kernel=group.kernel, order=group.order,
                             leaf_size=group.leaf_size, c_cour=group.c_cour,
                             c_force=group.c_force, steps_per_chunk=steps_per_chunk,
                             progress=progress)
        by_seed[s] = scene
    return [by_seed[s] for _, s in group.members]


ON_MISMATCH = ("error", "recompute")


def run_group(group: RunGroup, out_dir, *, steps_per_chunk: int = 64, progress: bool = True,
              mesh=None, on_mismatch: str = "error") -> list[dict]:
    """Run (or load, or resume) a group; returns one dict per member (:func:`group_runs`).

    The group's file is ``<out_dir>/<tag>.nc`` (:func:`group_dataset`). If it exists and
    :func:`stale_reason` finds nothing, it is loaded, not rerun. If it was written with another
    configuration, fmmjax version or float type: ``on_mismatch="error"`` raises
    :class:`StaleRunFile` (nothing is run or overwritten), ``"recompute"`` warns
    (:class:`RunFileWarning`) and overwrites it with a new run. An interrupted group resumes
    from its checkpoint ``<tag>.partial-<key>.npz`` (``key``: a hash of configuration,
    version and float type). ``steps_per_chunk`` (steps per compiled scan) and ``mesh``
    (:func:`fmmjax.integrator.batch_mesh`) change speed, not results. Float type: float64
    where the caller enabled JAX's x64 mode, else float32 (this function never changes
    JAX's configuration)."""
    if not isinstance(group, RunGroup):
        raise TypeError(f"run_group needs a RunGroup, got {type(group).__name__}")
    _int_tuple(steps_per_chunk, "steps_per_chunk", 1)
    if on_mismatch not in ON_MISMATCH:
        raise ValueError(f"on_mismatch must be one of {ON_MISMATCH}, got {on_mismatch!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{group.tag}.nc"
    dtype = _run_dtype()
    if path.exists():
        try:
            reason = stale_reason(read_group(path), group, dtype)
        except RunFileError as exc:
            reason = str(exc)
        if reason is None:
            return group_runs(read_group(path))
        if on_mismatch == "error":
            raise StaleRunFile(f"{path} does not match this group ({reason}): not reused. "
                               "Move or delete it, choose another output folder, or pass "
                               "on_mismatch='recompute' (--on-mismatch recompute) to overwrite "
                               "it with a new run.")
        _note(f"{path}: {reason}; recomputing the group and overwriting the file")
    old = out / f"{group.tag}.npz"
    if old.exists():
        _note(f"{old}: a group in the old NPZ format (no configuration or version recorded) "
              "is not reused; computing the group")
    checkpoint = _checkpoint(group, out, dtype)
    for other in sorted(out.glob(f"{glob.escape(group.tag)}.partial*.npz")):
        if other != checkpoint:
            _note(f"{other}: a checkpoint of another configuration, fmmjax version or float "
                  "type (or of the old layout) is not resumed")
    scenes = _group_scenes(group, steps_per_chunk=steps_per_chunk, progress=progress)
    thetas = [th for th, _ in group.members]
    options = dict(walk=group.walk, kernel=group.kernel, order=group.order,
                   leaf_size=group.leaf_size, mac=group.mac, c_cour=group.c_cour,
                   c_force=group.c_force, energy=group.energy, viscosity=group.viscosity,
                   softening_grad_h=group.softening_grad_h, split=group.split)
    redos = []
    t0 = time.perf_counter()
    _, diags = simulate_batch(scenes, group.t_end, theta=thetas,
                              steps_per_chunk=steps_per_chunk, mesh=mesh, progress=progress,
                              checkpoint=checkpoint,
                              on_problem=lambda problems, _: redos.append(problems.describe()),
                              **options)
    wall = time.perf_counter() - t0
    scene = scenes[0]
    config_options = {k: v for k, v in options.items() if k not in ("c_cour", "c_force")}
    final = learned_config(run_config(hydro=scene.hydro, gravity=scene.gravity, n=scene.n,
                                      **config_options), scene.n)
    ds = group_dataset(group, diags, scenes, wall, dtype=dtype, steps_per_chunk=steps_per_chunk,
                       devices=1 if mesh is None else mesh.size, final_config=final,
                       redos=redos)
    write_group(ds, path)
    if checkpoint.exists():
        checkpoint.unlink()
    return group_runs(read_group(path))


def load(out_dir) -> list:
    """Every run group in the folder ``out_dir``: a list of :class:`xarray.Dataset`, one per
    ``*.nc`` group file, sorted by file name (layout: :func:`group_dataset`; attributes
    ``config``, ``fmmjax_version``, ``created``, ...). Select runs with the per-run
    coordinates, e.g. ``ds.com.where(ds.theta == 0.5, drop=True)``; join the groups with
    ``xarray.concat(load(out_dir), dim="run", join="outer")`` (shorter runs padded with NaN;
    the attributes are the first file's, the per-run coordinate ``group`` tells the runs
    apart); trim to dicts with :func:`group_runs` or :func:`load_runs`. Padded rows are NaN:
    reduce over ``step`` with numpy (NaN stays NaN), not xarray's skipna sums. Files that are
    not group files of this layout, old-format NPZ groups and checkpoints of unfinished groups
    are skipped with a :class:`RunFileWarning` each. Raises FileNotFoundError if the folder
    does not exist."""
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"no folder {out}")
    groups = []
    for path in sorted(out.glob("*.nc")):
        try:
            groups.append(read_group(path))
        except RunFileError as exc:
            _note(f"skipped: {exc}")
    for path in sorted(out.glob("*.npz")):
        if ".partial" in path.name:
            _note(f"{path}: the checkpoint of an unfinished group, not loaded (rerun the same "
                  "command to finish it)")
            continue
        try:
            with np.load(path, allow_pickle=False) as z:
                is_group = "meta" in z.files
        except Exception:  # noqa: BLE001 -- not an NPZ of ours either way
            is_group = False
        if is_group:
            _note(f"{path}: a group in the old NPZ format (no configuration or version "
                  "recorded): ignored; rerun it to get its .nc file")
    return groups


def load_runs(out_dir) -> list[dict]:
    """Every run of every group file in ``out_dir`` (:func:`load`), one dict per run
    (:func:`group_runs`), groups in file-name order, members in batch order."""
    return [run for ds in load(out_dir) for run in group_runs(ds)]


def displacement(diag) -> np.ndarray:
    """|X_com(t) - X_com(0)| per row of a run's diagnostics (steps + 1,), km."""
    return np.linalg.norm(diag["com"] - diag["com"][0], axis=1)


def net_force(diag) -> np.ndarray:
    """The paper's f = |sum_i m_i a_i| per row (steps + 1,), M_sun km / u_time^2."""
    return np.linalg.norm(diag["net_force"], axis=1)


def run_summary(run: dict) -> dict:
    """One table row of a run (a dict of :func:`group_runs`): scene, N, walk, kernel, theta,
    seed, T (the last t, u_time), steps, mean dt (u_time), the final displacement (km) and its
    ratio to R, F = max f and the median f (M_sun km / u_time^2), the prediction of eq. (37)
    from this run's F, mean dt and T (km), the final |V_com| (km / u_time), the coherence
    |sum_n f_n dt_n| / sum_n |f_n| dt_n of the net-force vectors (1: every kick in one
    direction; about 1/sqrt(steps) for the independent random kicks of eq. 36), the group's
    wall time (s), then the configuration (t_end, leaf_size, mac, c_cour, c_force, t_relax,
    options: the non-default ones as text), the fmmjax version and the file it came from
    (None where the run dict lacks them)."""
    d = displacement(run)
    f = net_force(run)[1:]
    dt = run["dt"][1:]
    T = float(run["t"][-1])
    mass = run["mass"]
    row = dict(scene=run["scene"], n=int(run["n"]), walk=run["walk"], kernel=run["kernel"],
               theta=float(run["theta"]), seed=int(run["seed"]), T=T, steps=len(dt),
               mean_dt=float(dt.mean()), displacement=float(d[-1]),
               displacement_over_R=float(d[-1] / run["radius"]) if run["radius"] else np.nan,
               F_max=float(f.max()), f_median=float(np.median(f)),
               v_com=float(np.linalg.norm(run["com_velocity"][-1])),
               coherence=float(np.linalg.norm(run["net_force"][1:].T @ dt)
                               / max(float(net_force(run)[1:] @ dt), 1e-300)),
               eq37=float(random_walk_prediction(f.max(), mass, dt.mean(), T)[0]),
               wall_s=float(run["wall_s"]))
    for key in ("t_end", "leaf_size", "mac", "c_cour", "c_force", "t_relax", "options",
                "fmmjax_version", "file"):
        row[key] = run.get(key)
    return row


def _growth_series(run: dict):
    """(t, dict of d, P, dE per row): the displacement |X_com(t) - X_com(0)| (km), |P(t)|
    (M_sun km / u_time) and |E(t) - E(0)| / |E(0)| with E = e_kin + e_therm + e_pot + e_self
    (0 in files without it), what :func:`growth_exponents` fits and :func:`drift_series`
    thins."""
    t = np.asarray(run["t"], float)
    e = (np.asarray(run["e_kin"]) + np.asarray(run["e_therm"]) + np.asarray(run["e_pot"])
         + np.asarray(run.get("e_self", 0.0)))
    return t, dict(d=displacement(run), P=np.linalg.norm(np.asarray(run["momentum"]), axis=1),
                   dE=np.abs(e - e[0]) / max(abs(float(e[0])), 1e-300))


def growth_exponents(run: dict, late_fraction: float = 0.1) -> dict:
    """How the drift grows over a run's late window t >= late_fraction T (T the last t): the
    power-law exponent a (y ~ t^a, least squares in log-log, :func:`fit_power_law`, with its
    standard error) of the displacement d(t) = |X_com(t) - X_com(0)| (km), the momentum |P(t)|
    (M_sun km / u_time) and the energy error |E(t) - E(0)| / |E(0)|, E = e_kin + e_therm +
    e_pot + e_self (0 in files without it). Keys: t_from, then d, d_err, P, P_err, dE, dE_err (NaN where fewer than three rows
    of the window are > 0), and the values at T: d_T, P_T, dE_T. A ballistic drift has a = 1
    for d, a random walk of independent kicks 3/2 (eq. 37) and 1/2 for P (eq. 38); round-off
    is a random walk of its own."""
    t, series = _growth_series(run)
    t_from = late_fraction * float(t[-1])
    window = t >= t_from
    out = dict(t_from=t_from)
    for name, y in series.items():
        keep = window & (y > 0) & (t > 0)
        a, err = (fit_power_law(t[keep], y[keep])[:2] if np.count_nonzero(keep) >= 3
                  else (float("nan"), float("nan")))
        out.update({name: a, f"{name}_err": err, f"{name}_T": float(y[-1])})
    return out


SERIES_COLUMNS = ("n", "walk", "kernel", "theta", "seed", "t", "d", "P", "dE")


def drift_series(run: dict, points: int = 200) -> list[dict]:
    """A run's growth curves thinned to at most ``points`` rows, for plots of long runs
    without their files: the rows of the diagnostics nearest to ``points`` times spaced
    evenly in log t over (0, T] (the last row always; repeats dropped), each a dict of
    :data:`SERIES_COLUMNS` -- N, walk, kernel, theta, seed, t (u_time), the displacement d (km),
    |P| (M_sun km / u_time) and |E - E(0)| / |E(0)|, as in :func:`growth_exponents`. Written by
    ``python -m fmmjax drift`` as ``series.csv`` beside ``runs.csv``."""
    if points < 2:
        raise ValueError(f"points must be >= 2, got {points}")
    t, series = _growth_series(run)
    if len(t) < 2 or t[-1] <= 0:
        rows = np.arange(len(t))
    else:
        positive = np.flatnonzero(t > 0)
        targets = np.geomspace(t[positive[0]], t[-1], points)
        rows = np.unique(np.concatenate([
            positive[np.clip(np.searchsorted(t[positive], targets), 0, len(positive) - 1)],
            [len(t) - 1]]))
    head = dict(n=int(run["n"]), walk=run["walk"], kernel=run["kernel"],
                theta=float(run["theta"]), seed=int(run["seed"]))
    return [dict(head, t=float(t[i]), **{k: float(y[i]) for k, y in series.items()})
            for i in rows]


def list_census(scene, thetas, *, walk: str = "phantom", leaf_size: int = 10):
    """How the walk splits the initial scene's interactions: for each theta, (far pairs, near
    leaf pairs, all leaf pairs) of ``walk`` on the scene's tree with its h (criteria (4) and
    (5)). With the phantom walk a far pair is (leaf, node) and near pairs are (leaf, leaf); with
    the mutual walk (:func:`fmmjax.walks.dual_walk`) both are pairs of nodes of any level."""
    from .. import solver
    from ..tree import tree_layout
    from ..walks import WalkCapacity

    x = jnp.asarray(scene.positions)
    m = jnp.asarray(scene.masses, x.dtype)
    h = jnp.asarray(scene.h, x.dtype)
    n_leaves = 1 << tree_layout(scene.n, leaf_size).depth
    # room for everything (the mutual walk's pairs may also join nodes below the leaves)
    room = n_leaves if walk == "phantom" else 4 * n_leaves
    capacity = WalkCapacity(room, room, 2 * room)

    @jax.jit
    def counts(x, m, h, theta):  # one compiled walk for every theta (theta is traced)
        tree, layout = solver.walk_tree(x, m, h, walk=walk, kernel=None, leaf_size=leaf_size)
        lists = solver.interaction_lists(tree, layout, theta, walk, capacity,
                                         leaf_size=leaf_size)
        if walk == "mutual":  # cell-cell and cell-body far pairs; node, node-body, wide near
            return (jnp.sum(lists.far_valid) + jnp.sum(lists.far_body_valid),
                    jnp.sum(lists.near_valid) + jnp.sum(lists.near_body_valid)
                    + jnp.sum(lists.near_wide_valid), lists.overflow)
        return (jnp.sum(lists.far_valid), jnp.sum(lists.near_valid),
                lists.overflow)

    rows = []
    for th in thetas:
        far, near, overflow = counts(x, m, h, jnp.asarray(th, x.dtype))
        if bool(overflow):  # cannot happen with room for every pair; never count a cut list
            raise RuntimeError("list_census: interaction lists overflowed")
        rows.append((float(th), int(far), int(near), n_leaves * n_leaves))
    return rows


def fit_power_law(x, y):
    """Least-squares fit of log y = a log x + b. Returns (a, sigma_a, exp(b)); sigma_a from the
    coefficient covariance scaled by the residuals (needs at least 3 points; NaN with 2)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    if lx.size >= 4:
        coef, cov = np.polyfit(lx, ly, 1, cov=True)
        err = float(np.sqrt(cov[0, 0]))
    else:
        coef = np.polyfit(lx, ly, 1)
        if lx.size == 3:
            resid = ly - np.polyval(coef, lx)
            s2 = float(resid @ resid) / (lx.size - 2)
            err = float(np.sqrt(s2 / np.sum((lx - lx.mean()) ** 2)))
        else:
            err = float("nan")
    return float(coef[0]), err, float(np.exp(coef[1]))


def random_walk_prediction(F, M, dt, T):
    """rms centre-of-mass displacement and velocity after time T of kicks of random direction,
    magnitude uniform in [0, F], one per step dt, on a mass M.

    Returns (r_eq37, v_eq38, r_integrated): the paper's (37) r = (F/M) sqrt(dt/3) T^(3/2), its
    (38) v = (F/M) sqrt(dt/3) T^(1/2), and the displacement that integrating that velocity gives,
    <r^2> = D int_0^T int_0^T min(t, t') dt dt' = D T^3 / 3 with D = <v^2>/T = F^2 dt / (3 M^2),
    i.e. r = (F/M) sqrt(dt/9) T^(3/2): (37) is sqrt(3) larger (it takes <r^2> = <v^2> T^2)."""
    amp = F / M * np.sqrt(dt / 3.0)
    T = np.asarray(T, float)
    return amp * T**1.5, amp * T**0.5, amp / np.sqrt(3.0) * T**1.5


def synthetic_kicks(key, F, M, dt, steps: int, realisations: int = 2000):
    """Draw the process of eq. (36): each step dt a force of uniform random direction and
    magnitude uniform in [0, F] acts on the mass M (kick-drift). Returns (t (steps,),
    rms displacement (steps,), rms velocity (steps,)) over the realisations."""

    def one(k):
        def step(carry, kk):
            x, v = carry
            k1, k2 = jax.random.split(kk)
            d = jax.random.normal(k1, (3,))
            f = F * jax.random.uniform(k2) * d / jnp.linalg.norm(d)
            v = v + f / M * dt
            x = x + v * dt
            return (x, v), (x, v)

        zero = jnp.zeros(3)
        _, (xs, vs) = jax.lax.scan(step, (zero, zero), jax.random.split(k, steps))
        return xs, vs

    xs, vs = jax.jit(jax.vmap(one))(jax.random.split(key, realisations))
    r = np.sqrt(np.mean(np.sum(np.asarray(xs) ** 2, -1), 0))
    v = np.sqrt(np.mean(np.sum(np.asarray(vs) ** 2, -1), 0))
    return dt * np.arange(1, steps + 1), r, v
