"""Geometry cases: degenerate and extreme particle distributions (coincident points, a line, a
plane, a tiny distant cluster, a large offset, N = 1 .. 7 and 2^10 + 1, extreme and zero masses),
each measured against direct summation (eq. 18) with both walks."""
from __future__ import annotations

import functools

import numpy as np

from ...metrics import relative_force_errors
from .common import (EXACT, H_STD, MOMENTUM_MUTUAL, N_STD, P99_MUTUAL, P99_PHANTOM, STD_BOUNDS,
                     STD_EXPECT, accuracy, direct, exact_case, max_relative_potential_error, solve,
                     standard_configuration, uniform_ball)
from .registry import GEOMETRY, case

# collinear / coplanar cells are the worst case of the expansion (error ~ theta^(p+1) of each
# cell pair's force, and at the centre those partial forces cancel), so the bound is on
# |da| / mean |a| (revised after the first run: per-particle p99 was 5.3 on the line, measured
# to converge with theta like theta^4)
FLAT_BOUNDS = {"mutual": 0.2, "phantom": 0.5}
FLAT_EXPECT = ("finite; p99 |da| / mean|a| < 0.2 (mutual), < 0.5 (phantom); mutual momentum "
               f"< {MOMENTUM_MUTUAL:g}")



def _exactly_zero_for_both_walks(pos, m, h, describe):
    """(passed, observed): both walks give a = 0 and phi = 0 exactly; ``describe(acc, phi)``
    words the observation."""
    ok, parts = True, []
    for walk in ("mutual", "phantom"):
        acc, phi = solve(pos, m, h, walk)
        ok &= bool(np.all(acc == 0) and np.all(phi == 0))
        parts.append(f"{walk}: {describe(acc, phi)}")
    return ok, "; ".join(parts)

@case("one point x1000", category=GEOMETRY,
      expected="all a exactly 0, phi = direct to 1e-12 (both walks)")
def coincident_points():
    """1000 particles at one point: every pair separation is 0, so every acceleration must be
    exactly 0 (as in direct summation) and the softened potential equal direct summation's."""
    pos = np.tile([[0.3, -0.2, 0.1]], (N_STD, 1))
    m, h = np.full(N_STD, 1.0 / N_STD), np.full(N_STD, H_STD)
    ref, ref_phi = direct(pos, m, h)
    ok, parts = True, []
    for walk in ("mutual", "phantom"):
        acc, phi = solve(pos, m, h, walk)
        pe = max_relative_potential_error(phi, ref_phi)
        good = bool(np.all(acc == 0) and np.all(ref == 0) and np.all(np.isfinite(phi))
                    and pe < EXACT)
        ok &= good
        parts.append(f"{walk}: max |a| {np.abs(acc).max():.1e}, phi err {pe:.1e}")
    return ok, "; ".join(parts)


@case("line", category=GEOMETRY, expected=FLAT_EXPECT)
def collinear():
    """1000 particles uniform on x in [-1, 1] (a line): p99 of |da| / mean |a_direct|."""
    rng = np.random.default_rng(1)
    pos = np.zeros((N_STD, 3))
    pos[:, 0] = rng.uniform(-1, 1, N_STD)
    return accuracy(pos, *standard_configuration()[1:], FLAT_BOUNDS, norm="mean")


@case("plane", category=GEOMETRY, expected=FLAT_EXPECT)
def coplanar():
    """The unit ball projected onto z = 0 (a disc): p99 of |da| / mean |a_direct|."""
    pos = uniform_ball(N_STD, seed=2)
    pos[:, 2] = 0.0
    return accuracy(pos, *standard_configuration()[1:], FLAT_BOUNDS, norm="mean")


@case("tiny cluster at 1e8 sizes", category=GEOMETRY,
      expected=STD_EXPECT + " (radius 1e-4 cluster at 1e4)")
def distant_tiny_cluster():
    """500 particles in the unit ball and 500 in a ball of radius 1e-4 (h scaled by 1e-4) at
    distance 1e4: the tree spans 1e8 cluster sizes; per-particle errors against direct
    summation."""
    half = N_STD // 2
    big, tiny = uniform_ball(half, 1.0, seed=3), uniform_ball(half, 1e-4, seed=4) + [1e4, 0.0, 0.0]
    pos = np.concatenate([big, tiny])
    m = np.full(N_STD, 1.0 / N_STD)
    h = np.concatenate([np.full(half, H_STD), np.full(half, H_STD * 1e-4)])
    return accuracy(pos, m, h, STD_BOUNDS)


@case("offset 1e8", category=GEOMETRY,
      expected=STD_EXPECT + "; translated vs untranslated p99 < 1e-5")
def large_offset():
    """The standard configuration translated by 1e8 on every axis: accuracy against direct
    summation of the translated set, and the relative difference e_i of the translated result
    from the untranslated one (p99 < 1e-5: float64 keeps ~1e-8 of the coordinates)."""
    pos, m, h = standard_configuration()
    shifted = pos + 1e8

    def translation(walk, acc, phi, ref, ref_phi):
        base, _ = solve(pos, m, h, walk)
        d = relative_force_errors(acc, base)
        return bool(np.percentile(d, 99) < 1e-5), (f"{walk} shifted vs unshifted: "
                                                   f"p99 {np.percentile(d, 99):.1e}")
    return accuracy(shifted, m, h, STD_BOUNDS, extra=translation)


@case("N = 1", category=GEOMETRY, expected="a = 0 and phi = 0 exactly (both walks)")
def single_particle():
    """One particle: no pair, so acceleration and potential are exactly 0."""
    pos, m, h = standard_configuration(1, seed=5)
    return _exactly_zero_for_both_walks(
        pos, m, h, lambda acc, phi: f"a {acc.ravel().tolist()}, phi {phi.tolist()}")


def few_particles(n):
    """n particles (fewer than one leaf): the tree sums them directly, so both walks must equal
    direct summation to EXACT (forces and potentials)."""
    pos, m, h = standard_configuration(n, seed=5)
    return exact_case(pos, m, h)


for _n in (2, 3, 7):  # N = 3 with --slow only: one more compile, nothing N = 2 and 7 miss
    case(f"N = {_n}", category=GEOMETRY,
         expected=f"= direct to {EXACT:g} (one leaf), both walks", slow=_n == 3)(
        functools.partial(few_particles, _n))
del _n


@case("N = 1025 (2^10 + 1)", category=GEOMETRY,
      expected=f"finite; p99 e < {P99_MUTUAL:g}, momentum < {MOMENTUM_MUTUAL:g} (mutual)")
def one_past_a_power_of_two():
    """N = 2^10 + 1, one past a power of two: the fixed-depth balanced tree leaves most of its
    slots padded (mutual walk only)."""
    return accuracy(*standard_configuration(1025, seed=11), {"mutual": P99_MUTUAL})


HEAVY_P99_MUTUAL = 0.2


@case("mass ratio 1e10", category=GEOMETRY,
      expected=f"finite; p99 e < {HEAVY_P99_MUTUAL:g} (mutual p3), < {P99_PHANTOM:g} (phantom "
               f"stepwise); mutual momentum < {MOMENTUM_MUTUAL:g}")
def one_heavy_particle():
    """The standard configuration with particle 123 made 1e10 times heavier. Its field is
    nearly every particle's whole force, and the mutual walk gives it to each cell as one
    cell-body interaction accepted at s_cell / r < theta: a local expansion whose error is
    about theta^p = 0.125 of that force at theta = 0.5, p = 3 (measured p99 0.12; the
    same-level walk, which paired the heavy particle's whole leaf, gave < 0.03)."""
    pos, m, h = standard_configuration()
    m = m.copy()
    m[123] = m[0] * 1e10
    return accuracy(pos, m, h, {"mutual": HEAVY_P99_MUTUAL, "phantom": P99_PHANTOM})


@case("half zero-mass", category=GEOMETRY, expected=STD_EXPECT)
def half_zero_mass():
    """Every second particle massless (test particles): they feel the field, exert none."""
    pos, m, h = standard_configuration()
    m = m.copy()
    m[::2] = 0.0
    return accuracy(pos, m, h, STD_BOUNDS)


@case("all zero-mass", category=GEOMETRY,
      expected="a = 0 and phi = 0 exactly, no NaN (both walks)")
def all_zero_mass():
    """Every mass 0 (so every cell's centre of mass is 0 / 0): a and phi must be exactly 0."""
    pos, _, h = standard_configuration()
    m = np.zeros(N_STD)
    return _exactly_zero_for_both_walks(
        pos, m, h, lambda acc, phi: f"max |a| {np.abs(acc).max():.1e}, "
                                    f"max |phi| {np.abs(phi).max():.1e}")
