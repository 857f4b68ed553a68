"""``python -m fmmjax bench profile``: where the time of one fused gravity call goes, by stage
and by source line, from XLA's own trace of the compiled program.

``bench stages`` times each stage as a program of its own, which re-materialises its inputs and
misses what XLA overlaps; knocking stages out of the fused call (twenty-second session) gives
only coarse totals. This command runs the fused ``tree_gravity`` program of one setting under
``jax.profiler.trace`` and reads the trace back (``jax.profiler.ProfileData``): XLA's CPU
runtime records one event per executed thunk (a fusion, a dot, a scatter, ...), named as the
instruction in the compiled HLO, on each worker thread. The HLO text's metadata gives every
instruction a ``stack_frame_id``, and its ``FileNames`` / ``FunctionNames`` /
``FileLocations`` / ``StackFrames`` tables give the Python call stack that made it: each event
is charged to the innermost source line (file:line, function) and to its stage, the function
called from ``tree_gravity`` (``walk_tree``, ``interaction_lists``, ``far_field_locals``,
``evaluate_locals``, ``near_field``, ...).

The times are *thread* time summed over XLA's worker threads (the call's wall time is less:
independent thunks run concurrently; the table prints both). Control-flow thunks (``while``,
``cond``, ``call``) contain the events of their bodies and are left out of the sums. The
parsing relies on the text format of JAX 0.10's compiled HLO; where an instruction has no
stack frame its event is charged to "?" under its own name. Newtonian (h = None), float64, the
distributions of ``bench gravity`` (seed 0), the capacities a first ``fmmjax.gravity`` call
learned.
"""
from __future__ import annotations

import argparse
import collections
import glob
import re
import tempfile
import time

from ..lab.tables import markdown_table
from .interleaved import parse_mutual
from .timing import machine_line

_SECTIONS = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")
_CONTROL = ("while", "cond", "call", "conditional")


def stack_tables(hlo_text: str):
    """(instruction name -> stack frame id, frame id -> list of (file, function, line) from
    the innermost call out) parsed from a compiled module's ``as_text()``."""
    files, functions, locations, frames, section = {}, {}, {}, {}, None
    instruction_frame = {}
    for line in hlo_text.splitlines():
        if line in _SECTIONS:
            section = line
            continue
        if section and not line.strip():
            section = None
            continue
        if section is None:
            found = re.match(r"^\s+(?:ROOT )?%?([\w.\-]+) = .*stack_frame_id=(\d+)", line)
            if found:
                instruction_frame[found.group(1)] = int(found.group(2))
            continue
        key, _, rest = line.partition(" ")
        if section in ("FileNames", "FunctionNames"):
            (files if section == "FileNames" else functions)[int(key)] = rest.strip('"')
            continue
        fields = dict(re.findall(r"(\w+)=(\d+)", rest))
        if section == "FileLocations":
            locations[int(key)] = (files[int(fields["file_name_id"])].split("/")[-1],
                                   functions[int(fields["function_name_id"])],
                                   int(fields["line"]))
        else:  # a frame's printed parent_frame_id is its parent's id + 1 (0: none)
            frames[int(key)] = (int(fields["file_location_id"]),
                                int(fields["parent_frame_id"]) - 1)

    def chain(frame):
        out, seen = [], set()
        while frame in frames and frame not in seen:
            seen.add(frame)
            location, frame = frames[frame]
            out.append(locations[location])
        return out

    return instruction_frame, {f: chain(f) for f in frames}


def attribute(events, hlo_text: str, calls: int, top: int = 25):
    """Thread milliseconds per call by stage and by source line: ``events`` an iterable of
    (thread name, event name, duration ns) of ``calls`` calls. Returns (stage rows, line rows),
    each a list of dicts sorted by time."""
    instruction_frame, chains = stack_tables(hlo_text)
    by_stage, by_line = collections.Counter(), collections.Counter()
    for _thread, name, ns in events:
        if name.startswith("ThunkExecutor") or name.split(".")[0] in _CONTROL:
            continue
        chain = chains.get(instruction_frame.get(name), [])
        stage = "?"
        for outer, inner in zip(chain[1:], chain):
            if outer[1] == "tree_gravity":
                stage = inner[1]
                break
        where = f"{chain[0][0]}:{chain[0][2]} {chain[0][1]}" if chain else name
        by_stage[stage] += ns
        by_line[(stage, where)] += ns
    ms = 1e-6 / calls
    stages = [dict(stage=s, thread_ms=v * ms) for s, v in by_stage.most_common()]
    lines = [dict(stage=s, line=w, thread_ms=v * ms) for (s, w), v in by_line.most_common(top)]
    return stages, lines


def profile(dist: str, n: int, leaf: int, order: int, theta: float, body, calls: int = 2,
            top: int = 25):
    """(wall seconds per call, stage rows, line rows) of the fused mutual-walk program of one
    setting, traced over ``calls`` calls after two untimed ones."""
    import jax
    import jax.numpy as jnp

    from .. import solver
    from ..kernels import get_kernel
    from .gravity import sample

    pos, m = sample(dist, n, 0)
    x, mj = jnp.asarray(pos), jnp.asarray(m)
    kernel = get_kernel("symmetric", order)
    solver.gravity(x, mj, theta=theta, walk="mutual", order=order, leaf_size=leaf,
                   body_order=body)  # learns the capacities
    cap = solver.starting_capacity(("mutual", n, leaf, kernel, "source", "median"), theta)
    compiled = solver.tree_gravity.lower(x, mj, None, theta, walk="mutual", kernel=kernel,
                                         leaf_size=leaf, capacity=cap,
                                         body_order=body).compile()
    for _ in range(2):
        jax.block_until_ready(compiled(x, mj, None, theta))
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder):
            start = time.perf_counter()
            for _ in range(calls):
                jax.block_until_ready(compiled(x, mj, None, theta))
            wall = (time.perf_counter() - start) / calls
        path = sorted(glob.glob(f"{folder}/**/*.xplane.pb", recursive=True))[-1]
        data = jax.profiler.ProfileData.from_file(path)
        events = [(line.name, event.name, event.duration_ns)
                  for plane in data.planes for line in plane.lines
                  if not line.name.startswith("python") for event in line.events]
    stages, lines = attribute(events, compiled.as_text(), calls, top)
    return wall, stages, lines


def main(argv=None):
    """``python -m fmmjax bench profile --n N --dist D --mutual LEAF,P,THETA[,Q]``: two
    tables (thread ms per call by stage, the ``--top`` source lines)."""
    p = argparse.ArgumentParser(prog="python -m fmmjax bench profile", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=100000, help="particles (default: 100000)")
    p.add_argument("--dist", choices=["plummer", "polytrope"], default="plummer",
                   help="particle distribution (default: plummer)")
    p.add_argument("--mutual", default="16,5,0.52,3", metavar="LEAF,P,THETA[,Q]",
                   help="the mutual-walk setting (default: 16,5,0.52,3)")
    p.add_argument("--calls", type=int, default=2, help="traced calls (default: 2)")
    p.add_argument("--top", type=int, default=25, help="source lines listed (default: 25)")
    a = p.parse_args(argv)  # first: --help and bad options answer before any work
    try:
        leaf, order, theta, body = parse_mutual(a.mutual)
    except ValueError as exc:
        p.error(str(exc))
    if a.n < 2 or a.calls < 1 or a.top < 1:
        p.error("--n must be >= 2, --calls and --top >= 1")
    import jax

    jax.config.update("jax_enable_x64", True)  # an application entry point, not library code
    wall, stages, lines = profile(a.dist, a.n, leaf, order, theta, body, a.calls, a.top)
    total = sum(r["thread_ms"] for r in stages)
    print(f"\n{a.dist} N = {a.n}, mutual {a.mutual}: {wall * 1e3:.1f} ms per call (wall), "
          f"{total:.1f} thread ms in XLA's thunks\n\n{machine_line()}\n")
    print(markdown_table(stages, [("stage", "stage"), ("thread ms", "thread_ms", ".1f")]))
    print()
    print(markdown_table(lines, [("stage", "stage"), ("source line", "line"),
                                 ("thread ms", "thread_ms", ".1f")]))
    return 0
