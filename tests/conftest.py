"""Tests run in float64 (library code never sets this; the caller does). Float32 paths are
exercised explicitly with float32 inputs.

Every compiled XLA executable maps memory regions; a suite that compiles hundreds of programs
reaches the kernel's vm.max_map_count (65530 here) and segfaults. Each test module therefore
drops the compiled programs it made when it ends (measured: ~2500 maps per 20 s of tests).
"""
import functools
import gc

import jax
import pytest

jax.config.update("jax_enable_x64", True)


def _clear_fmmjax_caches():
    from fmmjax.lab import pairs

    for name in dir(pairs):
        obj = getattr(pairs, name)
        if name.startswith("jitted_") and isinstance(obj, functools._lru_cache_wrapper):
            obj.cache_clear()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    _clear_fmmjax_caches()
    jax.clear_caches()
    gc.collect()
