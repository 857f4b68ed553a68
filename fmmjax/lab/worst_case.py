"""The worst case of PHANTOM's asymmetric pair (section 4), found by gradient ascent.

The paper bounds the net force of the asymmetric pair of Fig. 2 -- a leaf alpha that takes the
super-cell beta = beta1 u beta2 whole (one M2L), while the leaves beta1 and beta2 each take
alpha -- by the leading-order expansion (33) maximised over the direction of x (eq. 34):
F ~ 4 l^3 M_alpha M_beta mu (1 - mu) / r^5, mu = M_beta1 / M_beta2 <= 1, l = |x| the distance
of beta1's centre of mass from beta's. Nobody has searched the configurations for the real
worst case. Here the particles of the three cells move freely, at fixed topology (the same
particles in each cell, the same masses) and inside the region where PHANTOM's walk makes
exactly these interactions:

* alpha accepts beta (criterion (4), source MAC): s_beta <= theta r;
* beta1 and beta2 accept alpha: s_alpha <= theta (r - s_beta) <= theta r_i (r_i >= r - s_beta
  the distance of beta_i's centre from alpha's), which also keeps the cells apart
  (s_alpha + s_beta < r, the overlap test (5) without softening).

:func:`configuration` maps free parameters (raw particle offsets and two logits) onto that
region, with r = 1 (everything else is scale-free). The objective is the net force relative to
the pair force, |F_(beta->alpha) + F_(alpha->beta1) + F_(alpha->beta2)| / |F_(beta->alpha)|
(eq. 32), maximised with optax's Adam from several random starts; random configurations drawn
by the same map give the comparison. Gradients are JAX's through the whole P2M -> M2L -> L2P
chain of each kernel (checked against finite differences with ``jax.test_util.check_grads``).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..expansion import centre_of_mass
from ..kernels import Kernel
from .pairs import batched_cell_forces

__all__ = ["Cells", "configuration", "relative_residual", "eq34_relative", "search",
           "random_configurations", "SearchResult", "initial_parameters", "worst_case_rows",
           "COLUMNS"]


class Cells(NamedTuple):
    """Fixed topology: particle masses of alpha (n_a,), beta1 (n_1,) and beta2 (n_2,)."""

    m_alpha: jax.Array
    m_beta1: jax.Array
    m_beta2: jax.Array


def _unit_size(offsets, masses):
    """Offsets re-centred on their centre of mass and scaled to size (max distance) 1."""
    y = offsets - centre_of_mass(offsets, masses)
    return y / jnp.max(jnp.linalg.norm(y, axis=1))


def configuration(params, cells: Cells, theta, point_alpha: bool = False):
    """The cells ((pos, m) of alpha, beta1, beta2) of free ``params``: beta's centre of mass
    at the origin with size s_beta = theta sigmoid(params["s_beta"]), alpha's at (1, 0, 0)
    with size s_alpha = theta (1 - s_beta) sigmoid(params["s_alpha"]); the raw offsets
    params["alpha"] (n_a, 3) and params["beta"] (n_1 + n_2, 3) give the shapes (re-centred,
    scaled to these sizes). ``point_alpha``: alpha's particles all at its centre (size 0, the
    paper's leaf alpha in eq. 33-35). Distances in units of r."""
    n1 = cells.m_beta1.shape[0]
    m_beta = jnp.concatenate([cells.m_beta1, cells.m_beta2])
    s_beta = theta * jax.nn.sigmoid(params["s_beta"])
    s_alpha = theta * (1.0 - s_beta) * jax.nn.sigmoid(params["s_alpha"])
    beta = _unit_size(params["beta"], m_beta) * s_beta
    if point_alpha:
        alpha = jnp.zeros_like(params["alpha"])
    else:
        alpha = _unit_size(params["alpha"], cells.m_alpha) * s_alpha
    alpha = alpha + jnp.array([1.0, 0.0, 0.0], alpha.dtype)
    return ((alpha, cells.m_alpha), (beta[:n1], cells.m_beta1), (beta[n1:], cells.m_beta2))


def relative_residual(kernel: Kernel, params, cells: Cells, theta, point_alpha: bool = False):
    """|F| / |F_(beta->alpha)| of eq. (32) for the configuration of ``params`` (scalar)."""
    alpha, beta1, beta2 = configuration(params, cells, theta, point_alpha)
    beta = (jnp.concatenate([beta1[0], beta2[0]]), jnp.concatenate([beta1[1], beta2[1]]))
    # the three forces of eq. (32) once (fmmjax.lab.pairs.fig2_residual sums the same list);
    # the first is the pair force F_(beta->alpha)
    forces = batched_cell_forces(kernel, [(alpha, beta), (beta1, alpha), (beta2, alpha)])
    return jnp.linalg.norm(jnp.sum(forces, axis=0)) / jnp.linalg.norm(forces[0])


def eq34_relative(config):
    """Eq. (34) relative to the pair force at leading order, 4 (l / r)^3 mu (1 - mu) with the
    configuration's l, r and mu = M_light / M_heavy of beta's children; and |eq. (33)| / pair
    force (the leading-order value for this x)."""
    (pa, ma), (p1, m1), (p2, m2) = config
    mb1, mb2 = jnp.sum(m1), jnp.sum(m2)
    z1, z2 = centre_of_mass(p1, m1), centre_of_mass(p2, m2)
    zb = (mb1 * z1 + mb2 * z2) / (mb1 + mb2)
    r = jnp.linalg.norm(centre_of_mass(pa, ma) - zb)
    light = jnp.where(mb1 <= mb2, 1, 2)
    l = jnp.where(light == 1, jnp.linalg.norm(z1 - zb), jnp.linalg.norm(z2 - zb))
    mu = jnp.minimum(mb1, mb2) / jnp.maximum(mb1, mb2)
    bound = 4.0 * (l / r) ** 3 * mu * (1.0 - mu)
    pair = jnp.sum(ma) * (mb1 + mb2) / r**2
    # eq. (33) is written for beta1 the lighter child, in the frame of alpha's direction
    axis1 = (centre_of_mass(pa, ma) - zb) / r
    x = jnp.where(light == 1, z1 - zb, z2 - zb)
    x1 = x @ axis1
    x2 = jnp.linalg.norm(x - x1 * axis1)
    pref = jnp.sum(ma) * (mb1 + mb2) * mu * (1.0 - mu) / r**5
    f33 = jnp.hypot(2.0 * pref * (2 * x1**2 - 3 * x2**2) * x1,
                    1.5 * pref * (x2**2 - 4 * x1**2) * x2)
    return bound, f33 / pair


def initial_parameters(key, cells: Cells, dtype=jnp.float64):
    """Random free parameters: Gaussian raw offsets, logits uniform in [-2, 2]."""
    ka, kb, ks = jax.random.split(key, 3)
    n_b = cells.m_beta1.shape[0] + cells.m_beta2.shape[0]
    logits = jax.random.uniform(ks, (2,), dtype, -2.0, 2.0)
    return dict(alpha=jax.random.normal(ka, (cells.m_alpha.shape[0], 3), dtype),
                beta=jax.random.normal(kb, (n_b, 3), dtype),
                s_beta=logits[0], s_alpha=logits[1])


@functools.lru_cache(maxsize=None)
def _value_and_grad(kernel: Kernel, point_alpha: bool):
    return jax.jit(jax.value_and_grad(functools.partial(relative_residual, kernel,
                                                        point_alpha=point_alpha)))


@functools.lru_cache(maxsize=None)
def _value(kernel: Kernel, point_alpha: bool):
    return jax.jit(jax.vmap(functools.partial(relative_residual, kernel,
                                              point_alpha=point_alpha),
                            in_axes=(0, None, None)))


def random_configurations(kernel: Kernel, cells: Cells, theta, count: int, seed: int = 0,
                          point_alpha: bool = False):
    """The relative residual (count,) of ``count`` random configurations (same map)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), count)
    params = jax.vmap(lambda k: initial_parameters(k, cells, cells.m_alpha.dtype))(keys)
    return np.asarray(_value(kernel, point_alpha)(params, cells, theta))


class SearchResult(NamedTuple):
    """What :func:`search` returns: the best relative residual and its parameters, the history
    of the best run (steps,), and the best value of each start (starts,)."""

    value: float
    params: dict
    history: np.ndarray
    per_start: np.ndarray


def search(kernel: Kernel, cells: Cells, theta, *, starts: int = 4, steps: int = 300,
           learning_rate: float = 0.05, seed: int = 0, point_alpha: bool = False
           ) -> SearchResult:
    """Maximise :func:`relative_residual` over the free parameters with optax's Adam from
    ``starts`` random starts of ``steps`` steps each (one compiled value-and-gradient)."""
    import optax

    opt = optax.adam(learning_rate)
    fn = _value_and_grad(kernel, point_alpha)
    best = (-np.inf, None, None)
    per_start = []
    for k in jax.random.split(jax.random.PRNGKey(seed), starts):
        params = initial_parameters(k, cells, cells.m_alpha.dtype)
        state = opt.init(params)
        history, top, top_params = [], -np.inf, params
        for _ in range(steps):
            value, grad = fn(params, cells, theta)
            value = float(value)
            history.append(value)
            if value > top:
                top, top_params = value, params
            updates, state = opt.update(jax.tree.map(jnp.negative, grad), state, params)
            params = optax.apply_updates(params, updates)
        per_start.append(top)
        if top > best[0]:
            best = (top, top_params, np.asarray(history))
    return SearchResult(best[0], best[1], best[2], np.asarray(per_start))


COLUMNS = [("theta", "theta", ".2g"), ("alpha", "alpha"), ("kernel", "kernel"),
           ("random median", "random_median", ".2e"), ("random p99", "random_p99", ".2e"),
           ("random max", "random_max", ".3f"), ("search", "worst", ".3f"),
           ("eq. 34 at the worst", "eq34_at_worst", ".3f"),
           ("eq. 34 max 4 theta^3 mu(1-mu)", "eq34_max", ".3f"), ("l / r at the worst", "l_r", ".3f"),
           ("s_alpha / r", "s_alpha", ".3f")]


def worst_case_rows(thetas, kernels=("stepwise", "p3"), starts: int = 4, steps: int = 300,
                    random: int = 2000, cells: Cells | None = None) -> list[dict]:
    """One row per theta, alpha kind (point, extended) and kernel: the random configurations'
    relative residual (median, p99, max), the search's worst, eq. (34) at the worst
    configuration and its largest value 4 theta^3 mu (1 - mu) (l <= s_beta <= theta r)."""
    from ..kernels import get_kernel

    if cells is None:
        cells = Cells(jnp.full(6, 1 / 6), jnp.full(4, 1 / 12), jnp.full(4, 1 / 6))
    mb1, mb2 = float(jnp.sum(cells.m_beta1)), float(jnp.sum(cells.m_beta2))
    mu = min(mb1, mb2) / max(mb1, mb2)
    rows = []
    for theta in thetas:
        for point in (True, False):
            for name in kernels:
                kernel = get_kernel("stepwise", 3) if name == "stepwise" else get_kernel(
                    "symmetric", int(name[1:]))
                rnd = random_configurations(kernel, cells, theta, random, point_alpha=point)
                found = search(kernel, cells, theta, starts=starts, steps=steps,
                               point_alpha=point)
                config = configuration(found.params, cells, theta, point)
                bound, _ = eq34_relative(config)
                (pa, ma), (p1, m1), (p2, m2) = config
                z = [centre_of_mass(p, m) for p, m in config]
                zb = (mb1 * z[1] + mb2 * z[2]) / (mb1 + mb2)
                light = z[1] if mb1 <= mb2 else z[2]
                rows.append(dict(theta=theta, alpha="point" if point else "extended",
                                 kernel=name, random_median=float(np.median(rnd)),
                                 random_p99=float(np.percentile(rnd, 99)),
                                 random_max=float(rnd.max()), worst=found.value,
                                 eq34_at_worst=float(bound),
                                 eq34_max=4 * theta**3 * mu * (1 - mu),
                                 l_r=float(jnp.linalg.norm(light - zb)),
                                 s_alpha=float(jnp.max(jnp.linalg.norm(pa - z[0], axis=1)))))
    return rows


def main(argv=None) -> int:
    """``python -m fmmjax worst-case [--theta T ...] [--starts S] [--steps K] [--random R]``:
    the table of docs/results.md "The worst asymmetric pair"."""
    import argparse

    from .tables import markdown_table
    from ..bench.timing import machine_line

    p = argparse.ArgumentParser(prog="python -m fmmjax worst-case", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--theta", type=float, nargs="+", default=[0.3, 0.5, 0.7],
                   help="opening angles in (0, 1] (default: 0.3 0.5 0.7)")
    p.add_argument("--starts", type=int, default=4, help="random starts (default 4)")
    p.add_argument("--steps", type=int, default=300, help="Adam steps per start (default 300)")
    p.add_argument("--random", type=int, default=2000,
                   help="random configurations for the comparison (default 2000)")
    a = p.parse_args(argv)
    if any(not 0 < t <= 1 for t in a.theta) or min(a.starts, a.steps, a.random) < 1:
        p.error("theta in (0, 1]; starts, steps, random >= 1")
    jax.config.update("jax_enable_x64", True)
    rows = worst_case_rows(a.theta, starts=a.starts, steps=a.steps, random=a.random)
    print("cells: alpha 6, beta1 4, beta2 4 equal-mass particles, M_beta1 / M_beta2 = 1/2; "
          "|F| / |F_(beta->alpha)| of eq. (32)\n")
    print(machine_line() + "\n")
    print(markdown_table(rows, COLUMNS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
