"""Command line: ``python -m fmmjax COMMAND [options]``; each command parses its own options
(``python -m fmmjax drift --help``, ``python -m fmmjax bench gravity --help``).

  drift                 the drift experiments of sections 5-6 (README's main job)
  pairs                 the pair results of sections 3-4 as tables
  stability             the stability suite's report table
  compare A.ev B.ev ... PHANTOM's and fmmjax's .ev files on one figure (drift, |P|, |L|, dE/E)
  sedov                 the Sedov-Taylor blast test of the energy equation and viscosity switch
  factors L=F.nc ...    the drift of several run groups on one figure (docs/results.md's factors)
  worst-case            the worst asymmetric pair of section 4 by gradient ascent (a table)
  angular               torque residual and angular momentum of the walks, star at rest and rotating
  bench NAME            a benchmark table; NAME in gravity, stages, momentum, step, batch,
                        derivatives, interleaved, memory, profile
"""
from __future__ import annotations

import importlib
import sys

COMMANDS = {"drift": "fmmjax.lab.drift_report", "pairs": "fmmjax.lab.pair_report",
            "stability": "fmmjax.lab.stability", "compare": "fmmjax.lab.compare",
            "sedov": "fmmjax.lab.sedov", "factors": "fmmjax.lab.factors",
            "worst-case": "fmmjax.lab.worst_case", "angular": "fmmjax.lab.angular"}
BENCHMARKS = {name: f"fmmjax.bench.{name}"
              for name in ("gravity", "stages", "momentum", "step", "batch", "derivatives",
                           "interleaved", "memory", "profile")}


def _usage(stream) -> int:
    print(__doc__.strip(), file=stream)
    return 2 if stream is sys.stderr else 0


def main(argv=None) -> int:
    """Dispatch to the ``main(argv)`` of the command's module (imported only when asked)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        return _usage(sys.stdout if argv else sys.stderr)
    command, rest = argv[0], argv[1:]
    if command == "bench":
        if not rest or rest[0] in ("-h", "--help"):
            print(f"python -m fmmjax bench NAME [options]; NAME in {', '.join(BENCHMARKS)}; "
                  "python -m fmmjax bench NAME --help: that benchmark's options")
            return 0 if rest else 2
        if rest[0] not in BENCHMARKS:
            print(f"unknown benchmark {rest[0]!r}; choose from {', '.join(BENCHMARKS)}",
                  file=sys.stderr)
            return 2
        module = BENCHMARKS[rest[0]]
        rest = rest[1:]
    elif command in COMMANDS:
        module = COMMANDS[command]
    else:
        print(f"unknown command {command!r}\n", file=sys.stderr)
        return _usage(sys.stderr)
    return importlib.import_module(module).main(rest) or 0


if __name__ == "__main__":
    sys.exit(main())
