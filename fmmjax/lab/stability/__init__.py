"""``python -m fmmjax stability``: the solver and the SPH loop at their edges.

Every case is a :class:`Case`: a name, a category, the expected behaviour written down before it
runs (a bound on a measured number, or a specific error) and a function that runs it and returns
(passed, observed). Each check function carries its case with the :func:`case` decorator, so the
stated expectation sits beside the code that checks it. :func:`run_cases` runs a selection and
:func:`main` prints the markdown table case | category | expected | observed | pass | s.

Categories, one module each: ``geometry`` (degenerate distributions), ``parameters`` (theta,
order, leaf size, softening at their limits), ``precision`` (float32, mixed dtypes, momentum
floors), ``bad-input`` (every malformed argument raises before anything compiles) and
``dynamics`` (stiff SPH runs with :func:`fmmjax.simulate`; ``--slow``).

Accuracy is always measured against :func:`fmmjax.direct_gravity` with the same softening
(the paper's eq. 18): per-particle relative force error e_i = |a_i - a_i^direct| / |a_i^direct|
(median / p99 / max), and the momentum residual |sum m a| / sum m |a| of one evaluation (the
normalised net force of eq. 35; the mutual walk keeps Newton's third law, eq. 20, so it sits at
float64 round-off; PHANTOM's leaf <- node walk does not).

To keep the number of compiled programs small, the geometry and parameter cases share one
configuration: N = 1000, leaf size 10, per-particle softening lengths h (float64), theta = 0.5,
the mutual walk with the symmetric p = 3 kernel and PHANTOM's walk with the stepwise kernel. The
stiff dynamical cases (``--slow``) integrate small SPH scenes with :func:`fmmjax.simulate`.
"""
from __future__ import annotations

# importing each category module registers its cases, in this order
from . import geometry, parameters, precision, bad_input, dynamics  # noqa: F401
from .registry import (BAD_INPUT, CASES, CATEGORIES, DYNAMICS, GEOMETRY, PARAMETERS, PRECISION,
                       Case, case)
from .report import Result, main, results_table, run_cases

__all__ = ["Case", "case", "CASES", "CATEGORIES", "GEOMETRY", "PARAMETERS", "PRECISION",
           "BAD_INPUT", "DYNAMICS", "Result", "run_cases", "results_table", "main"]
