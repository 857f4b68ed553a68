"""``python -m fmmjax bench stages``: where the time of one ``fmmjax.gravity`` call goes.

Each stage of :func:`fmmjax.solver.tree_gravity` (tree build with moments, walk, M2L, L2P, P2P)
is jitted on its own with the list capacities that the full call learned and timed by
:func:`fmmjax.bench.timing.time_call`: compile (``jax.jit(...).lower(...).compile()``) apart, run
time the median of ``repeats`` calls after a warm-up, each waited for with
``block_until_ready``; seconds. Stage times add up to slightly more than the fused call (each
stage re-materialises its inputs). Distributions: ``plummer``
(:func:`fmmjax.scenes.plummer_positions`), ``polytrope``
(:func:`fmmjax.scenes.polytrope_n1_positions`), ``cube`` (uniform in [-1, 1]^3), equal masses
summing to 1, seed 0; Newtonian (h = None), float64.
"""
from __future__ import annotations

import argparse

import numpy as np

from ..lab.tables import markdown_table
from .timing import machine_line, time_call

STAGE_COLUMNS = [("stage", "stage"), ("run (s)", "run_s", ".4f"),
                 ("compile (s)", "compile_s", ".1f")]


def print_stage_table(title: str, rows) -> None:
    """Print ``title``, the machine line and rows (stage, run s, compile s) as a markdown
    table."""
    print(f"\n{title}\n\n{machine_line()}\n")
    print(markdown_table([dict(stage=n, run_s=t, compile_s=c) for n, t, c in rows],
                         STAGE_COLUMNS))


def stage_times(positions, masses, h=None, *, theta=0.5, walk="mutual", kernel="symmetric",
                order=3, leaf_size=10, mac="source", repeats=5):
    """Rows (stage, run s, compile s) of each stage of one ``fmmjax.gravity`` configuration
    (positions (N, 3), masses (N,), h (N,) or None), plus the fused call; and a dict of the
    walk's far pairs, near leaf pairs and list capacity."""
    import jax.numpy as jnp

    from .. import solver as grav
    from ..kernels import get_kernel
    from ..tree import tree_layout

    positions = jnp.asarray(positions)
    masses = jnp.asarray(masses)
    k = get_kernel(kernel, order)
    grav.gravity(positions, masses, h, theta=theta, walk=walk, kernel=kernel, order=order,
                 leaf_size=leaf_size, mac=mac)  # learns the capacities
    cap = grav.starting_capacity((walk, positions.shape[0], leaf_size, k, mac, "median"), theta)
    rows = []

    def timed(name, fn, *args):
        """Time jax.jit(fn)(*args), append (name, run s, compile s); return the output."""
        t = time_call(fn, *args, repeats=repeats)
        rows.append((name, t.run_s, t.compile_s))
        return t.output

    tree = timed("tree build (+ moments)", lambda x, m: grav.walk_tree(
        x, m, h, walk=walk, kernel=k, leaf_size=leaf_size)[0], positions, masses)
    layout = tree_layout(positions.shape[0], 1 if walk == "mutual" else leaf_size)
    lists = timed(f"{walk} walk", lambda tr, th: grav.interaction_lists(
        tr, layout, th, walk, cap, mac, leaf_size), tree, theta)
    slots = grav.slot_arrays(positions, masses, h, tree, layout, walk)
    local = timed("M2L (far pairs)", lambda tr, li: grav.far_field_locals(
        tr, layout, li, k, walk, leaf_size=leaf_size), tree, lists)
    timed("L2P", lambda lo, tr, sl: grav.evaluate_locals(lo, tr, layout, sl, k, walk,
                                                        leaf_size),
          local, tree, slots)
    timed("P2P (near pairs)", lambda sl, li: grav.near_field(sl, layout, li, walk, leaf_size),
          slots, lists)
    timed("full call", lambda x, m, th: grav.tree_gravity(
        x, m, h, th, walk=walk, kernel=k, leaf_size=leaf_size, capacity=cap, mac=mac)[:2],
        positions, masses, theta)
    info = {"capacity": cap}
    # the ceiling on this machine: the blocked direct sum, per ordered pair, at up to 4096
    from ..direct import direct_gravity
    nd = min(positions.shape[0], 4096)
    t = time_call(lambda x, m: direct_gravity(x, m), positions[:nd], masses[:nd],
                  repeats=repeats)
    info["direct_gravity ns per pair"] = round(t.run_s / nd / nd * 1e9, 1)
    if walk == "mutual":
        info.update({"far cell-cell pairs": int(lists.far_valid.sum()),
                     "far cell-body pairs": int(lists.far_body_valid.sum()),
                     "near node pairs": int(lists.near_valid.sum()),
                     "near node-body pairs": int(lists.near_body_valid.sum()),
                     "near wide pairs": int(lists.near_wide_valid.sum()),
                     "direct particle pairs": _direct_pairs(lists, slots.count)})
        p2p = [r for r in rows if r[0].startswith("P2P")][0][1]
        info["P2P ns per particle pair"] = round(p2p / info["direct particle pairs"] * 1e9, 1)
    else:
        info.update({"far pairs": int(lists.far_valid.sum()),
                     "near leaf pairs": int(lists.near_valid.sum())})
    return rows, info


def _direct_pairs(lists, count) -> int:
    """Particle pairs the mutual walk's near field sums (each unordered pair once)."""
    count = np.asarray(count)
    pairs = np.concatenate([np.asarray(lists.near)[np.asarray(lists.near_valid)],
                            np.asarray(lists.near)[np.asarray(lists.near_body_valid)],
                            np.asarray(lists.near_wide)[np.asarray(lists.near_wide_valid)]])
    ca, cb = count[pairs[:, 0]], count[pairs[:, 1]]
    return int(np.where(pairs[:, 0] == pairs[:, 1], ca * (ca - 1) // 2, ca * cb).sum())


def sample(dist: str, n: int, seed: int = 0):
    """Positions (n, 3) and masses (n,) of ``dist`` (plummer, polytrope or cube)."""
    from .. import scenes

    if dist == "plummer":
        return scenes.plummer_positions(n, seed)
    if dist == "polytrope":
        return scenes.polytrope_n1_positions(n, seed)
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n, 3)), np.full(n, 1.0 / n)


def main(argv=None):
    """``python -m fmmjax bench stages [--n N ...] [--dist D] [--walk W] [--kernel K]
    [--order P] [--theta T] [--leaf-size L] [--repeats R]``: one table per N."""
    p = argparse.ArgumentParser(prog="python -m fmmjax bench stages", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[10000, 100000],
                   help="particle numbers, one table each (default: 10000 100000)")
    p.add_argument("--dist", choices=["plummer", "polytrope", "cube"], default="plummer",
                   help="particle distribution (default: plummer)")
    p.add_argument("--walk", choices=["mutual", "phantom"], default="mutual",
                   help="gravity walk (default: mutual)")
    p.add_argument("--kernel", choices=["symmetric", "stepwise"], default="symmetric",
                   help="far-field kernel (default: symmetric)")
    p.add_argument("--order", type=int, default=3,
                   help="expansion order of the symmetric kernel (default: 3)")
    p.add_argument("--theta", type=float, default=0.5,
                   help="opening angle in [0, 1] (default: 0.5)")
    p.add_argument("--leaf-size", type=int, default=10,
                   help="particles per leaf (default: 10, PHANTOM's minpart)")
    p.add_argument("--repeats", type=int, default=5,
                   help="timed calls per stage; the table gives their median (default: 5)")
    a = p.parse_args(argv)  # first: --help and bad options answer before any work
    import jax

    jax.config.update("jax_enable_x64", True)
    for n in a.n:
        pos, m = sample(a.dist, n, 0)
        rows, info = stage_times(pos, m, theta=a.theta, walk=a.walk, kernel=a.kernel,
                                 order=a.order, leaf_size=a.leaf_size, repeats=a.repeats)
        print_stage_table(f"{a.dist} N = {n}, {a.walk} walk, {a.kernel} p = {a.order}, "
                          f"theta = {a.theta}, leaf size {a.leaf_size}; {info}", rows)
    return 0


if __name__ == "__main__":
    main()
