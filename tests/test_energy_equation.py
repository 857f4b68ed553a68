"""PHANTOM's energy equation and Cullen & Dehnen viscosity switch (fmmjax.sph) against brute
force and the identities they must satisfy: the hydro exchanges kinetic and thermal energy
without creating any (sum_i m_i (v_i . a_i + du_i/dt) = 0 at round-off), the exact linear
gradient reproduces a linear field, and the switch reads compression, not rotation."""

import jax
import jax.numpy as jnp
import numpy as np

import fmmjax
import pytest

from fmmjax import sph
from fmmjax.neighbours import DEFAULT_NEIGHBOUR_CAPACITY


@pytest.fixture(scope="module")
def blob():
    """A jittered cubic lattice (9^3, rho ~ 1) with random velocities and internal energies."""
    k, dx = 9, 0.1
    g = (np.arange(k) - (k - 1) / 2) * dx
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(3)
    pos = pos + rng.normal(scale=0.05 * dx, size=pos.shape)
    m = np.full(len(pos), dx**3)
    vel = rng.normal(scale=0.3, size=pos.shape)
    u = rng.uniform(0.5, 2.0, len(pos))
    alpha = rng.uniform(0.0, 1.0, len(pos))
    acc_prev = rng.normal(size=pos.shape)
    return pos, m, vel, u, alpha, acc_prev, np.full(len(pos), 1.2 * dx)


def forces(blob, params, conductivity_speed="projected", with_u=True, with_alpha=True):
    pos, m, vel, u, alpha, acc_prev, h0 = blob
    return sph.sph_forces(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(m), jnp.asarray(h0),
                          params, 1.2, leaf_size=10, capacity=DEFAULT_NEIGHBOUR_CAPACITY,
                          u=jnp.asarray(u) if with_u else None,
                          alpha=jnp.asarray(alpha) if with_alpha else None,
                          acc_prev=jnp.asarray(acc_prev), conductivity_speed=conductivity_speed)


def brute_rates(pos, vel, m, rho, h, omega, u, alpha, params, conductivity_speed):
    """O(N^2) accelerations and du/dt of :func:`fmmjax.sph.hydro_list_accelerations`'s
    docstring (Price et al. 2018, eqs. 35, 40-42)."""
    dx = pos[:, None] - pos[None]
    r = np.linalg.norm(dx, axis=-1)
    np.fill_diagonal(r, 1.0)
    vr = np.sum((vel[:, None] - vel[None]) * dx, -1) / r
    p = (params.gamma - 1) * rho * u
    c = np.sqrt(params.gamma * (params.gamma - 1) * u)

    def dw(hh):
        q = r / hh
        return np.where(q < 1, -3 * q + 2.25 * q**2,
                        np.where(q < 2, -0.75 * (2 - q) ** 2, 0.0)) / (np.pi * hh**4)

    dw_i, dw_j = dw(h[:, None]), dw(h[None, :])
    q_i = np.where(vr < 0, -0.5 * rho[:, None] * (alpha[:, None] * c[:, None]
                                                   + params.beta_av * np.abs(vr)) * vr, 0.0)
    q_j = np.where(vr < 0, -0.5 * rho[None, :] * (alpha[None, :] * c[None, :]
                                                   + params.beta_av * np.abs(vr)) * vr, 0.0)
    c_i = (p[:, None] + q_i) / (omega[:, None] * rho[:, None] ** 2) * dw_i
    c_j = (p[None, :] + q_j) / (omega[None, :] * rho[None, :] ** 2) * dw_j
    np.fill_diagonal(c_i, 0.0)
    np.fill_diagonal(c_j, 0.0)
    acc = -np.einsum("j,ij,ijk->ik", m, (c_i + c_j) / r, dx)
    if conductivity_speed == "projected":
        vsig_u = np.abs(vr)
    else:
        vsig_u = np.sqrt(np.abs(p[:, None] - p[None, :]) * 2 / (rho[:, None] + rho[None, :]))
    kern = 0.5 * (dw_i / (omega[:, None] * rho[:, None]) + dw_j / (omega[None, :] * rho[None, :]))
    np.fill_diagonal(kern, 0.0)
    dudt = (np.einsum("j,ij->i", m, c_i * vr)
            + np.einsum("j,ij->i", m, params.alpha_u * vsig_u * (u[:, None] - u[None, :]) * kern))
    return acc, dudt


@pytest.mark.parametrize("speed", ["projected", "pressure"])
def test_energy_equation_matches_brute_force_and_conserves_energy(blob, speed):
    pos, m, vel, u, alpha, _, _ = blob
    params = sph.SPHParams(gamma=5.0 / 3.0)
    f = forces(blob, params, speed)
    acc, dudt = np.asarray(f.acc), np.asarray(f.dudt)
    rho, h, omega = (np.asarray(a) for a in (f.rho, f.h, f.omega))
    acc_ref, dudt_ref = brute_rates(pos, vel, m, rho, h, omega, u, alpha, params, speed)
    assert np.max(np.abs(acc - acc_ref)) < 1e-12 * np.max(np.abs(acc_ref))
    assert np.max(np.abs(dudt - dudt_ref)) < 1e-12 * np.max(np.abs(dudt_ref))
    # the hydro only moves energy between kinetic and thermal: d/dt sum m (v^2/2 + u) = 0
    power = m * (np.sum(vel * acc, axis=1) + dudt)
    assert abs(power.sum()) < 1e-14 * np.sum(np.abs(m * np.sum(vel * acc, axis=1))
                                             + np.abs(m * dudt))
    assert np.linalg.norm(m @ acc) / np.sum(m * np.linalg.norm(acc, axis=1)) < 1e-14


def test_entropy_start_gives_the_barotropic_forces(blob):
    """u = K rho^(gamma - 1) / (gamma - 1) makes (gamma - 1) rho u = K rho^gamma and the same
    sound speed: the adiabatic forces equal the barotropic ones (the start of an adiabatic run
    from a polytrope), with the switch's per-particle alpha as well (then the adiabatic forces
    are the program of the brute-force test above)."""
    params = sph.SPHParams(K=0.7, gamma=2.0)
    baro = forces(blob, params, with_u=False)
    pos, m, vel, _, alpha, acc_prev, h0 = blob
    u = np.asarray(sph.entropy_energy(baro.rho, params))
    adia = forces((pos, m, vel, u, alpha, acc_prev, h0), params)
    np.testing.assert_allclose(adia.acc, baro.acc, rtol=1e-12, atol=1e-12 * np.abs(baro.acc).max())
    np.testing.assert_allclose(adia.vsig, baro.vsig, rtol=1e-12)


def test_exact_linear_gradient_reproduces_linear_fields(blob):
    pos, m, _, _, _, _, h0 = blob
    rng = np.random.default_rng(5)
    grad_v, grad_a = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    vel = pos @ grad_v.T + rng.normal(size=3)
    acc = pos @ grad_a.T
    n = len(pos)
    rho, h, _ = sph.density(pos, m, h0)

    @jax.jit
    def gradients(pos, vel, acc, m, rho, h):
        tree, lists = sph.neighbour_lists(pos, m, 1.2 * h, leaf_size=10,
                                          capacity=DEFAULT_NEIGHBOUR_CAPACITY)
        perm = tree.perm

        def slots(a, fill=0.0):
            return sph.permute_to_slots(a, perm, fill)

        gv, ga = sph.velocity_gradients(slots(pos), slots(vel), slots(acc), slots(m),
                                        tree.valid, slots(rho, 1.0), slots(h, 1.0), lists)
        return sph.permute_from_slots(gv, perm, n), sph.permute_from_slots(ga, perm, n)

    gv, ga = (np.asarray(g) for g in gradients(*(jnp.asarray(a) for a in
                                                 (pos, vel, acc, m, rho, h))))
    # every particle, edges included: the correction matrix makes the estimate exact
    assert np.max(np.abs(gv - grad_v)) < 1e-10
    assert np.max(np.abs(ga - grad_a)) < 1e-10


def test_switch_reads_compression_not_rotation():
    params = sph.SPHParams(alpha_min=0.0, alpha_max=1.0)
    h, c = np.array([0.1]), np.array([1.0])
    zero = np.zeros((1, 3, 3))
    rotation = np.array([[[0.0, -2.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    assert float(sph.switch_alpha_loc(rotation, zero, c, h, params)[0]) == 0.0
    # uniform convergence v = -x, a = 0: d(div v)/dt = -tr(G G) = -3, xi = 1
    converge = -np.eye(3)[None]
    expected = 10 * 0.1**2 * 3 / 1.0**2  # 0.3
    np.testing.assert_allclose(sph.switch_alpha_loc(converge, zero, c, h, params), [expected])
    # a strong compression saturates at alpha_max
    assert float(sph.switch_alpha_loc(100 * converge, zero, c, h, params)[0]) == 1.0
    # the step: a jump up to alpha_loc, an implicit decay toward it on tau = h / (0.1 c)
    up = sph.switch_alpha_update(np.array([0.1]), np.array([0.8]), c, h, 1e-3)
    assert float(up[0]) == 0.8
    dt, tau = 0.05, 0.1 / (0.1 * 1.0)
    down = sph.switch_alpha_update(np.array([0.9]), np.array([0.1]), c, h, dt)
    np.testing.assert_allclose(down, [(0.9 + dt * 0.1 / tau) / (1 + dt / tau)])


# ---- the energy equation and the switch in the time loop -------------------------------------

N_STAR = 400
T_SHORT = 12.0


@pytest.fixture(scope="module")
def adiabatic_run():
    from fmmjax import integrator, scenes
    star = scenes.neutron_star(N_STAR)
    return star, integrator.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8,
                                     progress=False, energy="adiabatic", viscosity="switch")


def test_adiabatic_start_is_the_barotropic_start_and_momentum_stays_at_round_off(adiabatic_run):
    """u from the entropy K at the first density: the t = 0 row equals the barotropic run's
    (same forces, same thermal energy); the mutual walk keeps sum m v at round-off with the
    energy equation and the switch."""
    import jax.numpy as jnp

    from fmmjax import integrator
    star, (state, diag) = adiabatic_run
    baro = integrator.run_config(hydro=True, gravity=True)
    adia = integrator.run_config(hydro=True, gravity=True, energy="adiabatic",
                                 viscosity="switch")
    args = [jnp.asarray(a) for a in (star.positions, star.velocities, star.masses, star.h)]
    params = star.params._replace(**{k: float(v) for k, v in star.params._asdict().items()})
    s_b, d_b, _ = integrator.initial_state(*args, 0.5, params, baro)
    u0 = integrator.initial_energies(star)
    s_a, d_a, _ = integrator.initial_state(*args, 0.5, params, adia, u0)
    np.testing.assert_allclose(s_a.acc, s_b.acc, rtol=1e-10, atol=1e-12 * float(
        jnp.max(jnp.abs(s_b.acc))))
    np.testing.assert_allclose(float(d_a["e_therm"]), float(d_b["e_therm"]), rtol=1e-12)
    np.testing.assert_allclose(diag["e_therm"][0], float(d_b["e_therm"]), rtol=1e-12)
    # the switch: alpha in [alpha_min, alpha_max], and raised somewhere by the collapse
    alpha = np.asarray(state.alpha)
    assert alpha.min() >= 0.0 and alpha.max() <= 1.0 and alpha.max() > 0.0
    p = np.linalg.norm(diag["momentum"], axis=1)
    scale = np.sum(star.masses * np.linalg.norm(np.asarray(state.v), axis=1))
    assert p.max() < 1e-13 * scale
    # e_therm is sum m u of the state's u
    np.testing.assert_allclose(diag["e_therm"][-1], float(np.sum(star.masses
                                                                  * np.asarray(state.u))),
                               rtol=1e-12)


@pytest.mark.slow
def test_adiabatic_checkpoint_resume_gives_the_same_run(adiabatic_run, tmp_path):
    from fmmjax import integrator
    star, (state, diag) = adiabatic_run
    path = tmp_path / "run.npz"
    kw = dict(theta=0.5, steps_per_chunk=8, progress=False, energy="adiabatic",
              viscosity="switch", checkpoint=path)
    integrator.simulate(star, T_SHORT, max_chunks=1, **kw)
    state2, diag2 = integrator.simulate(star, T_SHORT, **kw)
    for k in ("e_therm", "e_kin", "com", "dt"):
        np.testing.assert_array_equal(diag2[k], diag[k])
    for f in ("x", "u", "alpha", "alpha_loc", "dudt"):
        np.testing.assert_array_equal(np.asarray(getattr(state2, f)),
                                      np.asarray(getattr(state, f)))
    # a barotropic run of the same scene does not resume the adiabatic checkpoint
    with pytest.raises(ValueError, match="another run"):
        integrator.simulate(star, T_SHORT, theta=0.5, steps_per_chunk=8, progress=False,
                            checkpoint=path)


@pytest.mark.optimised
def test_sedov_blast_shock_radius_and_energy():
    """The Sedov-Taylor blast (hydro only, adiabatic, switch): the shock at the analytic
    R_s = xi_0 (E t^2 / rho_0)^(1/5) = 0.6 R within two radial bins (measured 0.6125 at
    N = 4093), E_kin + E_therm conserved to the leapfrog's error (measured 9e-4), momentum at
    round-off, the medium ahead of the shock undisturbed."""
    from fmmjax.lab.sedov import sedov_run
    row = sedov_run(4000, "switch")
    assert abs(row["r_measured"] - row["r_analytic"]) <= 0.05
    assert row["peak"] > 1.2
    assert row["energy_error"] < 2e-3
    assert row["momentum"] < 1e-13


def test_bad_physics_options_raise_before_any_work():
    from fmmjax import integrator, scenes
    star = scenes.neutron_star(50)
    with pytest.raises(ValueError, match="energy must be one of"):
        integrator.simulate(star, 1.0, energy="isothermal", progress=False)
    with pytest.raises(ValueError, match="viscosity must be one of"):
        integrator.simulate(star, 1.0, viscosity="morris", progress=False)
    with pytest.raises(ValueError, match="need an SPH scene"):
        integrator.simulate(scenes.plummer(50).replace(h=np.full(50, 0.1)), 1.0,
                            energy="adiabatic", progress=False)
    blast = scenes.sedov_blast(200)
    with pytest.raises(ValueError, match="only the energy equation uses"):
        integrator.simulate(blast, 1.0, progress=False)
    with pytest.raises(ValueError, match="u must be a finite"):
        integrator.simulate(blast.replace(u=-blast.u), 1.0, energy="adiabatic",
                            progress=False)
    with pytest.raises(ValueError, match="alpha_min"):
        integrator.simulate(star.replace(params=star.params._replace(alpha_min=2.0)), 1.0,
                            viscosity="switch", progress=False)


@pytest.mark.slow
def test_softening_grad_h_makes_the_star_conserve_energy_at_second_order():
    """Adaptive softening conserves energy only with its grad-h term and the self-energy
    (Price & Monaghan 2007): with softening_grad_h the total e_kin + e_therm + e_pot + e_self of
    an adiabatic star (theta = 0: no tree error) falls ~3x for half the step (measured N = 300:
    -7.1e-4 -> -2.5e-4), where without it the error stays at +0.8% for any step (+0.79%,
    +0.84%). The runs take every choice of fmmjax.PHANTOM but theta (PHANTOM's walk on its com
    tree at theta = 0 is the direct sum), so the preset's test below reuses their program; the
    step factors are traced, so the two runs are one compiled program."""
    from fmmjax import integrator, scenes
    star = scenes.neutron_star(300)
    errors = []
    programs = integrator.run_chunk._cache_size()
    for c in (0.3, 0.15):
        _, d = integrator.simulate(star, 20.0, **{**fmmjax.PHANTOM, "theta": 0.0, "c_cour": c,
                                                  "c_force": c * 0.25 / 0.3},
                                   steps_per_chunk=64, progress=False)
        e = d["e_kin"] + d["e_therm"] + d["e_pot"] + d["e_self"]
        errors.append(abs(e[-1] - e[0]) / abs(e[0]))
        assert np.max(np.linalg.norm(d["momentum"], axis=1)) < 1e-15
    assert errors[0] < 3e-3
    assert errors[1] < 0.5 * errors[0]
    assert integrator.run_chunk._cache_size() == programs + 1


@pytest.mark.slow
def test_a_run_with_every_phantom_choice():
    """fmmjax.PHANTOM as it is (theta 0.5; the program of the test above): alpha stays in
    [alpha_min, alpha_max] and u finite. The random star is built in +-x pairs, and PHANTOM's
    com split keeps that mirror symmetry in every tree of the run (the median split does not:
    tests/test_com_split.py), so even PHANTOM's one-sided walk leaves no net force beyond
    round-off over these 64 steps (measured: median 2e-19 of sum m |a| ~ 1e-2)."""
    from fmmjax import scenes
    star = scenes.neutron_star(300)
    state, d = fmmjax.simulate(star, 20.0, steps_per_chunk=64, max_chunks=1, progress=False,
                               **fmmjax.PHANTOM)
    assert state.u is not None and np.all(np.isfinite(d["e_therm"])) and len(d["t"]) > 10
    alpha = np.asarray(state.alpha)
    assert alpha.min() >= star.params.alpha_min and alpha.max() <= star.params.alpha_max
    assert alpha.max() > alpha.min()
    f = np.linalg.norm(d["net_force_gravity"][1:], axis=1)
    scale = float(np.sum(np.asarray(star.masses) * np.linalg.norm(np.asarray(state.acc), axis=1)))
    assert np.max(f) < 1e-14 * scale
