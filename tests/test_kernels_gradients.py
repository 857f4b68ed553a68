"""Gradients through P2M -> M2L -> L2P against finite differences, and where the expanded
force is (and is not) minus the gradient of the expanded potential."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from fmmjax.kernels import cell_field, stepwise_kernel, symmetric_kernel
from fmmjax.lab.pairs import random_cluster_pair

from _shared import field_fn

PAIR = random_cluster_pair(jax.random.PRNGKey(3), 6, 6, separation=5.0)


@pytest.mark.parametrize("kernel,second_order",
                         [(stepwise_kernel(), False), (symmetric_kernel(3), True),
                          (symmetric_kernel(5), False)], ids=["stepwise", "p3", "p5"])
@pytest.mark.slow
def test_check_grads_positions_and_masses(kernel, second_order):
    fn = field_fn(kernel)

    def summary(pa, ma, pb, mb):
        acc, phi = fn(pa, ma, pb, mb)
        return jnp.sum(acc * jnp.arange(1.0, 4.0)) + jnp.sum(phi)

    check_grads(summary, PAIR, order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
    if second_order:
        check_grads(lambda pb, mb: summary(PAIR[0], PAIR[1], pb, mb), PAIR[2:], order=2,
                    modes=("rev",), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kernel", [stepwise_kernel(), symmetric_kernel(1), symmetric_kernel(4)],
                         ids=["stepwise", "p1", "p4"])
def test_force_is_minus_gradient_at_fixed_expansion(kernel):
    """With the expansion (centres and coefficients) held fixed, a(x) = -grad Phi(x) exactly."""
    pa, ma, pb, mb = PAIR
    acc, _ = field_fn(kernel)(pa, ma, pb, mb)
    from fmmjax.expansion import centre_of_mass

    za, zb = centre_of_mass(pa, ma), centre_of_mass(pb, mb)
    local = kernel.m2l(kernel.derivatives(za - zb), kernel.p2m(pb, mb, zb))
    grad = jax.vmap(jax.grad(lambda x: kernel.l2p(local, x)[1]))(pa - za)
    np.testing.assert_allclose(acc, -grad, rtol=1e-12, atol=1e-16)


@pytest.mark.slow
def test_energy_gradient_differs_at_truncation_order():
    """The pair energy W = sum m Phi as a function of *all* positions (the centres of mass and
    the moments move too) has -grad W = m a only for p = 1; otherwise the mismatch is of the
    size of (and below) the truncation error, and shrinks with p."""
    pa, ma, pb, mb = PAIR
    mismatch = []
    for p in (1, 3, 6):
        kernel = symmetric_kernel(p)

        def energy(x):
            return ma @ cell_field(kernel, (x, ma), pb, mb)[1]

        acc, _ = field_fn(kernel)(pa, ma, pb, mb)
        # jitted: op by op the p = 6 gradient took 8.5 s, compiled 6.0 s (p 1, 3: 1.6, 1.9 ->
        # 0.15, 0.64 s; 2-core EPYC, empty compilation cache)
        g = jax.jit(jax.grad(energy))(pa)
        mismatch.append(float(jnp.max(jnp.linalg.norm(-g / ma[:, None] - acc, axis=1))
                              / jnp.max(jnp.linalg.norm(acc, axis=1))))
    assert mismatch[0] < 1e-14
    assert 1e-8 < mismatch[2] < mismatch[1] < 1e-1
