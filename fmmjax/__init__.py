"""fmmjax: differentiable JAX fast multipole gravity, built to study Potashov (2024).

``fmmjax.gravity(positions, masses, h=None, theta=0.5, walk="mutual", ...)`` and
``fmmjax.direct_gravity`` compute self-gravity (G = 1); ``fmmjax.simulate(fmmjax.scenes.neutron_star(N), t_end)`` runs the
jitted SPH leapfrog loop (:mod:`fmmjax.sph`, :mod:`fmmjax.integrator`);
``fmmjax.simulate(scene, t_end, **fmmjax.PHANTOM)`` with every choice of PHANTOM's run
(:mod:`fmmjax.presets`). The foundation underneath: Green's-function derivatives by autodiff
(:mod:`fmmjax.green`), the Cartesian multipole algebra (:mod:`fmmjax.expansion`), the two
far-field kernels (:mod:`fmmjax.kernels`) and PHANTOM's literal formulas
(:mod:`fmmjax.phantom_m2l`); the tree solver's stages live in :mod:`fmmjax.solver`.

The experiments (:mod:`fmmjax.lab`) and the benchmarks (:mod:`fmmjax.bench`) are built on this
package and are not imported by it; ``fmmjax.drift`` (the drift run files:
``fmmjax.drift.load("drift_out")``) is imported from :mod:`fmmjax.lab.drift` on first use.

Library code never changes JAX's global configuration; call
``jax.config.update("jax_enable_x64", True)`` yourself for float64.
"""
from . import (capacity, direct, expansion, green, integrator, kernels, metrics, multiindex,
               phantom_m2l, presets, scenes, solver, sph, tree, validation, walks)
from .direct import direct_gravity
from .solver import gravity, tree_gravity
from .green import green_derivatives, radial_derivatives
from .integrator import simulate, simulate_batch
from .plan import GravityPlan, plan
from .presets import PHANTOM
from .kernels import Kernel, get_kernel, stepwise_kernel, symmetric_kernel

__version__ = "0.1.0"


def __getattr__(name):
    """``fmmjax.drift`` on first use (PEP 562), so that ``import fmmjax`` imports no lab code."""
    if name == "drift":
        import importlib

        return importlib.import_module(".drift", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "gravity",
    "tree_gravity",
    "direct_gravity",
    "simulate",
    "simulate_batch",
    "plan",
    "GravityPlan",
    "PHANTOM",
    "presets",
    "direct",
    "capacity",
    "metrics",
    "solver",
    "tree",
    "walks",
    "validation",
    "integrator",
    "scenes",
    "sph",
    "expansion",
    "green",
    "kernels",
    "multiindex",
    "phantom_m2l",
    "green_derivatives",
    "radial_derivatives",
    "Kernel",
    "get_kernel",
    "stepwise_kernel",
    "symmetric_kernel",
]
