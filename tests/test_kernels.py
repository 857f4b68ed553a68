"""The two kernels: Newton's third law for mutual pairs (section 3), equality with PHANTOM's
literal formulas (eq. 6-8, eq. 29-31, reference section 6.2), convergence in p."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmmjax import phantom_m2l
from fmmjax.expansion import centre_of_mass
from fmmjax.kernels import get_kernel, stepwise_kernel, symmetric_kernel
from fmmjax.lab.pairs import convergence_in_p, random_cluster_pair

from _shared import KERNEL_IDS, KERNELS, field_fn, max_rel, residual_fn

N_CLUSTER = 12
N_DRAWN_KERNELS = 7  # stepwise and p 1-6 (KERNELS order)


@pytest.mark.slow
@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), separation=st.floats(3.0, 40.0),
       kernel_i=st.integers(0, N_DRAWN_KERNELS - 1), n_live_a=st.integers(1, N_CLUSTER),
       n_live_b=st.integers(1, N_CLUSTER), mass_spread=st.floats(0.0, 0.99))
def test_mutual_pair_conserves_momentum(seed, separation, kernel_i, n_live_a, n_live_b,
                                        mass_spread):
    """|F_A + F_B| / |F| at float64 round-off for random well-separated clusters, any kernel.

    Cluster sizes vary by giving trailing particles zero mass (fixed shapes: one compile per
    kernel). Drawn from stepwise and p 1-6: p 7 and 8 compile in 7 and 15 s, and their
    symmetry is the same construction (test_kept_sets_are_symmetric_in_force_orders).
    """
    pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(seed), N_CLUSTER, N_CLUSTER,
                                         separation)
    ma = (1 + mass_spread * (ma - 1)) * (jnp.arange(N_CLUSTER) < n_live_a)
    mb = (1 + mass_spread * (mb - 1)) * (jnp.arange(N_CLUSTER) < n_live_b)
    res, f_a, f_b = residual_fn(KERNELS[kernel_i])(pa, ma, pb, mb)
    assert float(res) < 1e-14, (KERNEL_IDS[kernel_i], float(res))
    assert float(jnp.linalg.norm(f_a)) > 0


@pytest.mark.parametrize("kernel", KERNELS, ids=KERNEL_IDS)
def test_kept_sets_are_symmetric_in_force_orders(kernel):
    """The kept set in force orders (n = |k| - 1, m) is symmetric under n <-> m for every
    kernel: the structural reason for Newton's third law of a mutual pair (module docstring
    of fmmjax.kernels), checked without compiling the pair."""
    force_orders = {(k - 1, m) for k, m in kernel.allowed if k >= 1}
    assert force_orders == {(m, n) for n, m in force_orders}
    assert (0, 0) in force_orders


@pytest.mark.parametrize("kernel", KERNELS, ids=KERNEL_IDS)
def test_mutual_shortcut_matches_separate_m2l(kernel):
    pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(5))
    za, zb = centre_of_mass(pa, ma), centre_of_mass(pb, mb)
    mom_a, mom_b = kernel.p2m(pa, ma, za), kernel.p2m(pb, mb, zb)
    la, lb = kernel.m2l_mutual(kernel.derivatives(za - zb), mom_a, mom_b)
    np.testing.assert_allclose(la, kernel.m2l(kernel.derivatives(za - zb), mom_b), rtol=1e-12,
                               atol=1e-16)
    np.testing.assert_allclose(lb, kernel.m2l(kernel.derivatives(zb - za), mom_a), rtol=1e-12,
                               atol=1e-16)


def test_float32_floor():
    """Float32 inputs stay float32; the momentum residual sits at float32 round-off."""
    worst = 0.0
    for kernel in (stepwise_kernel(), symmetric_kernel(3), symmetric_kernel(5)):
        for seed in range(4):
            pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(seed), dtype=jnp.float32)
            res, f_a, _ = residual_fn(kernel)(pa, ma, pb, mb)
            assert f_a.dtype == jnp.float32
            worst = max(worst, float(res))
    assert worst < 2e-6


def _pair():
    return random_cluster_pair(jax.random.PRNGKey(1), separation=4.0)


def test_fnode_formulas_match_autodiff_of_eq6():
    pa, ma, pb, mb = _pair()
    zb = centre_of_mass(pb, mb)
    r = centre_of_mass(pa, ma) - zb
    quad = phantom_m2l.traceless_quadrupole(pb - zb, mb)
    explicit = phantom_m2l.fnode_v2025(r, jnp.sum(mb), quad)
    auto = phantom_m2l.fnode_v2025_autodiff(r, jnp.sum(mb), quad)
    for a, b in zip(explicit[:3], auto):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-16)


def test_stepwise_equals_phantom_eq6_to_8_and_restricted_p5():
    pa, ma, pb, mb = _pair()
    za, zb = centre_of_mass(pa, ma), centre_of_mass(pb, mb)
    fnode = phantom_m2l.fnode_v2025(za - zb, jnp.sum(mb),
                                    phantom_m2l.traceless_quadrupole(pb - zb, mb))
    literal = jax.vmap(lambda d: phantom_m2l.fnode_l2p(fnode, d))(pa - za)
    step, _ = field_fn(stepwise_kernel())(pa, ma, pb, mb)
    assert max_rel(step, literal) < 1e-14
    restricted = symmetric_kernel(5).restricted(2, 2)
    assert restricted.allowed == stepwise_kernel().allowed
    res, _ = field_fn(restricted)(pa, ma, pb, mb)
    assert max_rel(step, res) < 1e-14
    # and it is *not* the p = 3 series (it has the (1,2), (2,1), (2,2) terms of eq. 29)
    p3, _ = field_fn(symmetric_kernel(3))(pa, ma, pb, mb)
    assert max_rel(step, p3) > 1e-6


def test_phantom_head_m2l_is_symmetric_p3_in_acceleration():
    """HEAD compute_M2L = symmetric p = 3 for accelerations; its potential lacks the p = 3
    octupole term -M_3 : d^3 G that the total-order series keeps."""
    pa, ma, pb, mb = _pair()
    za, zb = centre_of_mass(pa, ma), centre_of_mass(pb, mb)
    head = phantom_m2l.m2l_head(za - zb, jnp.sum(mb), phantom_m2l.second_moments(pb - zb, mb))
    lit = jax.vmap(lambda d: phantom_m2l.fnode_l2p(head, d))(pa - za)
    p3, _ = field_fn(symmetric_kernel(3))(pa, ma, pb, mb)
    assert max_rel(p3, lit) < 1e-14
    k = symmetric_kernel(3)
    mom = k.p2m(pb, mb, zb)
    local = k.m2l(k.derivatives(za - zb), mom)
    octupole = -jnp.sum(mom[10:20] * k.derivatives(za - zb)[10:20])
    np.testing.assert_allclose(head[3] + octupole, local[0], rtol=1e-13)
    assert abs(float(octupole)) > 1e-6 * abs(float(local[0]))


@pytest.mark.slow
def test_convergence_in_p_is_geometric():
    pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(7), 64, 64, separation=6.0)
    # p = 1..6 (orders 7 and 8 cost more compile than they add; measured: worst 0.28 at p = 1,
    # 2.0e-4 at p = 6, rate 0.235 per order)
    rows = convergence_in_p([symmetric_kernel(p) for p in range(1, 7)], pa, ma, pb, mb)
    worst = np.array([r["max"] for r in rows])
    phi = np.array([r["phi_rel_l2"] for r in rows])
    assert np.all(np.diff(np.log(worst)) < 0) and np.all(np.diff(np.log(phi)) < 0)
    rate = np.exp(np.polyfit(np.arange(1, 7), np.log(worst), 1)[0])
    assert rate < 0.4  # (s_A + s_B) / r = 1/3
    assert worst[-1] < 3e-4


def test_kernel_interface_and_errors():
    assert get_kernel("stepwise") is stepwise_kernel()
    assert get_kernel("symmetric", 4).derivative_order == 4
    assert stepwise_kernel().derivative_order == 5
    with pytest.raises(ValueError, match="kernel"):
        get_kernel("octopus")
    for bad in (0, 11, 2.5):
        with pytest.raises(ValueError, match="order"):
            symmetric_kernel(bad)


def test_no_recompile_on_new_values():
    kernel = symmetric_kernel(4)
    fn = residual_fn(kernel)
    pa, ma, pb, mb = random_cluster_pair(jax.random.PRNGKey(0))
    fn(pa, ma, pb, mb)
    before = fn._cache_size()
    for seed in (1, 2):
        fn(*random_cluster_pair(jax.random.PRNGKey(seed), separation=7.0))
    assert fn._cache_size() == before


def test_vmap_matches_loop():
    kernel = symmetric_kernel(3)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    batch = jax.vmap(lambda k: random_cluster_pair(k))(keys)
    vm = jax.vmap(lambda *a: residual_fn(kernel)(*a)[1])(*batch)
    loop = jnp.stack([residual_fn(kernel)(*[b[i] for b in batch])[1] for i in range(4)])
    np.testing.assert_allclose(vm, loop, rtol=1e-13)
    from fmmjax.lab.pairs import pair_force_residual

    with jax.disable_jit():
        nojit = pair_force_residual(kernel, *[b[0] for b in batch])[1]
    np.testing.assert_allclose(nojit, loop[0], rtol=1e-13)
