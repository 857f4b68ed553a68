"""The benchmark room's shared parts: the one timer and machine line (fmmjax.bench.timing), the
samplers in fmmjax.scenes, the gravity benchmark's child process without JAX, and one benchmark's main at tiny size."""
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax import scenes
from fmmjax.bench import derivatives, gravity, timing
from fmmjax.lab.tables import markdown_table


# --- the timer ----------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["lower", "first"])
def test_timer_reports_finite_positive_compile_and_run(mode):
    x = jnp.linspace(0.0, 1.0, 257)
    fn = (lambda a: jnp.sum(jnp.sin(a) ** 2)) if mode == "lower" else jax.jit(
        lambda a: jnp.cumsum(jnp.cos(a) * 3.0))
    t = timing.time_call(fn, x, repeats=3, warmups=1, compile=mode)
    assert len(t.times) == 3 and all(s > 0 for s in t.times)
    assert math.isfinite(t.run_s) and t.run_s > 0
    assert t.run_s == float(np.median(t.times))
    assert math.isfinite(t.compile_s) and t.compile_s > 0
    assert math.isfinite(t.first_s) and t.first_s > 0
    expected = fn(x)
    np.testing.assert_allclose(np.asarray(t.output), np.asarray(expected), rtol=1e-15)


def test_timer_counts_calls_and_times_non_jax_code():
    calls = []

    def fn(v):
        calls.append(v)
        return v * 2

    t = timing.time_call(fn, 21, repeats=4, warmups=2, compile="first", block=timing.no_wait)
    assert len(calls) == 2 + 4 and t.output == 42 and len(t.times) == 4
    assert t.compile_s == pytest.approx(t.first_s - t.run_s)
    reference_only = timing.time_call(fn, 1, repeats=0, compile="first", block=timing.no_wait)
    assert math.isnan(reference_only.run_s) and reference_only.first_s > 0
    with pytest.raises(ValueError, match="compile"):
        timing.time_call(fn, 1, compile="jit")


def test_machine_line_names_jax_dtype_and_cpu():
    line = timing.machine_line()
    assert f"JAX {jax.__version__} " in line
    assert "float64" in line  # tests run in float64 (conftest)
    assert jax.devices()[0].platform in line and timing.cpu_model() in line
    given = timing.machine_line(dtype="float32", device="gpu: H100 x1", packages=("numpy",))
    assert "gpu: H100 x1" in given and "float32" in given and f"numpy {np.__version__}" in given


# --- samplers -----------------------------------------------------------------------------------

@pytest.mark.parametrize("sampler, total", [(scenes.plummer_positions, 1.0),
                                            (scenes.polytrope_n1_positions, 1.0)])
def test_samplers_shapes_mass_and_seeds(sampler, total):
    pos, m = sampler(301, seed=4)
    assert pos.shape == (301, 3) and m.shape == (301,)
    assert pos.dtype == np.float64 and m.dtype == np.float64
    assert np.all(np.isfinite(pos)) and np.allclose(m, m[0])
    assert m.sum() == pytest.approx(total, rel=1e-14)
    again, _ = sampler(301, seed=4)
    other, _ = sampler(301, seed=5)
    np.testing.assert_array_equal(pos, again)
    assert not np.allclose(pos, other)


def test_samplers_follow_their_profiles():
    pos, _ = scenes.polytrope_n1_positions(400, seed=1, radius=10.0, mass=2.0)
    r = np.linalg.norm(pos, axis=1)
    assert r.max() <= 10.0
    # n = 1 polytrope: the half-mass radius solves sin x - x cos x = pi / 2, x = pi r / R
    assert np.median(r) == pytest.approx(10.0 * 1.9057 / np.pi, rel=0.1)
    pos, _ = scenes.plummer_positions(400, seed=1, cut=30.0)
    np.testing.assert_allclose(pos.mean(0), 0.0, atol=1e-14)
    r = np.linalg.norm(pos, axis=1)
    assert np.median(r) == pytest.approx(1.0 / np.sqrt(2.0 ** (2.0 / 3.0) - 1.0), rel=0.15)


def test_plummer_scene_uses_the_one_plummer_sampler():
    pos, m = scenes.plummer_positions(250, seed=3)
    for virial in (True, False):
        scene = scenes.plummer(250, seed=3, virial=virial)
        np.testing.assert_array_equal(scene.positions, pos)
        np.testing.assert_array_equal(scene.masses, m)
    np.testing.assert_array_equal(gravity.sample("plummer", 250, 3)[0], pos)


def test_gravity_table_uses_the_table_writer():
    row = dict(n=10, dist="plummer", method="fmmjax", walk="mutual", kernel="symmetric",
               order=3, theta=0.5, status="ok", med_err=1e-4, p99_err=2e-4, max_err=3e-4,
               rms_err=1.5e-4, pot_err=math.nan, momentum=1e-17, run_s=0.01, compile_s=1.0,
               peak_MiB=300.0, note="a|b")
    text = gravity._table([row, dict(row, status="error", note="boom")], 10, "plummer", "## t")
    lines = text.splitlines()
    assert lines[0] == "## t" and lines[2].startswith("| method | walk | kernel/order | θ |")
    assert "| symmetric p=3 | 0.5 | 1.00e-04 | 2.00e-04 |" in lines[4]
    assert "| - | 1.00e-17 |" in lines[4] and "a\\|b" in lines[4]  # NaN as "-", "|" escaped
    assert lines[5].endswith("| - | - | - | error: boom |")
    assert markdown_table([dict(a=1)], ["a", "b"]).splitlines()[-1] == "| 1 | - |"


def test_gravity_rows_per_leaf_size():
    """--leaf-sizes: the mutual rows once per leaf size (tagged and labelled with it), the
    phantom and pytreegrav rows once; a leaf-size row's table cell names its leaf size."""
    have = {"pytreegrav": True, "jaxfmm": True}
    rows = gravity._rows_for(["phantom", "mutual", "pytreegrav"], [0.5], [0.5], [5], [], 128,
                             2, 1, have, leaf_sizes=(None, 16))
    mutual = [r for r in rows if r["walk"] == "mutual"]
    assert [(r["kernel"], r["leaf_size"]) for r in mutual] == [
        ("stepwise", None), ("stepwise", 16), ("symmetric", None), ("symmetric", 16)]
    assert sum(r["walk"] == "phantom" for r in rows) == 1
    assert sum(r["method"] == "pytreegrav" for r in rows) == 1
    both = gravity._rows_for(["pytreegrav"], [0.5], [0.4, 0.5], [5], [], 128, 2, 1, have,
                             tree_kernels=("monopole", "quadrupole"))
    assert [(r["kernel"], r["theta"], r["family"]) for r in both] == [
        ("monopole", 0.4, "pytreegrav"), ("monopole", 0.5, "pytreegrav"),
        ("quadrupole", 0.4, "pytreegrav quadrupole"), ("quadrupole", 0.5, "pytreegrav quadrupole")]
    assert len({gravity._row_tag("plummer", 100, r) for r in both}) == 4
    assert all(r["family"] in gravity.FAMILY_STYLE for r in both)
    tags = [gravity._row_tag("plummer", 100, r) for r in mutual]
    assert len(set(tags)) == 4 and tags[1].endswith("_L16")
    row = dict(mutual[3], n=100, dist="plummer", status="ok", med_err=1e-4, p99_err=2e-4,
               max_err=3e-4, rms_err=1e-4, pot_err=1e-5, momentum=1e-17, run_s=0.1,
               compile_s=1.0)
    assert "| mutual, leaf 16 | symmetric p=5 |" in gravity._table([row], 100, "plummer", "")
    # --body-orders: each mutual symmetric row once more per body order below its order
    bodies = gravity._rows_for(["mutual"], [0.5], [0.5], [3, 5], [], 128, 2, 1, have,
                               body_orders=(3, 5))
    assert [(r["kernel"], r["order"], r["body_order"]) for r in bodies] == [
        ("stepwise", None, None), ("symmetric", 3, None), ("symmetric", 5, None),
        ("symmetric", 5, 3)]
    assert gravity._row_tag("plummer", 100, bodies[3]).endswith("_q3")
    row = dict(bodies[3], n=100, dist="plummer", status="ok", med_err=1e-4, p99_err=2e-4,
               max_err=3e-4, rms_err=1e-4, pot_err=1e-5, momentum=1e-17, run_s=0.1,
               compile_s=1.0)
    assert "| symmetric p=5, cell-body p=3 |" in gravity._table([row], 100, "plummer", "")


# --- the gravity benchmark's row process and one benchmark main ---------------------------------

def test_gravity_child_without_jax_loads_no_jax():
    """A pytreegrav row's process loads fmmjax.bench.gravity (and timing, metrics, tables) from
    the same tree without the package __init__, hence without JAX."""
    probe = gravity._CHILD.replace(
        "sys.exit(gravity._worker(spec))",
        "print(sorted(k for k in sys.modules if k == 'jax' or k.startswith('fmmjax')))")
    assert probe != gravity._CHILD
    out = subprocess.run([sys.executable, "-c", probe, gravity._SOURCE_ROOT, "bare", "unused"],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    loaded = eval(out.strip().splitlines()[-1])
    assert "jax" not in loaded and "fmmjax.solver" not in loaded
    assert "fmmjax.bench.gravity" in loaded and "fmmjax.metrics" in loaded


def test_derivatives_main_at_tiny_size(capsys):
    assert derivatives.main(["--max-order", "1", "--n", "16", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert f"JAX {jax.__version__}" in out
    table = [ln for ln in out.splitlines() if ln.startswith("| ")]
    assert table[0].startswith("| green | order | components | closed_form ns/eval")
    assert len(table) == 1 + 2  # header, one order for each of the two Green's functions
    assert all(not c.strip() == "-" for c in table[1].split("|")[1:-1])


def test_momentum_table_reports_the_torque_leak():
    """bench momentum's rows: at theta = 0 (every pair summed directly) the forces are central
    pairs, so torque and momentum residuals are round-off for every walk; at theta = 0.5 the
    truncated cell-cell forces exert a net torque, the mutual walk's momentum stays round-off."""
    from fmmjax.bench.momentum import residual_table

    rows = residual_table([200], [0.0, 0.5], kernels=("symmetric",))
    assert len(rows) == 6
    for r in rows:
        if r["theta"] == 0.0:
            assert r["torque"] < 1e-14 and r["momentum"] < 1e-14
        else:
            assert r["torque"] > 1e-9
        if r["walk"] == "mutual":
            assert r["momentum"] < 1e-15


def test_interleaved_settings_round_robin_and_bad_specs_refused(tmp_path, capsys):
    """bench interleaved: every setting once per round (after its warm-ups), its errors
    against the exact sum; malformed settings answer with a usage error before any work; the
    exact sum is cached in bench gravity's file and recomputed for other positions."""
    from fmmjax.bench import interleaved

    calls, order = {}, []
    exact = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, -1.0]])
    m = np.ones(3)
    for name, scale in (("a", 1.0), ("b", 1.001)):
        calls[name] = lambda name=name, scale=scale: (order.append(name), exact * scale)[1]
    rows = interleaved.interleaved_table(calls, exact, m, rounds=3, warmups=2)
    assert order == ["a", "a", "b", "b"] + ["a", "b"] * 3
    assert [len(r["times"]) for r in rows] == [3, 3]
    assert rows[0]["p99_err"] == 0 and abs(rows[1]["p99_err"] - 1e-3) < 1e-12
    assert rows[0]["min_s"] <= rows[0]["run_s"]
    assert interleaved.parse_mutual("16,5,0.5,3") == (16, 5, 0.5, 3)
    assert interleaved.parse_mutual("16,5,0.5") == (16, 5, 0.5, None)
    for bad in (["--mutual", "16,5"], ["--mutual", "x,5,0.5"], ["--pytreegrav", "octupole,0.5"],
                ["--mutual", "--pytreegrav"], ["--mutual", "16,5,0.5,6"],
                ["--mutual", "16,5,0.5,3,1"]):
        with pytest.raises(SystemExit) as exit_:
            interleaved.main(bad + ["--out", str(tmp_path)])
        assert exit_.value.code == 2
    assert list(tmp_path.iterdir()) == []
    pos = np.random.default_rng(0).normal(size=(40, 3))
    acc = interleaved.exact_reference(pos, np.ones(40), str(tmp_path), "cube", 0)
    again = interleaved.exact_reference(pos, np.ones(40), str(tmp_path), "cube", 0)
    other = interleaved.exact_reference(pos[::-1].copy(), np.ones(40), str(tmp_path), "cube", 0)
    np.testing.assert_array_equal(acc, again)
    np.testing.assert_allclose(other, acc[::-1], rtol=1e-12, atol=1e-14)


def test_memory_row_fields_and_bad_settings_refused():
    """bench memory: one setting measured in this process (the command runs each in a fresh
    one): both calls and the compile timed, peak RSS non-decreasing, XLA's plan and the list
    capacities reported, errors on sampled particles against direct sums, for the mutual walk and for
    PHANTOM's (``--walk phantom``, its stepwise kernel); malformed settings answer with a usage
    error before any work."""
    from fmmjax.bench import memory

    assert memory.parse_setting("5,0.4") == (5, 0.4, 10, None)
    assert memory.parse_setting("5,0.5,16,3") == (5, 0.5, 16, 3)
    for bad in (["--settings", "5"], ["--settings", "x,0.5"], ["--settings", "3,0.5,10,4"],
                ["--settings", "3,1.5"], ["--n", "0"], ["--walk", "leaf"],
                ["--walk", "phantom", "--settings", "5,0.5,16,3"]):
        with pytest.raises(SystemExit) as exit_:
            memory.main(bad)
        assert exit_.value.code == 2
    row = memory.measure(dist="plummer", n=400, order=2, theta=0.5, leaf=10, body=None,
                         n_sample=60)
    assert row["first_s"] > 0 and row["second_s"] > 0 and row["compile_s"] > 0
    assert 0 < row["rss1_gib"] <= row["rss2_gib"] and row["temp_gib"] > 0
    assert row["capacity"] == "256/80/96" and row["grown"] == "no"
    assert 0 < row["med_err"] <= row["p99_err"] <= row["max_err"] < 0.2
    row = memory.measure(dist="plummer", n=400, order=3, theta=0.5, leaf=10, body=None,
                         n_sample=60, walk="phantom", kernel="stepwise")
    assert row["temp_gib"] > 0 and row["capacity"] == "96/96/160"
    assert 0 < row["med_err"] <= row["p99_err"] <= row["max_err"] < 0.5


@pytest.mark.parametrize("bad", [["--search-factor", "0.9"], ["--search-factor", "nan"],
                                 ["--list-width", "0"]])
def test_bench_step_refuses_a_bad_skin_before_any_work(bad):
    from fmmjax.bench import step

    with pytest.raises(SystemExit) as exit_:
        step.main(["--n", "100"] + bad)
    assert exit_.value.code == 2


def test_profile_charges_the_fused_call_to_its_stages_and_lines():
    """bench profile: XLA's trace of one fused call read back and charged, through the compiled
    HLO's stack frames, to the stages of tree_gravity and their source lines (the near field
    and the walk must appear, every line belongs to a stage listed); bad options answer with a
    usage error before any work."""
    from fmmjax.bench import profile

    for bad in (["--mutual", "10,5"], ["--calls", "0"], ["--n", "1"]):
        with pytest.raises(SystemExit) as exit_:
            profile.main(bad)
        assert exit_.value.code == 2
    wall, stages, lines = profile.profile("plummer", 600, 10, 3, 0.5, None, calls=1, top=10)
    names = {r["stage"] for r in stages}
    assert wall > 0 and {"walk_tree", "interaction_lists", "near_field",
                         "far_field_locals"} <= names
    assert all(r["thread_ms"] > 0 for r in stages) and len(lines) == 10
    assert {r["stage"] for r in lines} <= names
    import re
    assert all(re.match(r"^\w+\.py:\d+ \S", r["line"]) for r in lines if r["stage"] != "?")
