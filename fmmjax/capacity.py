"""Fixed capacity made explicit: the problem flags a jitted step returns, and the caches of what
was learned about capacities (in the manner of jax-md's ``partition``: a buffer of static size,
a flag when it was too small, and a driver outside ``jit`` that grows it and redoes the work).

Inside ``jit`` (or a ``lax.scan`` of time steps) a buffer cannot grow. Every fixed-size list of
the tree walks therefore reports whether it was too small, and the step reports a
:class:`Problems` record; the caller outside ``jit`` (:func:`fmmjax.gravity`,
:func:`fmmjax.simulate`) redoes the work with more room. Nothing is truncated silently.

What a retry learned (a grown capacity, a grown run configuration) is kept in a
:class:`CapacityCache` so that the next call of the same shape starts with enough room instead
of overflowing again. Every cache is listed in :data:`CACHES`; :func:`clear_caches` empties
them all (results never depend on them: a capacity only decides whether a call must be redone).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Problems", "CapacityCache", "CACHES", "clear_caches"]


class Problems(NamedTuple):
    """Problem flags of one jitted call or step (bool arrays: scalars, or (B,) for a vmapped
    batch). Any flag set means the result is incomplete and must be redone with more room.

    gravity_overflow: a gravity interaction list (far, near or candidate pairs) was too short;
    neighbour_overflow: a table of the SPH neighbour search (leaf pairs, source leaves,
    trial neighbours per leaf, or the leaves with more than the first tier of them) was too
    short;
    h_search: a solved smoothing length was still outside its neighbour-search radius after
    the step's last search;
    neighbour_spill_overflow: the SPH lists' spill tier was too small (more lists longer than
    the dense tier than spill rows, or a list longer than both tiers; default False);
    tree_overflow: PHANTOM's centre-of-mass gravity tree needed more levels than its layout
    (``split="com"``; default False);
    h_unconverged: the Newton iteration for h did not meet its tolerance within its iterations
    on complete lists (default False; before the tenth session one flag with h_search).
    """

    gravity_overflow: jax.Array
    neighbour_overflow: jax.Array
    h_search: jax.Array
    neighbour_spill_overflow: jax.Array = False
    tree_overflow: jax.Array = False
    h_unconverged: jax.Array = False

    @classmethod
    def none(cls, shape=()) -> "Problems":
        """No problem (all flags False), of ``shape``."""
        return cls(*(jnp.zeros(shape, bool) for _ in cls._fields))

    def merge(self, other: "Problems", where=True) -> "Problems":
        """Flags set in either record (``other`` counted only where ``where`` is true)."""
        return Problems(*(a | (b & where) for a, b in zip(self, other)))

    def any(self):
        """True (traced bool) when any flag is set, over every batch member."""
        return jnp.any(jnp.stack([jnp.any(f) for f in self]))

    def on_host(self) -> "Problems":
        """The flags as Python bools, each reduced over batch members (outside ``jit``)."""
        return Problems(*(bool(np.any(np.asarray(f))) for f in self))

    def describe(self) -> str:
        """Which problems are set, in words (outside ``jit``)."""
        flags = self.on_host()
        words = [MESSAGES[name] for name, flag in zip(self._fields, flags) if flag]
        return "; ".join(words) if words else "no problem"


MESSAGES = {
    "gravity_overflow": "a gravity interaction list overflowed",
    "neighbour_overflow": "an SPH neighbour list overflowed",
    "h_search": "a smoothing length outgrew its neighbour search",
    "neighbour_spill_overflow": "the SPH neighbour lists' spill rows overflowed",
    "tree_overflow": "the centre-of-mass gravity tree needed more levels",
    "h_unconverged": "the smoothing-length iteration did not converge",
}


class CapacityCache:
    """What retries learned, keyed by the static shape of a call: ``get(key, default)``,
    ``remember(key, value)``, ``clear()``. Created once per kind at module level and listed in
    :data:`CACHES`, so that :func:`clear_caches` reaches every one."""

    def __init__(self, description: str):
        self.description = description
        self._store: dict = {}
        CACHES.append(self)

    def get(self, key, default):
        """The remembered value for ``key``, or ``default``."""
        return self._store.get(key, default)

    def remember(self, key, value) -> None:
        self._store[key] = value

    def clear(self) -> None:
        self._store.clear()

    def __len__(self) -> int:
        return len(self._store)

    def __repr__(self) -> str:
        return f"CapacityCache({self.description!r}, {len(self)} entries)"


CACHES: list[CapacityCache] = []


def clear_caches() -> None:
    """Forget every learned capacity and run configuration (and the batched programs built for
    them): the next call starts from the default capacities again."""
    for cache in CACHES:
        cache.clear()
