"""JAX's persistent compilation cache for the command-line tools, and saying when they compile.

``enable(directory)`` points JAX at a cache folder and caches every program (JAX's default skips
programs that compile in under a second), so a second process with the same model and batch
shape loads the compiled program instead of compiling it. ``announce(log)`` wraps the first call
of a jitted function: it says "compiling..." once if JAX does compile (no cache entry after a
short look), and says so when the program came from the cache instead.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import threading
from collections.abc import Callable, Iterator

import jax

ENV = "JAX_COMPILATION_CACHE_DIR"
DEFAULT_DIR = pathlib.Path("~/.cache/tdcnet_jax/jax_cache")
# A cache read takes milliseconds; a compile request unanswered after this long is compiling.
_LOOKUP_S = 1.0
_REQUEST = "/jax/compilation_cache/compile_requests_use_cache"
_HIT = "/jax/compilation_cache/cache_hits"


def resolve_dir(flag: str | None) -> pathlib.Path | None:
    """The cache folder: the flag ("" or "none": no cache), else $JAX_COMPILATION_CACHE_DIR,
    else DEFAULT_DIR."""
    if flag is not None:
        return None if flag.strip().lower() in ("", "none") else pathlib.Path(flag).expanduser()
    return pathlib.Path(os.environ.get(ENV) or DEFAULT_DIR).expanduser()


def enable(directory: pathlib.Path | None) -> pathlib.Path | None:
    """Uses ``directory`` (created) as JAX's persistent compilation cache; None: no cache."""
    if directory is None:
        return None
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", os.fspath(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return directory


@contextlib.contextmanager
def announce(log: Callable[[str], None], cache: pathlib.Path | None,
             what: str = "the model") -> Iterator[None]:
    """Around a first call: "compiling ..." once if it compiles, or "compiled program loaded
    from the cache ..." if it came from the persistent cache."""
    if cache is None:
        log(f"compiling {what}... (no compilation cache)")
        yield
        return
    state = {"hits": 0, "said": False}
    lock = threading.Lock()
    timers: list[threading.Timer] = []

    def say():
        with lock:
            if not state["said"] and state["hits"] == 0:
                state["said"] = True
                log(f"compiling {what}... (once: later runs load it from the cache {cache})")

    def listener(event: str, **kwargs) -> None:
        if event == _REQUEST:
            timer = threading.Timer(_LOOKUP_S, say)
            timer.daemon = True
            timers.append(timer)
            timer.start()
        elif event == _HIT:
            with lock:
                state["hits"] += 1
            for timer in timers:
                timer.cancel()

    jax.monitoring.register_event_listener(listener)
    try:
        yield
    finally:
        for timer in timers:
            timer.cancel()
        _unregister(listener)
    if state["hits"] and not state["said"]:
        log(f"compiled program loaded from the cache {cache}")


def _unregister(listener) -> None:
    unregister = getattr(jax.monitoring, "unregister_event_listener", None)
    if unregister is None:  # older JAX: the private helper
        from jax._src import monitoring  # noqa: PLC0415

        unregister = monitoring._unregister_event_listener_by_callback  # noqa: SLF001
    with contextlib.suppress(Exception):
        unregister(listener)
