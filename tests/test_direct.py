"""The reference direct summation: Newtonian and M4-softened, against numpy brute force;
block-size invariance; antisymmetric pair forces (momentum at round-off); gradient = -m a."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax.direct import direct_gravity
from fmmjax.green import spline_force_kernel, spline_potential_kernel

RNG = np.random.default_rng(2)
N = 61
POS = RNG.normal(size=(N, 3))
MASS = RNG.uniform(0.5, 1.5, N)
H = RNG.uniform(0.2, 0.6, N)


def brute(pos, m, h):
    """Every pair (i, j != i) summed in numpy, the spline kernels evaluated once on the whole
    (N, N) matrix of r / h (a Python double loop of scalar jnp calls took 40 s)."""
    d = pos[:, None, :] - pos[None, :, :]
    r = np.linalg.norm(d, axis=-1)
    np.fill_diagonal(r, 1.0)  # the i = j term is masked below
    if h is None:
        g, p = 1 / r**3, -1 / r
    else:
        hi, hj = h[:, None], h[None, :]
        fi = np.asarray(spline_force_kernel(jnp.asarray(r / hi))) / hi**2
        fj = np.asarray(spline_force_kernel(jnp.asarray(r / hj))) / hj**2
        pi = np.asarray(spline_potential_kernel(jnp.asarray(r / hi))) / hi
        pj = np.asarray(spline_potential_kernel(jnp.asarray(r / hj))) / hj
        g, p = 0.5 * (fi + fj) / r, 0.5 * (pi + pj)
    off = ~np.eye(len(m), dtype=bool)
    w = np.where(off, m[None, :], 0.0)
    acc = -np.einsum("ij,ij,ijk->ik", w, g, d)
    phi = np.sum(w * p, axis=1)
    return acc, phi


@pytest.mark.parametrize("softened", [False, True])
def test_matches_brute_force(softened):
    h = H if softened else None
    acc, phi = direct_gravity(POS, MASS, h, block=16)
    ref_acc, ref_phi = brute(POS, MASS, h)
    np.testing.assert_allclose(acc, ref_acc, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(phi, ref_phi, rtol=1e-12)
    resid = np.linalg.norm(MASS @ np.asarray(acc)) / np.sum(MASS * np.linalg.norm(acc, axis=1))
    assert resid < 1e-15
    acc2, phi2 = direct_gravity(POS, MASS, h, block=N)
    # another block size sums in another order: equal to the round-off of the sum, whose terms
    # are as large as the largest force (a component that cancels to 0.07 of forces ~10 moved
    # by 1e-14 on an AVX2 CPU: 1.5e-13 of itself)
    np.testing.assert_allclose(acc2, acc, rtol=1e-13, atol=1e-14 * np.max(np.abs(acc)))


def test_gradient_of_energy_is_force():
    pos, m, h = jnp.asarray(POS), jnp.asarray(MASS), jnp.asarray(H)
    energy = lambda x: 0.5 * m @ direct_gravity(x, m, h)[1]  # noqa: E731
    acc, _ = direct_gravity(pos, m, h)
    np.testing.assert_allclose(-jax.grad(energy)(pos) / m[:, None], acc, rtol=1e-10, atol=1e-12)


def test_float32_and_far_softening_is_newtonian():
    acc32, _ = direct_gravity(POS.astype(np.float32), MASS.astype(np.float32))
    assert acc32.dtype == jnp.float32
    acc64, _ = direct_gravity(POS, MASS)
    assert float(jnp.max(jnp.abs(acc32 - acc64)) / jnp.max(jnp.abs(acc64))) < 1e-5
    tiny = direct_gravity(POS, MASS, 1e-6)[0]
    np.testing.assert_allclose(tiny, acc64, rtol=1e-12)


@pytest.mark.parametrize("args,match", [
    ((np.array([[0.0, 0, 0], [np.inf, 0, 0]]), np.ones(2)), "NaN or inf"),
    ((np.zeros((2, 3)), np.array([1.0, -1.0])), "masses"),
    ((np.zeros((3, 3)), np.ones(2)), "match"),
    ((np.zeros((2, 3)), np.ones(2), -np.ones(2)), "h must"),
])
def test_direct_gravity_rejects_bad_input(args, match):
    with pytest.raises((ValueError, TypeError), match=match):
        direct_gravity(*args)


@pytest.mark.slow
def test_gravity_gradient_in_masses_only():
    """Value checks skip traced arrays: grad with respect to the masses alone works, and at
    theta = 0 (every pair near: direct summation) equals the direct sum's gradient. The scene,
    h, walk and capacity of notebook 04's tree-code gradient at theta 0.5: theta is traced, so
    these are the notebook's compiled programs, which whichever of the two runs second finds
    in the suite's compilation cache. (Without the capacity theta 0 would start from 8 times
    the room, ``solver.theta_room``: another program. At N = 300 every leaf pair fits in the
    theta-0.5 start.)"""
    from fmmjax import gravity
    from fmmjax.scenes import plummer
    from fmmjax.solver import DEFAULT_LEAF_SIZE, default_capacity

    s = plummer(300, seed=2)
    pos, m = jnp.asarray(s.positions), jnp.asarray(s.masses)
    h = jnp.full(300, 0.05)
    cap = default_capacity("mutual", 300, DEFAULT_LEAF_SIZE, 0.5)
    g = jax.grad(lambda mm: 0.5 * jnp.sum(mm * direct_gravity(pos, mm, h)[1]))(m)
    g2 = jax.grad(lambda mm: 0.5 * jnp.sum(mm * gravity(pos, mm, h, theta=0.0, walk="mutual",
                                                         capacity=cap)[1]))(m)
    np.testing.assert_allclose(g2, g, rtol=1e-12)


def test_pair_kernel_to_ulps_and_finite_gradient_at_contact():
    """1/r is formed as sqrt(r^2) / r^2 (XLA's float64 rsqrt is 3x slower): within 2 ulp of
    numpy's 1/r, and a masked r = 0 pair leaves the gradient finite (sqrt'(0) = inf must not
    reach it)."""
    from fmmjax.direct import pair_interaction_r2

    r2 = jnp.asarray(np.concatenate([[0.0], RNG.uniform(1e-6, 1e6, 999)]))
    g, phi = jax.jit(pair_interaction_r2)(r2)
    r = np.sqrt(np.asarray(r2[1:]))
    np.testing.assert_allclose(phi[1:], -1 / r, rtol=4.5e-16, atol=0)
    np.testing.assert_allclose(g[1:], 1 / r**3, rtol=9e-16, atol=0)
    assert g[0] == 0 and phi[0] == 0
    w = jnp.where(r2 > 0, 1.0, 0.0)
    for h in (None, jnp.full(r2.shape, 0.3)):
        grad = jax.grad(lambda x: jnp.sum(w * sum(pair_interaction_r2(x, h, h))))(r2)
        assert bool(jnp.all(jnp.isfinite(grad)))
