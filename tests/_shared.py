"""Compiled functions shared across test modules (compile once per kernel, reuse)."""
import jax
import jax.numpy as jnp

from fmmjax.kernels import stepwise_kernel, symmetric_kernel
from fmmjax.tree import build_tree
from fmmjax.lab.pairs import (jitted_cell_field, jitted_fig2_leading_term, jitted_fig2_residual,
                          jitted_pair_force_residual)

KERNELS = [stepwise_kernel()] + [symmetric_kernel(p) for p in range(1, 9)]
KERNEL_IDS = ["stepwise"] + [f"p{p}" for p in range(1, 9)]


residual_fn = jitted_pair_force_residual
field_fn = jitted_cell_field
fig2_fn = jitted_fig2_residual
leading_fn = jitted_fig2_leading_term
# the tree build jitted, one program per static configuration: called eagerly it compiled every
# primitive on its own (measured: tests/test_tree.py 74 -> 48 s, tests/test_walks.py 31 -> 9 s
# from an empty cache)
jit_build = jax.jit(build_tree, static_argnames=("leaf_size", "multipole_order",
                                                 "coarse_leaf_size", "moment_depth", "layout",
                                                 "halved_from"))




def max_rel(a, b):
    """max_i |a_i - b_i| / max_i |b_i| over rows (vectors)."""
    return float(jnp.max(jnp.linalg.norm(a - b, axis=-1)) / jnp.max(jnp.linalg.norm(b, axis=-1)))
