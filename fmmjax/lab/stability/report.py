"""Running the registered cases and their report: :func:`run_cases`, :func:`results_table`
(case | category | expected | observed | pass | s, written by
:func:`fmmjax.lab.tables.markdown_table`) and the command line :func:`main`."""
from __future__ import annotations

import argparse
import dataclasses
import time

from ..tables import markdown_table
from .registry import CASES, CATEGORIES, Case

__all__ = ["Result", "run_cases", "results_table", "main", "TABLE_COLUMNS"]


@dataclasses.dataclass
class Result:
    """One case's outcome: passed, the observed text and the wall time of its check."""

    case: Case
    passed: bool
    observed: str
    seconds: float


def run_cases(categories=None, fast_only: bool = True, names=None, verbose=False):
    """Run the selected cases in registry order: those of ``categories`` (all when None),
    skipping the slow ones when ``fast_only``, or exactly ``names``. An unexpected exception is
    a failure whose observed text is the exception. Returns a list of :class:`Result`."""
    out = []
    for case in CASES:
        if names is not None and case.name not in names:
            continue
        if categories is not None and case.category not in categories:
            continue
        if fast_only and case.slow and names is None:
            continue
        start = time.perf_counter()
        try:
            passed, observed = case.check()
        except Exception as err:  # noqa: BLE001
            passed, observed = False, f"unexpected {type(err).__name__}: {str(err)[:200]}"
        res = Result(case, bool(passed), observed, time.perf_counter() - start)
        if verbose:
            print(f"[{'pass' if res.passed else 'FAIL'}] {case.name} ({res.seconds:.1f} s): "
                  f"{observed}", flush=True)
        out.append(res)
    return out


TABLE_COLUMNS = [("case", "case"), ("category", "category"), ("expected", "expected"),
                 ("observed", "observed"), ("pass", "pass"), ("s", "seconds", ".1f")]


def results_table(results) -> str:
    """Markdown table case | category | expected | observed | pass | s, then the summary line
    "<passed> of <run> cases pass; <total> s"."""
    rows = [dict(case=r.case.name, category=r.case.category, expected=r.case.expected,
                 observed=r.observed, seconds=r.seconds,
                 **{"pass": "yes" if r.passed else "**NO**"})
            for r in results]
    n_ok = sum(r.passed for r in results)
    summary = f"{n_ok} of {len(results)} cases pass; {sum(r.seconds for r in results):.0f} s"
    return "\n".join([markdown_table(rows, TABLE_COLUMNS), "", summary])


def main(argv=None) -> int:
    """CLI: ``python -m fmmjax stability [--slow] [--only-slow] [--category C ...]
    [--markdown PATH] [-v]``. Prints the table; exit status 1 when a case fails."""
    from .. import stability

    parser = argparse.ArgumentParser(prog="python -m fmmjax stability",
                                     description=stability.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--slow", action="store_true",
                        help="include the slow cases (stiff dynamics, order 10)")
    parser.add_argument("--only-slow", action="store_true", help="run only the slow cases")
    parser.add_argument("--category", nargs="+", choices=CATEGORIES, default=None)
    parser.add_argument("--markdown", default=None, help="also write the table to this file")
    parser.add_argument("-v", "--verbose", action="store_true", help="print each case as it ends")
    args = parser.parse_args(argv)

    import jax

    # an application may choose the precision (library code never does)
    jax.config.update("jax_enable_x64", True)
    names = [c.name for c in CASES if c.slow] if args.only_slow else None
    start = time.perf_counter()
    results = run_cases(args.category, fast_only=not args.slow, names=names,
                        verbose=args.verbose)
    table = results_table(results) + f" (wall {time.perf_counter() - start:.0f} s)"
    print(table)
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write(table + "\n")
    return 0 if all(r.passed for r in results) else 1
