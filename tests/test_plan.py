"""fmmjax.plan: settings from an error target, checked against an exact sum on particles the
plan never saw."""

import numpy as np
import pytest

import fmmjax
from fmmjax import scenes

N = 1500
THETAS = (0.8, 0.6, 0.45, 0.3)


@pytest.fixture(scope="module")
def plummer():
    x, _ = scenes.plummer_positions(N, 3)
    m = np.full(N, 1.0 / N)
    acc, _ = fmmjax.direct_gravity(x, m)
    return x, m, np.asarray(acc)


def p99(acc, exact, idx):
    e = np.linalg.norm(np.asarray(acc)[idx] - exact[idx], axis=1) / np.linalg.norm(exact[idx],
                                                                                   axis=1)
    return float(np.quantile(e, 0.99))


@pytest.mark.parametrize("err_tol", [2e-2, 4e-3])
def test_plan_meets_its_target_on_particles_it_never_sampled(plummer, err_tol):
    x, m, exact = plummer
    pl = fmmjax.plan(x, m, err_tol=err_tol, orders=(3,), thetas=THETAS, leaf_sizes=(10,),
                     sample=400, seed=1)
    assert pl.error <= err_tol and pl.held_out_error <= err_tol
    acc, phi = pl(x, m)
    direct_acc, direct_phi = fmmjax.gravity(x, m, **pl.settings)
    np.testing.assert_array_equal(np.asarray(acc), np.asarray(direct_acc))
    rng = np.random.default_rng(1)
    sampled = rng.choice(N, size=400, replace=False)  # the plan's own draw
    unseen = np.setdiff1d(np.arange(N), sampled)
    assert p99(acc, exact, unseen) <= err_tol
    # the scan stops at the first theta that met the target: every wider theta failed it
    tried = [r for r in pl.candidates if r["order"] == pl.order]
    assert tried[-1]["met"] and tried[-1]["theta"] == pl.theta
    assert not any(r["met"] for r in tried[:-1])
    assert [r["theta"] for r in tried] == sorted(THETAS, reverse=True)[:len(tried)]
    assert "p99" in pl.describe()


def test_plan_tries_the_cell_body_pairs_at_a_lower_order(plummer):
    """body_orders: each order also with its cell-body pairs at each lower body order (the
    order itself is the None candidate, not tried twice); the plan's settings carry the
    choice; bad body orders are refused before any work. The p = 3 program of the tests
    above."""
    x, m, exact = plummer
    pl = fmmjax.plan(x, m, err_tol=2e-2, orders=(3,), thetas=THETAS, leaf_sizes=(10,),
                     body_orders=(None, 2, 3), sample=400, seed=1)
    assert {r["body_order"] for r in pl.candidates} == {None, 2}
    assert pl.settings["body_order"] == pl.body_order
    acc, _ = pl(x, m)
    np.testing.assert_array_equal(np.asarray(acc),
                                  np.asarray(fmmjax.gravity(x, m, **pl.settings)[0]))
    for bad in (dict(body_orders=(4,)), dict(body_orders=()),
                dict(body_orders=(2,), walk="phantom")):
        with pytest.raises(ValueError, match="body_order"):
            fmmjax.plan(x, m, orders=(3,), thetas=THETAS, leaf_sizes=(10,), **bad)


def test_a_stricter_target_never_buys_a_wider_theta(plummer):
    x, m, _ = plummer
    loose = fmmjax.plan(x, m, err_tol=2e-2, orders=(3,), thetas=THETAS, leaf_sizes=(10,),
                        sample=400, seed=1)
    strict = fmmjax.plan(x, m, err_tol=4e-3, orders=(3,), thetas=THETAS, leaf_sizes=(10,),
                         sample=400, seed=1)
    assert strict.theta < loose.theta


def test_plan_says_when_no_setting_reaches_the_target_and_checks_input(plummer):
    x, m, _ = plummer
    with pytest.raises(RuntimeError, match="no candidate reached"):
        fmmjax.plan(x, m, err_tol=1e-9, orders=(3,), thetas=(0.9,), leaf_sizes=(10,),
                    sample=64)
    for bad in (dict(err_tol=0.0), dict(err_tol=float("nan")), dict(quantile=1.0),
                dict(walk="octree"), dict(orders=()), dict(thetas=(1.5,)),
                dict(leaf_sizes=(0,)), dict(sample=1)):
        with pytest.raises(ValueError):
            fmmjax.plan(x, m, **bad)
    with pytest.raises(ValueError):
        fmmjax.plan(x[:, :2], m)
