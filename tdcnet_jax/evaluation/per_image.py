"""Per-image metrics of a test set: the table behind the summary, its CSV file, the worst frames.

    table = PerImageTable(methods=("model", "raw_depth", "inpainted_raw_depth"))
    table.add(ids, masked_pixels, {"model": {"rmse": (B,), ...}, ...})   # per batch, valid rows
    write_csv(out_dir / "per_image_transcg_test.csv", table)
    worst = worst_indices(table.column("model", "rmse"), k=4)           # highest RMSE first

The CSV has one row per test frame in evaluation order: ``index`` (0-based position in the
test set), ``id`` (the sample id, empty when the loader gives none), ``masked_pixels`` (the
evaluation mask's pixel count on the protocol's grid, 0 for a frame that adds 0 to every
metric) and ``<method>_<metric>`` for every method and metric. Values are written with
Python's shortest round-trip repr, so the mean of a column read back is the summary table's
value (``summary``) to float64 rounding.

``WorstFrames`` keeps the K highest-RMSE frames' pictures while a test set streams by, so the
worst frames are drawn without a second pass; it picks what ``worst_indices`` picks.
"""

from __future__ import annotations

import csv
import heapq
import math
import os
import pathlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

INDEX, ID, MASKED_PIXELS = "index", "id", "masked_pixels"


def column_name(method: str, metric: str) -> str:
    return f"{method}_{metric}"


class PerImageTable:
    """Per-image values of one test set, appended batch by batch (host numpy, float64)."""

    def __init__(self, methods: Sequence[str], metric_names: Sequence[str] | None = None):
        self.methods = tuple(methods)
        self.metric_names = None if metric_names is None else tuple(metric_names)
        self.ids: list[str] = []
        self.masked_pixels: list[int] = []
        self._values: dict[tuple[str, str], list[float]] = {}

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, ids: Sequence[Any] | None, masked_pixels: Any,
            per_method: Mapping[str, Mapping[str, Any]]) -> None:
        """Appends B frames. ids: B sample ids (None: empty ids); masked_pixels: (B,) ints;
        per_method: {method: {metric: (B,)}} for every method of the table."""
        masked_pixels = np.asarray(masked_pixels).reshape(-1)
        b = masked_pixels.shape[0]
        if ids is not None and len(ids) != b:
            raise ValueError(f"PerImageTable.add: {len(ids)} ids for {b} frames")
        if set(per_method) != set(self.methods):
            raise ValueError(f"PerImageTable.add: methods {sorted(per_method)}; expected "
                             f"{sorted(self.methods)}")
        if self.metric_names is None:
            self.metric_names = tuple(per_method[self.methods[0]])
        for method in self.methods:
            values = per_method[method]
            if set(values) != set(self.metric_names):
                raise ValueError(f"PerImageTable.add: {method} metrics {sorted(values)}; "
                                 f"expected {sorted(self.metric_names)}")
            for metric in self.metric_names:
                v = np.asarray(values[metric], np.float64).reshape(-1)
                if v.shape != (b,):
                    raise ValueError(f"PerImageTable.add: {method} {metric} has shape "
                                     f"{v.shape}; expected ({b},)")
                self._values.setdefault((method, metric), []).extend(v.tolist())
        self.ids.extend([""] * b if ids is None else [_text(i) for i in ids])
        self.masked_pixels.extend(int(n) for n in masked_pixels)

    def column(self, method: str, metric: str) -> np.ndarray:
        """(N,) float64 values of one method's metric, in evaluation order."""
        return np.asarray(self._values.get((method, metric), []), np.float64)

    def summary(self) -> dict[str, dict[str, float]]:
        """{method: {metric: mean over the frames}}: the summary table's numbers."""
        if not self.ids:
            raise ValueError("PerImageTable.summary: no frames")
        return {m: {k: float(np.mean(self.column(m, k))) for k in self.metric_names}
                for m in self.methods}


def _text(sample_id: Any) -> str:
    if isinstance(sample_id, bytes):
        return sample_id.decode("utf-8", "replace")
    return str(sample_id)


def write_csv(path: str | os.PathLike, table: PerImageTable) -> pathlib.Path:
    """Writes the table as CSV (see the module docstring); folders made. Returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = [column_name(m, k) for m in table.methods for k in table.metric_names or ()]
    columns = [table.column(m, k) for m in table.methods for k in table.metric_names or ()]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([INDEX, ID, MASKED_PIXELS, *names])
        for i, (sample_id, count) in enumerate(zip(table.ids, table.masked_pixels)):
            writer.writerow([i, sample_id, count, *(repr(float(c[i])) for c in columns)])
    tmp.replace(path)
    return path


def read_csv(path: str | os.PathLike) -> dict[str, Any]:
    """A per-image CSV back: {"index": (N,) int, "id": [str], "masked_pixels": (N,) int,
    "<method>_<metric>": (N,) float64}."""
    path = pathlib.Path(path)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or rows[0][:3] != [INDEX, ID, MASKED_PIXELS]:
        raise ValueError(f"{path}: not a per-image metrics file (expected the columns "
                         f"{INDEX},{ID},{MASKED_PIXELS},... on the first line)")
    header, body = rows[0], rows[1:]
    out: dict[str, Any] = {INDEX: np.array([int(r[0]) for r in body], np.int64),
                           ID: [r[1] for r in body],
                           MASKED_PIXELS: np.array([int(r[2]) for r in body], np.int64)}
    for j, name in enumerate(header[3:], start=3):
        out[name] = np.array([float(r[j]) for r in body], np.float64)
    return out


def _rank_key(value: float) -> float:
    """NaN (a prediction that went wrong) ranks as the worst."""
    return math.inf if math.isnan(value) else float(value)


def worst_indices(rmse: Any, k: int) -> np.ndarray:
    """Indices of the k highest values of ``rmse`` (N,), highest first; ties in index order,
    NaN counted as the highest. Fewer than k when N < k."""
    rmse = np.asarray(rmse, np.float64).reshape(-1)
    key = np.where(np.isnan(rmse), np.inf, rmse)
    order = np.lexsort((np.arange(rmse.size), -key))
    return order[:max(0, int(k))]


class WorstFrames:
    """The k frames of highest RMSE seen so far, with what is needed to draw them.

    ``offer(rmse, index, make)`` keeps ``make()``'s result (called only when the frame makes
    the cut) for the frame at ``index``; ``frames()`` gives [(index, rmse, payload)] highest
    RMSE first, ties in index order: the frames ``worst_indices`` picks on the whole column.
    """

    def __init__(self, k: int):
        self.k = max(0, int(k))
        self._heap: list[tuple[float, int, int, Any]] = []  # (key, -index, index, payload)

    def offer(self, rmse: float, index: int, make: Callable[[], Any]) -> bool:
        if self.k == 0:
            return False
        entry_key = (_rank_key(rmse), -int(index))
        if len(self._heap) < self.k:
            heapq.heappush(self._heap, (*entry_key, int(index), (float(rmse), make())))
            return True
        if entry_key > self._heap[0][:2]:
            heapq.heapreplace(self._heap, (*entry_key, int(index), (float(rmse), make())))
            return True
        return False

    def frames(self) -> list[tuple[int, float, Any]]:
        ranked = sorted(self._heap, key=lambda e: (-e[0], e[2]))
        return [(index, value[0], value[1]) for _, _, index, value in ranked]
