"""The drift experiments' run files (fmmjax.lab.drift, python -m fmmjax drift): one netCDF file
per run group that describes itself (dimensions, units, configuration, versions), loads back,
is reused only for the same configuration, fmmjax version and float type; the command gathers
every group file of its folder; its options reach the runs; ``bench NAME --help`` shows the
benchmark's own options.

One small group is integrated once (module fixture: N = 200, 2 steps, phantom walk, a batch of
2); every later run in this file (the command's two calls, the recompute) has the same shape
and configuration, so they reuse its compiled program."""
import datetime
import json
import shutil
import types
import warnings

import jax
import jaxlib
import numpy as np
import pytest
import xarray as xr

import fmmjax
from fmmjax import __main__ as cli
from fmmjax.integrator import DIAGNOSTIC_NAMES
from fmmjax.lab import drift, drift_report

N = 200
STEPS = 4  # steps per compiled chunk, shared by every run here (one program)
T_END = 2.0  # 2 steps at N = 200
GROUP = drift.RunGroup(n=N, t_end=T_END, thetas=(0.0, 0.5))
EXPECTED_UNITS = {"t": "u_time", "dt": "u_time", "com": "km", "com_velocity": "km / u_time",
                  "momentum": "M_sun km / u_time", "net_force": "M_sun km / u_time^2",
                  "e_kin": "M_sun km^2 / u_time^2", "e_therm": "M_sun km^2 / u_time^2",
                  "e_pot": "M_sun km^2 / u_time^2", "e_self": "M_sun km^2 / u_time^2",
                  "angular_momentum": "M_sun km^2 / u_time",
                  "net_force_gravity": "M_sun km / u_time^2", "rho_max": "M_sun / km^3",
                  "rho_mean": "M_sun / km^3", "neighbour_searches": "1"}
VECTORS = ("com", "com_velocity", "momentum", "angular_momentum", "net_force",
           "net_force_gravity")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    runs = drift.run_group(GROUP, out, steps_per_chunk=STEPS, progress=False)
    return out, runs


def _cli_args(out, *extra):
    return ["--walk", "phantom", "--n", str(N), "--t-end", str(T_END), "--theta", "0", "0.5",
            "--steps-per-chunk", str(STEPS), "--no-progress", "--out", str(out), *extra]


# --- the file ---------------------------------------------------------------------------------

def test_group_file_describes_itself(written):
    out, runs = written
    assert sorted(p.name for p in out.iterdir()) == [GROUP.tag + ".nc"]  # no checkpoint left
    with xr.open_dataset(out / f"{GROUP.tag}.nc", engine="h5netcdf") as ds:  # plain xarray
        ds = ds.load()
    steps = len(runs[0]["t"]) - 1
    assert steps >= 1 and dict(ds.sizes) == dict(run=2, step=steps + 1, xyz=3)
    for name in DIAGNOSTIC_NAMES:
        dims = ("run", "step", "xyz") if name in VECTORS else ("run", "step")
        assert ds[name].dims == dims, name
        assert ds[name].attrs["units"] == EXPECTED_UNITS[name], name
        assert ds[name].attrs["long_name"]
    np.testing.assert_array_equal(ds["steps"], [len(r["t"]) - 1 for r in runs])
    np.testing.assert_array_equal(ds["theta"], [0.0, 0.5])
    np.testing.assert_array_equal(ds["seed"], [0, 0])
    assert list(ds["walk"].values) == ["phantom"] * 2 and list(ds["kernel"].values) == [
        "stepwise"] * 2
    assert (ds["mass"].attrs["units"], ds["radius"].attrs["units"]) == ("M_sun", "km")
    np.testing.assert_array_equal(ds["radius"], [10.0, 10.0])
    assert list(ds["xyz"].values) == ["x", "y", "z"]
    # the whole configuration and the versions, as attributes
    assert json.loads(ds.attrs["config"]) == GROUP.config()
    assert drift.RunGroup.from_config(ds.attrs["config"]) == GROUP
    assert ds.attrs["fmmjax_version"] == fmmjax.__version__
    assert ds.attrs["jax_version"] == jax.__version__
    assert ds.attrs["jaxlib_version"] == jaxlib.__version__
    assert ds.attrs["dtype"] == "float64" and ds.attrs["steps_per_chunk"] == STEPS
    age = datetime.datetime.now(datetime.timezone.utc) - datetime.datetime.fromisoformat(
        ds.attrs["created"])
    assert datetime.timedelta(0) <= age < datetime.timedelta(hours=1)
    assert "2.745e-06 s" in ds.attrs["units"]
    # the configuration the run ended with (what a redo grew) and what each redo reported
    final = json.loads(ds.attrs["run_config"])
    assert final["walk"] == "phantom" and final["max_searches"] >= 6
    assert final["leaf_size"] == GROUP.leaf_size and "per_particle" in str(
        final["neighbour_capacity"])
    assert isinstance(json.loads(ds.attrs["redos"]), list)
    # the values are the run's, member by member; and the physics is in them: theta = 0
    # (direct sum) has a round-off net force, theta = 0.5 under the phantom walk does not
    for i, run in enumerate(runs):
        for name in DIAGNOSTIC_NAMES:
            np.testing.assert_array_equal(ds[name].values[i], run[name], err_msg=name)
    f = [drift.run_summary(r)["F_max"] for r in runs]
    assert f[0] < 1e-16 and f[1] > 1e6 * f[0]


def test_load_gives_every_group_and_its_runs(written):
    out, runs = written
    groups = fmmjax.drift.load(out)
    assert fmmjax.drift.load is drift.load
    assert len(groups) == 1 and groups[0].attrs["tag"] == GROUP.tag
    loaded = drift.load_runs(out)
    assert [(r["theta"], r["seed"], r["file"]) for r in loaded] == [
        (0.0, 0, GROUP.tag + ".nc"), (0.5, 0, GROUP.tag + ".nc")]
    for a, b in zip(loaded, runs):
        for name in DIAGNOSTIC_NAMES:
            np.testing.assert_array_equal(a[name], b[name])
    # reloaded through run_group, not rerun (the stored wall time comes back)
    again = drift.run_group(GROUP, out, steps_per_chunk=STEPS, progress=False)
    assert again[1]["wall_s"] == runs[1]["wall_s"]


def test_shorter_runs_are_padded_with_nan_and_trimmed_back(tmp_path):
    """Members of 2 and 4 steps in one file: NaN past each run's steps; group_runs returns the
    arrays as they were (synthetic diagnostics: no run needed)."""
    group = drift.RunGroup(n=N, t_end=T_END, thetas=(0.3, 0.7))
    rng = np.random.default_rng(0)
    diags = [{k: rng.normal(size=(rows, 3) if k in VECTORS else (rows,))
              for k in DIAGNOSTIC_NAMES} for rows in (3, 5)]
    for d in diags:  # as a run returns it: the search counts are int32
        d["neighbour_searches"] = rng.integers(0, 3, len(d["t"])).astype(np.int32)
    star = types.SimpleNamespace(meta=dict(mass=1.0, radius=10.0), masses=np.ones(N))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # NaN cast into an int array warned and left garbage
        dataset = drift.group_dataset(group, diags, [star, star], 1.5)
    path = drift.write_group(dataset, tmp_path / f"{group.tag}.nc")
    ds = drift.read_group(path)
    np.testing.assert_array_equal(ds["steps"], [2, 4])
    assert np.all(np.isnan(ds["com"].values[0, 3:])) and np.all(np.isnan(ds["t"].values[0, 3:]))
    assert np.all(np.isnan(ds["neighbour_searches"].values[0, 3:]))
    assert not np.any(np.isnan(ds["com"].values[1]))
    for run, d in zip(drift.group_runs(ds), diags):
        for k in DIAGNOSTIC_NAMES:
            np.testing.assert_array_equal(run[k], d[k])
    bad = [dict(diags[0], com=diags[0]["com"][:, :2]), diags[1]]
    with pytest.raises(ValueError, match="com"):
        drift.group_dataset(group, bad, [star, star], 1.5)


# --- caches to trust -----------------------------------------------------------------------------

def test_a_mismatching_configuration_is_not_reused(written, tmp_path):
    """order = 5 with the stepwise kernel has the same tag (the kernel ignores the order) but
    another configuration: an error by default, a recompute (with a warning) on request."""
    out, _ = written
    shutil.copy(out / f"{GROUP.tag}.nc", tmp_path)
    other = drift.RunGroup(n=N, t_end=T_END, thetas=(0.0, 0.5), order=5)
    assert other.tag == GROUP.tag and other.config() != GROUP.config()
    before = (tmp_path / f"{GROUP.tag}.nc").read_bytes()
    with pytest.raises(drift.StaleRunFile, match="order: 3 != 5"):
        drift.run_group(other, tmp_path, steps_per_chunk=STEPS, progress=False)
    assert (tmp_path / f"{GROUP.tag}.nc").read_bytes() == before  # nothing overwritten
    with pytest.warns(drift.RunFileWarning, match="recomputing"):
        runs = drift.run_group(other, tmp_path, steps_per_chunk=STEPS, progress=False,
                               on_mismatch="recompute")
    ds = drift.read_group(tmp_path / f"{GROUP.tag}.nc")
    assert json.loads(ds.attrs["config"])["order"] == 5 and len(runs) == 2
    assert drift.stale_reason(ds, other) is None and drift.stale_reason(ds, GROUP) is not None


def test_another_version_or_float_type_is_not_reused(written, tmp_path, monkeypatch):
    out, _ = written
    shutil.copy(out / f"{GROUP.tag}.nc", tmp_path)
    ds = drift.read_group(tmp_path / f"{GROUP.tag}.nc")
    assert drift.stale_reason(ds, GROUP) is None
    assert "float type float64" in drift.stale_reason(ds, GROUP, dtype="float32")
    mine = fmmjax.__version__
    monkeypatch.setattr(fmmjax, "__version__", mine + "+other")
    assert "fmmjax" in drift.stale_reason(ds, GROUP)
    with pytest.raises(drift.StaleRunFile, match=f"written by fmmjax {mine}, this is"):
        drift.run_group(GROUP, tmp_path, steps_per_chunk=STEPS, progress=False)
    # an unfinished group's checkpoint is keyed by the version too: never resumed across it
    key_other = drift._checkpoint(GROUP, tmp_path, "float64")
    monkeypatch.setattr(fmmjax, "__version__", mine)
    assert drift._checkpoint(GROUP, tmp_path, "float64") != key_other
    # the same version with edited code (a development checkout) is not reused either
    from fmmjax import _provenance

    assert ds.attrs["fmmjax_source_sha256"] == _provenance.source_sha256()
    key_mine = drift._checkpoint(GROUP, tmp_path, "float64")
    real = drift.versions
    monkeypatch.setattr(drift, "versions", lambda: dict(real(), fmmjax_source="0" * 64))
    assert "other fmmjax source code" in drift.stale_reason(ds, GROUP)
    assert drift._checkpoint(GROUP, tmp_path, "float64") != key_mine


def test_an_unreadable_file_or_an_old_npz_is_not_reused(tmp_path):
    (tmp_path / f"{GROUP.tag}.nc").write_bytes(b"not netCDF")
    with pytest.raises(drift.StaleRunFile, match="cannot be read"):
        drift.run_group(GROUP, tmp_path, progress=False)
    old = tmp_path / "old"
    old.mkdir()
    np.savez(old / f"{GROUP.tag}.npz", meta=json.dumps([{}]), m0_t=np.zeros(2))
    with pytest.warns(drift.RunFileWarning, match="old NPZ format"):
        assert drift.load(old) == []


def test_run_group_checks_its_input_first():
    for bad in (dict(n=1), dict(seeds=(-1,)), dict(thetas=()), dict(thetas=(1.5,)),
                dict(t_relax=-1.0), dict(c_cour=0.0), dict(walk="mutual", mac="pair"),
                dict(scene="sun"), dict(t_end=float("nan")), dict(lattice="cubic"),
                dict(lattice="closepacked", seeds=(0, 1)), dict(energy="isothermal"),
                dict(viscosity="morris"), dict(softening_grad_h=1)):
        with pytest.raises(ValueError):
            drift.RunGroup(**dict(dict(n=N, t_end=T_END), **bad))
    with pytest.raises(ValueError, match="on_mismatch"):
        drift.run_group(GROUP, "unused", on_mismatch="reuse")


# --- the command ---------------------------------------------------------------------------------

def test_the_command_gathers_every_group_file(written, tmp_path, capsys):
    """Two calls with other seeds write two groups; runs.csv, report.md and drift.png of the
    second call hold both."""
    assert drift_report.main(_cli_args(tmp_path, "--seeds", "1")) == 0
    assert drift_report.main(_cli_args(tmp_path, "--seeds", "2")) == 0
    capsys.readouterr()
    tags = [GROUP.tag.replace("_s0_", f"_s{s}_") for s in (1, 2)]
    assert sorted(p.name for p in tmp_path.glob("*.nc")) == sorted(t + ".nc" for t in tags)
    import csv

    with open(tmp_path / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted((r["seed"], r["theta"], r["file"]) for r in rows) == sorted(
        (str(s), th, t + ".nc") for s, t in zip((1, 2), tags) for th in ("0.0", "0.5"))
    report = (tmp_path / "report.md").read_text()
    assert all(t + ".nc" in report for t in tags) and "4 runs in 2 group files" in report
    growth = report.split("### Growth over the late window")[1].split("###")[0]
    assert sum(line.startswith("| neutron_star |") for line in growth.splitlines()) == 4
    assert (tmp_path / "drift.png").stat().st_size > 1000


def test_the_command_honours_theta_for_every_walk(tmp_path, capsys):
    """--walk mutual --theta 0 ran theta = 0.5 before; the plan (--dry-run: the groups main
    runs) now has theta = 0. Without --theta, the main job's groups stay as they were."""
    assert drift_report.main(["--walk", "mutual", "--theta", "0", "--n", str(N), "--dry-run",
                              "--out", str(tmp_path)]) == 0
    plan = capsys.readouterr().out.strip().splitlines()
    assert len(plan) == 1 and f"neutron_star_N{N}_mutual_stepwise_th0_s0_T400.nc: run" in plan[0]
    assert "theta=0 seed=0" in plan[0] and "theta=0.5" not in plan[0]
    assert drift_report.main(["--dry-run", "--out", str(tmp_path)]) == 0
    plan = capsys.readouterr().out
    assert "N500_phantom_stepwise_th0-0.5_s0_T400.nc: run" in plan
    assert "N500_mutual_stepwise_th0.5_s0_T400.nc: run" in plan
    assert drift_report.main(["--n", "300", "600", "--walk", "phantom", "--theta", "0.4",
                              "--leaf-size", "16", "--mac", "pair", "--c-cour", "0.2",
                              "--dry-run", "--out", str(tmp_path)]) == 0
    plan = capsys.readouterr().out
    assert "N300_phantom_stepwise_th0.4_s0_T400_L16_macpair_cc0.2.nc" in plan
    assert "N600_phantom_stepwise_th0.4_s0_T400_L16_macpair_cc0.2.nc" in plan
    assert list(tmp_path.iterdir()) == []  # a dry run writes nothing


def test_the_command_stops_at_a_mismatching_group_file(written, tmp_path, capsys):
    """--order 5 (ignored by the stepwise kernel, same tag) against a file of order 3: the
    plan says it would stop, the command stops with a message and leaves the file alone."""
    out, _ = written
    shutil.copy(out / f"{GROUP.tag}.nc", tmp_path)
    before = (tmp_path / f"{GROUP.tag}.nc").read_bytes()
    assert drift_report.main(_cli_args(tmp_path, "--order", "5", "--dry-run")) == 0
    assert "stop: configuration differs" in capsys.readouterr().out
    assert drift_report.main(_cli_args(tmp_path, "--order", "5")) == 2
    assert f"{GROUP.tag}.nc: configuration differs" in capsys.readouterr().err
    assert (tmp_path / f"{GROUP.tag}.nc").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [GROUP.tag + ".nc"]


@pytest.mark.parametrize("argv, message", [
    (["--walk", "mutual", "--mac", "pair"], "mac applies to walk='phantom' only"),
    (["--paper", "--n", "500"], "--paper runs fixed groups"),
    (["--theta", "2"], "theta must lie in"),
    (["--paper-t-end", "10"], "--paper-t-end needs --paper"),
])
def test_the_command_rejects_bad_options_before_running(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        drift_report.main(argv + ["--dry-run", "--out", str(tmp_path)])
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_power_laws_across_n_recover_the_exponents():
    rng = np.random.default_rng(1)
    rows = []
    for n in (250, 500, 1000, 2000):
        for seed in (0, 1):
            noise = np.exp(rng.normal(0, 0.02, 3))
            rows.append(dict(scene="neutron_star", walk="phantom", kernel="stepwise",
                             theta=0.5, t_end=400.0, options="-", n=n,
                             displacement=1e-6 * n**0.8 * noise[0],
                             F_max=2e-9 * n**0.3 * noise[1], f_median=0.0))
    rows.append(dict(rows[0], walk="mutual"))  # one N only: no fit
    (fit,) = drift_report.power_laws_across_n(rows)
    assert fit["ns"] == "250, 500, 1000, 2000" and fit["runs"] == 8
    assert abs(fit["a_d"] - 0.8) < 4 * fit["a_d_err"] and fit["a_d_err"] < 0.05
    assert abs(fit["sigma"] - 0.3) < 4 * fit["sigma_err"] and fit["sigma_err"] < 0.05
    assert fit["b_f"] is None  # zeros are not fitted


@pytest.mark.parametrize("name, option", [("step", "--repeats"), ("gravity", "--dists"),
                                          ("stages", "--dist"), ("momentum", "--theta"),
                                          ("batch", "--chunk"), ("derivatives", "--max-order"),
                                          ("interleaved", "--pytreegrav")])
def test_bench_help_shows_the_benchmarks_own_options(name, option, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", name, "--help"])
    out = capsys.readouterr().out
    assert exit_.value.code == 0
    assert out.startswith(f"usage: python -m fmmjax bench {name}") and option in out


def test_presets_plan_the_runs_at_scale(tmp_path, capsys):
    """--preset runs fixed groups (the drift at scale); with scan options it is refused."""
    assert drift_report.main(["--preset", "scale-1e4", "--dry-run", "--out", str(tmp_path)]) == 0
    plan = capsys.readouterr().out
    for tag in ("N10000_phantom_stepwise_th0.5_s0_T2500", "N10000_mutual_stepwise_th0.5_s0_T2500",
                "N10000_phantom_stepwise_th0_s0_T250"):
        assert tag + ".nc: run" in plan
    assert drift_report.main(["--preset", "sigma", "--dry-run", "--out", str(tmp_path)]) == 0
    plan = capsys.readouterr().out
    assert all(f"N{n}_phantom_stepwise_th0.5_s0_T400.nc" in plan
               for n in (1000, 3000, 10000, 30000))
    with pytest.raises(SystemExit):
        drift_report.main(["--preset", "scale-3e3", "--n", "500", "--dry-run"])
    assert list(tmp_path.iterdir()) == []


def test_a_closepacked_group_records_the_lattice_and_its_real_particle_count(tmp_path):
    """lattice="closepacked": PHANTOM's setup (1000 requested -> 1002 particles); the tag says
    so and the file's n is the real count (synthetic diagnostics: no run needed)."""
    group = drift.RunGroup(n=1000, t_end=T_END, thetas=(0.5,), lattice="closepacked")
    assert group.tag.endswith("_closepacked") and group.options == {"lattice": "closepacked"}
    (star,) = drift._group_scenes(group, steps_per_chunk=STEPS, progress=False)
    assert star.n == 1002 and star.meta["lattice"] == "closepacked"
    rng = np.random.default_rng(0)
    diags = [{k: rng.normal(size=(3, 3) if k in VECTORS else (3,)) for k in DIAGNOSTIC_NAMES}]
    ds = drift.group_dataset(group, diags, [star], 1.0)
    assert int(ds["n"].values[0]) == 1002
    assert drift.RunGroup.from_config(ds.attrs["config"]) == group


def test_a_group_with_phantoms_equations_says_so_in_its_tag_and_config():
    group = drift.RunGroup(n=N, t_end=T_END, energy="adiabatic", viscosity="switch",
                           softening_grad_h=True)
    assert group.tag.endswith("_adiabatic_switch_gradh")
    assert group.options == {"energy": "adiabatic", "viscosity": "switch",
                             "softening_grad_h": True}
    assert drift.RunGroup.from_config(group.config()) == group
    assert drift.RunGroup(n=N, t_end=T_END).tag != group.tag


def test_a_com_tree_group_says_so_and_the_factors_figure_plots_it(tmp_path):
    group = drift.RunGroup(n=N, t_end=T_END, split="com", lattice="closepacked")
    assert group.tag.endswith("_closepacked_com") and group.options["split"] == "com"
    assert drift.RunGroup.from_config(group.config()) == group
    with pytest.raises(ValueError, match="split must be"):
        drift.RunGroup(n=N, t_end=T_END, split="kd")
    # the factors figure from a synthetic group file (no run needed)
    rng = np.random.default_rng(1)
    rows = 6
    diag = {k: rng.normal(size=(rows, 3) if k in drift.VECTORS else (rows,))
            for k in DIAGNOSTIC_NAMES}
    diag["t"] = np.linspace(0.0, T_END, rows)
    star = types.SimpleNamespace(meta=dict(mass=1.0, radius=10.0), masses=np.ones(N))
    path = drift.write_group(drift.group_dataset(group, [diag], [star], 1.0),
                             tmp_path / f"{group.tag}.nc")
    from fmmjax.lab import factors
    n, curves = factors.read_curves(path)
    assert n == N and len(curves) == 1
    np.testing.assert_allclose(curves[0][1], np.linalg.norm(diag["com"] - diag["com"][0], axis=1))
    np.testing.assert_allclose(curves[0][2], np.linalg.norm(diag["momentum"], axis=1))
    out = tmp_path / "f.png"
    assert cli.main(["factors", f"com tree={path}", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    with pytest.raises(SystemExit):
        factors.main(["no-label-here"])
