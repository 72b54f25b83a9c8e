"""What an evaluation writes per test set beside the summary: the per-image CSV, the error-map
pictures of the first N and of the K highest-RMSE frames, the RMSE histogram; and report.html.

    outputs = SetOutputs("transcg:test", out_dir, num_first=4, num_worst=4)
    for each batch:                       # what the evaluation loop has after the metrics
        outputs.add(per_image, masked_pixels, valid, ids, samples)
    section = outputs.finish()            # writes the CSV, the worst pictures, the histogram
    write_report(out_dir, [section, ...], metadata={...})

Files (``out_dir``): ``per_image_<set>.csv`` (``per_image``), ``rmse_histogram_<set>.png``,
``pictures/<set>/first_<k>_<id>_rmse<r>.png`` (k from 000, in evaluation order) and
``pictures/<set>/worst_<rank>_<id>_rmse<r>.png`` (rank from 01, highest RMSE first; r the
model's RMSE in metres), ``report.html``. The pictures are ``visualize.error_map_figure``; the
three depth panels of one test set share one colour range (``depth_range``, or the 2nd-98th
percentiles of the first batch's ground truth).

The K worst are known only at the end: ``per_image.WorstFrames`` keeps the K highest-RMSE
frames' arrays seen so far (K x a few MB at model resolution), so one pass over the data does.

Several JAX processes: ``per_image``, ``masked_pixels``, ``valid`` and ``ids`` are the global
batch (the same on every process); ``samples`` holds this process's rows, at the global
positions ``local_rows``. Every process draws the pictures of its own frames; process 0 writes
the CSV, the histogram and the page, which links every picture by its name.
"""

from __future__ import annotations

import os
import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

from tdcnet_jax.evaluation import per_image, report, visualize
from tdcnet_jax.evaluation.metrics import whole_frame_name

PICTURES_FOLDER = "pictures"
ERROR_MAX = 0.10  # relative error at the error panel's top (the delta 1.10 threshold)


def file_stem(text: str) -> str:
    """``text`` made safe as part of a file name (runs of other characters become ``_``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("_") or "sample"


def picture_name(kind: str, number: int, sample_id: str, rmse: float) -> str:
    """``first_003_<id>_rmse0.0123.png`` / ``worst_01_<id>_rmse0.0456.png``."""
    digits = 3 if kind == "first" else 2
    stem = f"_{file_stem(sample_id)}" if sample_id else ""
    return f"{kind}_{number:0{digits}d}{stem}_rmse{rmse:.4f}.png"


class SetOutputs:
    """Collects one test set's per-image metrics and pictures while it is evaluated.

    out_dir: the evaluation's folder (CSV, histogram; None: neither is written, the table is
    kept in ``table``); pictures go to ``picture_dir/<set>/``
    (default ``out_dir/pictures``). num_first, num_worst: N and K. methods: the table's
    methods (the first is the model, whose RMSE ranks the frames). depth_range: metres for
    the depth panels (None: from the first batch).
    """

    def __init__(self, name: str, out_dir: str | os.PathLike | None, *, num_first: int = 4,
                 num_worst: int = 4,
                 methods: Sequence[str] = ("model", "predict", "raw_depth",
                                           "inpainted_raw_depth"),
                 picture_dir: str | os.PathLike | None = None,
                 depth_range: tuple[float, float] | None = None, error_max: float = ERROR_MAX):
        if out_dir is None and picture_dir is None and (num_first or num_worst):
            raise ValueError("SetOutputs: pictures need an out_dir or a picture_dir")
        self.name = name
        self.out_dir = None if out_dir is None else pathlib.Path(out_dir)
        pictures = picture_dir if picture_dir is not None else (
            None if out_dir is None else self.out_dir / PICTURES_FOLDER)
        self.picture_dir = None if pictures is None else pathlib.Path(pictures) / file_stem(name)
        self.num_first, self.num_worst = max(0, int(num_first)), max(0, int(num_worst))
        self.methods = tuple(methods)
        self.shows_predict = "predict" in self.methods  # pictures of what predict writes
        self.depth_range = depth_range
        self.error_max = float(error_max)
        # every method masked, then every method over the whole frame (the CSV's columns)
        self.table = per_image.PerImageTable(
            self.methods + tuple(whole_frame_name(m) for m in self.methods))
        self.first: list[report.Picture] = []
        self._worst = per_image.WorstFrames(self.num_worst)
        self._writer = jax.process_index() == 0

    @property
    def wants_samples(self) -> bool:
        """Whether ``add`` needs the frames' arrays (it draws pictures)."""
        return bool(self.num_first or self.num_worst)

    def add(self, per_image_values: Mapping[str, Mapping[str, Any]], masked_pixels: Any,
            valid: Any, ids: Sequence[Any] | None,
            samples: Mapping[str, np.ndarray] | None = None,
            local_rows: Sequence[int] | None = None) -> None:
        """One batch. per_image_values: {method: {metric: (B,)}} for the methods and their
        ``whole_frame_name``s; masked_pixels, valid: (B,); ids: B sample ids or None; samples:
        rgb (b, H, W, 3), depth, depth_gt, model and (when scored) predict (b, H, W) metres,
        mask (b, H, W) bool for this process's b rows (None: no pictures);
        local_rows: their positions in the batch (default 0..b-1)."""
        valid = np.asarray(valid, bool).reshape(-1)
        keep = np.flatnonzero(valid)
        start = len(self.table)
        self.table.add(None if ids is None else [ids[i] for i in keep],
                       np.asarray(masked_pixels).reshape(-1)[keep],
                       {m: {k: np.asarray(v).reshape(-1)[keep] for k, v in d.items()}
                        for m, d in per_image_values.items()})
        if samples is None or not (self.num_first or self.num_worst):
            return
        rows = np.arange(len(samples["depth"])) if local_rows is None else np.asarray(local_rows)
        index_of = {int(g): start + j for j, g in enumerate(keep)}  # batch row -> test-set index
        local = [(r, index_of[int(g)]) for r, g in enumerate(rows) if int(g) in index_of]
        if not local:
            return
        if self.depth_range is None:
            self.depth_range = visualize.depth_range(samples["depth_gt"][[r for r, _ in local]])
        rmse = self.table.column(self.methods[0], "rmse")
        for r, index in local:
            def arrays(r=r):
                out = {k: np.array(samples[k][r]) for k in ("rgb", "depth", "depth_gt", "mask")}
                out["shown"] = np.array(samples["predict" if self.shows_predict else "model"][r])
                return out
            if index < self.num_first:
                self.first.append(self._write("first", index, index, rmse[index], arrays()))
            self._worst.offer(float(rmse[index]), index, arrays)

    def _picture(self, kind: str, number: int, index: int, rmse: float) -> report.Picture:
        sample_id = self.table.ids[index]
        path = self.picture_dir / picture_name(kind, number, sample_id, float(rmse))
        return report.Picture(path, int(index), sample_id, float(rmse))

    def _write(self, kind: str, number: int, index: int, rmse: float,
               arrays: Mapping[str, np.ndarray]) -> report.Picture:
        picture = self._picture(kind, number, index, rmse)
        figure = visualize.error_map_figure(
            arrays["rgb"], arrays["depth"], arrays["shown"], arrays["depth_gt"], arrays["mask"],
            self.depth_range, self.error_max, whole_frame=self.shows_predict,
            prediction_title="predict's output" if self.shows_predict else "prediction")
        self.picture_dir.mkdir(parents=True, exist_ok=True)
        visualize.write_png(picture.path, figure)
        return picture

    @property
    def csv_path(self) -> pathlib.Path | None:
        if self.out_dir is None:
            return None
        return self.out_dir / f"per_image_{file_stem(self.name)}.csv"

    def finish(self, method_labels: Mapping[str, str] | None = None) -> report.SetSection:
        """Writes the worst frames' pictures (each process its own), and on process 0 the
        per-image CSV and the RMSE histogram. Returns the page's section of this set."""
        rmse_model = self.table.column(self.methods[0], "rmse")
        worst = per_image.worst_indices(rmse_model, self.num_worst)
        held = {index: arrays for index, _, arrays in self._worst.frames()}
        pictures = []
        for rank, index in enumerate(worst, start=1):
            if int(index) in held and self.depth_range is not None:
                pictures.append(self._write("worst", rank, int(index), rmse_model[index],
                                            held[int(index)]))
            else:  # another process's frame (or no pictures): linked by its name
                pictures.append(self._picture("worst", rank, int(index), rmse_model[index]))
        self._worst = per_image.WorstFrames(0)  # the arrays are no longer needed
        rmse = {m: self.table.column(m, "rmse") for m in self.methods}
        csv_path = hist = None
        if self._writer and len(self.table) and self.out_dir is not None:
            csv_path = per_image.write_csv(self.csv_path, self.table)
            hist = report.rmse_histogram(
                self.out_dir / f"rmse_histogram_{file_stem(self.name)}.png", rmse,
                method_labels, title=f"{self.name}: per-image RMSE")
        if not (self.num_first or self.num_worst) or self.depth_range is None:
            pictures = []
        return report.SetSection(self.name, len(self.table),
                                 self.table.summary() if len(self.table) else {}, rmse,
                                 csv_path, hist, pictures, list(self.first))


def write_report(out_dir: str | os.PathLike, sections: Sequence[report.SetSection], *,
                 method_labels: Mapping[str, str], columns: Sequence[tuple[str, str, str]],
                 metadata: Mapping[str, Any] | None = None,
                 note: str | None = None) -> pathlib.Path | None:
    """``out_dir/report.html`` (process 0; others return None)."""
    if jax.process_index() != 0:
        return None
    return report.write_report(pathlib.Path(out_dir) / report.REPORT_FILE, sections,
                               method_labels=method_labels, columns=columns,
                               metadata=metadata, note=note)
