"""Compile settings for the suite's run-bound code (tests/conftest.py sets the suite's -O0)."""
import contextlib


@contextlib.contextmanager
def optimised_compiles():
    """Programs compiled inside this block compile at XLA's default LLVM optimisation level
    instead of the suite's -O0 (tests/conftest.py), through the per-compile overrides that JAX
    hands to XLA: for run-bound code (long SPH runs) that spends its time running programs, not
    compiling them. A program compiled earlier in the same process is reused as it was
    compiled. Results differ between the levels at round-off only. With a JAX that has no such
    hook the block runs at -O0, only slower. The measurements are at its users (the
    ``optimised`` marker in tests/conftest.py, test_integrator's module fixture)."""
    try:
        from jax._src import compiler
        original = compiler.get_compile_options
    except (ImportError, AttributeError):
        yield
        return

    def at_default_level(*args, env_options_overrides=None, **kwargs):
        options = dict(env_options_overrides or {})
        options.setdefault("xla_backend_optimization_level", 2)
        return original(*args, env_options_overrides=options, **kwargs)

    compiler.get_compile_options = at_default_level
    try:
        yield
    finally:
        compiler.get_compile_options = original
