"""Compiled functions shared across test modules (compile once per kernel, reuse)."""
import functools

import jax
import jax.numpy as jnp

from fmmjax.kernels import cell_field, direct_field, stepwise_kernel, symmetric_kernel
from fmmjax.pairs import fig2_leading_term, fig2_residual, pair_force_residual

KERNELS = [stepwise_kernel()] + [symmetric_kernel(p) for p in range(1, 9)]
KERNEL_IDS = ["stepwise"] + [f"p{p}" for p in range(1, 9)]


@functools.lru_cache(maxsize=None)
def residual_fn(kernel):
    return jax.jit(functools.partial(pair_force_residual, kernel))


@functools.lru_cache(maxsize=None)
def field_fn(kernel):
    return jax.jit(lambda pa, ma, pb, mb: cell_field(kernel, (pa, ma), pb, mb))


@functools.lru_cache(maxsize=None)
def fig2_fn(kernel):
    return jax.jit(functools.partial(fig2_residual, kernel))


@functools.lru_cache(maxsize=None)
def leading_fn(kernel):
    return jax.jit(functools.partial(fig2_leading_term, kernel))


direct_fn = jax.jit(direct_field)


def max_rel(a, b):
    """max_i |a_i - b_i| / max_i |b_i| over rows (vectors)."""
    return float(jnp.max(jnp.linalg.norm(a - b, axis=-1)) / jnp.max(jnp.linalg.norm(b, axis=-1)))
