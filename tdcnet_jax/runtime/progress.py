"""Progress of long jobs: a tqdm bar on a terminal, a line per 10 % in a log, nothing when quiet.

    for scene in progress.bar(jobs, desc="generate scenes", unit="scene"):
        ...
    with progress.bar(total=n, desc="predict", unit="frame") as bar:
        bar.update(1)

Where it goes (``bar``):
- ``quiet`` (or ``set_quiet(True)``, what the entry points' ``--quiet`` flags call): nothing;
- stderr is a terminal: a tqdm bar on stderr (count, rate, elapsed and ETA);
- otherwise (a log file, CI, a pipe): one line on stderr at each 10 % of ``total`` with the
  count, elapsed time and ETA, since tqdm's carriage-return redraws become one very long line
  in a file; without a ``total``, a line each ``LOG_EVERY_S`` seconds.
``write`` (a message between bar updates) always prints, to stdout, as ``tqdm.write`` does.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TextIO

LOG_EVERY_S = 60.0  # seconds between lines when the total is unknown and stderr is a log
_QUIET = False


def set_quiet(quiet: bool) -> None:
    """The default of ``bar(quiet=None)`` for this process (the ``--quiet`` flags)."""
    global _QUIET
    _QUIET = bool(quiet)


def is_quiet() -> bool:
    return _QUIET


@contextlib.contextmanager
def quiet_if(quiet: bool):
    """``set_quiet(quiet)`` for the ``with`` block, the previous default restored after it."""
    previous = _QUIET
    set_quiet(quiet)
    try:
        yield
    finally:
        set_quiet(previous)


def _seconds(s: float) -> str:
    s = int(round(s))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class _Progress:
    """The part of tqdm's interface the project uses: iterate, update, set_postfix, write,
    close, ``with``."""

    def __init__(self, iterable: Iterable | None, total: int | None, initial: int = 0):
        self.iterable = iterable
        self.total = total
        self.n = int(initial)

    def __iter__(self) -> Iterator:
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __len__(self) -> int:
        return len(self.iterable) if self.total is None else int(self.total)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += int(n)

    def set_postfix(self, **values: Any) -> None:
        pass

    def set_description(self, desc: str) -> None:
        pass

    def write(self, message: str) -> None:
        print(message, flush=True)

    def close(self) -> None:
        pass


class _Silent(_Progress):
    pass


class _Lines(_Progress):
    """One line per 10 % of total (or per LOG_EVERY_S seconds without one) on ``stream``."""

    def __init__(self, iterable, total, initial, desc: str, unit: str, stream: TextIO):
        super().__init__(iterable, total, initial)
        self.desc, self.unit, self.stream = desc, unit, stream
        self.start, self.start_n = time.monotonic(), self.n
        self.last_tenth = self._tenth()
        self.last_time = self.start
        self.postfix = ""
        self.closed = False

    def _tenth(self) -> int:
        return 10 * self.n // self.total if self.total else 0

    def _line(self) -> str:
        elapsed = time.monotonic() - self.start
        done = self.n - self.start_n
        text = f"{self.desc}: " if self.desc else ""
        if self.total:
            text += f"{100 * self.n // self.total:3d}% {self.n}/{self.total} {self.unit}"
        else:
            text += f"{self.n} {self.unit}"
        text += f", {_seconds(elapsed)}"
        if self.total and 0 < done and self.n < self.total:
            text += f", ETA {_seconds(elapsed / done * (self.total - self.n))}"
        return text + (f", {self.postfix}" if self.postfix else "")

    def _print(self) -> None:
        print(self._line(), file=self.stream, flush=True)

    def update(self, n: int = 1) -> None:
        super().update(n)
        if self.total:
            tenth = self._tenth()
            if tenth > self.last_tenth:
                self.last_tenth = tenth
                self._print()
        elif time.monotonic() - self.last_time >= LOG_EVERY_S:
            self.last_time = time.monotonic()
            self._print()

    def set_postfix(self, **values: Any) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def set_description(self, desc: str) -> None:
        self.desc = desc

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if not self.total and self.n > self.start_n:  # the 100 % line is already out otherwise
            self._print()


class _Bar(_Progress):
    """tqdm on a terminal."""

    def __init__(self, iterable, total, initial, desc, unit, stream, leave):
        import tqdm  # noqa: PLC0415

        super().__init__(iterable, total, initial)
        self._tqdm = tqdm.tqdm(total=total, initial=initial, desc=desc or None, unit=unit,
                               file=stream, dynamic_ncols=True, leave=leave)

    def update(self, n: int = 1) -> None:
        super().update(n)
        self._tqdm.update(n)

    def set_postfix(self, **values: Any) -> None:
        self._tqdm.set_postfix(**values)

    def set_description(self, desc: str) -> None:
        self._tqdm.set_description(desc)

    def write(self, message: str) -> None:
        self._tqdm.write(message, file=sys.stdout)

    def close(self) -> None:
        self._tqdm.close()


def bar(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "",
        unit: str = "it", initial: int = 0, quiet: bool | None = None,
        stream: TextIO | None = None, leave: bool = True) -> _Progress:
    """A progress reporter over ``iterable`` (iterate it) or a count to ``update``.

    total: the count at 100 % (default ``len(iterable)`` when it has one). quiet: None takes
    ``set_quiet``'s default. stream: default sys.stderr; a terminal gets tqdm, anything else a
    line per 10 %. leave: keep tqdm's finished bar on screen.
    """
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    quiet = _QUIET if quiet is None else bool(quiet)
    if quiet:
        return _Silent(iterable, total, initial)
    stream = sys.stderr if stream is None else stream
    tty = getattr(stream, "isatty", lambda: False)()
    if tty:
        return _Bar(iterable, total, initial, desc, unit, stream, leave)
    return _Lines(iterable, total, initial, desc, unit, stream)
