"""Green's functions and all their Cartesian derivatives up to a static order.

Every Green's function here is radial, G(r) = g(s) with s = |r|^2 / 2, and negative (G = -1/|r|
far from the source; the paper's eq. 11 without the 4 pi). With that variable the radial
derivatives D_k = d^k g / ds^k = (r^-1 d/dr)^k g are Dehnen's (2002, eq. 7) and every Cartesian
derivative is a fixed combination of them:

    d^n G(r) = sum_j  prod_i [ n_i! / (j_i! 2^j_i (n_i - 2 j_i)!) ] r_i^(n_i - 2 j_i)  D_(|n| - |j|),

the sum running over multi-indices j with 2 j_i <= n_i (write s = sum_i r_i^2 / 2 and
differentiate each factor in one variable). Results are stored compactly, one number per
multi-index n with |n| <= order in the layout of :mod:`fmmjax.multiindex`: the
(k+1)(k+2)/2 independent components of each order k, not 3^k arrays.

Three implementations of the same numbers, selected by ``method``:

* ``"closed_form"`` (default, fastest, see ``python -m fmmjax bench derivatives``): D_k from the
  exact recursions (Newtonian/Plummer: D_k = -(2k-1) D_(k-1) / (r^2 + eps^2); the M4 spline is a
  sum of powers of r on each branch, and (r^-1 d/dr)^k r^a = a (a-2) ... (a-2k+2) r^(a-2k)),
  assembled with the formula above.
* ``"taylor"``: forward Taylor-mode autodiff. D_k come from ``jax.experimental.jet`` applied to
  g(s) itself, and the multivariate Taylor polynomial of G(r + delta) is obtained by composing
  that univariate series with the exact polynomial s(r + delta) - s(r) = r.delta + delta^2/2 in
  truncated multivariate polynomial arithmetic (Horner). Coefficient n times n! is d^n G.
* ``"jacfwd"``: nested ``jax.jacfwd`` of G(r), then the independent components are picked out of
  the 3^k arrays. The reference; its cost grows as 3^k.

Softening kinds (``green``):

* ``"newtonian"``: G = -1/r (``eps`` ignored);
* ``"plummer"``: G = -1/sqrt(r^2 + eps^2);
* ``"spline"``: PHANTOM's M4 cubic-spline softened potential with softening length h = eps,
  G = phi~(r/h) / h, Newtonian for r >= 2h (Price & Monaghan 2007, MNRAS 374, 1347, appendix A; the paper's
  eq. 18).

All functions are pure, jit-able and vmap-able over r; ``order`` and ``green``/``method`` are
static Python values.
"""
from __future__ import annotations

import functools
from math import factorial

import jax
import jax.numpy as jnp
from jax.experimental import jet

from .multiindex import group_terms, multi_indices, num_components, sum_of_products, tables

__all__ = [
    "GREEN_KINDS",
    "DERIVATIVE_METHODS",
    "green_function",
    "radial_derivatives",
    "green_derivatives",
    "monomials",
    "spline_potential_kernel",
    "spline_force_kernel",
]

GREEN_KINDS = ("newtonian", "plummer", "spline")
DERIVATIVE_METHODS = ("closed_form", "taylor", "jacfwd")

# M4 cubic-spline softening potential phi~(q) in units h = 1, as {power of q: coefficient},
# one dict per branch: q < 1, 1 <= q < 2, q >= 2 (PHANTOM kernel_cubic.f90; Price & Monaghan 2007, appendix A).
_SPLINE_POTENTIAL_BRANCHES = (
    {5: 1 / 10, 4: -3 / 10, 2: 2 / 3, 0: -7 / 5},
    {5: -1 / 30, 4: 3 / 10, 3: -1.0, 2: 4 / 3, 0: -8 / 5, -1: 1 / 15},
    {-1: -1.0},
)
# force kernel F(q) (the magnitude of d phi~ / dq), same branches.
_SPLINE_FORCE_BRANCHES = (
    {1: 4 / 3, 3: -6 / 5, 4: 1 / 2},
    {1: 8 / 3, 2: -3.0, 3: 6 / 5, 4: -1 / 6, -2: -1 / 15},
    {-2: 1.0},
)


def _check_kind(green: str, method: str | None = None) -> None:
    if green not in GREEN_KINDS:
        raise ValueError(f"green must be one of {GREEN_KINDS}, got {green!r}")
    if method is not None and method not in DERIVATIVE_METHODS:
        raise ValueError(f"method must be one of {DERIVATIVE_METHODS}, got {method!r}")


def squared_norm(dx):
    """|dx|^2 (...) of vectors dx (..., 3) as dx_x^2 + dx_y^2 + dx_z^2, written out: XLA's
    CPU backend lowers ``jnp.sum(dx * dx, axis=-1)`` over the axis of 3 to a reduction fusion
    that costs several times the elementwise loop (ARCHITECTURE.md, eighteenth session)."""
    return dx[..., 0] * dx[..., 0] + dx[..., 1] * dx[..., 1] + dx[..., 2] * dx[..., 2]


def spline_potential_kernel(q):
    """M4 cubic-spline softened potential phi~(q) in units h = 1; -1/q for q >= 2.

    q: array of r/h >= 0. The pair potential is m phi~(r/h) / h.
    """
    q_safe = jnp.where(q > 0, q, 1.0)
    vals = [
        sum(c * q**a for a, c in _SPLINE_POTENTIAL_BRANCHES[0].items()),
        sum(c * q_safe**a for a, c in _SPLINE_POTENTIAL_BRANCHES[1].items()),
        sum(c * q_safe**a for a, c in _SPLINE_POTENTIAL_BRANCHES[2].items()),
    ]
    return jnp.where(q < 1.0, vals[0], jnp.where(q < 2.0, vals[1], vals[2]))


def spline_force_kernel(q):
    """M4 cubic-spline softened force kernel F(q) in units h = 1; 1/q^2 for q >= 2.

    The pair acceleration magnitude is m F(r/h) / h^2, directed towards the source.
    """
    q_safe = jnp.where(q > 0, q, 1.0)
    vals = [
        sum(c * q**a for a, c in _SPLINE_FORCE_BRANCHES[0].items()),
        sum(c * q_safe**a for a, c in _SPLINE_FORCE_BRANCHES[1].items()),
        sum(c * q_safe**a for a, c in _SPLINE_FORCE_BRANCHES[2].items()),
    ]
    return jnp.where(q < 1.0, vals[0], jnp.where(q < 2.0, vals[1], vals[2]))


def green_function(s, eps=None, green: str = "newtonian"):
    """g(s) = G(r) with s = |r|^2 / 2: the radial Green's function (negative; G = 1).

    s: array >= 0 (r^2/2); eps: softening (Plummer eps, or the spline's h); ignored for
    ``"newtonian"``.
    """
    _check_kind(green)
    r2 = 2.0 * s
    if green == "newtonian":
        return -jax.lax.rsqrt(r2)
    if green == "plummer":
        return -jax.lax.rsqrt(r2 + eps**2)
    return spline_potential_kernel(jnp.sqrt(r2) / eps) / eps


def _power_series_radial(r2, order, powers_coeffs):
    """D_k, k = 0..order, of g = sum_a c_a r^a: (r^-1 d/dr)^k r^a = a(a-2)...(a-2k+2) r^(a-2k)."""
    r = jnp.sqrt(r2)
    out = []
    for k in range(order + 1):
        total = 0.0
        for a, c in powers_coeffs.items():
            f = 1.0
            for t in range(k):
                f *= a - 2 * t
            if f != 0.0:
                total = total + c * f * r ** (a - 2 * k)
        out.append(jnp.zeros_like(r) + total)
    return jnp.stack(out)


def radial_derivatives(s, order: int, eps=None, green: str = "newtonian",
                       method: str = "closed_form"):
    """Radial derivatives D_k = d^k g / ds^k at s = r^2/2 for k = 0..order; shape (order+1,).

    ``method="closed_form"`` uses the exact recursions; anything else uses
    ``jax.experimental.jet`` (Taylor-mode autodiff) on :func:`green_function`.
    """
    _check_kind(green)
    if method != "closed_form":
        g = functools.partial(green_function, eps=eps, green=green)
        if order == 0:
            return g(s)[None]
        s = jnp.asarray(s)
        one, zero = jnp.ones_like(s), jnp.zeros_like(s)
        primal, series = jet.jet(g, (s,), ((one,) + (zero,) * (order - 1),))
        return jnp.stack([primal] + list(series))
    r2 = 2.0 * s
    if green in ("newtonian", "plummer"):
        x = 1.0 / (r2 if green == "newtonian" else r2 + eps**2)
        d = [-jnp.sqrt(x)]
        for k in range(1, order + 1):
            d.append(-(2 * k - 1) * x * d[-1])
        return jnp.stack(d)
    h = eps
    q = jnp.sqrt(r2) / h
    branches = []
    for br in _SPLINE_POTENTIAL_BRANCHES:
        # c q^a / h = c h^(-a-1) r^a
        coeffs = {a: c * h ** (-a - 1) for a, c in br.items()}
        branches.append(_power_series_radial(r2, order, coeffs))
    return jnp.where(q < 1.0, branches[0], jnp.where(q < 2.0, branches[1], branches[2]))


def monomials(x, order: int, scaled: bool = False):
    """All monomials x^n for |n| <= order, shape (num_components(order),); x: (3,).

    With ``scaled=True`` returns x^n / n! instead. Built one multiplication per entry
    (x^n = x^(n - e_i) x_i), unrolled at trace time.
    """
    t = tables(order)
    parent, axis = t.monomial_plan()
    xs = [x[0], x[1], x[2]]
    mono = [jnp.ones((), dtype=x.dtype)]
    for j in range(1, t.size):
        m = mono[parent[j]] * xs[axis[j]]
        if scaled and t.exponents[j, axis[j]] > 1:
            m = m / float(t.exponents[j, axis[j]])
        mono.append(m)
    return jnp.stack(mono)


@functools.lru_cache(maxsize=None)
def _closed_form_plan(order: int):
    """Terms (coefficient, monomial position, D index) of the separable formula, per output."""
    from .multiindex import index_of

    coef, mono, dk, outp = [], [], [], []
    for j_out, n in enumerate(multi_indices(order)):
        for j1 in range(n[0] // 2 + 1):
            for j2 in range(n[1] // 2 + 1):
                for j3 in range(n[2] // 2 + 1):
                    c = 1.0
                    for ni, ji in zip(n, (j1, j2, j3)):
                        c *= factorial(ni) / (factorial(ji) * 2**ji * factorial(ni - 2 * ji))
                    rest = (n[0] - 2 * j1, n[1] - 2 * j2, n[2] - 2 * j3)
                    coef.append(c)
                    mono.append(index_of(rest, order))
                    dk.append(sum(n) - j1 - j2 - j3)
                    outp.append(j_out)
    return group_terms(outp, num_components(order), coef, mono, dk)


def _closed_form_derivatives(r, order, eps, green):
    s = 0.5 * jnp.dot(r, r)
    d = radial_derivatives(s, order, eps=eps, green=green, method="closed_form")
    return sum_of_products(_closed_form_plan(order), monomials(r, order), d)


@functools.lru_cache(maxsize=None)
def _product_plan(order: int):
    """Truncated product p * h of two polynomials, h without constant term: (ia, ib, iab).

    Applied with ``segment_sum``: the Taylor mode is the reference, and unrolling its P
    products (24k terms at order 8) would cost ~10x the compile time of the closed form.
    """
    return tables(order).sum_pairs(lambda a, b: b >= 1)


def _taylor_derivatives(r, order, eps, green):
    t = tables(order)
    n = t.size
    s = 0.5 * jnp.dot(r, r)
    d = radial_derivatives(s, order, eps=eps, green=green, method="jet")
    # h(delta) = s(r + delta) - s(r) = r . delta + |delta|^2 / 2, exactly.
    h = jnp.zeros(n, dtype=r.dtype)
    if order >= 1:
        h = h.at[1:4].set(r)
    if order >= 2:
        from .multiindex import index_of

        for i in range(3):
            e = [0, 0, 0]
            e[i] = 2
            h = h.at[index_of(tuple(e), order)].set(0.5)
    ia, ib, iab = _product_plan(order)
    poly = jnp.zeros(n, dtype=r.dtype).at[0].set(d[order] / factorial(order))
    for k in range(order - 1, -1, -1):
        poly = jax.ops.segment_sum(poly[ia] * h[ib], iab, num_segments=n)
        poly = poly.at[0].add(d[k] / factorial(k))
    return poly * jnp.asarray(t.factorial, dtype=r.dtype)


def _jacfwd_derivatives(r, order, eps, green):
    def g_of_r(x):
        return green_function(0.5 * jnp.dot(x, x), eps=eps, green=green)

    out = []
    f = g_of_r
    for k in range(order + 1):
        full = f(r)
        for n in multi_indices(order):
            if sum(n) != k:
                continue
            idx = (0,) * n[0] + (1,) * n[1] + (2,) * n[2]
            out.append(full[idx])
        f = jax.jacfwd(f)
    return jnp.stack(out)


def green_derivatives(r, order: int, eps=None, green: str = "newtonian",
                      method: str = "closed_form"):
    """All Cartesian derivatives d^n G(r) for |n| <= order, shape (num_components(order),).

    r: (3,) separation receiver - source (any float dtype); eps: softening (scalar, traced) for
    ``"plummer"``/``"spline"``. Use ``jax.vmap`` for many r. These are the tensors D_(n+m) of
    the paper's eq. (23)-(27).
    """
    _check_kind(green, method)
    if order < 0:
        raise ValueError(f"order must be >= 0, got {order}")
    r = jnp.asarray(r)
    if r.shape != (3,):
        raise ValueError(f"r must have shape (3,), got {r.shape}; vmap for many separations")
    if green != "newtonian" and eps is None:
        raise ValueError(f"green={green!r} needs a softening eps")
    impl = {"closed_form": _closed_form_derivatives, "taylor": _taylor_derivatives,
            "jacfwd": _jacfwd_derivatives}[method]
    return impl(r, order, eps, green)
