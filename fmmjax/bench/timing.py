"""The one timer and the one machine line of the benchmark tables.

:func:`time_call` times a callable in one of two ways and always reports the same three numbers
(seconds of wall-clock time, ``time.perf_counter``):

* ``compile="lower"`` (a function that ``jax.jit`` can trace): the program is built ahead of
  time with ``jax.jit(fn).lower(*args).compile()`` and that is the compile time; the compiled
  program is then called ``warmups`` times untimed and ``repeats`` times timed;
* ``compile="first"`` (any callable: one that jits inside, retries, or is not JAX at all): the
  first call is timed on its own (``first_s``, compilation and any retries included), then
  ``warmups - 1`` more untimed calls and ``repeats`` timed ones; the compile time is the first
  call's excess over a typical call, ``first_s - run_s``.

The run time is the median of the ``repeats`` timed calls; each call's result is waited for
(``jax.block_until_ready`` unless ``block`` says otherwise) before its clock stops.

:func:`machine_line` is the line printed above every table: JAX version, backend with device
kind and count, CPU model and the cores this process may use, dtype, Python version and date.
Neither function imports JAX at module level: a process that times code without JAX (the
pytreegrav rows of ``bench gravity``) imports this module without loading JAX.
"""
from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import statistics
import time
from importlib import metadata
from typing import Any, Callable

__all__ = ["Timing", "time_call", "no_wait", "machine_line", "device_description", "cpu_model",
           "package_version"]


@dataclasses.dataclass(frozen=True)
class Timing:
    """What :func:`time_call` measured, in seconds.

    ``compile_s``: ahead-of-time compile (``"lower"``) or first call minus ``run_s``
    (``"first"``); ``run_s``: median of ``times`` (NaN when ``repeats`` = 0); ``first_s``: the
    first call (``"first"``) or compile plus the first call of the compiled program
    (``"lower"``); ``times``: the timed calls; ``output``: what the first call returned.
    """

    compile_s: float
    run_s: float
    first_s: float
    times: tuple
    output: Any


def no_wait(result):
    """A ``block`` for results that are ready when the call returns (numpy, numba)."""
    return result


def _jax_block(result):
    import jax

    return jax.block_until_ready(result)


def time_call(fn: Callable, *args, repeats: int = 5, warmups: int = 1, compile: str = "lower",
              block: Callable | None = None) -> Timing:
    """Time ``fn(*args)``: compile time apart, run time the median of ``repeats`` calls after
    ``warmups`` untimed ones (``"first"``: the timed first call counts as one warm-up).

    ``compile``: ``"lower"`` (``fn`` is jitted here, or used as is if it has ``.lower``) or
    ``"first"`` (``fn`` is called as given). ``block``: waits for a result; default
    ``jax.block_until_ready``, :func:`no_wait` for non-JAX results.
    """
    if compile not in ("lower", "first"):
        raise ValueError(f"compile must be 'lower' or 'first', got {compile!r}")
    if repeats < 0 or warmups < (1 if compile == "first" else 0):
        raise ValueError(f"repeats {repeats} and warmups {warmups} out of range")
    block = _jax_block if block is None else block
    if compile == "lower":
        import jax

        jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
        t0 = time.perf_counter()
        call = jitted.lower(*args).compile()
        compile_s = time.perf_counter() - t0
    else:
        call, compile_s = fn, math.nan
    output = first_s = None
    for i in range(max(warmups, 1 if repeats == 0 else 0)):
        t0 = time.perf_counter()
        result = block(call(*args))
        if i == 0:
            first_s = time.perf_counter() - t0
            output = result
        del result
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = block(call(*args))
        times.append(time.perf_counter() - t0)
        if output is None:
            output, first_s = result, times[-1]
        del result
    run_s = statistics.median(times) if times else math.nan
    if compile == "lower":
        first_s = compile_s + first_s
    else:
        compile_s = first_s - run_s
    return Timing(compile_s=compile_s, run_s=run_s, first_s=first_s, times=tuple(times),
                  output=output)


# --- the machine line -------------------------------------------------------------------------

def package_version(name: str) -> str:
    """Installed version of distribution ``name`` ("not installed" if absent); imports nothing."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "not installed"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform``)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cores() -> str:
    total = os.cpu_count()
    try:
        return f"{len(os.sched_getaffinity(0))} of {total} cores"
    except AttributeError:
        return f"{total} cores"


def device_description() -> str:
    """JAX's default backend as "platform: device kind xcount", e.g. "cpu: cpu x1" (this
    initialises the backend: on a GPU it claims the device's memory)."""
    import jax

    d = jax.devices()[0]
    return f"{d.platform}: {getattr(d, 'device_kind', d)} x{jax.device_count()}"


def machine_line(dtype: str | None = None, device: str | None = None, packages=()) -> str:
    """One line naming what a table was measured on, e.g. ``JAX 0.4.35 on cpu: cpu x1; Intel
    Xeon, 2 of 16 cores; float64; Python 3.12.3; 2025-01-31``.

    ``dtype``: default from ``jax_enable_x64`` (float64 or float32); ``device``: default
    :func:`device_description` (pass one measured in another process to leave this process's
    backend untouched); ``packages``: further distributions whose versions to name.
    """
    if dtype is None:
        import jax

        dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    if device is None:
        device = device_description()
    extra = "".join(f"; {p} {package_version(p)}" for p in packages)
    return (f"JAX {package_version('jax')} (jaxlib {package_version('jaxlib')}) on {device}; "
            f"{cpu_model()}, {_cores()}; {dtype}{extra}; Python {platform.python_version()}; "
            f"{datetime.date.today().isoformat()}")
