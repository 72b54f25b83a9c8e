"""A pipelined map: read the next items and write the last results while the model runs.

    pipelined(jobs, read=load, compute=model, write=save, depth=2)

does what ``for job in jobs: save(model(load(job)))`` does, in the same order, with three
stages at once: a reader thread calls ``read`` on the items ahead, the calling thread runs
``compute`` (the model call: JAX and OpenVINO stay on the thread that made them), and a writer
thread calls ``write`` on the results behind, in order.

- Bounded: ``read`` is at most ``depth`` items ahead of ``compute`` (when item k is taken
  from ``items`` and read, ``compute`` has taken item ``k - depth``; ``items`` may be a
  generator that does the reading), and at most ``depth`` results wait for ``write``.
  ``depth=0`` runs the plain loop on the calling thread (no threads).
- Errors, in order: an exception in ``read(item k)`` (or in ``items`` making it) or in
  ``compute(item k)`` is raised on the calling thread (the same exception object) once the
  results before item k are written, as the plain loop would; one in ``write`` stops the reader
  and the model at their next item and is raised then. Either way nothing after it is written
  (items read ahead are dropped), and both threads are joined before the call returns or
  raises: no thread outlives it. A ``BaseException`` on the calling thread (Ctrl-C) stops
  every stage without writing what waits (a write under way is finished).
- ``write_scope``: a callable returning a context manager entered on the writer thread before the
  first ``write`` and exited there after the last one (with the write's exception, if any): for
  an output that must stay on one thread (a ``rosbags`` writer, sqlite3).

Each ``write`` should be whole or not started (write to a temporary name, then rename:
``atomic_path``), so that an error leaves only completed outputs.
"""

from __future__ import annotations

import collections
import contextlib
import os
import pathlib
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")
C = TypeVar("C")

_END = object()  # after the last item


class _Stopped(Exception):  # noqa: N818 (internal: a stage was told to stop)
    pass


class _Channel:
    """A bounded, ordered hand-over between two threads, which either side can stop.

    ``reserve`` takes one of ``capacity`` places before its item is made (so the producer is
    never more than ``capacity`` items ahead); ``get`` frees it.
    """

    def __init__(self, capacity: int):
        self._cond = threading.Condition()
        self._items: collections.deque = collections.deque()
        self._capacity = capacity
        self._used = 0
        self._stopped = False

    def reserve(self) -> None:
        with self._cond:
            while not self._stopped and self._used >= self._capacity:
                self._cond.wait()
            if self._stopped:
                raise _Stopped
            self._used += 1

    def put(self, kind: str, value: Any) -> None:
        """``kind``: "item", "error" or "end" (the last two need no place)."""
        with self._cond:
            if self._stopped:
                raise _Stopped
            self._items.append((kind, value))
            self._cond.notify_all()

    def get(self) -> tuple[str, Any]:
        with self._cond:
            while not self._stopped and not self._items:
                self._cond.wait()
            if self._stopped:
                raise _Stopped
            kind, value = self._items.popleft()
            if kind == "item":
                self._used -= 1
                self._cond.notify_all()
            return kind, value

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._items.clear()
            self._cond.notify_all()


def pipelined(items: Iterable[T], read: Callable[[T], C], compute: Callable[[C], R],
              write: Callable[[R], None], *, depth: int = 2,
              write_scope: Callable[[], contextlib.AbstractContextManager] | None = None
              ) -> None:
    """``for item in items: write(compute(read(item)))`` with the three stages overlapped
    (the module docstring: order, bounds, errors)."""
    if depth < 0:
        raise ValueError(f"pipelined depth {depth}: expected >= 0")
    scope = write_scope or contextlib.nullcontext
    if depth == 0:
        with scope():
            for item in items:
                write(compute(read(item)))
        return

    ahead, behind = _Channel(depth), _Channel(depth)
    write_error: list[BaseException] = []

    def reader() -> None:
        iterator = iter(items)
        try:
            while True:
                ahead.reserve()  # before the next item is made (by the iterator, then read)
                try:
                    item = next(iterator)
                except StopIteration:
                    ahead.put("end", None)
                    return
                value = read(item)
                ahead.put("item", value)
        except _Stopped:
            pass
        except BaseException as e:  # noqa: BLE001 (handed to the calling thread, in order)
            with contextlib.suppress(_Stopped):
                ahead.put("error", e)
        finally:  # a generator stopped early is closed here, not later by another thread
            close = getattr(iterator, "close", None)
            if close is not None:
                with contextlib.suppress(Exception):
                    close()

    def writer() -> None:
        try:
            with scope():
                while True:
                    kind, value = behind.get()
                    if kind == "end":
                        return
                    write(value)
        except _Stopped:
            pass
        except BaseException as e:  # noqa: BLE001 (handed to the calling thread)
            write_error.append(e)
            behind.stop()  # the calling thread stops at its next result,
            ahead.stop()  # the reader at its next item

    threads = [threading.Thread(target=reader, name="pipelined-read"),
               threading.Thread(target=writer, name="pipelined-write")]
    for thread in threads:
        thread.start()
    try:
        try:
            while True:
                try:
                    kind, value = ahead.get()
                except _Stopped:
                    break  # the writer failed
                if kind == "end":
                    break
                if kind == "error":
                    raise value
                result = compute(value)
                behind.reserve()
                behind.put("item", result)
        except _Stopped:
            pass  # the writer failed while the result waited for a place
        finally:
            ahead.stop()
            with contextlib.suppress(_Stopped):
                behind.put("end", None)  # what waits is written (as the plain loop would)
    except Exception:
        _join(threads)
        raise
    except BaseException:
        behind.stop()  # Ctrl-C: nothing more is written
        _join(threads)
        raise
    _join(threads)
    if write_error:
        raise write_error[0]


def _join(threads: list[threading.Thread]) -> None:
    for thread in threads:
        thread.join()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """A temporary name beside ``path`` to write to; renamed to ``path`` when the block ends
    without error, deleted otherwise (``path`` is then untouched). The name is hidden, unique to
    this process and thread, and keeps the suffix (writers that pick the format from it, e.g.
    ``cv2.imwrite``, still work); the writer creates the file, with its usual permissions."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}-{threading.get_ident()}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
