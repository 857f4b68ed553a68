"""Batches (vmap, theta scans, sharding) and the drift measurements of sections 5-6."""
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import fmmjax
from fmmjax import integrator, scenes
from fmmjax.lab import drift

N_BATCH = 500
STEPS = 4  # steps per compiled chunk, shared by every batch test (one program)
T_BATCH = 6.0


@pytest.fixture(scope="module")
def phantom_batch():
    stars = [scenes.neutron_star(N_BATCH, seed=s) for s in (0, 1)]
    thetas = [0.5, 0.3]
    state, diags = integrator.simulate_batch(stars, T_BATCH, theta=thetas, walk="phantom",
                                             kernel="stepwise", steps_per_chunk=STEPS,
                                             progress=False)
    return stars, thetas, state, diags


@pytest.mark.slow
def test_batch_members_equal_single_runs(phantom_batch):
    """vmap over (realisation, theta) == one simulate() per member, to round-off: the vmapped
    program is another XLA program, which may order a sum differently (bitwise equal with
    XLA's default optimisation, 1 ulp apart in dt at the suite's -O0 on an AVX2 CPU), so each
    quantity is compared at 1e-12 of its natural scale (a centre of mass at the star's radius,
    a momentum at M max|v|, a net force at M max|a|)."""
    stars, thetas, state, diags = phantom_batch
    for i, (star, th) in enumerate(zip(stars, thetas)):
        single_state, single = fmmjax.simulate(star, T_BATCH, theta=th, walk="phantom",
                                               kernel="stepwise", steps_per_chunk=STEPS,
                                               progress=False)
        assert len(single["t"]) == len(diags[i]["t"])
        x, v, a = (np.abs(np.asarray(q)).max() for q in (single_state.x, single_state.v,
                                                          single_state.acc))
        mass = float(np.sum(star.masses))
        natural = dict(com=x, com_velocity=v, momentum=mass * v, angular_momentum=mass * x * v,
                       net_force=mass * a, net_force_gravity=mass * a)
        for k in single:
            scale = natural.get(k, np.abs(single[k]).max())
            np.testing.assert_allclose(diags[i][k], single[k], rtol=1e-12, atol=1e-12 * scale,
                                       err_msg=k)
        np.testing.assert_allclose(np.asarray(state.x[i]), np.asarray(single_state.x),
                                   rtol=0, atol=1e-12 * x)
    # the two members really differ (another seed and theta): not one run copied twice
    assert not np.array_equal(diags[0]["com"][-1], diags[1]["com"][-1])


def _batch_programs():
    """The jitted chunk program that the phantom_batch fixture compiled (a cache hit of
    integrator.batched_programs for its configuration), in a tuple."""
    cfg = integrator.run_config(hydro=True, gravity=True, walk="phantom", kernel="stepwise")
    return (integrator.batched_programs(integrator.learned_config(cfg, N_BATCH), STEPS, None),)


@pytest.mark.slow
def test_new_theta_values_do_not_recompile(phantom_batch):
    stars, _, _, _ = phantom_batch
    before = len(integrator.BATCHED_PROGRAMS)
    # an earlier module of this process may have run the same program with other argument
    # types: count this call's compiles, not the process's
    sizes = [program._cache_size() for program in _batch_programs()]
    assert min(sizes) >= 1  # the fixture's run compiled it
    saved = ([], [])  # per member: (index, t, x) of each snapshot

    def writer(member):
        return lambda index, t, x, v, h: saved[member].append((index, t, np.array(x)))

    state, _ = integrator.simulate_batch(stars, 2.0, theta=[0.45, 0.35], walk="phantom",
                                         kernel="stepwise", steps_per_chunk=STEPS,
                                         progress=False, save_times=[1.0],
                                         dumps=[writer(0), writer(1)], c_cour=0.2,
                                         c_force=0.2)
    assert len(integrator.BATCHED_PROGRAMS) == before
    # not compiled again: theta, t_end, the save times (the chunk's stop time) and the step
    # factors are traced
    assert [program._cache_size() for program in _batch_programs()] == sizes
    for member in range(2):
        assert [(i, t) for i, t, _ in saved[member]] == [(0, 1.0), (1, 2.0)]
        np.testing.assert_array_equal(saved[member][1][2], np.asarray(state.x[member]))


@pytest.mark.slow
def test_batch_checkpoint_resumes_to_the_same_result(phantom_batch, tmp_path):
    """Interrupted after one chunk, then resumed: the same as the uninterrupted run."""
    stars, thetas, state, diags = phantom_batch
    ck = tmp_path / "batch.npz"
    kw = dict(theta=thetas, walk="phantom", kernel="stepwise", steps_per_chunk=STEPS,
              progress=False, checkpoint=ck)
    _, partial = integrator.simulate_batch(stars, T_BATCH, max_chunks=1, **kw)
    assert ck.exists() and partial[0]["t"][-1] < T_BATCH
    resumed_state, resumed = integrator.simulate_batch(stars, T_BATCH, **kw)
    for i in range(2):
        for k in resumed[i]:
            np.testing.assert_array_equal(resumed[i][k], diags[i][k], err_msg=k)
    np.testing.assert_array_equal(np.asarray(resumed_state.x), np.asarray(state.x))


SHARDED = textwrap.dedent("""
    import os
    # added to the suite's compile flags (tests/conftest.py), which the child inherits
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_force_host_platform_device_count=2")
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    from fmmjax import integrator, scenes
    assert len(jax.devices()) == 2
    stars = [scenes.plummer(64, seed=s).replace(h=np.full(64, 0.05)) for s in range(3)]
    kw = dict(theta=[0.3, 0.5, 0.7], walk="mutual", kernel="symmetric", order=2,
              steps_per_chunk=4, progress=False)
    state_split, split = integrator.simulate_batch(stars, 0.05, mesh=integrator.batch_mesh(),
                                                   **kw)
    state_one, one = integrator.simulate_batch(stars, 0.05, **kw)
    for name in ("t", "x", "v", "h", "acc", "dt"):  # the members' states: bitwise
        np.testing.assert_array_equal(np.asarray(getattr(state_split, name))[:3],
                                      np.asarray(getattr(state_one, name)), err_msg=name)
    for a, b in zip(split, one):  # the diagnostics' sums over particles: to round-off
        for k in a:
            scale = np.abs(np.asarray(b[k])).max()
            np.testing.assert_allclose(a[k], b[k], rtol=1e-14, atol=1e-14 * scale, err_msg=k)
    print("OK", [len(d["t"]) for d in split])
""")


@pytest.mark.slow
def test_batch_split_over_two_devices_equals_one_device():
    """jax.sharding on 2 forced host devices (3 members: padded to 4) == unsharded: the
    members' states bitwise, their diagnostics (sums over the particles, e.g. the angular
    momentum) to round-off. Those reductions are compiled per batch shape (each device runs a
    vmap of 2 members, the unsharded program one of 3) and need not round alike: measured
    under the suite's compile flags (tests/conftest.py) with the near field's windowed gathers
    alone (23rd session), the sharded run's angular momentum differed by 1.4e-17 in one
    element while every state was bitwise the unsharded one, and unsharded batches of 2 and
    3 members differed as much (2e-16 relative) in member 0's diagnostics; with the session's
    later changes both were bitwise again (ARCHITECTURE.md, twenty-third session)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SHARDED], capture_output=True, text=True,
                         env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK" in out.stdout


def test_a_batch_of_one_runs_the_single_run_program():
    """A batch of one member (a drift group with one theta) runs simulate's step, not a vmap
    of one, whose gravity scans computed every chunk of the list capacity (N = 500 phantom
    walk: 6.0 s against 4.0 s per run on the 2-core EPYC): the same steps, at round-off."""
    star = scenes.plummer(64, seed=0).replace(h=np.full(64, 0.05))
    kw = dict(walk="mutual", kernel="symmetric", order=2, steps_per_chunk=4, progress=False)
    single_state, single = integrator.simulate(star, 0.05, theta=0.5, **kw)
    state, (diag,) = integrator.simulate_batch([star], 0.05, theta=[0.5], **kw)
    assert len(diag["t"]) == len(single["t"]) > 2
    for k in single:
        np.testing.assert_allclose(diag[k], single[k], rtol=1e-13,
                                   atol=1e-13 * np.abs(single[k]).max(), err_msg=k)
    np.testing.assert_allclose(np.asarray(state.x[0]), np.asarray(single_state.x), rtol=1e-14)


def test_synthetic_kicks_follow_the_integrated_law_not_eq37():
    """The process of eq. (36): rms velocity = eq. (38); rms displacement = (F/M) sqrt(dt/9)
    T^(3/2) (velocity integrated), which is eq. (37) / sqrt(3). 4000 realisations: the rms has
    a relative sampling error ~ 1/sqrt(2 * 4000 / 3) ~ 2%; bound 6%."""
    F, M, dt, steps = 2e-7, 1.0, 0.5, 400
    t, r, v = drift.synthetic_kicks(jax.random.PRNGKey(1), F, M, dt, steps, realisations=4000)
    r37, v38, r_int = drift.random_walk_prediction(F, M, dt, t)
    late = slice(steps // 2, None)
    np.testing.assert_allclose(v[late] / v38[late], 1.0, atol=0.06)
    np.testing.assert_allclose(r[late] / r_int[late], 1.0, atol=0.06)
    assert abs(r[-1] / r37[-1] - 1 / np.sqrt(3)) < 0.04
    a, a_err, _ = drift.fit_power_law(t[t >= t[-1] / 10], r[t >= t[-1] / 10])
    assert abs(a - 1.5) < 0.05 and a_err < 0.05


def test_fit_power_law_recovers_exponent_and_error():
    rng = np.random.default_rng(0)
    x = np.geomspace(1, 100, 30)
    y = 3.0 * x**0.3 * np.exp(rng.normal(0, 0.05, x.size))
    a, err, c = drift.fit_power_law(x, y)
    assert abs(a - 0.3) < 3 * err and 0.005 < err < 0.03
    assert abs(c / 3.0 - 1) < 0.1


@pytest.mark.slow
def test_growth_exponents_of_known_power_laws():
    """d ~ t^1.5, |P| ~ t^0.5, |dE/E| ~ t over the late window; the early rows (t < T/10),
    which follow another law, do not enter."""
    t = np.linspace(0.0, 100.0, 401)
    early = t < 10.0
    d = np.where(early, 1e-3 * t**3, 1e-3 * 10.0**1.5 * t**1.5)
    com = np.stack([d, np.zeros_like(t), np.zeros_like(t)], axis=1)
    p = np.stack([np.zeros_like(t), 2e-5 * np.sqrt(t), np.zeros_like(t)], axis=1)
    e0 = -2.0
    run = dict(t=t, com=com, momentum=p, e_kin=np.zeros_like(t), e_therm=np.zeros_like(t),
               e_pot=e0 * (1 + 1e-6 * t))
    g = drift.growth_exponents(run)
    assert g["t_from"] == 10.0
    np.testing.assert_allclose([g["d"], g["P"], g["dE"]], [1.5, 0.5, 1.0], atol=1e-9)
    assert g["d_err"] < 1e-9 and g["d_T"] == d[-1]
    np.testing.assert_allclose(g["dE_T"], 1e-4, rtol=1e-9)
    # a series that is 0 (momentum at exactly 0) has no exponent, not a made-up one
    g0 = drift.growth_exponents(dict(run, momentum=np.zeros_like(p)))
    assert np.isnan(g0["P"]) and g0["P_T"] == 0.0


def test_drift_series_thins_in_log_time_and_keeps_the_values():
    """drift_series: at most ``points`` rows, t increasing and spaced evenly in log t, the
    last row always, each row's d, |P| and energy error those of its diagnostics row."""
    t = np.concatenate([[0.0], np.cumsum(np.full(5000, 0.5))])
    d = 1e-6 * t**2
    com = np.stack([d, np.zeros_like(t), np.zeros_like(t)], axis=1)
    p = np.stack([np.zeros_like(t), 3e-7 * t, np.zeros_like(t)], axis=1)
    e0 = -2.0
    run = dict(t=t, com=com, momentum=p, e_kin=np.zeros_like(t), e_therm=np.zeros_like(t),
               e_pot=e0 * (1 + 1e-6 * t), n=1000, walk="phantom", kernel="stepwise",
               theta=0.5, seed=3)
    rows = drift.drift_series(run, points=50)
    assert 30 < len(rows) <= 50 and set(rows[0]) == set(drift.SERIES_COLUMNS)
    ts = np.array([r["t"] for r in rows])
    assert ts[0] == 0.5 and ts[-1] == t[-1] and np.all(np.diff(ts) > 0)
    # log-spaced: the late rows are far apart, the early ones dense (every row at first)
    assert ts[1] - ts[0] == 0.5 and ts[-1] - ts[-2] > 100
    i = np.searchsorted(t, ts)
    np.testing.assert_array_equal([r["d"] for r in rows], d[i])
    np.testing.assert_allclose([r["P"] for r in rows], 3e-7 * t[i], rtol=1e-12)
    np.testing.assert_allclose([r["dE"] for r in rows], 1e-6 * t[i], rtol=1e-9)
    assert rows[0]["walk"] == "phantom" and rows[0]["n"] == 1000 and rows[0]["seed"] == 3
    with pytest.raises(ValueError, match="points"):
        drift.drift_series(run, points=1)


def test_drift_group_runs_saves_and_reloads(tmp_path, phantom_batch):
    """run_group: phantom theta 0.5 drifts, theta 0 (direct sum) stays at round-off; the saved
    group is reloaded, not rerun."""
    g = drift.RunGroup(n=N_BATCH, t_end=T_BATCH, thetas=(0.0, 0.5))
    runs = drift.run_group(g, tmp_path, steps_per_chunk=STEPS, progress=False)
    rows = {r["theta"]: drift.run_summary(r) for r in runs}
    print(rows)
    assert rows[0.0]["F_max"] < 1e-17  # direct sum: sum m a ~ 1e-3 here, round-off
    assert rows[0.5]["F_max"] > 1e3 * rows[0.0]["F_max"]
    assert rows[0.5]["displacement"] > 1e3 * rows[0.0]["displacement"]
    again = drift.run_group(g, tmp_path, steps_per_chunk=STEPS, progress=False)
    np.testing.assert_array_equal(again[1]["com"], runs[1]["com"])
    assert again[1]["wall_s"] == runs[1]["wall_s"]


@pytest.mark.slow
def test_list_census_theta_zero_is_all_near_and_theta_saturates():
    """theta = 0: every leaf pair near, no far pair (direct summation). At N = 500 the smoothing
    criterion (5) (h ~ leaf size) decides: the lists are the same for theta 0.4 and 0.7
    (measured: 245 far pairs, 3834 of 4096 leaf pairs near)."""
    star = scenes.neutron_star(N_BATCH)
    rows = drift.list_census(star, [0.0, 0.4, 0.7])
    (_, far0, near0, total), (_, far4, near4, _), (_, far7, near7, _) = rows
    assert far0 == 0 and near0 == total
    assert (far4, near4) == (far7, near7) and 0 < far4 and near4 < total
