"""PHANTOM's initial conditions for a star, rebuilt: a close-packed lattice cut to a sphere and
stretch-mapped radially to a polytrope's density profile (numpy float64, no JAX).

What PHANTOM's ``phantomsetup`` does for ``SETUP=star`` with a polytrope and no relaxation
(Price et al. 2018, PASA 35, e031, section 3.1; the steps follow its setup routines):

1. **The profile** (:func:`polytrope_table`): the Lane-Emden equation for v = xi theta,
   v'' = -xi (v / xi)^n with n = 1 / (gamma - 1), by the explicit central-difference recursion
   v_{i+1} = 2 v_i - v_{i-1} - dr^2 r_i (v_i / r_i)^n on r_i = (i - 1) dr, dr = 0.001, from
   v_1 = 0, v_2 = dr (1 - dr^2 / 6), up to the last v >= 0; density rho_i ∝ (v_i / r_i)^n,
   radii scaled so that the last one is the star's radius R. For n = 1 the table ends at
   xi = 3.141 (3142 points), where the density is 1.9e-4 of the centre's, not 0.
2. **The lattice** (:func:`closepacked_sphere`): a hexagonal close-packed lattice of spacing
   delta (rows dy = delta sqrt(3/4) apart, layers dz = delta sqrt(6)/3, alternate rows shifted
   by delta / 2, the three layers of a cell by dy / 3), started at (-R + delta/4, -R + dy/6,
   -R + dz/2), x fastest, kept where x^2 + y^2 + z^2 <= R^2. delta = (4/3 pi R^3)^(1/3) / n_x
   2^(1/6) for the integer n_x whose sphere holds the fewest particles not below the request
   (PHANTOM never uses fewer than requested: 1000 -> 1002, 10000 -> 10659).
3. **The stretch map** (:func:`stretch_map`): each radius r moves to r' with
   M(r') = M(R) (r / R)^3, M the table's cumulative mass sum 4/3 pi (r_i^3 - r_{i-1}^3) rho_i,
   linearly interpolated, by Newton's method (steps limited to a factor 0.8..1.2, bisection
   after 30 steps or a step out of [0, R], tolerance 1e-10 of M(R)), the direction kept
   through (phi, theta); h scaled by (rho_mean / rho(r'))^(1/3).
4. **Recentred**: the mean position subtracted (equal masses).

Checked against a real PHANTOM dump (``tests/data/phantom/ns1002_00000``, PHANTOM v2026.0.1):
the same 1002 positions in the same order (tests/test_scenes.py).
"""
from __future__ import annotations

import functools

import numpy as np

__all__ = ["polytrope_table", "closepacked_lattice", "closepacked_sphere", "stretch_map",
           "phantom_star_positions"]

TABLE_SIZE = 5000  # PHANTOM's profile table length (the step doubles if it would overflow)
STRETCH_TOL = 1e-10
STRETCH_MAX_ITERATIONS = 100
STRETCH_MAX_NEWTON = 30


@functools.lru_cache(maxsize=None)
def polytrope_table(gamma: float, radius: float):
    """The polytrope's density table as PHANTOM integrates it: (r (npts,), rho (npts,)), r
    from 0 to ``radius`` (the last point), rho normalised to 1 at the centre, for
    P = K rho^gamma (index n = 1 / (gamma - 1))."""
    an = 1.0 / (gamma - 1.0)
    dr = 0.001
    while True:
        v = [0.0, dr * (1.0 - dr * dr / 6.0)]
        r = [0.0]
        i = 1  # 0-based index of v_i
        while v[i] >= 0.0 and i + 2 <= TABLE_SIZE:
            r.append(i * dr)
            v.append(2.0 * v[i] - v[i - 1] + dr * dr * (-r[i] * (v[i] / r[i]) ** an))
            i += 1
        if v[i] < 0.0:
            break
        dr *= 2.0  # the table would overflow: a coarser step, as PHANTOM
    npts = i  # points 0..npts-1 have v >= 0
    r = np.asarray(r[:npts])
    v = np.asarray(v[:npts])
    den = np.ones(npts)
    den[1:] = (v[1:] / r[1:]) ** an
    rfac = radius / r[-1]
    return r * rfac, den


def closepacked_lattice(delta: float, radius: float) -> np.ndarray:
    """The close-packed lattice points of spacing ``delta`` in the box [-R, R]^3 that lie in
    the sphere x^2 + y^2 + z^2 <= R^2, in PHANTOM's order (x fastest, then y, then z): (n, 3)."""
    dx = delta
    dy = delta * np.sqrt(3.0 / 4.0)
    dz = delta * np.sqrt(6.0) / 3.0
    delx = 0.5 * delta
    dely = 1.0 / 3.0 * dy
    bound = 2.0 * radius
    eps = np.finfo(float).eps
    nx, ny, nz = (int((1.0 - eps) * bound / d) + 1 for d in (dx, dy, dz))
    k = np.arange(1, nx + 1)[None, None, :]
    l = np.arange(1, ny + 1)[None, :, None]
    m = np.arange(1, nz + 1)[:, None, None]
    jy, jz = l % 2, m % 3
    xs = -radius + 0.5 * delx
    ys = -radius + 0.5 * dely
    zs = -radius + 0.5 * dz
    shift_x = np.where(jz == 0, jy == 0, np.where(jz == 2, jy == 1, jy == 0))
    xstart = np.where(shift_x, xs + delx, xs)
    ystart = np.where(jz == 0, ys + 2.0 * dely, np.where(jz == 2, ys + dely, ys))
    shape = (nz, ny, nx)
    x = np.broadcast_to(xstart + (k - 1) * dx, shape)
    y = np.broadcast_to(ystart + (l - 1) * dy, shape)
    z = np.broadcast_to(zs + (m - 1) * dz, shape)
    rr2 = (x * x + y * y) + z * z
    inside = (0.0 <= rr2) & (rr2 <= radius * radius)
    return np.stack([x[inside], y[inside], z[inside]], axis=-1)


def closepacked_sphere(n_request: int, radius: float):
    """PHANTOM's close-packed sphere of about ``n_request`` particles: (positions (n, 3),
    delta), n >= n_request the fewest a lattice of spacing
    delta = (4/3 pi R^3)^(1/3) / n_x 2^(1/6) gives over integer n_x."""
    if n_request < 1:
        raise ValueError(f"need at least one particle, got {n_request}")
    volume = 4.0 / 3.0 * np.pi * radius**3
    nx = 1
    while True:
        delta = volume ** (1.0 / 3.0) / nx * np.sqrt(2.0) ** (1.0 / 3.0)
        pts = closepacked_lattice(delta, radius)
        if len(pts) >= n_request:
            return pts, delta
        nx += 1


def _interp(ytab, xtab, x):
    """PHANTOM's ``yinterp``: linear in [x_{i-1}, x_i), clamped to the end values."""
    return np.interp(x, xtab, ytab)


def stretch_map(positions, h, r_tab, rho_tab):
    """Move each particle radially so that the table's enclosed mass at its new radius is the
    uniform sphere's at its old one, M(r') = M(R) (r / R)^3 (PHANTOM's spherical stretch map),
    and scale h by (rho_mean / rho(r'))^(1/3). positions (n, 3), h (n,); returns both new."""
    radius = r_tab[-1]
    mass_tab = np.concatenate([[0.0], np.cumsum(4.0 / 3.0 * np.pi
                                                * (r_tab[1:]**3 - r_tab[:-1]**3) * rho_tab[1:])])
    total = mass_tab[-1]
    rho_zero = total / (4.0 / 3.0 * np.pi * radius**3)
    x, y, z = positions[:, 0], positions[:, 1], positions[:, 2]
    r_old = np.sqrt(x * x + y * y + z * z)
    move = r_old > 0.0
    target = 4.0 / 3.0 * np.pi * rho_zero * r_old**3
    xi = r_old.copy()
    func = _interp(mass_tab, r_tab, xi) - target
    its = np.zeros(len(xi), int)
    lo, hi = np.zeros(len(xi)), np.full(len(xi), radius)
    bisect = np.zeros(len(xi), bool)
    active = move & (np.abs(func / total) > STRETCH_TOL)
    while np.any(active):
        xprev = xi.copy()
        its = np.where(active, its + 1, its)
        func = np.where(active, _interp(mass_tab, r_tab, xi) - target, func)
        dfunc = 4.0 * np.pi * xi**2 * _interp(rho_tab, r_tab, xi)
        # bisection (once switched on)
        hi_b = np.where(func > 0.0, xi, hi)
        lo_b = np.where(func > 0.0, lo, xi)
        xi_b = 0.5 * (lo_b + hi_b)
        # Newton, limited to a factor 0.8 .. 1.2 of the previous point
        with np.errstate(divide="ignore", invalid="ignore"):
            xi_n = xprev - func / dfunc
        xi_n = np.where(np.abs(xi_n) < 0.8 * np.abs(xprev), 0.8 * xprev,
                        np.where(np.abs(xi_n) > 1.2 * np.abs(xprev), 1.2 * xprev, xi_n))
        fail = (xi_n > radius) | (xi_n < 0.0) | (its > STRETCH_MAX_NEWTON)
        xi_n = np.where(fail, 0.5 * (lo + hi), xi_n)
        new_xi = np.where(bisect, xi_b, xi_n)
        lo = np.where(active & bisect, lo_b, lo)
        hi = np.where(active & bisect, hi_b, hi)
        bisect = bisect | (active & ~bisect & fail)
        xi = np.where(active, new_xi, xi)
        active = active & (np.abs(func / total) > STRETCH_TOL) & (its < STRETCH_MAX_ITERATIONS)
    if np.any(move & (its >= STRETCH_MAX_ITERATIONS)):
        raise RuntimeError("stretch_map: the radial root did not converge")
    rho_i = _interp(rho_tab, r_tab, xi)
    safe = np.where(move, r_old, 1.0)
    phi = np.arctan2(y, x)
    theta = np.arccos(np.where(move, z / safe, 1.0))
    new = np.stack([xi * np.cos(phi) * np.sin(theta), xi * np.sin(phi) * np.sin(theta),
                    xi * np.cos(theta)], axis=-1)
    new = np.where(move[:, None], new, positions)
    h_new = np.where(move, h * (rho_zero / rho_i) ** (1.0 / 3.0), h)
    return new, h_new


def phantom_star_positions(n_request: int, gamma: float, radius: float, h_fact: float = 1.2):
    """PHANTOM's star setup without relaxation: the close-packed sphere of about ``n_request``
    particles, stretch-mapped to the polytrope of ``gamma`` and recentred. Returns
    (positions (n, 3), h (n,)), h = h_fact delta (rho_mean / rho)^(1/3) as PHANTOM sets it."""
    r_tab, rho_tab = polytrope_table(float(gamma), float(radius))
    radius_table = float(r_tab[-1])
    pts, delta = closepacked_sphere(n_request, radius_table)
    h = np.full(len(pts), h_fact * delta)
    pos, h = stretch_map(pts, h, r_tab, rho_tab)
    pos = pos - np.sum(pos, axis=0) / len(pos)
    return pos, h
