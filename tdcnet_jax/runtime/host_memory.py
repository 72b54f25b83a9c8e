"""Host-memory settings that make XLA:CPU training steps fast (train.py, evaluate.py,
``python -m tdcnet_jax.predict`` and benchmarks/train_step.py call ``retain_freed_memory()``
first thing).

Why: an XLA:CPU executable takes its whole scratch space (gigabytes for the official model's
train step) from ``malloc`` on every run and frees it at the end. glibc serves a request that
large with a fresh ``mmap`` and returns it with ``munmap``, so every step page-faults and the
kernel zeroes all of it again (``benchmarks/train_step.py --jax_malloc default`` measures the
difference; docs/performance.md has the figures). With the settings below the scratch
space is carved from the heap once and reused by every later step.

What it changes, for the whole process:
- glibc ``mallopt``: no ``mmap`` for large blocks in the main heap (``M_MMAP_MAX = 0``) and no
  trimming of freed heap memory (``M_TRIM_THRESHOLD`` = max). The process keeps its peak heap
  size until it exits.
- after every XLA compilation of at least ``TRIM_MIN_COMPILE_SECS``, the compiler's freed memory
  goes back to the system (``release_free_memory``, from a ``jax.monitoring`` listener on the
  backend-compile event):
  with trimming off it would otherwise stay resident under the step's scratch space, which then
  comes on top of it at the first step.
- ``jax_cpu_enable_async_dispatch = False``: the CPU backend runs a computation on the calling
  (main) thread, whose allocations come from the main heap; worker threads' heaps are capped at
  64 MiB by glibc and always ``mmap`` blocks larger than that. A jitted call then returns when
  the step is done. GPU and TPU dispatch is unchanged. This holds only for inputs already on
  the device: ``on_device_now`` places numpy inputs first (the train step and the forward of
  ``steps`` and ``inference`` call it; the input pipeline's prefetched batches are placed
  already).

It has to run before JAX creates its CPU client (the first computation or device query); later,
off glibc (macOS, musl) or with ``TDCNET_RETAIN_HOST_MEMORY=0`` it changes nothing.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
from typing import Any

ENV_SWITCH = "TDCNET_RETAIN_HOST_MEMORY"
_M_TRIM_THRESHOLD = -1  # glibc's <malloc.h> constants
_M_MMAP_MAX = -4

_applied = False


def _backends_started() -> bool:
    from jax._src import xla_bridge  # noqa: PLC0415

    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started and started())


def retain_freed_memory() -> bool:
    """Applies the settings above; returns True when they are in effect.

    Changes nothing and returns False once JAX's backends exist (the dispatch mode of a CPU
    client is fixed when it is made), off glibc, or when switched off by the environment.
    """
    global _applied
    if _applied:
        return True
    import jax  # noqa: PLC0415

    if _backends_started() or not keep_freed_heap():
        return False
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    jax.monitoring.register_event_duration_secs_listener(_trim_after_compile)
    _applied = True
    return True


_BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
# Only compiles this long are followed by a trim: a step's compile frees gigabytes, the many
# small ones (eager ops) free little, and a trim makes the heap's next growth fault in again.
TRIM_MIN_COMPILE_SECS = 1.0


def _trim_after_compile(event: str, duration_secs: float, **kwargs) -> None:
    # Called synchronously when a backend compile ends, before the executable first runs.
    if event == _BACKEND_COMPILE_EVENT and duration_secs >= TRIM_MIN_COMPILE_SECS:
        release_free_memory()


def keep_freed_heap() -> bool:
    """Only the ``mallopt`` half: large blocks from the main heap, freed memory kept.

    Returns True when glibc accepted both settings (False off glibc or when switched off).
    """
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return False
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(None)
    # mallopt returns 1 on success. -1 as the trim threshold is SIZE_MAX: never trim.
    return libc.mallopt(_M_MMAP_MAX, 0) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, -1) == 1


def release_free_memory() -> bool:
    """Returns the heap's free pages to the system (glibc ``malloc_trim(0)``); True if any were.

    With ``keep_freed_heap`` in effect nothing is trimmed automatically, so what the compiler
    allocated and freed stays resident; calling this between compiling a step and running it
    lets the step's scratch space reuse those pages' place instead of coming on top of them.
    Off glibc it does nothing and returns False.
    """
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    return bool(ctypes.CDLL(None).malloc_trim(0))


def on_device_now(tree: Any, target: Any = None) -> Any:
    """``tree`` with its numpy leaves placed on the device and ready, when the settings above are
    in effect; ``tree`` itself otherwise (and on GPU/TPU, and with several processes).

    Why: the CPU backend runs a computation on the calling thread only when all its inputs are
    ready. A numpy input is copied to the device asynchronously, so the computation is started
    later by a worker thread, whose glibc heap cannot hold the scratch space: it is mapped and
    faulted in afresh at every call. target: a ``jax.sharding.Sharding`` (or None: the default
    device), as ``jax.device_put`` takes it.
    """
    import jax  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    if not _applied or jax.default_backend() != "cpu" or jax.process_count() > 1:
        return tree
    if not any(isinstance(leaf, np.ndarray) for leaf in jax.tree.leaves(tree)):
        return tree
    return jax.block_until_ready(jax.device_put(tree, target))
