"""Precision cases: float32 against float64 (accuracy and the momentum floor), float32 far from
the origin, mixed input dtypes, and the momentum residual of the two walks (eq. 35's net force:
round-off for the mutual walk, eq. 20; a truncation-sized residual for PHANTOM's)."""
from __future__ import annotations

import numpy as np

from ...metrics import momentum_residual, relative_force_errors
from .common import MOMENTUM_MUTUAL, direct, error_text, solve, standard_configuration
from .registry import PRECISION, case


def float32_against_float64(theta):
    """The mutual walk on the standard configuration in float32 and in float64, both against
    float64 direct summation. Passed when the float32 result is float32 and finite, its momentum
    residual < 1e-6 (float64's < MOMENTUM_MUTUAL) and, at theta = 0, its p99 e < 1e-5; at theta
    > 0 the two p99 errors agree to 1e-4 (truncation, not round-off, dominates)."""
    pos, m, h = standard_configuration()
    ref, _ = direct(pos, m, h)
    acc64, _ = solve(pos, m, h, "mutual", theta)
    acc32, _ = solve(pos, m, h, "mutual", theta, dtype=np.float32)
    e32, e64 = relative_force_errors(acc32, ref), relative_force_errors(acc64, ref)
    mom32, mom64 = momentum_residual(m, acc32), momentum_residual(m, acc64)
    ok = bool(acc32.dtype == np.float32 and np.all(np.isfinite(acc32)) and mom32 < 1e-6
              and mom64 < MOMENTUM_MUTUAL)
    if theta == 0.0:
        ok &= bool(np.percentile(e32, 99) < 1e-5)
    else:
        ok &= bool(abs(np.percentile(e32, 99) - np.percentile(e64, 99)) < 1e-4)
    return ok, (f"float32: {error_text(e32)}, mom {mom32:.1e}; float64: {error_text(e64)}, "
                f"mom {mom64:.1e}")


@case("float32, theta = 0", category=PRECISION,
      expected="p99 e vs float64 direct < 1e-5; mutual momentum < 1e-6 "
               f"(float32), < {MOMENTUM_MUTUAL:g} (float64)")
def float32_direct_sum():
    """float32 at theta = 0 (direct summation inside the tree code): round-off alone."""
    return float32_against_float64(0.0)


@case("float32, theta = 0.5", category=PRECISION,
      expected="|p99(float32) - p99(float64)| < 1e-4 (truncation dominates); mutual momentum "
               "< 1e-6 (f32)")
def float32_expansion():
    """float32 at theta = 0.5: the p = 3 truncation error dwarfs float32 round-off."""
    return float32_against_float64(0.5)


@case("float32, offset 1e6", category=PRECISION,
      expected="RuntimeWarning naming float32 (1 ulp = 0.06, ~32 values across the system); "
               "none for float64 at 1e8 or centred float32")
def float32_far_from_origin():
    """float32 coordinates offset by 1e6 (one ulp = 0.0625, the unit ball keeps ~32 values per
    axis): the input itself has lost the distribution, which no solver can repair, so it
    must be loud. (At an offset of 1e8 one ulp is 8 and the float32 array *is* a single
    point, indistinguishable from a legitimate one: no warning is possible there.) Passed when
    :func:`fmmjax.validation.check_particles` warns exactly once, naming float32, over the
    offset float32, the offset float64 and the centred float32 inputs."""
    import warnings

    from ...validation import check_particles

    pos, m, _ = standard_configuration()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_particles((pos + 1e6).astype(np.float32), m.astype(np.float32))
        check_particles(pos + 1e8, m)                        # float64 resolves it
        check_particles(pos.astype(np.float32), m.astype(np.float32))  # centred float32
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    ok = len(msgs) == 1 and "float32" in msgs[0]
    return ok, (f"{len(msgs)} warning(s): {msgs[0][:110]}" if msgs else "no warning")


@case("float32 positions, float64 masses", category=PRECISION,
      expected="runs in float32, identical to all-float32 input")
def mixed_dtypes():
    """float32 positions with float64 masses and h: the computation follows the positions, so
    the accelerations are float32 and bit-identical to those of all-float32 input."""
    pos, m, h = standard_configuration()
    acc_mixed, _ = solve(pos.astype(np.float32), m, h, "mutual", dtype=None)
    acc32, _ = solve(pos, m, h, "mutual", dtype=np.float32)
    ok = acc_mixed.dtype == np.float32 and np.array_equal(acc_mixed, acc32)
    return bool(ok), (f"dtype {acc_mixed.dtype}, max |a_mixed - a_float32| "
                      f"{np.abs(acc_mixed - acc32).max():.1e}")


@case("momentum floors", category=PRECISION,
      expected=f"mutual < {MOMENTUM_MUTUAL:g}; phantom > 1e3 x mutual")
def momentum_floors():
    """The momentum residual |sum m a| / sum m |a| of one evaluation with each walk (float64):
    the mutual walk's at round-off, PHANTOM's more than 1e3 times larger."""
    pos, m, h = standard_configuration()
    acc_m, _ = solve(pos, m, h, "mutual")
    acc_p, _ = solve(pos, m, h, "phantom")
    rm, rp = momentum_residual(m, acc_m), momentum_residual(m, acc_p)
    return bool(rm < MOMENTUM_MUTUAL and rp > 1e3 * rm), (f"mutual {rm:.1e}, phantom {rp:.1e} "
                                                          f"(ratio {rp / max(rm, 1e-300):.0e})")
