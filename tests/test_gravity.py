"""fmmjax.gravity with the mutual walk: direct summation at theta = 0, momentum at round-off,
errors falling with theta and p, overflow handling, bad input, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax.direct import direct_gravity
from fmmjax.gravity import gravity, mutual_gravity
from fmmjax.kernels import get_kernel
from fmmjax.walks import WalkCapacity


def uniform_cube(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n, 3)), rng.uniform(0.5, 1.5, n) / n


def plummer(n, seed=1):
    rng = np.random.default_rng(seed)
    u = rng.uniform(1e-6, 1 - 1e-3, n)
    r = 1.0 / np.sqrt(u ** (-2.0 / 3.0) - 1.0)
    v = rng.normal(size=(n, 3))
    return r[:, None] * v / np.linalg.norm(v, axis=1, keepdims=True), np.full(n, 1.0 / n)


def polytrope_n1(n, radius=10.0, seed=2):
    """Equal-mass particles stretch-mapped to the n = 1 profile rho ~ sin(xi)/xi (xi = pi r/R)."""
    rng = np.random.default_rng(seed)
    xi = np.linspace(0, np.pi, 4001)
    mass_profile = np.sin(xi) - xi * np.cos(xi)  # enclosed mass ~ sin xi - xi cos xi
    r = np.interp(rng.uniform(0, mass_profile[-1], n), mass_profile, xi) * radius / np.pi
    v = rng.normal(size=(n, 3))
    return r[:, None] * v / np.linalg.norm(v, axis=1, keepdims=True), np.full(n, 1.0 / n)


# one capacity for the tests that must not overflow, so equal N and kernel share a compile
ROOMY = WalkCapacity(160, 160, 160)


def rel_errors(acc, ref):
    return np.linalg.norm(np.asarray(acc) - ref, axis=1) / np.linalg.norm(ref, axis=1)


def momentum_residual(m, acc):
    acc = np.asarray(acc)
    return np.linalg.norm(m @ acc) / np.sum(m * np.linalg.norm(acc, axis=1))


@pytest.mark.parametrize("n", [1, 2, 3, 7, 37, 131])
@pytest.mark.parametrize("softened", [False, True])
def test_theta_zero_is_direct_summation(n, softened):
    pos, m = uniform_cube(n, seed=n)
    h = np.full(n, 0.3) if softened else None
    acc, phi = gravity(pos, m, h, theta=0.0)
    ref_acc, ref_phi = direct_gravity(pos, m, h)
    scale = max(float(np.max(np.linalg.norm(ref_acc, axis=1))), 1e-300)
    assert float(np.max(np.abs(np.asarray(acc) - ref_acc))) <= 1e-13 * scale
    np.testing.assert_allclose(phi, ref_phi, rtol=1e-13, atol=1e-300)


@pytest.mark.parametrize("kernel", ["symmetric", "stepwise"])
@pytest.mark.parametrize("dist", [uniform_cube, plummer, polytrope_n1],
                         ids=["cube", "plummer", "polytrope"])
def test_mutual_momentum_at_round_off(kernel, dist):
    pos, m = dist(10000)
    acc, _ = gravity(pos, m, theta=0.5, kernel=kernel, order=3, capacity=ROOMY)
    assert momentum_residual(m, acc) < 1e-14


def test_errors_fall_with_theta_and_order():
    pos, m = plummer(2000, seed=4)
    ref, _ = direct_gravity(pos, m)
    p99 = {}
    for order in (2, 4):
        for theta in (0.3, 0.6):
            acc, _ = gravity(pos, m, theta=theta, order=order, capacity=ROOMY)
            p99[order, theta] = np.percentile(rel_errors(acc, ref), 99)
    assert p99[2, 0.3] < p99[2, 0.6] and p99[4, 0.3] < p99[4, 0.6]
    assert p99[4, 0.3] < p99[2, 0.3] and p99[4, 0.6] < p99[2, 0.6]
    assert p99[4, 0.3] < 1e-4


def test_overflow_is_detected_and_redone():
    pos, m = uniform_cube(600, seed=9)
    tiny = WalkCapacity(6, 6, 6)
    *_, needed, overflow = mutual_gravity(jnp.asarray(pos), jnp.asarray(m), None, 0.5,
                                          kernel=get_kernel("symmetric", 3), leaf_size=10,
                                          capacity=tiny)
    assert bool(overflow) and float(needed) > 1
    acc_retry, _ = gravity(pos, m, theta=0.5, capacity=tiny)
    acc_default, _ = gravity(pos, m, theta=0.5, capacity=ROOMY)
    np.testing.assert_allclose(acc_retry, acc_default, rtol=1e-12, atol=1e-14)


def test_under_outer_jit_and_gradient_of_energy():
    pos, m = uniform_cube(200, seed=3)
    pos, m = jnp.asarray(pos), jnp.asarray(m)
    f = jax.jit(lambda x: gravity(x, m, theta=0.4, order=3, capacity=ROOMY))
    acc, phi = f(pos)
    acc2, _ = gravity(pos, m, theta=0.4, order=3, capacity=ROOMY)
    np.testing.assert_allclose(acc, acc2, rtol=1e-13, atol=1e-15)
    energy = lambda x: 0.5 * m @ gravity(x, m, theta=0.4, order=3, capacity=ROOMY)[1]  # noqa: E731
    g = jax.grad(energy)(pos)
    err = rel_errors(-g / m[:, None], np.asarray(acc))
    ref, _ = direct_gravity(pos, m)
    force_err = rel_errors(acc, np.asarray(ref))
    assert np.median(err) < 10 * np.median(force_err) + 1e-12


@pytest.mark.parametrize("args,match", [
    ((np.array([[0.0, 0, 0], [np.nan, 0, 0]]), np.ones(2)), "NaN"),
    ((np.zeros((2, 3)), np.array([1.0, -1.0])), "masses"),
    ((np.zeros((2, 2)), np.ones(2)), "shape"),
    ((np.zeros((3, 3)), np.ones(2)), "match"),
    ((np.zeros((2, 3), dtype=np.int32), np.ones(2)), "floating"),
])
def test_bad_input(args, match):
    with pytest.raises((ValueError, TypeError), match=match):
        gravity(*args)


def test_bad_theta_and_h():
    pos, m = uniform_cube(5)
    with pytest.raises(ValueError, match="theta"):
        gravity(pos, m, theta=1.5)
    with pytest.raises(ValueError, match="h"):
        gravity(pos, m, h=-np.ones(5))
    with pytest.raises(NotImplementedError):
        gravity(pos, m, walk="phantom")
