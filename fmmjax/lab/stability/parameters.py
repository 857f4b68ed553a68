"""Parameter cases: the solver's parameters at their limits (theta = 0 and 1, expansion order
p = 1 and 10, leaf size 1 and 2N, softening h from 1e-200 to 1e6) on the standard
configuration, each against direct summation (eq. 18)."""
from __future__ import annotations

import functools

import numpy as np

from ...metrics import relative_force_errors
from .common import (EXACT, MOMENTUM_MUTUAL, N_STD, STD_BOUNDS, STD_EXPECT, accuracy, direct,
                     exact_case, solve, standard_configuration)
from .registry import PARAMETERS, case


@case("theta = 0", category=PARAMETERS, expected=f"= direct to {EXACT:g} (both walks)")
def theta_zero():
    """theta = 0: no cell pair passes the acceptance criterion, every interaction is summed
    directly, so both walks must equal direct summation to EXACT."""
    pos, m, h = standard_configuration()
    return exact_case(pos, m, h, theta=0.0)


@case("theta = 1", category=PARAMETERS,
      expected="finite; p99 e < 0.15 (mutual), < 0.5 (phantom); mutual momentum "
               f"< {MOMENTUM_MUTUAL:g}")
def theta_one():
    """theta = 1, the largest accepted opening angle: per-particle errors against direct."""
    pos, m, h = standard_configuration()
    return accuracy(pos, m, h, {"mutual": 0.15, "phantom": 0.5}, theta=1.0)


def expansion_order(order, p99_bound):
    """The mutual walk with the symmetric kernel of ``order`` (eq. 26-28): p99 e < p99_bound."""
    pos, m, h = standard_configuration()
    return accuracy(pos, m, h, {"mutual": p99_bound}, order=order)


@case("order p = 1", category=PARAMETERS,
      expected=f"finite; p99 e < 0.3 (monopole, mutual); momentum < {MOMENTUM_MUTUAL:g}")
def monopole_order():
    """p = 1: monopole forces only."""
    return expansion_order(1, 0.3)


@case("order p = 10 (max)", category=PARAMETERS,
      expected=f"finite; p99 e < 1e-4 (mutual); momentum < {MOMENTUM_MUTUAL:g}", slow=True)
def highest_order():
    """p = 10, the highest order the kernels support (derivatives of G to order 10)."""
    return expansion_order(10, 1e-4)


@case("leaf size 1 (N = 100)", category=PARAMETERS,
      expected=f"finite; mutual p99 e < 0.2, momentum < {MOMENTUM_MUTUAL:g}; p99 falls > 5x "
               "from theta 0.5 to 0.25 (truncation, theta^4)")
def leaf_size_one():
    """Leaf size 1: every interaction is an expansion at the MAC limit (none is summed
    directly), so the error is the truncation error itself; it must converge with theta (p99
    of e at theta 0.25 below a fifth of that at 0.5; p = 3 truncation goes like theta^4)."""
    pos, m, h = standard_configuration(100, seed=6)
    ok, txt = accuracy(pos, m, h, {"mutual": 0.2}, leaf_size=1)
    ref, _ = direct(pos, m, h)
    p99 = [np.percentile(relative_force_errors(solve(pos, m, h, "mutual", th, leaf_size=1)[0],
                                               ref), 99)
           for th in (0.5, 0.25)]
    ok &= bool(p99[1] < p99[0] / 5)
    return ok, txt + f"; mutual p99 at theta 0.5 / 0.25: {p99[0]:.1e} / {p99[1]:.1e}"


@case("leaf size 2N (N = 200, one leaf)", category=PARAMETERS,
      expected=f"= direct to {EXACT:g} (both walks)")
def one_leaf():
    """Leaf size 400 for N = 200: the whole system is one leaf, summed directly."""
    pos, m, h = standard_configuration(200, seed=12)
    return exact_case(pos, m, h, leaf_size=400)


def newtonian_softening(h_value):
    """h = 1e-12 and 1e-200 (h^2 underflows to 0 in float64): the pair kernel must stay
    Newtonian (direct summation with h against h = None: max e < EXACT), and the tree code
    within the standard bounds."""
    pos, m, _ = standard_configuration()
    h = np.full(N_STD, h_value)
    newton, _ = direct(pos, m, None)
    soft, _ = direct(pos, m, h)
    d = relative_force_errors(soft, newton)

    def vs_newton(walk, acc, phi, ref, ref_phi):
        return bool(d.max() < EXACT), f"direct(h={h_value:g}) vs Newtonian: max {d.max():.1e}"
    return accuracy(pos, m, h, STD_BOUNDS, extra=vs_newton)


for _name, _h in (("h = 1e-12", 1e-12), ("h = 1e-200 (h^2 underflows)", 1e-200)):
    case(_name, category=PARAMETERS, expected=STD_EXPECT + "; direct(h) = Newtonian to 1e-12")(
        functools.partial(newtonian_softening, _h))
del _name, _h


@case("h = 1e6 (>> system)", category=PARAMETERS,
      expected="= direct to 1e-10 (every pair within 2h: all near)")
def huge_softening():
    """h = 1e6 on the unit ball: every pair lies within the kernel's support 2h, so every
    interaction is near (summed directly) and both walks must equal direct summation."""
    pos, m, _ = standard_configuration()
    return exact_case(pos, m, np.full(N_STD, 1e6), tol=1e-10)
