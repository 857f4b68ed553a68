"""Pick gravity settings from an error target: :func:`plan`.

A user states the accuracy (a quantile of the per-particle relative force error, e.g. p99 <=
1e-3) instead of theta and p. :func:`plan` measures, on *this* particle set, the exact
accelerations of a random sample of targets (direct summation with the same softening,
O(sample x N)), then for each candidate (order p, leaf size) scans theta from the widest
opening angle down and keeps the first theta whose error quantile on half of the sample (the
calibration targets) meets the target and also does on the other half (the held-out targets:
two independent estimates of the quantile, since a p99 over a few hundred targets is noisy);
among those it returns the fastest (median run time of a full :func:`fmmjax.gravity` call,
compile apart). The result is a :class:`GravityPlan`: the
settings, what was measured (every candidate tried, with its errors and times), and a callable
that runs gravity with those settings (in a time loop it reuses the compiled program).

The error of a tree code depends on the configuration (a concentrated system has a heavier
tail than a uniform one at the same theta), which is why the plan measures rather than
tabulates; a configuration that changes much (a collapsing star) may need a new plan.
"""
from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from .direct import direct_field_at
from .solver import gravity
from .validation import check_options, check_particles
from .walks import WALKS

__all__ = ["GravityPlan", "plan", "PLAN_THETAS", "PLAN_ORDERS", "PLAN_LEAF_SIZES"]

PLAN_THETAS = (0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.25, 0.2, 0.15, 0.1)
PLAN_ORDERS = (3, 4, 5, 6)
PLAN_LEAF_SIZES = (10, 16)


@dataclasses.dataclass(frozen=True)
class GravityPlan:
    """Gravity settings chosen by :func:`plan`, and what was measured to choose them.

    walk, kernel ("symmetric"), order, theta, leaf_size, body_order: the settings (as
    :func:`fmmjax.gravity` takes them; body_order None: the cell-body pairs at ``order``);
    err_tol, quantile: the target; error: the error quantile on the calibration
    targets, held_out_error: on the held-out targets (both per-particle relative force errors
    against direct summation); run_s, compile_s: the chosen setting's median run time and first
    call's extra time (s); n_sample: targets with an exact sum; candidates: one dict per
    (order, body order, leaf size, theta) tried (order, body_order, leaf_size, theta, error,
    held_out_error, run_s, compile_s; met: whether both errors met err_tol). Call it like gravity:
    ``acc, phi = plan(positions, masses, h)``."""

    walk: str
    kernel: str
    order: int
    theta: float
    leaf_size: int
    err_tol: float
    quantile: float
    error: float
    held_out_error: float
    run_s: float
    compile_s: float
    n_sample: int
    candidates: tuple
    body_order: int | None = None

    @property
    def settings(self) -> dict:
        """The keyword arguments of :func:`fmmjax.gravity` this plan stands for."""
        return dict(theta=self.theta, walk=self.walk, kernel=self.kernel, order=self.order,
                    leaf_size=self.leaf_size, body_order=self.body_order)

    def __call__(self, positions, masses, h=None):
        """:func:`fmmjax.gravity` with the plan's settings: (acc (N, 3), phi (N,))."""
        return gravity(positions, masses, h, **self.settings)

    def describe(self) -> str:
        """The choice and its measurement, in words."""
        q = f"p{100 * self.quantile:g}"
        body = "" if self.body_order is None else f" (cell-body pairs p = {self.body_order})"
        return (f"{self.walk} walk, symmetric p = {self.order}{body}, theta = "
                f"{self.theta:g}, leaf size {self.leaf_size}: {q} relative force error "
                f"{self.error:.2e} on "
                f"{self.n_sample // 2} calibration targets, {self.held_out_error:.2e} on "
                f"{self.n_sample - self.n_sample // 2} held-out targets (target "
                f"{self.err_tol:.2e}); {self.run_s:.3g} s per call (compile "
                f"{self.compile_s:.3g} s); {len(self.candidates)} settings tried")


def _exact_at(positions, masses, h, targets, block: int = 256):
    """Exact accelerations (S, 3) at the particles ``targets`` (S,) from all N particles (same
    softening as the tree), in blocks of targets."""
    out = []
    f = jax.jit(lambda t, th, i: direct_field_at(t, th, positions, masses, h, self_index=i)[0])
    for start in range(0, len(targets), block):
        idx = jnp.asarray(targets[start:start + block])
        th = None if h is None else h[idx]
        out.append(np.asarray(f(positions[idx], th, idx)))
    return np.concatenate(out)


def _quantile_error(acc, exact, idx, quantile):
    e = np.linalg.norm(np.asarray(acc)[idx] - exact, axis=1) / np.linalg.norm(exact, axis=1)
    return float(np.quantile(e, quantile))


def plan(positions, masses, h=None, *, err_tol: float = 1e-3, quantile: float = 0.99,
         walk: str = "mutual", orders=PLAN_ORDERS, thetas=PLAN_THETAS,
         leaf_sizes=PLAN_LEAF_SIZES, body_orders=(None,), sample: int = 1024,
         repeats: int = 3, seed: int = 0) -> GravityPlan:
    """The cheapest gravity settings that reach ``err_tol`` on this particle set.

    positions (N, 3), masses (N,), h None or (N,) softening (as :func:`fmmjax.gravity`);
    err_tol > 0: the largest allowed ``quantile`` (in (0, 1), default the 99th percentile) of
    the per-particle relative force error |a - a_exact| / |a_exact|; walk "mutual" or
    "phantom"; candidates: the symmetric kernel at each of ``orders``, each of ``leaf_sizes``,
    theta scanned down ``thetas`` (stopping at the first that meets the target: smaller theta
    only costs more), and with each of ``body_orders`` below the order (None: the cell-body
    pairs at the order; e.g. (None, 3) also tries them at p = 3, :func:`fmmjax.gravity`'s
    ``body_order``, mutual walk only); ``sample`` random targets (without replacement,
    ``seed``; all N if fewer) get an exact sum, half for calibration and half held out; run
    times are the median of ``repeats`` calls. Every candidate is one compile per (order, body
    order, leaf size) -- theta is traced -- so a plan costs a few seconds per candidate at N =
    1e4 (measured). Raises ValueError before any work on bad input, and RuntimeError when no
    candidate meets the target (the message lists the best errors reached)."""
    check_particles(positions, masses, h)
    if not (np.isfinite(err_tol) and err_tol > 0):
        raise ValueError(f"err_tol must be finite and > 0, got {err_tol!r}")
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must lie in (0, 1), got {quantile!r}")
    if walk not in WALKS:
        raise ValueError(f"walk must be one of {WALKS}, got {walk!r}")
    orders, thetas, leaf_sizes = tuple(orders), tuple(thetas), tuple(leaf_sizes)
    if not orders or not thetas or not leaf_sizes:
        raise ValueError("orders, thetas and leaf_sizes need at least one value each")
    for p in orders:
        check_options(kernel="symmetric", order=p)
    for leaf in leaf_sizes:
        check_options(leaf_size=leaf)
    body_orders = tuple(body_orders)
    if not body_orders:
        raise ValueError("body_orders needs at least one value (None: the order itself)")
    for q in body_orders:
        if q is not None:
            check_options(walk=walk, kernel="symmetric", order=max(orders), body_order=q)
    if any(not (0.0 < float(t) <= 1.0) for t in thetas):
        raise ValueError(f"thetas must lie in (0, 1], got {thetas!r}")
    if int(sample) < 2 or int(repeats) < 1:
        raise ValueError(f"sample must be >= 2 and repeats >= 1, got {sample}, {repeats}")
    positions = jnp.asarray(positions)
    masses = jnp.asarray(masses, positions.dtype)
    if h is not None:
        h = jnp.broadcast_to(jnp.asarray(h, positions.dtype), masses.shape)
    n = positions.shape[0]
    rng = np.random.default_rng(seed)
    targets = rng.choice(n, size=min(int(sample), n), replace=False)
    exact = _exact_at(positions, masses, h, targets)
    half = len(targets) // 2
    calib, held = np.arange(half), np.arange(half, len(targets))

    def timed(settings):
        t0 = time.perf_counter()
        acc, _ = jax.block_until_ready(gravity(positions, masses, h, **settings))
        first = time.perf_counter() - t0
        runs = []
        for _ in range(int(repeats)):
            t0 = time.perf_counter()
            jax.block_until_ready(gravity(positions, masses, h, **settings))
            runs.append(time.perf_counter() - t0)
        run = float(np.median(runs))
        return np.asarray(acc)[targets], run, max(first - run, 0.0)

    rows, best = [], None
    for leaf in leaf_sizes:
        for p in orders:
            for q in dict.fromkeys(None if q is None or q >= p else int(q) for q in body_orders):
                for theta in sorted((float(t) for t in thetas), reverse=True):
                    settings = dict(theta=theta, walk=walk, kernel="symmetric", order=int(p),
                                    leaf_size=int(leaf), body_order=q)
                    acc, run, comp = timed(settings)
                    err = _quantile_error(acc, exact[calib], calib, quantile)
                    held_err = _quantile_error(acc, exact[held], held, quantile)
                    met = err <= err_tol and held_err <= err_tol
                    rows.append(dict(order=int(p), body_order=q, leaf_size=int(leaf),
                                     theta=theta, error=err, held_out_error=held_err,
                                     run_s=run, compile_s=comp, met=met))
                    if met:
                        if best is None or run < best["run_s"]:
                            best = rows[-1]
                        break
    if best is None:
        reached = min(r["error"] for r in rows)
        raise RuntimeError(f"fmmjax.plan: no candidate reached p{100 * quantile:g} <= "
                           f"{err_tol:.2e} (best {reached:.2e}); allow higher orders or "
                           "smaller thetas")
    return GravityPlan(walk=walk, kernel="symmetric", order=best["order"], theta=best["theta"],
                       leaf_size=best["leaf_size"], err_tol=float(err_tol),
                       quantile=float(quantile), error=best["error"],
                       held_out_error=best["held_out_error"], run_s=best["run_s"],
                       compile_s=best["compile_s"], n_sample=len(targets),
                       candidates=tuple(rows), body_order=best["body_order"])
