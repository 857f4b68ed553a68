"""SPH density / smoothing length and hydrodynamic forces (fmmjax.sph) against brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmmjax import sph


def brute_density(pos, m, h):
    r = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    q = r / h[:, None]
    w = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, np.where(q < 2, 0.25 * (2 - q) ** 3, 0.0))
    return (m[None, :] * w / (np.pi * h[:, None] ** 3)).sum(1)


def brute_hydro(pos, vel, m, rho, h, omega, params):
    """Direct O(N^2) evaluation of the module docstring's momentum equation."""
    dx = pos[:, None] - pos[None]
    r = np.linalg.norm(dx, axis=-1)
    np.fill_diagonal(r, 1.0)
    dv = vel[:, None] - vel[None]
    vr = np.sum(dv * dx, -1) / r
    c = np.sqrt(params.gamma * params.K * rho ** (params.gamma - 1))
    p = params.K * rho**params.gamma

    def dw(q):
        return np.where(q < 1, -3 * q + 2.25 * q**2, np.where(q < 2, -0.75 * (2 - q) ** 2, 0.0))

    q_i = np.where(vr < 0, -0.5 * rho[:, None] * (params.alpha_av * c[:, None]
                                                   + params.beta_av * np.abs(vr)) * vr, 0.0)
    q_j = np.where(vr < 0, -0.5 * rho[None, :] * (params.alpha_av * c[None, :]
                                                   + params.beta_av * np.abs(vr)) * vr, 0.0)
    coeff = ((p[:, None] + q_i) / (omega[:, None] * rho[:, None] ** 2)
             * dw(r / h[:, None]) / (np.pi * h[:, None] ** 4)
             + (p[None, :] + q_j) / (omega[None, :] * rho[None, :] ** 2)
             * dw(r / h[None, :]) / (np.pi * h[None, :] ** 4)) / r
    np.fill_diagonal(coeff, 0.0)
    return -np.einsum("j,ij,ijk->ik", m, coeff, dx)


@pytest.fixture(scope="module")
def jittered_lattice():
    k, dx = 9, 0.1
    g = (np.arange(k) - (k - 1) / 2) * dx
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    pos = pos + np.random.default_rng(0).normal(scale=0.02 * dx, size=pos.shape)
    m = np.full(len(pos), dx**3)  # rho_0 = 1
    return pos, m, dx


@pytest.fixture(scope="module")
def lattice_density(jittered_lattice):
    pos, m, dx = jittered_lattice
    rho, h, omega = sph.density(pos, m, np.full(len(pos), 0.9 * dx))
    return np.asarray(rho), np.asarray(h), np.asarray(omega)


def test_density_matches_brute_force_and_h_relation(jittered_lattice, lattice_density):
    pos, m, dx = jittered_lattice
    rho, h, omega = lattice_density
    np.testing.assert_allclose(rho, brute_density(pos, m, h), rtol=1e-13)
    np.testing.assert_allclose(h, sph.H_FACT * (m / rho) ** (1 / 3), rtol=1e-5)
    inner = np.all(np.abs(pos) < 4 * dx - 2.5 * dx, axis=1)
    assert inner.sum() > 20
    # M4 on a jittered cubic lattice with h = 1.2 dx: interior density within 2% of rho_0
    assert np.all(np.abs(rho[inner] - 1.0) < 0.02)
    assert np.all((omega > 0.5) & (omega < 1.5))


def test_hydro_forces_match_brute_force_and_conserve_momentum(jittered_lattice,
                                                                lattice_density):
    pos, m, dx = jittered_lattice
    rho, h, omega = lattice_density
    vel = np.random.default_rng(1).normal(scale=0.3, size=pos.shape)
    params = sph.SPHParams(K=0.7, gamma=2.0)
    acc, vsig = sph.hydro_accelerations(pos, vel, m, rho, h, omega, params)
    acc = np.asarray(acc)
    ref = brute_hydro(pos, vel, m, rho, h, omega, params)
    scale = np.max(np.linalg.norm(ref, axis=1))
    assert np.max(np.abs(acc - ref)) < 1e-12 * scale
    assert np.linalg.norm(m @ acc) / np.sum(m * np.linalg.norm(acc, axis=1)) < 1e-15
    c = np.sqrt(params.gamma * params.K * rho)
    assert np.all(np.asarray(vsig) >= c * (1 - 1e-14))


def test_short_search_radius_is_redone_not_clamped(jittered_lattice, lattice_density):
    """A first guess far too small: the solved h exceeds the search radius, the search is redone,
    and the answer equals the one from a good guess."""
    pos, m, dx = jittered_lattice
    rho, h, _ = sph.density(pos, m, np.full(len(pos), 0.3 * dx))
    np.testing.assert_allclose(h, lattice_density[1], rtol=1e-5)
    np.testing.assert_allclose(rho, lattice_density[0], rtol=1e-5)


def test_density_jit_matches_and_float32(jittered_lattice, lattice_density):
    pos, m, dx = jittered_lattice
    rho32, h32, _ = sph.density(pos.astype(np.float32), m.astype(np.float32),
                                np.full(len(pos), 0.9 * dx, np.float32))
    assert rho32.dtype == jnp.float32
    np.testing.assert_allclose(rho32, lattice_density[0], rtol=2e-5)
    np.testing.assert_allclose(h32, lattice_density[1], rtol=2e-5)


def test_kernel_normalisation_and_derivative():
    q = np.linspace(0, 2.5, 200001)
    w = np.asarray(sph.kernel_w(jnp.asarray(q)))
    # int W d^3r = 4 pi / pi * int w q^2 dq = 1
    assert abs(4 * np.trapezoid(w * q**2, q) - 1) < 1e-9
    dw = jax.vmap(jax.grad(sph.kernel_w))(jnp.asarray(q[:-1] + 1e-7))
    np.testing.assert_allclose(np.asarray(sph.kernel_dw(jnp.asarray(q[:-1] + 1e-7))), dw,
                               atol=1e-12)


def test_edge_particle_with_far_too_large_guess_converges():
    """neutron_star(500)'s outermost particles start with h = 5.1 where the root is 3.9: there
    f'(h) < 0 and plain Newton ran h away (to 4.7e4, 'could not size the lists'); the fixed-point
    fallback converges. h then satisfies h = h_fact (m/rho)^(1/3)."""
    from fmmjax import scenes

    star = scenes.neutron_star(500)
    rho, h, _ = sph.density(star.positions, star.masses, star.h)
    np.testing.assert_allclose(h, sph.H_FACT * (star.masses / rho) ** (1 / 3), rtol=1e-5)
    assert float(jnp.max(h)) < 5.0


def test_a_particle_that_leaves_its_search_does_not_stop_the_others():
    """rho_i depends on h_i alone: one particle whose h leaves its search radius is frozen
    there (list_ok False) while every other particle's iteration goes on to its root (the
    solve used to stop everyone at the first leaver: one more search per leaver)."""
    from fmmjax.neighbours import DEFAULT_NEIGHBOUR_CAPACITY

    rng = np.random.default_rng(11)
    pos = rng.uniform(-1.0, 1.0, (300, 3))
    m = np.full(300, 1.0 / 300)
    _, h_true, _ = sph.density(pos, m, np.full(300, 0.3))
    h_true = np.asarray(h_true)
    leaver = int(np.argmax(h_true))
    h_search = 1.2 * h_true
    h_search[leaver] = 0.9 * h_true[leaver]  # its root lies outside its search

    @jax.jit
    def solve(x, mm, hs, h0):
        tree, lists = sph.neighbour_lists(x, mm, hs, leaf_size=10,
                                          capacity=DEFAULT_NEIGHBOUR_CAPACITY)
        p = tree.perm
        res = sph.solve_density(sph.permute_to_slots(x, p), sph.permute_to_slots(mm, p),
                                tree.valid, sph.permute_to_slots(h0, p, 1.0),
                                sph.permute_to_slots(hs, p, 1.0), lists)
        return res, sph.permute_from_slots(res.h, p, x.shape[0])

    res, h = solve(pos, m, h_search, 0.85 * h_true)
    h = np.asarray(h)
    assert not bool(res.list_ok) and bool(res.converged)
    assert h[leaver] > h_search[leaver]
    others = np.arange(300) != leaver
    np.testing.assert_allclose(h[others], h_true[others], rtol=1e-5)
