"""fmmjax.metrics on hand-made cases with known answers: relative force errors and their
summary, momentum and torque residuals, the potential's relative L2 error."""
import math

import numpy as np
import pytest

from fmmjax import metrics


def test_relative_errors_and_summary_known_answers():
    exact = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, -4.0], [3.0, 4.0, 0]])
    acc = exact.copy()
    acc[0, 0] = 1.01  # 1 %
    acc[1, 0] = 0.1  # 0.1 / 2 = 5 %
    acc[3] *= 0.5  # 50 %
    e = metrics.relative_force_errors(acc, exact)
    np.testing.assert_allclose(e, [0.01, 0.05, 0.0, 0.5], rtol=1e-13)
    s = metrics.error_summary(e)
    assert s["median"] == pytest.approx(0.03) and s["max"] == pytest.approx(0.5)
    assert s["p99"] == pytest.approx(0.05 + 0.97 * 0.45)  # linear between 0.05 and 0.5


def test_residuals_and_potential_error_known_answers():
    m = np.array([1.0, 2.0])
    balanced = np.array([[2.0, 0, 0], [-1.0, 0, 0]])  # sum m a = 0
    assert metrics.momentum_residual(m, balanced) == 0.0
    pushed = np.array([[1.0, 0, 0], [1.0, 0, 0]])  # |sum m a| = 3 = sum m |a|
    assert metrics.momentum_residual(m, pushed) == pytest.approx(1.0)
    assert metrics.momentum_residual(m, np.zeros((2, 3))) == 0.0
    x = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    radial = -x  # central forces: no torque
    assert metrics.torque_residual(x, m, radial) == 0.0
    tangential = np.array([[0, 1.0, 0], [-1.0, 0, 0]])  # both turn about +z
    assert metrics.torque_residual(x, m, tangential) == pytest.approx(1.0)
    phi_exact = np.array([3.0, 4.0])
    assert metrics.potential_rel_l2(phi_exact * 1.01, phi_exact) == pytest.approx(0.01)
    stats = metrics.force_error_stats(pushed * 1.01, phi_exact * 0.99, m, pushed, phi_exact)
    assert stats["med_err"] == pytest.approx(0.01) and stats["rms_err"] == pytest.approx(0.01)
    assert stats["pot_err"] == pytest.approx(0.01) and stats["momentum"] == pytest.approx(1.0)
    alone = metrics.force_error_stats(pushed, None, m, None, None)
    assert math.isnan(alone["p99_err"]) and alone["momentum"] == pytest.approx(1.0)
