"""``python -m fmmjax bench stages``: where the time of one ``fmmjax.gravity`` call goes.

Each stage of :func:`fmmjax.gravity.tree_gravity` (tree build, walk, M2L, L2P, P2P) is jitted on
its own with the capacities that the full call learned, run after a warm-up, and timed as the
median of ``repeats`` calls with ``block_until_ready``; compile time is reported separately.
Stage times add up to slightly more than the fused call (each stage re-materialises its inputs).
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def time_jitted(fn, args, repeats):
    """(output, median run seconds of ``repeats`` calls after a warm-up, compile seconds) of
    ``jax.jit(fn)(*args)``, each call waited for with ``block_until_ready``."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = compiled(*args)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times)), compile_s


def print_stage_table(title: str, rows) -> None:
    """Print ``title`` and rows (stage, run s, compile s) as a markdown table."""
    print(f"\n{title}")
    print("| stage | run (s) | compile (s) |\n|---|---|---|")
    for name, t, c in rows:
        print(f"| {name} | {t:.4f} | {c:.1f} |")


def stage_times(positions, masses, h=None, *, theta=0.5, walk="mutual", kernel="symmetric",
                order=3, leaf_size=10, mac="source", repeats=5):
    """Rows (stage, run s, compile s) for one configuration, plus the full call."""
    import jax.numpy as jnp

    from .. import solver as grav
    from ..kernels import get_kernel
    from ..tree import build_tree, tree_layout

    positions = jnp.asarray(positions)
    masses = jnp.asarray(masses)
    k = get_kernel(kernel, order)
    grav.gravity(positions, masses, h, theta=theta, walk=walk, kernel=kernel, order=order,
                 leaf_size=leaf_size, mac=mac)  # learns the capacities
    cap = grav.LEARNED_CAPACITIES.get((walk, positions.shape[0], leaf_size, k, mac),
                                      grav.DEFAULT_CAPACITY[walk])
    layout = tree_layout(positions.shape[0], leaf_size)
    rows = []
    tree, t, c = time_jitted(lambda x, m: build_tree(x, m, h, leaf_size=leaf_size,
                                                      multipole_order=k.multipole_order),
                              (positions, masses), repeats)
    rows.append(("tree build (+ moments)", t, c))
    lists, t, c = time_jitted(lambda tr, th: grav.interaction_lists(tr, layout, th, walk, cap,
                                                                     mac), (tree, theta), repeats)
    rows.append((f"{walk} walk", t, c))
    slots = grav.slot_arrays(positions, masses, h, tree, layout)
    local, t, c = time_jitted(lambda tr, li: grav.far_field_locals(tr, layout, li, k, walk),
                               (tree, lists), repeats)
    rows.append(("M2L (far pairs)", t, c))
    _, t, c = time_jitted(lambda lo, tr, sl: grav.evaluate_locals(lo, tr, layout, sl, k, walk),
                           (local, tree, slots), repeats)
    rows.append(("L2P", t, c))
    _, t, c = time_jitted(lambda sl, li: grav.near_field(sl, layout, li, walk), (slots, lists),
                           repeats)
    rows.append(("P2P (near pairs)", t, c))
    _, t, c = time_jitted(lambda x, m, th: grav.tree_gravity(
        x, m, h, th, walk=walk, kernel=k, leaf_size=leaf_size, capacity=cap, mac=mac)[:2],
        (positions, masses, theta), repeats)
    rows.append(("full call", t, c))
    n_far = int(sum(int(v.sum()) for v in lists.far_valid))
    n_near = int(lists.near_valid.sum())
    return rows, {"far pairs": n_far, "near leaf pairs": n_near, "capacity": cap}


def main(argv=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    from .gravity import plummer_sphere, polytrope_n1

    p = argparse.ArgumentParser(prog="python -m fmmjax bench stages", description=__doc__)
    p.add_argument("--n", type=int, nargs="+", default=[10000, 100000])
    p.add_argument("--dist", choices=["plummer", "polytrope", "cube"], default="plummer")
    p.add_argument("--walk", default="mutual")
    p.add_argument("--kernel", default="symmetric")
    p.add_argument("--order", type=int, default=3)
    p.add_argument("--theta", type=float, default=0.5)
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args(argv)
    for n in a.n:
        if a.dist == "plummer":
            pos, m = plummer_sphere(n, 0)
        elif a.dist == "polytrope":
            pos, m = polytrope_n1(n, 0)
        else:
            rng = np.random.default_rng(0)
            pos, m = rng.uniform(-1, 1, (n, 3)), np.full(n, 1.0 / n)
        rows, info = stage_times(pos, m, theta=a.theta, walk=a.walk, kernel=a.kernel,
                                 order=a.order, repeats=a.repeats)
        print_stage_table(f"{a.dist} N = {n}, {a.walk} walk, {a.kernel} p = {a.order}, "
                          f"theta = {a.theta}; {info}; JAX {jax.__version__} on "
                          f"{jax.devices()[0].platform}", rows)


if __name__ == "__main__":
    main()
