"""Green's-function derivatives: three implementations against each other, against finite
differences, against harmonicity, and the spline softening against its definition."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax.green import (green_derivatives, green_function, radial_derivatives,
                          spline_force_kernel, spline_potential_kernel)
from fmmjax.multiindex import index_of, multi_indices, tables

R_SAMPLES = np.array([[0.7, -0.4, 1.1], [2.0, 0.1, -0.3], [-0.2, -0.9, 0.35]])
GREENS = [("newtonian", None), ("plummer", 0.3), ("spline", 1.0), ("spline", 0.2)]


@functools.lru_cache(maxsize=None)
def derivs_fn(order, green, method):
    return jax.jit(jax.vmap(lambda r, eps: green_derivatives(r, order, eps, green, method),
                            in_axes=(0, None)))


def per_order_error(a, b, order):
    """max over orders of max|a - b| / max|b| within that order."""
    deg = tables(order).degree
    return max(float(np.max(np.abs(a[..., deg == k] - b[..., deg == k]))
                     / np.max(np.abs(b[..., deg == k]))) for k in range(order + 1))


@pytest.mark.parametrize("green,eps", [pytest.param(*g, marks=pytest.mark.slow)
                                       if g in (("newtonian", None), ("spline", 1.0)) else g
                                       for g in GREENS])
def test_methods_agree(green, eps):
    eps_arr = None if eps is None else jnp.asarray(eps)
    r = jnp.asarray(R_SAMPLES)
    closed = derivs_fn(8, green, "closed_form")(r, eps_arr)
    taylor = derivs_fn(8, green, "taylor")(r, eps_arr)
    assert per_order_error(taylor, closed, 8) < 1e-12
    ref = derivs_fn(5, green, "jacfwd")(r, eps_arr)
    assert per_order_error(closed[:, : ref.shape[1]], ref, 5) < 1e-12


@pytest.mark.parametrize("green,eps", GREENS)
def test_finite_differences(green, eps):
    """d^(n + e_i) G against the central difference of d^n G along axis i."""
    order, step = 6, 1e-5
    eps_arr = None if eps is None else jnp.asarray(eps)
    fn = derivs_fn(order, green, "closed_form")
    r = jnp.asarray(R_SAMPLES)
    base = fn(r, eps_arr)
    t = tables(order)
    for i in range(3):
        e = np.zeros(3)
        e[i] = step
        fd = (fn(r + e, eps_arr) - fn(r - e, eps_arr)) / (2 * step)
        sel = np.nonzero(t.raise_index[i] >= 0)[0]
        got = base[:, t.raise_index[i, sel]]
        scale = np.max(np.abs(got), axis=1, keepdims=True)
        assert np.max(np.abs(fd[:, sel] - got) / scale) < 1e-7


def test_newtonian_closed_form_values():
    """Dehnen's D_n = (-1)^(n+1) (2n-1)!! / r^(2n+1) and the explicit low orders."""
    r = jnp.asarray(R_SAMPLES[0])
    d = float(np.linalg.norm(R_SAMPLES[0]))
    dn = radial_derivatives(0.5 * d * d, 8)
    double_fact = [1, 1, 3, 15, 105, 945, 10395, 135135, 2027025]
    expect = [(-1) ** (n + 1) * double_fact[n] / d ** (2 * n + 1) for n in range(9)]
    np.testing.assert_allclose(dn, expect, rtol=1e-14)
    np.testing.assert_allclose(radial_derivatives(0.5 * d * d, 8, method="jet"), expect, rtol=1e-13)
    g = green_derivatives(r, 2)
    np.testing.assert_allclose(g[0], -1 / d, rtol=1e-15)
    np.testing.assert_allclose(g[1:4], R_SAMPLES[0] / d**3, rtol=1e-14)
    x, y = R_SAMPLES[0][:2]
    np.testing.assert_allclose(g[index_of((1, 1, 0))], -3 * x * y / d**5, rtol=1e-14)


@pytest.mark.parametrize("green,eps", [("newtonian", None), ("spline", 0.3)])
def test_harmonic(green, eps):
    """Outside the softening, sum_i d^(n + 2 e_i) G = 0 for every n (Laplace's equation)."""
    order = 8
    g = derivs_fn(order, green, "closed_form")(jnp.asarray(R_SAMPLES), None if eps is None else jnp.asarray(eps))
    worst = 0.0
    for n in multi_indices(order - 2):
        lap = sum(g[:, index_of(tuple(n[j] + 2 * (j == i) for j in range(3)), order)]
                  for i in range(3))
        scale = np.max(np.abs(g[:, tables(order).degree == sum(n) + 2]), axis=1)
        worst = max(worst, float(np.max(np.abs(lap) / scale)))
    assert worst < 1e-13


def test_spline_kernel():
    q = jnp.linspace(0.0, 3.0, 301)
    # Newtonian beyond 2h, continuous at the joins, F = d phi~/dq
    np.testing.assert_allclose(spline_potential_kernel(q[q >= 2]), -1 / q[q >= 2], rtol=1e-15)
    for q0 in (1.0, 2.0):
        lo, hi = spline_potential_kernel(jnp.array([q0 - 1e-12, q0 + 1e-12]))
        assert abs(lo - hi) < 1e-10
    dphi = jax.vmap(jax.grad(spline_potential_kernel))(q[1:])
    np.testing.assert_allclose(dphi, spline_force_kernel(q[1:]), rtol=1e-12, atol=1e-14)
    assert float(spline_potential_kernel(jnp.array(0.0))) == pytest.approx(-1.4)
    # far from the softening the spline Green's function is Newtonian at every order
    r = jnp.asarray([[2.5, 0.3, 0.1]])
    sp = derivs_fn(8, "spline", "closed_form")(r, jnp.asarray(1.0))
    nw = derivs_fn(8, "newtonian", "closed_form")(r, None)
    assert per_order_error(sp, nw, 8) < 1e-13


def test_plummer_is_softened_newtonian():
    s = 0.5 * 2.0
    np.testing.assert_allclose(green_function(s, 0.5, "plummer"), -1 / np.sqrt(2.0 + 0.25))


def test_jit_vmap_and_float32():
    r = jnp.asarray(R_SAMPLES)
    loop = np.stack([green_derivatives(x, 6) for x in r])
    assert per_order_error(np.asarray(derivs_fn(6, "newtonian", "closed_form")(r, None)), loop,
                           6) < 1e-14
    r32 = r.astype(jnp.float32)
    for method in ("closed_form", "taylor"):
        out = derivs_fn(6, "newtonian", method)(r32, None)
        assert out.dtype == jnp.float32
        assert per_order_error(np.asarray(out, np.float64), loop, 6) < 3e-5


def test_bad_arguments():
    with pytest.raises(ValueError, match="green"):
        green_derivatives(jnp.ones(3), 2, green="gauss")
    with pytest.raises(ValueError, match="method"):
        green_derivatives(jnp.ones(3), 2, method="sympy")
    with pytest.raises(ValueError, match="shape"):
        green_derivatives(jnp.ones((2, 3)), 2)
    with pytest.raises(ValueError, match="eps"):
        green_derivatives(jnp.ones(3), 2, green="plummer")
