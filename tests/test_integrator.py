"""The jitted SPH leapfrog loop and the scenes: conservation, checkpoint/resume, diagnostics."""

import numpy as np
import pytest

import fmmjax
from fmmjax import scenes
from fmmjax.integrator import DIAGNOSTIC_NAMES

from _compile import optimised_compiles

N_STAR = 400
T_SHORT = 12.0  # ~0.4 dynamical times of the R = 10, M = 1 star (t_dyn = sqrt(R^3/GM) = 31.6)


def test_lane_emden_n1_is_sinc():
    xi, theta, mass = scenes.lane_emden(1.0)
    assert abs(xi[-1] - np.pi) < 1e-10
    np.testing.assert_allclose(theta[1:], np.sin(xi[1:]) / xi[1:], atol=1e-9)
    np.testing.assert_allclose(mass[-1], np.pi, rtol=1e-9)  # -xi^2 theta'(xi_1) = pi


def test_neutron_star_scene():
    ns = scenes.neutron_star(20000)
    assert ns.params.gamma == 2.0
    np.testing.assert_allclose(ns.params.K, 2 * 10.0**2 / np.pi, rtol=1e-10)
    np.testing.assert_allclose(ns.masses.sum(), 1.0)
    assert np.max(np.linalg.norm(ns.positions, axis=1)) < 10.0
    assert np.linalg.norm(ns.masses @ ns.positions) < 1e-14  # +-x pairs
    # mass inside R/2 is the n = 1 profile's (sin x - x cos x)/pi = 1/pi at x = pi/2; 10000
    # independent radii (+-x pairs share one): sigma = 0.0047, bound 3.2 sigma
    inside = np.mean(np.linalg.norm(ns.positions, axis=1) < 5.0)
    assert abs(inside - 1.0 / np.pi) < 0.015


@pytest.fixture(scope="module")
def mutual_run():
    """The module's SPH program (N_STAR, mutual walk, theta traced), compiled at XLA's default
    level: the relaxed star, the save times and the resume run it for hundreds of steps
    (measured, test_integrator.py alone on the 2-core EPYC: -O0 147 s, all at -O2 132 s; the
    relaxed star 50 -> 26 s)."""
    star = scenes.neutron_star(N_STAR)
    with optimised_compiles():
        return star, fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8,
                                     progress=False)


@pytest.mark.slow
def test_diagnostics_have_the_promised_fields(mutual_run):
    _, (state, diag) = mutual_run
    assert set(DIAGNOSTIC_NAMES) <= set(diag)
    steps = len(diag["t"])
    assert steps > 3 and np.all(np.diff(diag["t"]) > 0)
    assert diag["com"].shape == (steps, 3) and diag["e_kin"].shape == (steps,)
    np.testing.assert_allclose(diag["t"][-1], T_SHORT, rtol=1e-12)
    np.testing.assert_allclose(np.cumsum(diag["dt"][1:]), diag["t"][1:], rtol=1e-12)


@pytest.mark.slow
def test_mutual_walk_keeps_momentum_and_centre_of_mass(mutual_run):
    star, (state, diag) = mutual_run
    v = np.asarray(state.v)
    p_final = np.linalg.norm(star.masses @ v) / np.sum(star.masses * np.linalg.norm(v, axis=1))
    print("mutual: |P|/sum m|v| at t_end", p_final,
          "max |f|", np.linalg.norm(diag["net_force"], axis=1).max(),
          "COM shift", np.linalg.norm(diag["com"][-1] - diag["com"][0]))
    assert p_final < 1e-13
    # net force at the direct-summation floor: sum m |a| ~ M g ~ 1e-2 here, round-off 1e-16
    assert np.linalg.norm(diag["net_force"], axis=1).max() < 1e-16
    assert np.linalg.norm(diag["com"][-1] - diag["com"][0]) < 1e-14


@pytest.mark.slow
def test_phantom_walk_moves_the_centre_of_mass(mutual_run):
    star, (_, diag_mutual) = mutual_run
    _, diag = fmmjax.simulate(star, T_SHORT, walk="phantom", kernel="stepwise", theta=0.5,
                              steps_per_chunk=8, progress=False)
    f = np.linalg.norm(diag["net_force"], axis=1)
    f_mutual = np.linalg.norm(diag_mutual["net_force"], axis=1)
    assert np.median(f) > 1e6 * max(np.median(f_mutual), 1e-300)
    drift = np.linalg.norm(diag["com"][-1] - diag["com"][0])
    print("phantom: median |f|", np.median(f), "COM shift", drift)
    assert drift > 1e3 * max(np.linalg.norm(diag_mutual["com"][-1] - diag_mutual["com"][0]),
                             1e-18)


@pytest.mark.slow
def test_checkpoint_resume_gives_the_same_run(mutual_run, tmp_path, monkeypatch):
    star, (state, diag) = mutual_run
    path = tmp_path / "run.npz"
    fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                    checkpoint=path, max_chunks=1)
    state2, diag2 = fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8,
                                    progress=False, checkpoint=path)
    for k in DIAGNOSTIC_NAMES:
        np.testing.assert_array_equal(diag2[k], diag[k])
    np.testing.assert_array_equal(np.asarray(state2.x), np.asarray(state.x))
    # a checkpoint of another run (theta, walk, scene) is refused, never silently resumed
    for other in (dict(theta=0.3), dict(theta=0.5, walk="phantom")):
        with pytest.raises(ValueError, match="belongs to another run"):
            fmmjax.simulate(star, T_SHORT, steps_per_chunk=8, progress=False, checkpoint=path,
                            **other)
    with pytest.raises(ValueError, match="initial_state_sha256"):
        fmmjax.simulate(star.replace(positions=star.positions * 1.001), T_SHORT, theta=0.5,
                        steps_per_chunk=8, progress=False, checkpoint=path)
    # nor a checkpoint written by other fmmjax source code of the same version number
    from fmmjax import integrator

    monkeypatch.setattr(integrator, "source_sha256", lambda: "0" * 64)
    with pytest.raises(ValueError, match="fmmjax_source_sha256"):
        fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                        checkpoint=path)


@pytest.mark.slow
def test_save_times_write_phantom_dumps_and_survive_a_resume(mutual_run, tmp_path):
    """Dumps at the save times and at t_end, read back by sarracen (fmmjax.io.read_phantom);
    a run interrupted after its first chunk and resumed writes the same files as an
    uninterrupted run, and its steps land on the save times."""
    from fmmjax import io as fio

    star, (state_free, _) = mutual_run
    times = [0.0, 2.0, 7.5]
    seen = {}

    def writer(index, t, x, v, h):
        seen[index] = (t, np.array(x), np.array(v), np.array(h))

    state, diag = fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                                  save_times=times, dumps=writer)
    assert sorted(seen) == [0, 1, 2, 3]
    np.testing.assert_allclose([seen[i][0] for i in range(4)], times + [T_SHORT], rtol=1e-12)
    assert np.all(np.isin(times[1:], diag["t"]))  # steps were shortened to land on them
    np.testing.assert_array_equal(seen[3][1], np.asarray(state.x))
    # the shortened steps change the trajectory only at the integrator's error level
    assert np.max(np.abs(np.asarray(state.x) - np.asarray(state_free.x))) < 1e-2

    prefix = tmp_path / "star"
    path = tmp_path / "run.npz"
    fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                    save_times=times, dumps=prefix, checkpoint=path, max_chunks=2)
    # chunk 1 starts the run and stops at the save time t = 0; chunk 2 runs to t = 2
    assert sorted(p.name for p in tmp_path.glob("star_*")) == ["star_00000", "star_00001"]
    with pytest.raises(ValueError, match="save_times"):  # they are part of the run's identity
        fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                        save_times=[1.0], dumps=prefix, checkpoint=path)
    fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                    save_times=times, dumps=prefix, checkpoint=path)
    names = sorted(p.name for p in tmp_path.glob("star_*"))
    assert names == [f"star_{i:05d}" for i in range(4)]
    for i, name in enumerate(names):
        dump = fio.read_phantom(tmp_path / name)
        t, x, v, h = seen[i]
        assert dump.meta["time"] == t and dump.meta["ieos"] == 2
        np.testing.assert_array_equal(dump.positions, x)
        np.testing.assert_array_equal(dump.velocities, v)
        np.testing.assert_allclose(dump.h, h, rtol=6e-8)  # PHANTOM keeps h in 4-byte reals
        # u = K rho^(gamma - 1) / (gamma - 1) of the barotropic EOS: K comes back to round-off
        np.testing.assert_allclose(dump.params.K, star.params.K, rtol=1e-13)
        assert dump.meta["K_spread"]["rel_std"] < 1e-13
        assert dump.meta["units"]["G_is_one"] and dump.meta["units"]["udist"] == 1e5


def test_bad_save_times_raise_before_any_work(tmp_path):
    star = scenes.neutron_star(50)
    for times, match in (([1.0, 20.0], "in \\[0, t_end"), ([1.0, 1.0], "repeated"),
                         ([float("nan")], "finite"), ([-1.0], "in \\[0, t_end")):
        with pytest.raises(ValueError, match=match):
            fmmjax.simulate(star, 10.0, save_times=times, dumps=tmp_path / "s")
    with pytest.raises(ValueError, match="needs dumps"):
        fmmjax.simulate(star, 10.0, save_times=[1.0])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        fmmjax.simulate(star, 10.0, save_times=[1.0], dumps=tmp_path / "no" / "s")
    with pytest.raises(ValueError, match="not an SPH scene"):
        fmmjax.simulate(scenes.plummer(50).replace(h=np.full(50, 0.1)), 10.0,
                        dumps=tmp_path / "s")
    with pytest.raises(ValueError, match="one per scene"):
        fmmjax.integrator.simulate_batch([star, star], 10.0, dumps=tmp_path / "s")
    # one writer per scene, also from a generator (read once)
    writers = [lambda *a: None, lambda *a: None]
    times, got = fmmjax.integrator._save_plan([2.0, 1.0], (w for w in writers), 10.0,
                                              [star, star], "simulate_batch")
    assert times.tolist() == [1.0, 2.0] and got == writers
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_gravity_only_plummer_conserves_energy():
    pl = scenes.plummer(300, seed=3).replace(h=np.full(300, 0.05))
    _, diag = fmmjax.simulate(pl, 2.0, theta=0.3, order=4, steps_per_chunk=32, progress=False)
    e = diag["e_kin"] + diag["e_pot"]
    assert np.all(diag["e_therm"] == 0)
    assert np.max(np.abs(e - e[0])) / abs(e[0]) < 1e-3
    assert np.max(np.linalg.norm(diag["momentum"], axis=1)) < 1e-15


def test_bad_arguments():
    star = scenes.neutron_star(50)
    with pytest.raises(ValueError, match="t_end"):
        fmmjax.simulate(star, -1.0)
    with pytest.raises(ValueError, match="h"):
        fmmjax.simulate(scenes.plummer(50), 1.0)


@pytest.mark.slow
def test_relaxation_damps_and_keeps_the_centre_of_mass(mutual_run):
    star, (_, diag_free) = mutual_run
    relaxed, diag = fmmjax.integrator.relax(star, T_SHORT, damping=0.2, steps_per_chunk=8,
                                            progress=False)
    assert diag["e_kin"][-1] < 0.5 * diag_free["e_kin"][-1]
    np.testing.assert_allclose(relaxed.masses @ relaxed.positions, 0.0, atol=1e-15)
    assert np.linalg.norm(diag["com"][-1] - diag["com"][0]) < 1e-14
    assert np.all(relaxed.velocities == 0) and relaxed.damping == 0.0


T_DYN = float(np.sqrt(10.0**3 / 1.0))  # sqrt(R^3 / G M) = 31.6 for the R = 10, M = 1 star


@pytest.mark.slow
def test_relaxed_star_stays_in_equilibrium_and_conserves_energy():
    """Relax the N = 400 neutron star for 3 t_dyn (damping rate 1/t_dyn), then run it freely
    for 10 t_dyn (mutual walk, theta 0.5). Measured (this configuration): E drifts by 1.7e-3 of
    |E|; SPH density / sin(xi)/xi in radial shells r < 6 km: 0.91 (the kernel, h = 1.8-2.2 km
    against a = R/pi = 3.2 km, smooths the central peak), 6-8 km: 0.99; the 90%-mass radius moves
    by 0.17 km (h there: 2.8 km); the outermost particle sits 2.1 km inside R (about one h:
    the kernel support carries the density to R). Bounds below are these with margin."""
    from fmmjax import sph

    star = scenes.neutron_star(N_STAR)
    relaxed, _ = fmmjax.integrator.relax(star, 3 * T_DYN, steps_per_chunk=8, progress=False)
    state, diag = fmmjax.simulate(relaxed, 10 * T_DYN, theta=0.5, steps_per_chunk=8,
                                  progress=False)
    e = diag["e_kin"] + diag["e_therm"] + diag["e_pot"]
    energy_error = np.max(np.abs(e - e[0])) / abs(e[0])
    x = np.asarray(state.x)
    r = np.linalg.norm(x, axis=1)
    rho, h, _ = sph.density(x, relaxed.masses, np.asarray(state.h))
    rho, h = np.asarray(rho), np.asarray(h)
    xi = r / star.meta["a"]
    lane_emden = star.meta["rho_c"] * np.sinc(np.minimum(xi, np.pi) / np.pi)
    inner, outer = r < 6.0, (r >= 6.0) & (r < 8.0)
    ratio_inner = np.median(rho[inner] / lane_emden[inner])
    ratio_outer = np.median(rho[outer] / lane_emden[outer])
    r0 = np.linalg.norm(relaxed.positions, axis=1)
    r90_change = abs(np.quantile(r, 0.9) - np.quantile(r0, 0.9))
    h_outer = np.median(h[r > np.quantile(r, 0.9)])
    print(f"energy error {energy_error:.2e}; rho/LE inner {ratio_inner:.3f} outer "
          f"{ratio_outer:.3f}; r90 change {r90_change:.3f} (h {h_outer:.2f}); "
          f"R - r_max {10 - r.max():.2f}; steps {len(diag['t'])}")
    assert len(diag["t"]) > 100 and diag["t"][-1] == pytest.approx(10 * T_DYN)
    assert energy_error < 5e-3
    assert 0.85 < ratio_inner < 1.05 and 0.9 < ratio_outer < 1.1
    assert r90_change < 0.5 * h_outer
    assert 0 < 10.0 - r.max() < 1.5 * h_outer
    assert np.linalg.norm(diag["com"][-1] - diag["com"][0]) < 1e-13


def test_bad_run_arguments_raise_before_any_work():
    star = scenes.neutron_star(50)
    for t_end in (float("nan"), float("inf"), 0.0):
        with pytest.raises(ValueError, match="t_end"):
            fmmjax.simulate(star, t_end)
    with pytest.raises(ValueError, match="c_cour"):
        fmmjax.simulate(star, 1.0, c_cour=0.0)
    with pytest.raises(ValueError, match="c_force"):
        fmmjax.integrator.simulate_batch([star], 1.0, c_force=float("nan"))


@pytest.mark.parametrize("failure", ["nan", "stall"])
def test_a_chunk_that_breaks_or_stalls_raises(monkeypatch, failure):
    """A NaN (or a zero dt that stops t) from a chunk must raise, not loop forever. The compiled
    step is replaced by a stand-in that produces the failure, so nothing is compiled."""
    import jax.numpy as jnp

    from fmmjax import integrator
    from fmmjax.capacity import Problems

    star = scenes.neutron_star(50)

    def fake_chunk(state, m, theta, params, damping, t_end, start=False, factors=None, *, cfg,
                   steps):
        # the first chunk starts the run and advances; the next one fails
        state = state._replace(dt=jnp.ones(()))
        if bool(start):
            state = state._replace(t=state.t + 1.0)
        elif failure == "nan":
            state = state._replace(t=state.t + 1.0, x=state.x * jnp.nan)
        diag = {k: jnp.zeros((steps, 3) if k in ("com", "com_velocity", "momentum", "net_force")
                             else (steps,)) for k in DIAGNOSTIC_NAMES}
        return state, diag, Problems.none()

    monkeypatch.setattr(integrator, "run_chunk", fake_chunk)
    with pytest.raises(RuntimeError, match="non-finite" if failure == "nan" else "did not advance"):
        integrator.simulate(star, 10.0, steps_per_chunk=4, progress=False)


@pytest.mark.slow
def test_angular_momentum_is_kept_at_theta_zero_and_leaks_through_the_tree():
    """The rotating star (rigid rotation, omega 0.3): pairwise central forces (theta = 0, SPH)
    and the global-step leapfrog keep L at round-off; the mutual walk's truncated cell forces
    are not central, so L leaks although P stays at round-off -- unless angular=True makes each
    far pair's forces the gradient of its pair energy. The mutual_run program (theta is
    traced) for theta 0 and 0.5."""
    star = scenes.rotating_star(N_STAR)
    x, v, m = star.positions, star.velocities, star.masses
    l0 = m @ np.cross(x, v)
    rate = 0.3 * np.sqrt(1.0 / 10.0**3)
    np.testing.assert_allclose(l0[2], rate * np.sum(m * (x[:, 0] ** 2 + x[:, 1] ** 2)),
                               rtol=1e-13)
    assert np.linalg.norm(m @ v) < 1e-15
    leaks = {}
    for theta in (0.0, 0.5):
        _, d = fmmjax.simulate(star, T_SHORT, theta=theta, steps_per_chunk=8, progress=False)
        dl = np.linalg.norm(d["angular_momentum"] - d["angular_momentum"][0], axis=1).max()
        leaks[theta] = dl / np.linalg.norm(l0)
        assert np.linalg.norm(d["momentum"], axis=1).max() < 1e-15
    # the angular-momentum-conserving far field (one more program)
    _, d = fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                           angular=True)
    leaks["angular"] = np.linalg.norm(d["angular_momentum"] - d["angular_momentum"][0],
                                      axis=1).max() / np.linalg.norm(l0)
    assert leaks[0.0] < 1e-13 < 1e-9 < leaks[0.5]
    assert leaks["angular"] < 1e-13
    with pytest.raises(ValueError, match="omega"):
        scenes.rotating_star(10, omega=-1.0)
