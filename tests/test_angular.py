"""The angular-momentum-conserving mutual walk (``angular=True``): each far pair's forces are
the gradient of its truncated pair energy, so the torque of every cell pair cancels at any
order (hypothesis, random cell pairs) and whole trees keep the net torque at round-off."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmmjax import gravity, scenes
from fmmjax.direct import direct_gravity
from fmmjax.expansion import centre_of_mass, p2m
from fmmjax.kernels import angular_corrections, get_kernel, pair_energy
from fmmjax.lab.pairs import random_cluster_pair
from fmmjax.metrics import momentum_residual, relative_force_errors, torque_residual


@functools.lru_cache(maxsize=None)
def corrected_pair(order: int):
    """jit: (pos_a, m_a, pos_b, m_b) -> forces on A's and B's particles, L2P + correction."""
    kernel = get_kernel("symmetric", order)

    def forces(pa, ma, pb, mb):
        za, zb = centre_of_mass(pa, ma), centre_of_mass(pb, mb)
        mom_a, mom_b = kernel.p2m(pa, ma, za), kernel.p2m(pb, mb, zb)
        la = kernel.m2l(kernel.derivatives(za - zb), mom_b)
        lb = kernel.m2l(kernel.derivatives(zb - za), mom_a)
        acc_a = jax.vmap(lambda y: kernel.l2p(la, y)[0])(pa - za)
        acc_b = jax.vmap(lambda y: kernel.l2p(lb, y)[0])(pb - zb)
        c_a, c_b = angular_corrections(kernel, za, mom_a, zb, mom_b)
        return (ma[:, None] * (acc_a + c_a), mb[:, None] * (acc_b + c_b),
                ma[:, None] * acc_a, mb[:, None] * acc_b)

    return jax.jit(forces)


def torque(positions, forces):
    return np.sum(np.cross(positions, forces), axis=0)


@settings(max_examples=10, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), separation=st.floats(2.5, 30.0),
       shift=st.floats(-50.0, 50.0), order=st.sampled_from([2, 3]))
def test_every_cell_pair_cancels_its_torque(seed, separation, shift, order):
    """Random clusters (8 + 8 particles, unequal masses), any separation and origin: net
    force and net torque of the corrected pair at float64 round-off, where the plain pair's
    torque is the truncation error."""
    pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(seed), 8, 8, separation)
    offset = jnp.array([shift, -0.5 * shift, 0.3 * shift])
    pa, pb = pa + offset, pb + offset
    fa, fb, plain_a, plain_b = (np.asarray(f) for f in corrected_pair(order)(pa, ma, pb, mb))
    pa, pb = np.asarray(pa), np.asarray(pb)
    scale_f = np.abs(fa).sum() + np.abs(fb).sum()
    scale_t = (np.linalg.norm(pa, axis=1) * np.linalg.norm(fa, axis=1)).sum() + (
        np.linalg.norm(pb, axis=1) * np.linalg.norm(fb, axis=1)).sum()
    assert np.linalg.norm(fa.sum(0) + fb.sum(0)) < 1e-14 * scale_f
    assert np.linalg.norm(torque(pa, fa) + torque(pb, fb)) < 1e-14 * scale_t
    plain = np.linalg.norm(torque(pa, plain_a) + torque(pb, plain_b))
    assert plain > 1e3 * np.linalg.norm(torque(pa, fa) + torque(pb, fb))


def test_the_pair_energy_is_the_same_from_either_side_for_the_symmetric_kernel_only():
    pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(1), 8, 8, 4.0)
    za, zb = centre_of_mass(pa, ma), centre_of_mass(pb, mb)
    for name, order, same in (("symmetric", 3, True), ("stepwise", 3, False)):
        k = get_kernel(name, order)
        def full(pos, m, z):  # receiver moments to the local order (stepwise: 3 > 2)
            return p2m(pos, m, z, k.local_order)

        e_a = pair_energy(k, za, full(pa, ma, za), zb, k.p2m(pb, mb, zb))
        e_b = pair_energy(k, zb, full(pb, mb, zb), za, k.p2m(pa, ma, za))
        assert (abs(float(e_a - e_b)) < 1e-13 * abs(float(e_a))) == same, name


@pytest.fixture(scope="module")
def offset_plummer():
    pos, m = scenes.plummer_positions(500, 2)
    x = jnp.asarray(np.asarray(pos) + np.array([3.0, -1.0, 2.0]))  # torque about the origin
    m = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, 500))
    return x, m, direct_gravity(x, m, None)[0]


def test_whole_tree_keeps_the_torque_at_round_off(offset_plummer):
    """Measured (Plummer N = 500 offset from the origin, theta 0.6, p 3): torque residual
    1.5e-5 -> 7.9e-17, p99 force error 4.4e-3 -> 3.6e-3, momentum 1e-16 either way."""
    x, m, exact = offset_plummer
    plain, _ = gravity(x, m, None, theta=0.6, order=3)
    conserving, _ = gravity(x, m, None, theta=0.6, order=3, angular=True)
    assert torque_residual(x, m, conserving) < 1e-14 < 1e-8 < torque_residual(x, m, plain)
    assert momentum_residual(m, conserving) < 1e-15
    p99 = [np.percentile(np.asarray(relative_force_errors(a, exact)), 99)
           for a in (plain, conserving)]
    assert p99[1] < 1.2 * p99[0]


@pytest.mark.parametrize("kwargs", [dict(walk="phantom"), dict(kernel="stepwise"),
                                    dict(angular="yes")])
def test_angular_needs_the_mutual_walk_and_the_symmetric_kernel(kwargs):
    kwargs = dict(dict(angular=True), **kwargs)
    with pytest.raises(ValueError, match="angular"):
        gravity(np.arange(12.0).reshape(4, 3), np.ones(4), **kwargs)
