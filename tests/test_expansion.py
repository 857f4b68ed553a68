"""Exactness of the multipole algebra: M2M and L2L are exact re-expansions, L2P is the
gradient of the local potential, P2M -> M2L -> L2P converges to direct summation."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax import expansion
from fmmjax.green import green_derivatives, monomials
from fmmjax.kernels import stepwise_kernel, symmetric_kernel

RNG = np.random.default_rng(11)
POS = jnp.asarray(RNG.normal(size=(9, 3)) * 0.4)
MASS = jnp.asarray(RNG.uniform(0.5, 1.5, 9))


@pytest.mark.parametrize("order", [1, 3, 6, 8])
def test_m2m_is_exact(order):
    """Moments of the union about the parent's centre = sum of shifted child moments."""
    parent = expansion.centre_of_mass(POS, MASS)
    direct = expansion.p2m(POS, MASS, parent, order)
    shifted = 0.0
    for sl in (slice(0, 4), slice(4, 9)):
        c = expansion.centre_of_mass(POS[sl], MASS[sl])
        shifted = shifted + expansion.m2m(expansion.p2m(POS[sl], MASS[sl], c, order), c - parent,
                                          order)
    np.testing.assert_allclose(shifted, direct, rtol=1e-12, atol=1e-15)
    # the dipole about the centre of mass vanishes
    np.testing.assert_allclose(direct[1:4], 0.0, atol=1e-15)


@pytest.mark.parametrize("order", [2, 5, 8])
def test_l2l_is_exact(order):
    local = jnp.asarray(RNG.normal(size=symmetric_kernel(order).num_locals()))
    shift = jnp.array([0.3, -0.2, 0.1])
    x = jnp.array([0.05, 0.12, -0.07])
    a0, phi0 = expansion.l2p(local, x + shift, order)
    a1, phi1 = expansion.l2p(expansion.l2l(local, shift, order), x, order)
    np.testing.assert_allclose(a1, a0, rtol=1e-12)
    np.testing.assert_allclose(phi1, phi0, rtol=1e-12)


@pytest.mark.parametrize("order", [1, 3, 8])
def test_l2p_is_minus_gradient(order):
    """a = -grad_x Phi(x) of the local polynomial, exactly (eq. 26)."""
    local = jnp.asarray(RNG.normal(size=symmetric_kernel(order).num_locals()))
    x = jnp.array([0.21, -0.13, 0.4])
    acc, _ = expansion.l2p(local, x, order)
    grad = jax.grad(lambda y: expansion.local_potential(local, y, order))(x)
    np.testing.assert_allclose(acc, -grad, rtol=1e-13, atol=1e-15)


def test_scaled_monomials():
    x = jnp.array([0.3, -1.2, 2.0])
    m = monomials(x, 4, scaled=True)
    from fmmjax.multiindex import index_of

    assert float(m[index_of((2, 1, 1), 4)]) == pytest.approx(0.3**2 / 2 * -1.2 * 2.0)


def test_multipole_series_converges():
    """Potential of the cluster at a far point from its moments alone (receiver order 0)."""
    target = jnp.array([3.0, 1.0, -2.0])
    exact = -jnp.sum(MASS / jnp.linalg.norm(target - POS, axis=1))
    z = expansion.centre_of_mass(POS, MASS)
    errs = []
    for p in range(0, 9):
        m = expansion.p2m(POS, MASS, z, p)
        d = green_derivatives(target - z, p)
        from fmmjax.multiindex import tables

        sign = np.where(tables(p).degree % 2 == 0, 1.0, -1.0)
        errs.append(abs(float(jnp.sum(sign * m * d) - exact)))
    assert all(b < a for a, b in zip(errs[1:-1], errs[3:])) and errs[-1] < 1e-7 * abs(exact)


@pytest.mark.parametrize("kernel", [symmetric_kernel(p) for p in (1, 2, 3, 5, 6)]
                         + [stepwise_kernel()], ids=lambda k: f"{k.name}-{k.local_order}")
def test_reduced_m2l_equals_full_m2l(kernel):
    """The harmonic (reduced) M2L -- moments folded to the components with m_z <= 1, locals
    computed for k_z <= 1 and expanded by the trace identity -- gives the full M2L of a
    Newtonian d^n G to round-off, both directions of a mutual pair, for any kept set; and it
    uses fewer products (462 -> 301 per direction at p = 5)."""
    from fmmjax.multiindex import num_components, sum_of_products

    k_order, m_order = kernel.local_order, kernel.multipole_order
    fold = jnp.asarray(expansion.harmonic_fold(m_order))
    expand = jnp.asarray(expansion.harmonic_fold(k_order)).T
    assert fold.shape == (num_components(m_order), (m_order + 1) ** 2)
    plan_a, plan_b = expansion.reduced_m2l_plan(k_order, m_order, kernel.allowed)
    for _ in range(3):
        r = jnp.asarray(RNG.normal(size=3) * 3.0)
        derivs = kernel.derivatives(r)
        ma = jnp.asarray(RNG.normal(size=num_components(m_order)))
        mb = jnp.asarray(RNG.normal(size=num_components(m_order)))
        la, lb = kernel.m2l_mutual(derivs, ma, mb)
        ra = sum_of_products(plan_a, mb @ fold, derivs) @ expand
        rb = sum_of_products(plan_b, ma @ fold, derivs) @ expand
        np.testing.assert_allclose(ra, la, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(la))))
        np.testing.assert_allclose(rb, lb, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(lb))))
    full = sum(len(t) for t in kernel.plan[0])
    assert sum(len(t) for t in plan_a) <= full
    if kernel == symmetric_kernel(5):
        assert (full, sum(len(t) for t in plan_a)) == (462, 301)


def test_harmonic_fold_is_the_trace_identity():
    """F maps a traceless tensor set's reduced components back to all of them (T = T_r F^T),
    and leaves the reduced components themselves alone."""
    order = 4
    fold = expansion.harmonic_fold(order)
    red = expansion.reduced_positions(order)
    np.testing.assert_array_equal(fold[red], np.eye(len(red)))
    derivs = np.asarray(green_derivatives(jnp.array([0.7, -1.1, 0.4]), order))
    np.testing.assert_allclose(derivs[red] @ fold.T, derivs, rtol=1e-12, atol=1e-14)
