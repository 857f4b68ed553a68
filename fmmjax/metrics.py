"""Error and conservation measures that every table of fmmjax reports (numpy, float64, outside
``jit``).

Accuracy is a distribution, never one number: per-particle relative force errors

    e_i = |a_i - a_i^exact| / |a_i^exact|

summarised by median, 99th percentile and maximum; the RMS error
sqrt(<|a - a^exact|^2>) / sqrt(<|a^exact|^2>); and the potential's relative L2 error
||Phi - Phi^exact||_2 / ||Phi^exact||_2. The reference is direct summation with the same
softening (:func:`fmmjax.direct_gravity`).

Conservation: the momentum residual |sum_i m_i a_i| / sum_i m_i |a_i| (the paper's net force
f of eq. 35, normalised; round-off, ~1e-16 in float64, for a walk that keeps Newton's third law)
and the torque residual |sum_i m_i r_i x a_i| / sum_i m_i |r_i| |a_i|.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["relative_force_errors", "error_summary", "force_error_stats", "momentum_residual",
           "torque_residual", "potential_rel_l2"]


def relative_force_errors(acc, acc_exact) -> np.ndarray:
    """Per-particle e_i = |a_i - a_i^exact| / |a_i^exact| (N,); acc, acc_exact (N, 3)."""
    acc = np.asarray(acc, np.float64)
    acc_exact = np.asarray(acc_exact, np.float64)
    return np.linalg.norm(acc - acc_exact, axis=1) / np.linalg.norm(acc_exact, axis=1)


def error_summary(e) -> dict:
    """median, p99 and max of a sample of errors e (any shape)."""
    e = np.asarray(e, np.float64).ravel()
    return dict(median=float(np.median(e)), p99=float(np.percentile(e, 99)),
                max=float(np.max(e)))


def momentum_residual(masses, acc) -> float:
    """|sum_i m_i a_i| / sum_i m_i |a_i|: masses (N,), acc (N, 3); 0 when every a_i = 0."""
    masses = np.asarray(masses, np.float64)
    acc = np.asarray(acc, np.float64)
    scale = float(np.sum(masses * np.linalg.norm(acc, axis=1)))
    return float(np.linalg.norm(masses @ acc) / scale) if scale > 0 else 0.0


def torque_residual(positions, masses, acc) -> float:
    """|sum_i m_i r_i x a_i| / sum_i m_i |r_i| |a_i| about the origin: positions (N, 3)."""
    x = np.asarray(positions, np.float64)
    masses = np.asarray(masses, np.float64)
    acc = np.asarray(acc, np.float64)
    scale = float(np.sum(masses * np.linalg.norm(x, axis=1) * np.linalg.norm(acc, axis=1)))
    torque = masses @ np.cross(x, acc)
    return float(np.linalg.norm(torque) / scale) if scale > 0 else 0.0


def potential_rel_l2(phi, phi_exact) -> float:
    """||Phi - Phi^exact||_2 / ||Phi^exact||_2 (N,)."""
    phi = np.asarray(phi, np.float64)
    phi_exact = np.asarray(phi_exact, np.float64)
    return float(np.linalg.norm(phi - phi_exact) / np.linalg.norm(phi_exact))


def force_error_stats(acc, phi, masses, acc_exact, phi_exact) -> dict:
    """Every measure of one gravity result against the exact one, as a flat dict:
    ``med_err``, ``p99_err``, ``max_err`` (of e_i), ``rms_err``, ``pot_err`` (NaN without
    potentials), ``momentum`` (:func:`momentum_residual` of ``acc`` itself; with
    ``acc_exact=None`` only this one is measured and the others are NaN)."""
    out = dict(momentum=momentum_residual(masses, acc))
    if acc_exact is None:
        return dict(out, med_err=math.nan, p99_err=math.nan, max_err=math.nan, rms_err=math.nan,
                    pot_err=math.nan)
    acc = np.asarray(acc, np.float64)
    acc_exact = np.asarray(acc_exact, np.float64)
    s = error_summary(relative_force_errors(acc, acc_exact))
    da = acc - acc_exact
    out.update(med_err=s["median"], p99_err=s["p99"], max_err=s["max"],
               rms_err=float(np.sqrt(np.mean(np.sum(da**2, axis=1))
                                     / np.mean(np.sum(acc_exact**2, axis=1)))))
    out["pot_err"] = math.nan if phi is None or phi_exact is None else potential_rel_l2(phi, phi_exact)
    return out
