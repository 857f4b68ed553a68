"""Tests run in float64 (library code never sets this; the caller does). Float32 paths are
exercised explicitly with float32 inputs.

Compiled programs are kept in JAX's persistent compilation cache (``.jax_cache/`` at the
repository root, or $JAX_COMPILATION_CACHE_DIR): the two xdist workers, the notebook kernels and
the subprocess tests compile many of the same programs, and a module's programs are dropped
from memory when it ends (below). JAX keys every entry by the program, the compile options and
the JAX/jaxlib versions, so an entry is only ever reused for the identical program.

Every compiled XLA executable maps memory regions and holds memory; a suite that compiles
hundreds of programs reached the kernel's vm.max_map_count (65530 on the first machine) and
segfaulted. A test module therefore drops the compiled programs of its process when it ends --
once the process holds a third of the maps it may or more than RSS_LIMIT resident; below that
the next module reuses them (below).
"""
import functools
import gc
import os
from pathlib import Path

# before jax is imported, so that child processes (notebook kernels, subprocess tests) inherit it
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(__file__).resolve().parent.parent / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# The suite is compile-bound (hundreds of small programs, each run a few times). XLA's CPU
# backend without its MLIR fusion emitters (the LLVM loop emitters instead) compiles them much
# faster and runs them somewhat slower; measured on the 2-core CPU, fresh compilation cache:
# whole suite 708 -> 430 s (1377 -> 814 CPU-s); gravity N = 200 compile 4.6 -> 2.7 s, its
# gradient 13.1 -> 9.0 s; run time at N = 2e4 0.80 -> 1.15 s (mutual), SPH step +17%. A test
# compares results within one run, so both settings test the same code; unset by passing
# XLA_FLAGS with another value of the flag.
# LLVM's optimisation level 0 for the same reason (tenth session, 2-core AMD EPYC with AVX2,
# fresh cache, both flags against the first alone: whole suite 1231 -> 868 s, 2336 -> 1633
# CPU-s; test_energy_equation.py alone 228 -> 172 s, its backend compile 177 -> 95 s and its
# run time 15 -> 43 s; level 1 gained nothing). Results differ from level 2 at round-off only.
for flag in ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0"):
    if flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

from _compile import optimised_compiles  # noqa: E402

jax.config.update("jax_enable_x64", True)


def _clear_fmmjax_caches():
    from fmmjax.lab import pairs

    for name in dir(pairs):
        obj = getattr(pairs, name)
        if name.startswith("jitted_") and isinstance(obj, functools._lru_cache_wrapper):
            obj.cache_clear()


RSS_LIMIT = 3 * 2**30  # bytes resident per process before its programs are dropped


def _maps_and_resident():
    """(maps this process holds, the kernel's vm.max_map_count, resident bytes), or None off
    Linux."""
    try:
        with open("/proc/self/maps") as maps, open("/proc/sys/vm/max_map_count") as limit, \
                open("/proc/self/statm") as statm:
            return (sum(1 for _ in maps), int(limit.read()),
                    int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError):
        return None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop the compiled programs when a module ends, once the process holds a third of the
    maps it may or more than RSS_LIMIT: until then a later module reuses the traced and
    compiled programs (and the hundreds of small eager-op programs) of earlier ones instead of
    tracing and compiling them again. Measured, whole suite on the 2-core EPYC from an empty
    cache, with the other trims of the twelfth session: 834 -> 697-729 s (1556 -> 1295-1340
    CPU-s). Without the resident limit a worker grew to 6 GiB and 50k maps; with it each stays
    near 3.4 GiB (the allocator keeps what a clear frees, so past the limit every module
    clears, as before). Where the counts cannot be read, every module drops its programs."""
    yield
    maps = _maps_and_resident()
    if maps is None or maps[0] > maps[1] // 3 or maps[2] > RSS_LIMIT:
        _clear_fmmjax_caches()
        jax.clear_caches()
        gc.collect()


@pytest.fixture(autouse=True)
def _optimised_compiles(request):
    """Tests marked ``optimised`` compile inside :func:`optimised_compiles`. Measured on the
    2-core EPYC, whole suite from an empty cache: the Sedov test 47.6 -> 29.4 s. (A module
    fixture whose program a marked test reuses must compile in the block itself: the relaxed
    star's free run is test_integrator's fixture program, and marking the test alone gained
    nothing, 58.6 -> 59.9 s.)"""
    if request.node.get_closest_marker("optimised") is None:
        yield
        return
    with optimised_compiles():
        yield
