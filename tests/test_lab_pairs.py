"""Section 4: the asymmetric pair of Fig. 2 leaves a net force (eq. 32-34).

The measurement is checked against two predictions: the paper's eq. (33) and an independent
leading-order term (the first source multipole of beta that the kernel drops). The paper's claim
that the total-order p = 3 series would make the residual vanish (end of section 4, section 7)
is *not* assumed: the p = 3 residual is measured and compared with the same prediction.
"""
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax.kernels import stepwise_kernel, symmetric_kernel
from fmmjax.lab.pair_report import log_slope
from fmmjax.lab.pairs import dropped_source_order, fig2_configuration, fig2_eq33

from _shared import fig2_fn, leading_fn

R = 10.0


@pytest.mark.parametrize("angle", [0.0, 0.6, 1.2, np.pi / 2])
@pytest.mark.parametrize("mass_ratio", [0.2, 0.5, 0.9])
def test_eq33_is_the_octupole_leading_term(angle, mass_ratio):
    c = fig2_configuration(0.3, R, angle=angle, mass_ratio=mass_ratio)
    lead = leading_fn(stepwise_kernel())(c)
    np.testing.assert_allclose(fig2_eq33(c), lead, rtol=1e-10,
                               atol=1e-12 * float(jnp.linalg.norm(lead)))


@pytest.mark.parametrize("kernel", [stepwise_kernel(), symmetric_kernel(3)],
                         ids=["stepwise", "p3"])
def test_measured_over_eq33_tends_to_one(kernel):
    ls = [0.8, 0.4, 0.2, 0.1, 0.05]
    meas, pred = [], []
    for l in ls:
        c = fig2_configuration(l, R)
        f = fig2_fn(kernel)(c)
        meas.append(float(jnp.linalg.norm(f)))
        pred.append(float(jnp.linalg.norm(fig2_eq33(c))))
        assert float(f[2]) == 0.0  # F_3 vanishes: everything lies in one plane
    dev = np.abs(np.array(meas) / np.array(pred) - 1)
    assert np.all(np.diff(dev) < 0) and dev[-1] < 0.01
    # the deviation is the next order: linear in l / r
    assert abs(log_slope(ls, dev) - 1.0) < 0.05
    assert abs(log_slope(ls, meas) - 3.0) < 0.1
    rs = [5.0, 10.0, 20.0, 40.0, 80.0]
    f_r = [float(jnp.linalg.norm(fig2_fn(kernel)(fig2_configuration(0.4, r)))) for r in rs]
    assert abs(log_slope(rs, f_r) + 5.0) < 0.1


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5, pytest.param(6, marks=pytest.mark.slow)])
def test_symmetric_residual_follows_first_dropped_multipole(order):
    """Residual of order l^q / r^(q+2), q = max(p, 2): it falls with p but does not vanish."""
    kernel = symmetric_kernel(order)
    q = dropped_source_order(kernel)
    assert q == max(order, 2)
    c = fig2_configuration(0.2, R)
    meas = float(jnp.linalg.norm(fig2_fn(kernel)(c)))
    pred = float(jnp.linalg.norm(leading_fn(kernel)(c)))
    assert abs(meas / pred - 1) < 0.05
    assert meas > 1e4 * 1e-16 * (1.0 / R**2)  # far above round-off of the pair force
    ls = [0.8, 0.4, 0.2]
    f_l = [float(jnp.linalg.norm(fig2_fn(kernel)(fig2_configuration(l, R)))) for l in ls]
    assert abs(log_slope(ls, f_l) - q) < 0.15


def test_p3_does_not_cancel_the_residual():
    """Against the paper's sentence: with point-like cells the p = 3 residual equals the
    stepwise one to round-off. With an extended alpha the stepwise residual is unchanged at
    leading order, while p = 3 gains a term of alpha's quadrupole times beta's quadrupole,
    (|n|, |m|) = (2, 2), which p = 3 drops and the stepwise kernel keeps: ~ s_alpha^2 l^2 / r^6."""
    c = fig2_configuration(0.4, R)
    step = fig2_fn(stepwise_kernel())(c)
    p3 = fig2_fn(symmetric_kernel(3))(c)
    np.testing.assert_allclose(p3, step, rtol=1e-12)
    base = float(jnp.linalg.norm(fig2_eq33(c)))
    sizes = [0.1, 0.2, 0.4]
    excess_p3 = []
    for size in sizes:
        ce = fig2_configuration(0.4, R, alpha_size=size)
        step_e = float(jnp.linalg.norm(fig2_fn(stepwise_kernel())(ce)))
        p3_e = float(jnp.linalg.norm(fig2_fn(symmetric_kernel(3))(ce)))
        assert abs(step_e / float(jnp.linalg.norm(step)) - 1) < 0.01
        excess_p3.append(p3_e / base - float(jnp.linalg.norm(p3)) / base)
    assert all(e > 0 for e in excess_p3)
    assert abs(log_slope(sizes, excess_p3) - 2.0) < 0.15
