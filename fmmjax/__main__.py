"""Command line: ``python -m fmmjax drift`` (``--help``) | ``python -m fmmjax pairs`` | ``python -m fmmjax stability`` |
``python -m fmmjax bench derivatives|gravity|stages|momentum|step|batch`` (each bench but
``derivatives`` has its own options: ``python -m fmmjax bench gravity --help``)."""
from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    own_options = {"gravity": "bench_gravity", "stages": "bench_stages",
                   "momentum": "bench_momentum", "step": "bench_step", "batch": "bench_batch"}
    if argv and argv[0] == "drift":
        from .drift_report import main as drift_main

        return drift_main(argv[1:]) or 0
    if argv and argv[0] == "stability":
        from .stability import main as stability_main

        return stability_main(argv[1:]) or 0
    if len(argv) >= 2 and argv[0] == "bench" and argv[1] in own_options:
        import importlib

        module = importlib.import_module(f".{own_options[argv[1]]}", __package__)
        return module.main(argv[2:]) or 0
    parser = argparse.ArgumentParser(prog="python -m fmmjax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    # drift, stability and most benches parse their own options (dispatched above); listed here
    # so that --help shows them
    sub.add_parser("drift", help="the drift experiments of sections 5-6 (README's main job; "
                                 "python -m fmmjax drift --help)")
    sub.add_parser("stability", help="the stability suite's report table (--help)")
    p_pairs = sub.add_parser("pairs", help="the paper's section 3-4 pair results as tables")
    p_pairs.add_argument("--max-order", type=int, default=8)
    p_pairs.add_argument("--seeds", type=int, default=16)
    p_pairs.add_argument("--float32", action="store_true",
                         help="leave JAX in its default float32 mode (float32 tables are "
                              "always included)")
    p_bench = sub.add_parser("bench", help="benchmarks that print tables")
    p_bench.add_argument("what", choices=["derivatives"] + sorted(own_options))
    p_bench.add_argument("--max-order", type=int, default=8)
    p_bench.add_argument("--n", type=int, default=20000, help="separations per call")
    p_bench.add_argument("--repeats", type=int, default=7)
    p_bench.add_argument("--csv", default=None, help="also write the table as CSV here")
    args = parser.parse_args(argv)

    import jax

    # The CLI is an application, so it may choose the precision (library code never does).
    if not getattr(args, "float32", False):
        jax.config.update("jax_enable_x64", True)

    if args.command == "pairs":
        from .pair_report import pair_report

        print(pair_report(max_order=args.max_order, n_seeds=args.seeds))
    elif args.command == "bench":
        from .bench_derivatives import derivative_benchmark

        print(derivative_benchmark(max_order=args.max_order, n=args.n, repeats=args.repeats,
                                   csv_path=args.csv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
