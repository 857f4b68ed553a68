"""``python -m fmmjax bench momentum``: the momentum residual of one force evaluation against
theta and N, for PHANTOM's leaf <- node walk (both opening criteria) and the mutual walk.

Residual |sum m_i a_i| / sum m_i |a_i| (``shared/reference/metrics.md``) on the n = 1 polytrope
of section 6 (R = 10, M = 1, equal masses, stretch-mapped, seeded), Newtonian (h = None), with
the stepwise kernel (PHANTOM's) and the symmetric p = 3 kernel. The p99 relative force error
against direct summation is printed beside it, so the residual can be read against the
accuracy that bought it.
"""
from __future__ import annotations

import argparse

import numpy as np

CONFIGS = (("phantom", "source"), ("phantom", "pair"), ("mutual", "source"))


def residual_table(ns, thetas, kernels=("stepwise", "symmetric"), seed=0):
    """Rows (N, walk, mac, kernel, theta, momentum residual, p99 force error)."""
    import jax.numpy as jnp

    from .. import direct_gravity, gravity
    from .gravity import polytrope_n1

    rows = []
    for n in ns:
        pos, m = polytrope_n1(n, seed)
        pos, m = jnp.asarray(pos), jnp.asarray(m)
        ref = np.asarray(direct_gravity(pos, m)[0])
        for walk, mac in CONFIGS:
            for kernel in kernels:
                for theta in thetas:
                    acc = np.asarray(gravity(pos, m, theta=theta, walk=walk, mac=mac,
                                             kernel=kernel, order=3)[0])
                    mv = np.asarray(m)
                    res = np.linalg.norm(mv @ acc) / np.sum(mv * np.linalg.norm(acc, axis=1))
                    err = np.linalg.norm(acc - ref, axis=1) / np.linalg.norm(ref, axis=1)
                    rows.append((n, walk, mac, kernel, theta, res, np.percentile(err, 99)))
    return rows


def main(argv=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    p = argparse.ArgumentParser(prog="python -m fmmjax bench momentum", description=__doc__)
    p.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 100000])
    p.add_argument("--theta", type=float, nargs="+", default=[0.3, 0.5, 0.7])
    a = p.parse_args(argv)
    rows = residual_table(a.n, a.theta)
    print(f"n = 1 polytrope, Newtonian, float64; JAX {jax.__version__} on "
          f"{jax.devices()[0].platform}")
    print("| N | walk | MAC | kernel | theta | momentum residual | p99 force error |")
    print("|---|---|---|---|---|---|---|")
    for n, walk, mac, kernel, theta, res, p99 in rows:
        mac_name = {"source": "(4) theta r < s_b", "pair": "theta r < s_a + s_b"}[mac]
        if walk == "mutual":
            mac_name = "theta r > s_a + s_b"
        print(f"| {n} | {walk} | {mac_name} | {kernel} | {theta} | {res:.2e} | {p99:.2e} |")


if __name__ == "__main__":
    main()
