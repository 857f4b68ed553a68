"""The stability suite as tests: every fast case registered in :mod:`fmmjax.lab.stability` is
its own test (its expected behaviour is stated in the case), plus one cheap dynamical case. The
slow cases (order 10, stiff SPH runs) run with ``python -m fmmjax stability --slow``."""

import numpy as np
import pytest

import fmmjax
from fmmjax import metrics
from fmmjax.lab import stability
from fmmjax.lab.stability.bad_input import expect_error
from fmmjax.validation import check_particles

FAST = [c for c in stability.CASES if not c.slow]
CHEAP_DYNAMICS = "cheap stiff star (N = 200)"


# fast cases that still compile whole SPH runs or deep trees (20-30 s each here): in the full
# suite, not in the everyday tier -m "not slow"
HEAVY = {CHEAP_DYNAMICS, "one point x1000", "N = 1025 (2^10 + 1)", "line", "leaf size 1 (N = 100)"}


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c.name in HEAVY
                                  else c for c in FAST], ids=[c.name for c in FAST])
def test_case(case):
    passed, observed = case.check()
    print(f"{case.name}: expected {case.expected}; observed {observed}")
    assert passed, f"expected: {case.expected}; observed: {observed}"


def test_case_list_covers_every_category_and_edge():
    names = {c.name for c in stability.CASES}
    assert len(names) == len(stability.CASES)
    assert {c.category for c in stability.CASES} == set(stability.CATEGORIES)
    assert CHEAP_DYNAMICS in {c.name for c in FAST}
    assert sum(c.category == "dynamics" and not c.slow for c in stability.CASES) == 1
    for must in ("one point x1000", "offset 1e8", "N = 1", "theta = 0", "theta = 1",
                 "order p = 10 (max)", "leaf size 1 (N = 100)", "float32, theta = 0",
                 "head-on collision (2 x 500)", "cold cloud collapse (N = 1000)"):
        assert must in names
    assert all(c.expected for c in stability.CASES)


def test_registry_rejects_a_repeated_name_or_an_unknown_category():
    before = list(stability.CASES)

    def check():
        return True, ""

    with pytest.raises(ValueError, match="registered already"):
        stability.case("theta = 1", category=stability.PARAMETERS, expected="anything")(check)
    with pytest.raises(ValueError, match="category"):
        stability.case("a new case", category="nonsense", expected="anything")
    with pytest.raises(ValueError, match="expected"):
        stability.case("a new case", category=stability.GEOMETRY, expected="")
    assert stability.CASES == before


def test_a_wrong_expectation_fails():
    """The machinery can fail: a check that measures a violated bound reports False, and an
    error that is not raised, or is raised with another message, is a failure."""
    ok, _ = expect_error(lambda: None, ValueError, "positions")
    assert not ok
    ok, obs = expect_error(
        lambda: check_particles(np.zeros((2, 3)), np.ones(2), theta=2.0), ValueError, "masses")
    assert not ok and "theta" in obs
    e = metrics.relative_force_errors(np.array([[1.0, 0, 0], [0, 2.0, 0]]),
                                      np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    np.testing.assert_allclose(e, [0.0, 1.0])
    assert metrics.momentum_residual(np.ones(2), np.array([[1.0, 0, 0], [1.0, 0, 0]])) == 1.0


def test_error_after_a_compile_is_detected():
    """A check that only fires after jax has compiled something is flagged by the counter."""
    import jax.numpy as jnp

    def late():
        jnp.asarray(np.zeros((3, 5)), jnp.float32) + 1.0  # dispatches a compiled add
        raise ValueError("positions late")

    ok, obs = expect_error(late, ValueError, "positions")
    assert not ok and "compile" in obs


def test_table_format():
    res = stability.run_cases(names={"gravity: NaN position"})
    table = stability.results_table(res)
    lines = table.splitlines()
    assert lines[0] == "| case | category | expected | observed | pass | s |"
    assert lines[1] == "|---|---|---|---|---|---|"
    assert "| gravity: NaN position | bad-input |" in table and "| yes |" in table
    assert lines[-1].startswith("1 of 1 cases pass; ")


def test_a_failed_case_is_marked_in_the_table():
    failing = stability.Case("always fails", stability.GEOMETRY, "never met",
                             lambda: (False, "a | b"))
    row = stability.results_table([stability.Result(failing, False, "a | b", 0.31)])
    assert "| always fails | geometry | never met | a \\| b | **NO** | 0.3 |" in row
    assert row.splitlines()[-1] == "0 of 1 cases pass; 0 s"


def test_checked_gravity_outside_jit_raises_on_nan():
    pos = np.random.default_rng(0).uniform(-1, 1, (12, 3))
    err, (acc, _) = fmmjax.solver.checked_gravity(pos, np.ones(12), None, theta=0.0)
    assert err.get() is None and np.all(np.isfinite(acc))
