"""Quiet tracebacks of tensorstore reads that a failed orbax restore abandoned.

After a handled error (a damaged checkpoint refused), tensorstore may complete a read after orbax
closed its event loop and report ``RuntimeError: Event loop is closed`` through
``sys.excepthook`` or ``sys.unraisablehook``. ``quiet_abandoned_reads`` installs, once per
process, hooks that drop exactly those and pass every other exception on.
"""

from __future__ import annotations

import pathlib
import sys

_QUIET = {"installed": False}


def _abandoned_read_error(exc_type, exc, tb) -> bool:
    """``RuntimeError: Event loop is closed`` raised inside asyncio alone: a tensorstore read
    that a failed restore abandoned completes after orbax closed its event loop."""
    import traceback

    if exc_type is not RuntimeError or str(exc) != "Event loop is closed":
        return False
    frames = traceback.extract_tb(tb)
    return bool(frames) and all(pathlib.Path(f.filename).parts[-2:] == ("asyncio",
                                                                          "base_events.py")
                                for f in frames)


def quiet_abandoned_reads() -> None:
    """Keeps those late callbacks' tracebacks (tensorstore reports them through
    ``sys.excepthook`` or ``sys.unraisablehook``) off stderr after a handled error; every other
    exception is shown."""
    if _QUIET["installed"]:
        return
    previous, previous_unraisable = sys.excepthook, sys.unraisablehook

    def hook(exc_type, exc, tb):
        if not _abandoned_read_error(exc_type, exc, tb):
            previous(exc_type, exc, tb)

    def unraisable_hook(unraisable):
        if not _abandoned_read_error(unraisable.exc_type, unraisable.exc_value,
                                     unraisable.exc_traceback):
            previous_unraisable(unraisable)

    sys.excepthook, sys.unraisablehook = hook, unraisable_hook
    _QUIET["installed"] = True
