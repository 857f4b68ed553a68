"""The jitted SPH leapfrog loop and the scenes: conservation, checkpoint/resume, diagnostics."""

import numpy as np
import pytest

import fmmjax
from fmmjax import scenes
from fmmjax.integrator import DIAGNOSTIC_NAMES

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
    star = scenes.neutron_star(N_STAR)
    return star, fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False)


def test_diagnostics_have_the_promised_fields(mutual_run):
    _, (state, diag) = mutual_run
    assert set(DIAGNOSTIC_NAMES) <= set(diag)
    steps = len(diag["t"])
    assert steps > 3 and np.all(np.diff(diag["t"]) > 0)
    assert diag["com"].shape == (steps, 3) and diag["e_kin"].shape == (steps,)
    np.testing.assert_allclose(diag["t"][-1], T_SHORT, rtol=1e-12)
    np.testing.assert_allclose(np.cumsum(diag["dt"][1:]), diag["t"][1:], rtol=1e-12)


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


def test_checkpoint_resume_gives_the_same_run(mutual_run, tmp_path):
    star, (state, diag) = mutual_run
    path = tmp_path / "run.npz"
    fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                    checkpoint=path, max_chunks=1)
    state2, diag2 = fmmjax.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8,
                                    progress=False, checkpoint=path)
    for k in DIAGNOSTIC_NAMES:
        np.testing.assert_array_equal(diag2[k], diag[k])
    np.testing.assert_array_equal(np.asarray(state2.x), np.asarray(state.x))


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


def test_relaxation_damps_and_keeps_the_centre_of_mass(mutual_run):
    star, (_, diag_free) = mutual_run
    relaxed, diag = fmmjax.integrator.relax(star, T_SHORT, damping=0.2, steps_per_chunk=8,
                                            progress=False)
    assert diag["e_kin"][-1] < 0.5 * diag_free["e_kin"][-1]
    np.testing.assert_allclose(relaxed.masses @ relaxed.positions, 0.0, atol=1e-15)
    assert np.linalg.norm(diag["com"][-1] - diag["com"][0]) < 1e-14
    assert np.all(relaxed.velocities == 0) and relaxed.damping == 0.0
