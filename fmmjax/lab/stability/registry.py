"""The case registry of the stability suite: the :class:`Case` record, the list :data:`CASES`
and the decorator :func:`case` that registers a check function with its stated expectation.

Every category module (:mod:`.geometry`, :mod:`.parameters`, :mod:`.precision`,
:mod:`.bad_input`, :mod:`.dynamics`) registers its cases when it is imported; importing
:mod:`fmmjax.lab.stability` imports all of them, so :data:`CASES` then lists every case in
category order.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

__all__ = ["Case", "CASES", "CATEGORIES", "GEOMETRY", "PARAMETERS", "PRECISION", "BAD_INPUT",
           "DYNAMICS", "case"]

GEOMETRY = "geometry"
PARAMETERS = "parameters"
PRECISION = "precision"
BAD_INPUT = "bad-input"
DYNAMICS = "dynamics"
CATEGORIES = (GEOMETRY, PARAMETERS, PRECISION, BAD_INPUT, DYNAMICS)


@dataclasses.dataclass(frozen=True)
class Case:
    """One stability case: ``expected`` is the behaviour stated before it runs; ``check`` runs
    it and returns (passed, observed) with every number in ``observed`` measured. ``slow`` cases
    run only on request (``--slow``)."""

    name: str
    category: str
    expected: str
    check: Callable[[], tuple[bool, str]]
    slow: bool = False


CASES: list[Case] = []


def case(name: str, *, category: str, expected: str, slow: bool = False):
    """Decorator factory: ``@case(name, category=..., expected=...)`` on a check function
    (no arguments, returning (passed, observed)) appends its :class:`Case` to :data:`CASES` and
    returns the function unchanged. For one check run with several arguments, call it on a
    ``functools.partial`` per case. A repeated name, an unknown category or an empty
    expectation raises ValueError (nothing is registered)."""
    if category not in CATEGORIES:
        raise ValueError(f"case {name!r}: category {category!r} is not one of {CATEGORIES}")
    if not expected:
        raise ValueError(f"case {name!r}: the expected behaviour must be stated")

    def register(check):
        if any(c.name == name for c in CASES):
            raise ValueError(f"case {name!r} is registered already")
        CASES.append(Case(name, category, expected, check, slow))
        return check

    return register
