"""The worst case of PHANTOM's asymmetric pair (section 4, eq. 32-34) by gradient ascent:
the map onto PHANTOM's acceptance region, the gradients against finite differences, the
leading order against eq. (33), and the search against random configurations."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from fmmjax import get_kernel
from fmmjax.expansion import centre_of_mass
from fmmjax.lab import worst_case as wc
from fmmjax.lab.pairs import fig2_configuration, fig2_eq33, fig2_residual

STEPWISE = get_kernel("stepwise", 3)
CELLS = wc.Cells(jnp.full(5, 0.2), jnp.full(3, 1 / 9), jnp.full(3, 2 / 9))  # mu = 1/2
THETA = 0.5


def size(pos, m):
    return float(jnp.max(jnp.linalg.norm(pos - centre_of_mass(pos, m), axis=1)))


@pytest.mark.parametrize("seed", [0, 1])
def test_configurations_are_inside_phantoms_acceptance_region(seed):
    params = wc.initial_parameters(jax.random.PRNGKey(seed), CELLS)
    (pa, ma), (p1, m1), (p2, m2) = wc.configuration(params, CELLS, THETA)
    pb, mb = jnp.concatenate([p1, p2]), jnp.concatenate([m1, m2])
    np.testing.assert_allclose(centre_of_mass(pb, mb), 0.0, atol=1e-15)
    np.testing.assert_allclose(centre_of_mass(pa, ma), [1.0, 0.0, 0.0], atol=1e-15)
    s_beta, s_alpha = size(pb, mb), size(pa, ma)
    assert s_beta <= THETA  # alpha accepts beta (4), r = 1
    for p, m in ((p1, m1), (p2, m2)):  # beta_i accept alpha
        assert s_alpha <= THETA * float(jnp.linalg.norm(centre_of_mass(p, m) - jnp.array([1.0, 0, 0])))


def test_gradients_match_finite_differences():
    params = wc.initial_parameters(jax.random.PRNGKey(3), CELLS)
    fn = jax.jit(functools.partial(wc.relative_residual, STEPWISE, cells=CELLS, theta=THETA))
    # reverse mode: what the search differentiates (value_and_grad)
    check_grads(fn, (params,), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)


def test_eq33_is_the_leading_order_of_the_residual():
    """For l << r the net force of (32) is eq. (33), and eq34_relative's |eq. 33| is it."""
    config = fig2_configuration(0.05, 1.0, angle=0.6, mass_ratio=0.5, n_alpha=1, n_child=1)
    f = np.asarray(fig2_residual(STEPWISE, config))
    f33 = np.asarray(fig2_eq33(config))
    assert np.linalg.norm(f - f33) < 0.1 * np.linalg.norm(f33)
    _, rel33 = wc.eq34_relative(config)
    pair = float(jnp.sum(config[0][1]) * (jnp.sum(config[1][1]) + jnp.sum(config[2][1])))
    assert float(rel33) == pytest.approx(np.linalg.norm(f33) / pair, rel=1e-10)


# the search against random configurations and eq. (34) is asserted by notebook 05 (run by
# tests/test_notebooks.py), not repeated here


@pytest.mark.parametrize("argv", [["--theta", "0"], ["--steps", "0"], ["--theta", "1.5"]])
def test_the_command_rejects_bad_options_before_any_work(argv):
    with pytest.raises(SystemExit):
        wc.main(argv)
