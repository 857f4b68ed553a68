"""Scenes as data: initial conditions plus the physics a run needs (and nothing more).

A :class:`Scene` holds particle arrays and switches: ``hydro`` (SPH density, pressure,
viscosity), ``gravity`` (self-gravity by ``fmmjax.gravity``), ``damping`` (a velocity damping
rate for relaxation). A gravity-only N-body scene sets ``hydro=False``; a static force scene is a
Scene handed to :func:`fmmjax.integrator.derivatives` without integrating.

Units: G = 1. The star scenes use u_dist = 1 km and u_mass = 1 M_sun, so u_time =
sqrt(u_dist^3 / (G u_mass)) = 2.745e-6 s (eq. 1; ``U_TIME_S``).

Polytropes: the Lane-Emden equation theta'' + 2 theta' / xi + theta^n = 0, theta(0) = 1,
theta'(0) = 0 is integrated by diffrax (Dopri8, tight tolerances) to its first zero xi_1. For n = 1
the solution is sin(xi)/xi with xi_1 = pi (a test). Particles are placed uniformly and
isotropically in the unit ball (random points in +-x pairs, so the centre of mass is exactly at
the origin, as PHANTOM's ``set_sphere_mc``) and stretch-mapped radially so that the enclosed mass
fraction of the new radius equals that of the uniform ball (Herant 1994), at rest. Or, with
``lattice="closepacked"``, PHANTOM's own setup (:mod:`fmmjax.phantom_lattice`: a close-packed
lattice stretch-mapped to PHANTOM's Lane-Emden table; the positions of a real PHANTOM dump).

Bare samplers (positions (N, 3) and equal masses (N,), numpy float64, no Scene, no JAX) for
force benchmarks: :func:`plummer_positions` (the positions of :func:`plummer`) and
:func:`polytrope_n1_positions` (the n = 1 profile by its closed-form enclosed mass).
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from .sph import H_FACT, SPHParams

__all__ = ["Scene", "U_TIME_S", "LATTICES", "lane_emden", "polytrope", "neutron_star",
           "rotating_star", "white_dwarf",
           "plummer", "uniform_ball_pairs", "plummer_positions", "polytrope_n1_positions",
           "sedov_blast", "SEDOV_XI"]

U_TIME_S = 2.745e-6  # seconds per code time unit for u_dist = 1 km, u_mass = 1 M_sun (eq. 1)
LATTICES = ("random", "closepacked")  # the initial particle placements of :func:`polytrope`


@dataclasses.dataclass(frozen=True)
class Scene:
    """Initial state and physics switches of a run (arrays are numpy, float64)."""

    name: str
    positions: np.ndarray
    velocities: np.ndarray
    masses: np.ndarray
    h: np.ndarray | None
    hydro: bool = True
    gravity: bool = True
    params: SPHParams = SPHParams()
    damping: float = 0.0
    meta: dict = dataclasses.field(default_factory=dict)
    u: np.ndarray | None = None  # specific internal energies (N,) for the energy equation

    @property
    def n(self) -> int:
        return self.masses.shape[0]

    def replace(self, **changes) -> "Scene":
        return dataclasses.replace(self, **changes)


@functools.lru_cache(maxsize=None)
def lane_emden(n: float, num: int = 4001):
    """Tabulated Lane-Emden solution of index n: (xi, theta, mass) on [0, xi_1] with
    mass(xi) = -xi^2 theta'(xi) (enclosed mass in units of 4 pi rho_c a^3) and xi_1 the first
    zero. Integrated with diffrax from a series start at xi = 1e-6."""
    import diffrax
    import jax
    import jax.numpy as jnp

    with jax.enable_x64(True):
        def rhs(xi, y, args):
            theta, dtheta = y
            return jnp.stack([dtheta, -jnp.clip(theta, 0.0, None) ** n - 2.0 * dtheta / xi])

        xi0 = 1e-6
        y0 = jnp.array([1.0 - xi0**2 / 6.0, -xi0 / 3.0])
        import optimistix

        event = diffrax.Event(lambda t, y, args, **kw: y[0],
                              root_finder=optimistix.Newton(rtol=1e-13, atol=1e-13))
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(rhs), diffrax.Dopri8(), t0=xi0, t1=40.0, dt0=1e-4, y0=y0,
            stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-14),
            event=event, saveat=diffrax.SaveAt(t1=True), max_steps=200000)
        xi1 = float(sol.ts[-1])
        grid = jnp.linspace(xi0, xi1, num)
        dense = diffrax.diffeqsolve(
            diffrax.ODETerm(rhs), diffrax.Dopri8(), t0=xi0, t1=xi1, dt0=1e-4, y0=y0,
            stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-14),
            saveat=diffrax.SaveAt(ts=grid), max_steps=200000)
        theta = np.clip(np.asarray(dense.ys[:, 0]), 0.0, None)
        mass = -np.asarray(grid) ** 2 * np.asarray(dense.ys[:, 1])
    xi = np.concatenate([[0.0], np.asarray(grid)])
    return xi, np.concatenate([[1.0], theta]), np.concatenate([[0.0], mass])


def uniform_ball_pairs(n: int, seed: int = 0) -> np.ndarray:
    """n points uniform in the unit ball, in +-x pairs (one at the origin if n is odd), so the
    centroid is exactly zero."""
    rng = np.random.default_rng(seed)
    half = n // 2
    r = rng.uniform(0, 1, half) ** (1 / 3)
    d = rng.normal(size=(half, 3))
    x = r[:, None] * d / np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.concatenate([x, -x] + ([np.zeros((1, 3))] if n % 2 else []))
    return pts


def polytrope(n_particles: int, index: float, *, mass: float = 1.0, radius: float = 10.0,
              gamma: float | None = None, seed: int = 0, name: str | None = None,
              alpha_av: float = 1.0, beta_av: float = 2.0, lattice: str = "random") -> Scene:
    """An SPH polytrope of index n (P = K rho^(1+1/n) unless ``gamma`` is given), mass M and
    radius R, equal-mass particles stretch-mapped to the Lane-Emden profile, at rest.

    ``lattice``: "random" (uniform random points in +-x pairs, then the stretch map; exactly
    ``n_particles``) or "closepacked" (PHANTOM's setup: a close-packed lattice cut to a sphere,
    stretch-mapped to PHANTOM's own Lane-Emden table and recentred,
    :func:`fmmjax.phantom_lattice.phantom_star_positions`; it has the fewest particles not
    below ``n_particles`` that a lattice gives, e.g. 1000 -> 1002, 10000 -> 10659, and no
    seed). K follows from R and M: R = a xi_1, a^2 = (n+1) K rho_c^(1/n - 1) / (4 pi), and
    M = 4 pi rho_c a^3 mass(xi_1). h is the guess h_fact (m / rho(r))^(1/3) from the profile
    (the density solve of a run replaces it)."""
    xi, theta, m_le = lane_emden(float(index))
    xi1 = xi[-1]
    a = radius / xi1
    rho_c = mass / (4 * np.pi * a**3 * m_le[-1])
    K = 4 * np.pi * a**2 / ((index + 1) * rho_c ** (1 / index - 1))
    gamma = 1 + 1 / index if gamma is None else gamma
    meta = dict(index=index, mass=mass, radius=radius, rho_c=rho_c, K=K, a=a, lattice=lattice)
    if lattice == "random":
        unit = uniform_ball_pairs(n_particles, seed)
        r_old = np.linalg.norm(unit, axis=1)
        frac = np.interp(r_old**3, m_le / m_le[-1], xi) / xi1  # new radius / R, same mass
        scale = np.where(r_old > 0, frac / np.where(r_old > 0, r_old, 1.0), 0.0)
        pos = unit * scale[:, None] * radius
    elif lattice == "closepacked":
        from .phantom_lattice import phantom_star_positions

        pos, _ = phantom_star_positions(n_particles, 1.0 + 1.0 / float(index), radius)
        meta["n_requested"] = n_particles
    else:
        raise ValueError(f"lattice must be one of {LATTICES}, got {lattice!r}")
    n = len(pos)
    m = np.full(n, mass / n)
    rho = rho_c * np.interp(np.linalg.norm(pos, axis=1) / a, xi, theta) ** index
    rho_floor = rho_c * 1e-3
    h = H_FACT * (m / np.maximum(rho, rho_floor)) ** (1 / 3)
    return Scene(name or f"polytrope n={index}", pos, np.zeros_like(pos), m, h,
                 params=SPHParams(K=float(K), gamma=float(gamma), alpha_av=alpha_av,
                                  beta_av=beta_av),
                 meta=meta)


def neutron_star(n_particles: int, *, radius: float = 10.0, mass: float = 1.0,
                 seed: int = 0, lattice: str = "random") -> Scene:
    """The paper's neutron star (section 6, eq. 45): n = 1 polytrope (gamma = 2), R = 10 km,
    M = 1 M_sun in u_dist = 1 km, u_mass = 1 M_sun; K = 2 R^2 / pi. ``lattice="closepacked"``
    is PHANTOM's setup of the star (:func:`polytrope`; about ``n_particles``, e.g. 10000 ->
    10659 as PHANTOM's run)."""
    return polytrope(n_particles, 1.0, mass=mass, radius=radius, gamma=2.0, seed=seed,
                     name="neutron star", lattice=lattice)


def rotating_star(n_particles: int, *, omega: float = 0.3, radius: float = 10.0,
                  mass: float = 1.0, seed: int = 0, lattice: str = "random") -> Scene:
    """:func:`neutron_star` in rigid rotation about the z axis: v = Omega z_hat x x with
    Omega = ``omega`` sqrt(G M / R^3) (``omega`` = 1 is the Keplerian rate at the surface), so
    L = Omega sum m (-x z, -y z, x^2 + y^2) and P = 0 (the +-x pairs). Not an equilibrium (no
    centrifugal flattening): a scene for angular-momentum bookkeeping, whose L every pairwise
    central force conserves exactly."""
    if not (np.isfinite(omega) and omega >= 0):
        raise ValueError(f"omega must be finite and >= 0, got {omega!r}")
    star = neutron_star(n_particles, radius=radius, mass=mass, seed=seed, lattice=lattice)
    rate = omega * np.sqrt(mass / radius**3)
    x = np.asarray(star.positions)
    v = rate * np.stack([-x[:, 1], x[:, 0], np.zeros(len(x))], axis=1)
    return star.replace(velocities=v, name="rotating neutron star",
                        meta=dict(star.meta, omega=float(omega), rotation_rate=float(rate)))


def white_dwarf(n_particles: int, *, stretch: float = 600.0, mass: float = 1.0,
                seed: int = 0, lattice: str = "random") -> Scene:
    """Section 6's white dwarf: the neutron star stretched 600x in radius (R = 6000 km, the same
    particles and n = 1 density profile), with gamma = 5/3. K is chosen so that the central
    pressure is the stretched n = 1 star's, K_5/3 = K_1 rho_c^(1/3) (P = K_1 rho^2 of the
    stretched star at the centre): the profile is then near, not exactly at, equilibrium for
    gamma = 5/3. (Keeping the n = 1 K with gamma = 5/3, as before, is dimensionally a different
    star: its central pressure K rho_c^(5/3) was rho_c^(-1/3) = 6.5e3 times the equilibrium
    K rho_c^2.)"""
    star = polytrope(n_particles, 1.0, mass=mass, radius=10.0 * stretch, gamma=5.0 / 3.0,
                     seed=seed, name="white dwarf", lattice=lattice)
    k53 = star.meta["K"] * star.meta["rho_c"] ** (1.0 / 3.0)
    return star.replace(params=star.params._replace(K=float(k53)),
                        meta=dict(star.meta, K=k53, stretch=stretch))


def _plummer_draw(rng, n: int, cut: float):
    """The one Plummer sampler: radii (n,) and positions (n, 3) (not centred) of a Plummer
    sphere of unit scale radius truncated at ``cut``, drawn from ``rng`` in this order: u
    uniform in [0, M(cut)) with M(r) = r^3 / (1 + r^2)^(3/2) the enclosed-mass fraction,
    r = M^-1(u) = (u^(-2/3) - 1)^(-1/2); then one standard normal 3-vector per particle,
    normalised (isotropic directions)."""
    u = rng.uniform(0, 1, n) * (cut**3 / (1 + cut**2) ** 1.5)
    r = 1.0 / np.sqrt(u ** (-2.0 / 3.0) - 1.0)
    d = rng.normal(size=(n, 3))
    return r, r[:, None] * d / np.linalg.norm(d, axis=1, keepdims=True)


def plummer_positions(n: int, seed: int = 0, *, cut: float = 30.0):
    """Positions (n, 3) and equal masses (n,) of a Plummer (1911) sphere of unit scale radius
    and unit total mass, density rho(r) = 3 / (4 pi) (1 + r^2)^(-5/2), truncated at ``cut``
    scale radii: radii by inverting the enclosed-mass fraction M(r) = r^3 / (1 + r^2)^(3/2)
    at uniform u in [0, M(cut)), isotropic directions, then all shifted so the centre of mass
    is at the origin. numpy float64, reproducible from ``seed``; these are the
    positions of :func:`plummer` (same ``seed`` and ``cut``; with or without velocities)."""
    _, pos = _plummer_draw(np.random.default_rng(seed), n, cut)
    return pos - pos.mean(0), np.full(n, 1.0 / n)


def polytrope_n1_positions(n: int, seed: int = 0, *, radius: float = 10.0, mass: float = 1.0):
    """Positions (n, 3) and equal masses (n,) summing to ``mass`` of an n = 1 polytrope of
    radius ``radius``: rho ~ sin(x) / x, x = pi r / R (the Lane-Emden n = 1 solution; the
    paper's neutron star, section 6, has R = 10, M = 1 in km and M_sun).

    Uniform random mass fractions u are stretch-mapped to radii by inverting the enclosed-mass
    fraction q(r) = (sin x - x cos x) / pi numerically (``np.interp`` of x against q^(1/3),
    close to linear near the centre, on a grid of 20001 points); directions are isotropic and
    independent (no +-x pairs: the centre of mass is not exactly at the origin). numpy float64,
    reproducible from ``seed``. Unlike :func:`polytrope` this needs no ODE solve (and no JAX).
    """
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, np.pi, 20001)
    q = (np.sin(x) - x * np.cos(x)) / np.pi
    q = np.maximum.accumulate(np.clip(q, 0.0, 1.0))  # round-off near x = 0 and x = pi
    u = rng.random(n)
    r = np.interp(np.cbrt(u), np.cbrt(q), x) * radius / np.pi
    v = rng.normal(size=(n, 3))
    return r[:, None] * (v / np.linalg.norm(v, axis=1, keepdims=True)), np.full(n, mass / n)


def plummer(n_particles: int, *, seed: int = 0, cut: float = 30.0, virial: bool = True) -> Scene:
    """A gravity-only Plummer sphere (scale radius 1, M = 1; positions as
    :func:`plummer_positions`), velocities from the isotropic distribution function (Aarseth,
    Henon & Wielen 1974) when ``virial``, else at rest; centre of mass and mean velocity at
    zero; no SPH (h = None)."""
    rng = np.random.default_rng(seed)
    r, pos = _plummer_draw(rng, n_particles, cut)  # velocities continue the same stream
    vel = np.zeros_like(pos)
    if virial:
        # rejection sampling of q = v / v_esc from g(q) = q^2 (1 - q^2)^3.5
        q = np.empty(n_particles)
        todo = np.arange(n_particles)
        while todo.size:
            x, y = rng.uniform(0, 1, todo.size), rng.uniform(0, 0.1, todo.size)
            ok = y < x**2 * (1 - x**2) ** 3.5
            q[todo[ok]] = x[ok]
            todo = todo[~ok]
        v = q * np.sqrt(2.0) * (1 + r**2) ** -0.25
        dv = rng.normal(size=(n_particles, 3))
        vel = v[:, None] * dv / np.linalg.norm(dv, axis=1, keepdims=True)
    pos -= pos.mean(0)
    vel -= vel.mean(0)
    m = np.full(n_particles, 1.0 / n_particles)
    return Scene("plummer", pos, vel, m, None, hydro=False)


# Sedov-Taylor blast wave (Sedov 1959; Kamm & Timmes 2007): R_s(t) = XI (E t^2 / rho_0)^(1/5)
SEDOV_XI = {5.0 / 3.0: 1.15167}


def sedov_blast(n_particles: int, *, energy: float = 1.0, radius: float = 1.0,
                rho0: float = 1.0, gamma: float = 5.0 / 3.0, ambient_pressure: float = 1e-6,
                blast_h: float = 2.0) -> Scene:
    """A Sedov-Taylor blast in a uniform, cold, self-gravity-free sphere: PHANTOM's
    close-packed lattice (:func:`fmmjax.phantom_lattice.closepacked_sphere`) of about
    ``n_particles`` in radius ``radius`` with density ``rho0``, at rest, ideal gas of ``gamma``
    at pressure ``ambient_pressure``, and ``energy`` added as internal energy to the particles
    within 2 h_b of the centre, weighted by the kernel W(r, h_b) (h_b = ``blast_h`` lattice
    smoothing lengths; u_i = E W_i / sum_j m_j W_j). For an adiabatic run (``energy=
    "adiabatic"``, hydro only): the shock radius follows R_s = xi_0 (E t^2 / rho0)^(1/5)
    (:data:`SEDOV_XI`: xi_0 = 1.15167 for gamma = 5/3) while the ambient pressure stays
    negligible and R_s well inside the sphere. meta holds energy, rho0, radius, gamma and
    xi_0 (where tabulated)."""
    from .phantom_lattice import closepacked_sphere
    from .sph import kernel_w

    pos, delta = closepacked_sphere(n_particles, radius)
    n = len(pos)
    m = np.full(n, rho0 * 4.0 / 3.0 * np.pi * radius**3 / n)
    # a close-packed lattice of spacing delta holds sqrt(2) / delta^3 particles per volume
    h = np.full(n, H_FACT * (delta**3 / np.sqrt(2.0)) ** (1 / 3))
    u = np.full(n, ambient_pressure / ((gamma - 1.0) * rho0))
    h_b = blast_h * h[0]
    w = np.asarray(kernel_w(np.linalg.norm(pos, axis=1) / h_b))
    u = u + energy * w / np.sum(m * w)
    meta = dict(energy=energy, rho0=rho0, radius=radius, gamma=gamma,
                ambient_pressure=ambient_pressure, blast_h=h_b)
    xi = SEDOV_XI.get(gamma)
    if xi is not None:
        meta["xi0"] = xi
    return Scene("sedov blast", pos, np.zeros_like(pos), m, h, gravity=False,
                 params=SPHParams(K=0.0, gamma=float(gamma)), meta=meta, u=u)
