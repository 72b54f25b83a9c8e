"""Test-set evaluation: the model and two no-learning baselines, tables, results.json, pictures.

    evaluator = Evaluator.for_test_sets(model, config.data, "transcg:test,cleargrasp:real_test",
                                        16, mesh=mesh, picture_dir=workdir / "pictures")
    results = evaluator.run(variables)   # {set: {"model": {...}, "raw_depth": ..., ...}}
    print(format_table(results))
    write_results(workdir / "results.json", results, checkpoint=..., step=...,
                  selected_by="val")

Every method is scored with ``metrics.per_image_metrics`` (docs/protocol.md section 4: per image,
then averaged uniformly over the images; ``valid=False`` padding left out), one image at a time
and summed in float64, so the numbers are the same for any batch size. Methods (``METHODS``):

- ``model``: ``predict_fn(batch)``, (B, H, W) in the batch's depth units (metres / depth_norm);
- ``raw_depth``: the raw input depth itself as the prediction (0 where missing);
- ``inpainted_raw_depth``: the raw depth with every pixel that is 0 or inside the transparent
  mask filled by ``cv2.inpaint`` (Navier-Stokes, ``INPAINT_NS``, radius 5) on float32 metres at
  model resolution (``inpaint_depth``). Float32 input is fine for ``INPAINT_NS`` in the OpenCV
  5.1 wheel; ``INPAINT_TELEA`` is the one that returns values far outside the image's range on
  float32 (-1.1 to 2.1 m on a 0.35-0.56 m frame), which is why it is not used.

Host work (inpainting, pictures) runs on this process's rows of each batch, so global
``jax.Array`` batches on a multi-host mesh work as well as host numpy ones; the per-image metrics
are gathered to every process (a few floats per image) and summed in float64 on the host.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import pathlib
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import jax
import numpy as np

from tdcnet_jax import (
    checkpointing,
    cli,
    evaluation_outputs,
    inference,
    metrics,
    progress,
    sharding,
    visualize,
)
from tdcnet_jax.data import files, pipeline, prepare, sources
from tdcnet_jax.data.preprocess import cv2  # imported there with the EXR codec enabled

METHODS = ("model", "raw_depth", "inpainted_raw_depth")
METHOD_LABELS = {"model": "TDCNet", "raw_depth": "raw depth",
                 "inpainted_raw_depth": "inpainted raw depth"}
INPAINT_RADIUS = 5  # pixels
RESULTS_FILE = "results.json"
PICTURES_FOLDER = "pictures"
NUM_IMAGES = "num_images"  # per set in Evaluator.run's results: images evaluated
VALIDATION = "val"  # the set name of Evaluator.for_validation
SELECTION_METRIC = "rmse"  # lower is better; what checkpoint selection compares
DEFAULT_EVAL_BATCH = 16
# Picture colour ranges: the depth panels share a range fixed per test set (the 2nd-98th
# percentiles of the first pictured batch's ground truth); relative error spans [0, 0.10]
# (the delta 1.10 threshold; larger errors saturate red).
ERROR_MAX = 0.10

Batch = Mapping[str, Any]


class EvaluationError(ValueError):
    """Wrong use found before evaluating: bad split names, datasets not prepared, a checkpoint
    config without what evaluation needs. The message is one line and says what to do."""


# ------------------------------------------------------------------------------- inpainting


def inpaint_depth(depth: np.ndarray, mask: np.ndarray | None = None,
                  radius: int = INPAINT_RADIUS) -> np.ndarray:
    """The inpainting baseline of one frame: (H, W) float32 metres.

    depth: (H, W) raw depth in metres, 0 (or NaN, negative) = missing; mask: (H, W) bool, the
    transparent objects (their raw depth is not trusted either). Every missing or masked pixel
    is filled by ``cv2.inpaint(..., radius, cv2.INPAINT_NS)`` on float32 metres; the other
    pixels are returned unchanged. A frame with no usable pixel comes back as zeros.
    """
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2:
        raise ValueError(f"inpaint_depth: depth must be (H, W), got {depth.shape}")
    hole = ~np.isfinite(depth) | (depth <= 0)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != depth.shape:
            raise ValueError(f"inpaint_depth: mask {mask.shape} does not match depth "
                             f"{depth.shape}")
        hole |= mask
    if not hole.any():
        return depth.copy()
    if hole.all():
        return np.zeros_like(depth)
    source = np.ascontiguousarray(np.where(hole, 0.0, depth), np.float32)
    filled = cv2.inpaint(source, hole.astype(np.uint8), int(radius), cv2.INPAINT_NS)
    return np.where(hole, filled, depth).astype(np.float32)


def inpaint_batch(depth: np.ndarray, mask: np.ndarray, valid: np.ndarray | None = None,
                  radius: int = INPAINT_RADIUS) -> np.ndarray:
    """``inpaint_depth`` per image of (B, H, W) metres; rows with valid=False are copied."""
    depth = np.asarray(depth, np.float32)
    out = depth.copy()
    for b in range(depth.shape[0]):
        if valid is None or bool(valid[b]):
            out[b] = inpaint_depth(depth[b], mask[b], radius)
    return out


# ------------------------------------------------------------------ process-local host work


def _local(x: Any) -> np.ndarray:
    """This process's rows of a batch array: host numpy as is; a global jax.Array's
    addressable shards in row order (replicas counted once)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        rows = {}
        for shard in x.addressable_shards:
            rows.setdefault(shard.index[0].start or 0, shard.data)
        return np.concatenate([np.asarray(rows[k]) for k in sorted(rows)])
    return np.asarray(x)


def _local_rows(x: Any) -> np.ndarray:
    """The positions in the batch of ``_local(x)``'s rows (0..B-1 for host numpy)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        rows = {}
        for shard in x.addressable_shards:
            start = shard.index[0].start or 0
            rows.setdefault(start, np.arange(start, start + shard.data.shape[0]))
        return np.concatenate([rows[k] for k in sorted(rows)])
    return np.arange(np.shape(x)[0])


ID_BYTES = 256  # a sample id's UTF-8 bytes gathered across processes (longer ones are cut)


def _batch_ids(ids: Sequence[Any] | None, local_rows: np.ndarray, size: int) -> list | None:
    """The sample ids of the whole (global) batch, in batch order: this process's ``ids`` (at
    ``local_rows``) and, with several JAX processes, the others' (gathered as bytes)."""
    if ids is None:
        return None
    ids = [i.decode("utf-8", "replace") if isinstance(i, bytes) else str(i) for i in ids]
    if jax.process_count() == 1:
        return ids
    from jax.experimental import multihost_utils  # noqa: PLC0415

    encoded = np.zeros((len(ids), ID_BYTES), np.uint8)
    for j, text in enumerate(ids):
        raw = text.encode("utf-8")[:ID_BYTES]
        encoded[j, :len(raw)] = np.frombuffer(raw, np.uint8)
    every_id = np.asarray(multihost_utils.process_allgather(encoded)).reshape(-1, ID_BYTES)
    every_row = np.asarray(multihost_utils.process_allgather(np.asarray(local_rows))).reshape(-1)
    out = [""] * size
    for row, code in zip(every_row, every_id):
        out[int(row)] = bytes(code).rstrip(b"\0").decode("utf-8", "replace")
    return out


def _map_rows(fn: Callable[..., np.ndarray], *arrays: Any) -> Any:
    """fn (numpy rows in, numpy rows out) applied where the rows live.

    Host numpy in, numpy out; jax.Arrays (all of one batch sharding) are processed per
    addressable shard and reassembled into a global array of the first one's sharding.
    """
    first = arrays[0]
    if not isinstance(first, jax.Array):
        return fn(*(np.asarray(a) for a in arrays))
    parts = []
    for shards in zip(*(a.addressable_shards for a in arrays)):
        out = fn(*(np.asarray(s.data) for s in shards))
        parts.append(jax.device_put(out, shards[0].device))
    return jax.make_array_from_single_device_arrays(first.shape, first.sharding, parts)


def _mesh_of(*arrays: Any) -> jax.sharding.Mesh | None:
    for a in arrays:
        s = getattr(a, "sharding", None)
        if isinstance(s, jax.sharding.NamedSharding):
            return s.mesh
    return None


@functools.lru_cache(maxsize=16)
def _per_image_fn(protocol: str, mesh: jax.sharding.Mesh | None,
                  methods: tuple[str, ...] = METHODS) -> Callable:
    """Jitted: per-image metrics of every method and the evaluation mask's pixel count per
    image, gathered (replicated) to every process.

    ``lax.map`` runs one image at a time through one compiled body, so an image's metrics are
    bit-identical whatever the batch it came in (a batched reduction is not: XLA vectorizes it
    differently for other batch sizes, ~1e-7 apart).
    """

    def one_image(args):
        pred, raw, inpainted_m, gt_m, mask = (a[None] for a in args)
        out = {}
        for method, p in (("model", pred), ("raw_depth", raw),
                          ("inpainted_raw_depth", inpainted_m)):
            if method not in methods:
                continue
            per_image = metrics.per_image_metrics(p, gt_m, mask, protocol=protocol)
            out[method] = {k: v[0] for k, v in per_image.items()}
        return out, metrics.masked_pixel_counts(gt_m, mask, protocol=protocol)[0]

    def fn(pred, raw, inpainted_m, gt, mask, valid, scale):
        out, masked_pixels = jax.lax.map(one_image, (pred * scale, raw * scale, inpainted_m,
                                                     gt * scale, mask.astype(bool)))
        return out, masked_pixels, valid

    if mesh is None:
        return jax.jit(fn)
    return jax.jit(fn, out_shardings=sharding.replicated_sharding(mesh))


# ------------------------------------------------------------------------------- evaluation

progress_bar = progress.bar  # ``evaluate``'s ``progress`` argument shadows the module's name


def evaluate(predict_fn: Callable[[Batch], Any], loader: Iterable[Any], *,
             protocol: str = "official", depth_norm: float = 1.0,
             on_batch: Callable[[dict, Sequence[str] | None], None] | None = None,
             progress: str | None = None, methods: Sequence[str] = METHODS,
             record: evaluation_outputs.SetOutputs | None = None
             ) -> dict[str, dict[str, float]]:
    """Metrics of the model and of the two baselines over every image of ``loader``.

    predict_fn: batch -> (B, H, W) prediction in the batch's depth units (e.g.
      ``lambda b: inference.make_forward_fn(model)(variables, b["rgb"], b["depth"])``).
    loader: yields Batch dicts (host numpy or global jax.Arrays) or (batch, ids) pairs
      (``pipeline.make_eval_loader``); ``batch["valid"]`` (B,) marks the padding to leave out.
    protocol: ``metrics.PROTOCOLS`` ("official": 144 x 256 nearest, docs/protocol.md 4).
    depth_norm: the batches' depths are metres / depth_norm (``config.data.depth_norm``); the
      metrics are in metres.
    on_batch: called after each batch (until its ``done`` attribute is true) with this
      process's rows as host numpy in metres: rgb, depth, depth_gt, mask, valid, model,
      inpainted_raw_depth; and the ids (or None). ``ErrorMapWriter`` is one.
    progress: a progress bar with this description (``progress.bar``; None: no bar).
    methods: the ones of ``METHODS`` to score ("model" first; validation scores only it).
    record: gets every batch's per-image metrics, masked-pixel counts, validity and ids (the
      whole batch) and, when it draws pictures (``record.wants_samples``), this process's rows
      as for on_batch (``evaluation_outputs.SetOutputs.add``).
    Returns {method: {metric: value}} for ``methods`` and ``metrics.METRIC_NAMES`` (mse, rmse
    in m^2, m; rel; mae in m; delta_1.05 / 1.10 / 1.25 in %). Raises ValueError when the loader
    yields no valid image.
    """
    if protocol not in metrics.PROTOCOLS:
        raise ValueError(f"protocol must be one of {metrics.PROTOCOLS}, got {protocol!r}")
    methods = tuple(m for m in METHODS if m in methods)
    if "model" not in methods:
        raise ValueError(f"methods {methods}: 'model' is always scored")
    scale = np.float32(depth_norm)
    accumulators = {m: metrics.MetricAccumulator() for m in methods}
    if progress is not None:
        loader = progress_bar(loader, desc=progress, unit="batch", leave=False)
    for item in loader:
        batch, ids = item if isinstance(item, tuple) else (item, None)
        depth, mask = batch["depth"], batch["mask"]
        valid = batch.get("valid")
        if valid is None:
            valid = _map_rows(lambda d: np.ones(d.shape[0], bool), depth)
        pred = predict_fn(batch)
        if tuple(pred.shape) != tuple(depth.shape):
            raise ValueError(f"predict_fn returned shape {tuple(pred.shape)}; expected the "
                             f"batch's depth shape {tuple(depth.shape)}")
        pictures = on_batch is not None and not getattr(on_batch, "done", False)
        recorded_samples = record is not None and record.wants_samples
        if "inpainted_raw_depth" in methods or pictures:
            inpainted = _map_rows(lambda d, m, v: inpaint_batch(d * scale, m, v), depth, mask,
                                  valid)
        else:  # not scored: any array of the batch's shape and placement
            inpainted = depth
        fn = _per_image_fn(protocol, _mesh_of(pred, depth), methods)
        per_method, masked_pixels, valid_all = fn(pred, depth, inpainted, batch["depth_gt"],
                                                  mask, valid, scale)
        keep = np.asarray(valid_all, bool)
        for method, per_image in per_method.items():
            sums = {k: np.sum(np.asarray(v, np.float64)[keep]) for k, v in per_image.items()}
            sums["count"] = float(keep.sum())
            accumulators[method].update(sums)
        samples = None
        if pictures or recorded_samples:
            samples = {k: _local(batch[k]) for k in ("rgb", "depth", "depth_gt", "mask")}
            for k in ("depth", "depth_gt"):
                samples[k] = samples[k] * scale
            samples["valid"] = _local(valid).astype(bool)
            samples["model"] = _local(pred) * scale
            samples["inpainted_raw_depth"] = _local(inpainted)
        if pictures:
            on_batch(samples, None if ids is None else list(ids))
        if record is not None:
            rows = _local_rows(depth)
            record.add({m: {k: np.asarray(v) for k, v in d.items()}
                        for m, d in per_method.items()},
                       np.asarray(masked_pixels), keep,
                       _batch_ids(ids, rows, keep.shape[0]), samples, rows)
    if accumulators["model"].count == 0:
        raise ValueError("evaluate: the loader yielded no valid image")
    return {m: accumulators[m].result() for m in methods}


# --------------------------------------------------------------------------------- pictures


def _file_stem(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "sample"


class ErrorMapWriter:
    """``evaluate``'s ``on_batch``: writes the paper-style error-map figure
    (``visualize.error_map_figure``: RGB | raw depth | prediction | ground truth | relative
    error on the mask) of the first ``num_pictures`` valid images as PNGs in ``folder``.

    Files: ``{k:03d}_{id}.png`` (``{k:03d}.png`` without ids). The depth colour range is
    ``depth_range`` (metres) or, if None, fixed once from the first pictured batch's ground
    truth (``visualize.depth_range``); the error range is [0, error_max]. Only JAX process 0
    writes. ``paths``: the files written; ``depth_range``: the range used.
    """

    def __init__(self, folder: str | os.PathLike, num_pictures: int, *,
                 depth_range: tuple[float, float] | None = None, error_max: float = ERROR_MAX):
        self.folder = pathlib.Path(folder)
        self.num_pictures = int(num_pictures)
        self.depth_range = depth_range
        self.error_max = float(error_max)
        self.paths: list[pathlib.Path] = []
        self._active = jax.process_index() == 0

    @property
    def done(self) -> bool:
        return not self._active or len(self.paths) >= self.num_pictures

    def __call__(self, samples: Mapping[str, np.ndarray], ids: Sequence[str] | None) -> None:
        rows = [i for i in np.flatnonzero(samples["valid"])]
        if self.done or not rows:
            return
        if self.depth_range is None:
            self.depth_range = visualize.depth_range(samples["depth_gt"][rows])
        self.folder.mkdir(parents=True, exist_ok=True)
        for i in rows:
            if self.done:
                break
            figure = visualize.error_map_figure(
                samples["rgb"][i], samples["depth"][i], samples["model"][i],
                samples["depth_gt"][i], samples["mask"][i], self.depth_range, self.error_max)
            k = len(self.paths)
            name = f"{k:03d}_{_file_stem(ids[i])}.png" if ids else f"{k:03d}.png"
            self.paths.append(visualize.write_png(self.folder / name, figure))


def save_error_maps(predict_fn: Callable[[Batch], Any], loader: Iterable[Any],
                    folder: str | os.PathLike, num: int = 4, *, depth_norm: float = 1.0,
                    depth_range: tuple[float, float] | None = None,
                    error_max: float = ERROR_MAX) -> list[pathlib.Path]:
    """Error-map pictures (``ErrorMapWriter``) of the first ``num`` valid images of ``loader``
    (batches or (batch, ids) pairs), reading only as many batches as that takes; no metrics.

    To picture while evaluating, pass ``on_batch=ErrorMapWriter(...)`` to ``evaluate`` instead
    (one pass over the data). Call on every JAX process when ``predict_fn`` runs on a
    multi-process mesh (only process 0 writes). Returns the files written.
    """
    writer = ErrorMapWriter(folder, num, depth_range=depth_range, error_max=error_max)
    scale = np.float32(depth_norm)
    if writer.done:
        return []
    for item in loader:
        batch, ids = item if isinstance(item, tuple) else (item, None)
        pred = predict_fn(batch)
        samples = {k: _local(batch[k]) for k in ("rgb", "depth", "depth_gt", "mask")}
        samples["depth"] = samples["depth"] * scale
        samples["depth_gt"] = samples["depth_gt"] * scale
        valid = batch.get("valid")
        samples["valid"] = (np.ones(samples["depth"].shape[0], bool) if valid is None
                            else _local(valid).astype(bool))
        samples["model"] = _local(pred) * scale
        writer(samples, None if ids is None else list(ids))
        if writer.done:
            break
    return list(writer.paths)


# ------------------------------------------------------------------------- several datasets


def _round_up(n: int, multiple: int) -> int:
    return -(-int(n) // int(multiple)) * int(multiple)


def make_test_loaders(data_config: Any, specs: Sequence[str], batch_size: int, *,
                      mesh: jax.sharding.Mesh | None = None) -> dict[str, pipeline.EvalLoader]:
    """One ``pipeline.make_eval_loader`` per test set (with ids), all opened before any is read
    so a bad spec fails early. The batch size is rounded up to a multiple of the devices (and
    processes) and lowered to the set's size when that is smaller (padding is never scored)."""
    multiple = math.lcm(mesh.devices.size if mesh is not None else 1, jax.process_count())
    batch_size = _round_up(max(1, int(batch_size)), multiple)
    loaders = {}
    for spec in specs:
        loader = pipeline.make_eval_loader(data_config, spec, batch_size, mesh=mesh,
                                           with_ids=True)
        smaller = _round_up(max(1, loader.num_examples), multiple)
        if smaller < batch_size:
            loader = pipeline.make_eval_loader(data_config, spec, smaller, mesh=mesh,
                                               with_ids=True)
        loaders[spec] = loader
    return loaders


class Evaluator:
    """The model's metrics on some evaluation sets: what validation, checkpoint selection, the
    final tables and evaluate.py all run.

    ``run(variables) -> {set: {method: {metric: value}, "num_images": n}}`` scores each set's
    loader with ``evaluate`` (per image, then the mean over images; ``methods`` of ``METHODS``)
    through the one jitted forward (``inference.make_forward_fn``). With ``out_dir`` it also
    writes, per set (``evaluation_outputs.SetOutputs``), the per-image metrics of every frame
    (``out_dir/per_image_<set>.csv``), the RMSE histogram and the error-map pictures of the
    first ``num_pictures`` and of the ``num_worst`` highest-RMSE frames under
    ``picture_dir/<set>/`` (default ``out_dir/pictures``); ``write_report`` then writes
    ``out_dir/report.html``. ``score(results)``: the selection metric (``SELECTION_METRIC`` of
    the model on the first set), lower is better. Build one with ``for_test_sets`` or
    ``for_validation``.
    """

    def __init__(self, model, loaders: Mapping[str, Iterable[Any]], *, depth_norm: float = 1.0,
                 protocol: str = "official", mesh: jax.sharding.Mesh | None = None,
                 methods: Sequence[str] = METHODS,
                 picture_dir: str | os.PathLike | None = None, num_pictures: int = 0,
                 out_dir: str | os.PathLike | None = None, num_worst: int = 0,
                 progress: bool = False):
        if protocol not in metrics.PROTOCOLS:
            raise ValueError(f"protocol must be one of {metrics.PROTOCOLS}, got {protocol!r}")
        self.loaders = dict(loaders)
        self.depth_norm = float(depth_norm)
        self.protocol = protocol
        self.methods = tuple(methods)
        self.picture_dir = None if picture_dir is None else pathlib.Path(picture_dir)
        self.num_pictures = int(num_pictures)
        self.out_dir = None if out_dir is None else pathlib.Path(out_dir)
        self.num_worst = int(num_worst)
        self.progress = bool(progress)
        self.sections: list = []  # the last run's report.SetSection per set (with out_dir)
        self._forward = inference.make_forward_fn(model, mesh=mesh)
        self._preview: dict | None = None  # preview's frames, read once

    @classmethod
    def for_test_sets(cls, model, data_config: Any, specs: str | Sequence[str], batch_size: int,
                      *, mesh: jax.sharding.Mesh | None = None, **kwargs: Any) -> Evaluator:
        """On the test sets ``specs`` (``sources.parse_eval_specs`` text or a list), read
        with ``data_config`` (``config.data``; for a checkpoint ``eval_data_config``)."""
        specs = sources.parse_eval_specs(specs) if isinstance(specs, str) else list(specs)
        loaders = make_test_loaders(data_config, specs, batch_size, mesh=mesh)
        return cls(model, loaders, depth_norm=float(_get(data_config, "depth_norm", 1.0)),
                   mesh=mesh, **kwargs)

    @classmethod
    def for_validation(cls, model, data_config: Any, batch_size: int, *,
                       mesh: jax.sharding.Mesh | None = None,
                       protocol: str = "official") -> Evaluator:
        """On the validation slice of the training sets (``pipeline.make_val_loader``), the
        model only (no baselines, no pictures): the set is named ``VALIDATION``."""
        loader = pipeline.make_val_loader(data_config, batch_size, mesh=mesh)
        return cls(model, {VALIDATION: loader}, protocol=protocol, mesh=mesh,
                   depth_norm=float(_get(data_config, "depth_norm", 1.0)), methods=("model",))

    def run(self, variables: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        def predict_fn(batch):
            return self._forward(variables, batch["rgb"], batch["depth"])

        results, self.sections = {}, []
        pictures = self.out_dir is not None or self.picture_dir is not None
        for spec, loader in self.loaders.items():
            outputs = None
            if self.out_dir is not None or (pictures and (self.num_pictures or self.num_worst)):
                outputs = evaluation_outputs.SetOutputs(
                    spec, self.out_dir, num_first=self.num_pictures if pictures else 0,
                    num_worst=self.num_worst if pictures else 0, methods=self.methods,
                    picture_dir=self.picture_dir, error_max=ERROR_MAX)
            split = evaluate(predict_fn, loader, protocol=self.protocol,
                             depth_norm=self.depth_norm, methods=self.methods, record=outputs,
                             progress=spec if self.progress else None)
            split[NUM_IMAGES] = int(loader.num_examples)
            results[spec] = split
            if outputs is not None:
                self.sections.append(outputs.finish(METHOD_LABELS))
        return results

    def write_report(self, metadata: Mapping[str, Any] | None = None) -> pathlib.Path | None:
        """``out_dir/report.html`` of the last ``run`` (process 0; None without out_dir).
        metadata: shown at the top (checkpoint, step, protocol, selected_by, ...)."""
        if self.out_dir is None or not self.sections:
            return None
        note = (f"Protocol {self.protocol!r}: metrics per image, then the mean over the "
                f"images. RMSE and MAE in metres, REL relative, d1.05 / d1.10 / d1.25 in % of "
                f"the evaluated pixels. Pictures: RGB | raw | prediction | ground truth | "
                f"relative error (0-{100 * ERROR_MAX:.0f} %).")
        return evaluation_outputs.write_report(
            self.out_dir, self.sections, method_labels={m: METHOD_LABELS[m] for m in self.methods},
            columns=TABLE_COLUMNS, metadata=metadata, note=note)

    def preview(self, variables: Mapping[str, Any], num_frames: int = 4) -> np.ndarray | None:
        """The predict preview (``visualize.preview_sheet``) of the first ``num_frames`` valid
        frames of the first set's first batch (this process's rows), completed with
        ``variables``: the same frames and depth colours (their raw and ground-truth depth's
        range) at every call, e.g. once per epoch for TensorBoard. None without such frames.
        """
        if num_frames <= 0:
            return None
        if self._preview is None:
            batches = iter(next(iter(self.loaders.values())))
            item = next(batches, None)
            if hasattr(batches, "close"):
                batches.close()  # stops the loader's readers
            self._preview = {}
            if item is not None:
                batch = item[0] if isinstance(item, tuple) else item
                valid = batch.get("valid")
                keep = (np.ones(np.shape(batch["depth"])[0], bool) if valid is None
                        else _local(valid).astype(bool))
                rows = np.flatnonzero(keep)[:num_frames]
                raw = _local(batch["depth"])[rows] * self.depth_norm
                gt = _local(batch["depth_gt"])[rows] * self.depth_norm
                self._preview = {
                    "batch": batch, "rows": rows, "rgb": _local(batch["rgb"])[rows], "raw": raw,
                    "range": visualize.rounded_range(*visualize.depth_range(raw, gt))}
        frames = self._preview
        if not frames or len(frames["rows"]) == 0:
            return None
        batch = frames["batch"]
        pred = _local(self._forward(variables, batch["rgb"], batch["depth"]))[frames["rows"]]
        return visualize.preview_sheet(frames["rgb"], frames["raw"], pred * self.depth_norm,
                                       frames["range"])[0]

    @staticmethod
    def score(results: Mapping[str, Mapping[str, Any]]) -> float:
        """The selection metric of ``run``'s results: the model's RMSE on the first set."""
        return float(next(iter(results.values()))["model"][SELECTION_METRIC])


def scalars(results: Mapping[str, Mapping[str, Any]], prefix: str = "") -> dict[str, float]:
    """``run``'s results as flat ``{prefix + <set>/<metric>: value}`` of the model's metrics
    (``{prefix + <metric>}`` for the validation set alone), for metrics.jsonl."""
    out = {}
    for spec, entry in results.items():
        head = prefix if spec == VALIDATION and len(results) == 1 else f"{prefix}{spec}/"
        out.update({head + k: float(v) for k, v in entry["model"].items()})
    return out


# ------------------------------------------------------------------------ tables and files


def _split_items(results: Mapping[str, Any]):
    """(split, entry) pairs of a results dict, skipping results.json's metadata fields."""
    for key, value in results.items():
        if isinstance(value, Mapping) and all(m in value for m in METHODS):
            yield key, value


TABLE_COLUMNS = (("RMSE", "rmse", "{:8.4f}"), ("REL", "rel", "{:8.4f}"),
                 ("MAE", "mae", "{:8.4f}"), ("d1.05", "delta_1.05", "{:8.2f}"),
                 ("d1.10", "delta_1.10", "{:8.2f}"), ("d1.25", "delta_1.25", "{:8.2f}"))


def format_table(results: Mapping[str, Any]) -> str:
    """The paper's table, one block per test set: RMSE (m), REL, MAE (m), d1.05, d1.10, d1.25
    (%), the model's row first and the two baselines below it.

    results: ``Evaluator.run``'s dict or a results.json dict (metadata fields skipped).
    """
    name_width = max(len(v) for v in METHOD_LABELS.values())
    header = " " * name_width + "".join(f"{title:>8}" for title, _, _ in TABLE_COLUMNS)
    blocks = []
    for split, entry in _split_items(results):
        count = entry.get(NUM_IMAGES)
        title = split + (f" ({count} images)" if count is not None else "")
        lines = [title, header]
        for method in METHODS:
            values = entry[method]
            lines.append(f"{METHOD_LABELS[method]:<{name_width}}" + "".join(
                fmt.format(float(values[key])) for _, key, fmt in TABLE_COLUMNS))
        blocks.append("\n".join(lines))
    if not blocks:
        raise ValueError("format_table: no test-set results in the given dict")
    return "\n\n".join(blocks)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.generic, jax.Array, np.ndarray)):
        return _jsonable(np.asarray(value).tolist())
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def results_dict(results: Mapping[str, Mapping[str, Any]], *,
                 checkpoint: str | os.PathLike | None = None, step: int | None = None,
                 protocol: str = "official", selected_by: str | None = None,
                 **metadata: Any) -> dict:
    """The results.json content: ``{split: {"model", "raw_depth", "inpainted_raw_depth":
    metrics, "num_images"}}`` plus top-level metadata: checkpoint (path), step, protocol,
    selected_by (which split selected the checkpoint: e.g. "val" or a test set; None when
    unknown) and any ``metadata`` given (e.g. image_size)."""
    out: dict[str, Any] = {"checkpoint": None if checkpoint is None else os.fspath(checkpoint),
                           "step": None if step is None else int(step), "protocol": protocol,
                           "selected_by": selected_by}
    out.update(metadata)
    for split, entry in results.items():
        if split in out:
            raise ValueError(f"results: test set name {split!r} clashes with a metadata field")
        out[split] = {k: v for k, v in entry.items()}
    return _jsonable(out)


def write_results(path: str | os.PathLike, results: Mapping[str, Mapping[str, Any]],
                  metadata: Mapping[str, Any] | None = None, **kwargs: Any) -> pathlib.Path:
    """Writes ``results_dict(results, **metadata, **kwargs)`` as JSON to ``path`` (folders
    made); only JAX process 0 writes. Returns the path.

    metadata: the same fields as keywords, as one dict (checkpoint, step, protocol,
    selected_by, ...).
    """
    path = pathlib.Path(path)
    content = results_dict(results, **{**dict(metadata or {}), **kwargs})
    if jax.process_index() == 0:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(content, indent=2) + "\n")
        tmp.replace(path)
    return path


# ------------------------------------------------------------------- data for a checkpoint


def _get(config: Any, key: str, default: Any = None) -> Any:
    try:
        return config.get(key, default)
    except AttributeError:
        return getattr(config, key, default)


# ----------------------------------------------------------------------- checkpoint -> files


@dataclasses.dataclass
class CheckpointEvaluation:
    """What ``evaluate_checkpoint`` did: results (``Evaluator.run``), the resolved
    checkpoint, its step (None if not a training step), results.json, the pictures, the
    per-image CSVs (one per set) and report.html (None on processes other than 0)."""

    results: dict
    checkpoint: pathlib.Path
    step: int | None
    results_path: pathlib.Path
    pictures: list[pathlib.Path]
    per_image: list[pathlib.Path] = dataclasses.field(default_factory=list)
    report: pathlib.Path | None = None


def check_writable(folder: pathlib.Path, flag: str = "--out") -> None:
    """Makes ``folder`` and checks a file can be written in it (EvaluationError otherwise),
    before anything is computed."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise EvaluationError(f"{flag} {folder}: cannot write there ({e.strerror or e})") from e


def default_out_dir(checkpoint: pathlib.Path) -> pathlib.Path:
    """Where results go by default: ``<workdir>/eval/step_<N>`` for a training checkpoint
    (``<workdir>/checkpoints/<N>``), else ``<checkpoint>_eval`` beside the checkpoint folder
    (never inside it: orbax owns the checkpoint folders)."""
    if checkpoint.name.isdigit() and checkpoint.parent.name == "checkpoints":
        return checkpoint.parent.parent / "eval" / f"step_{checkpoint.name}"
    return checkpoint.with_name(checkpoint.name + "_eval")


def check_out_dir(out_dir: pathlib.Path, checkpoint: pathlib.Path, force: bool) -> None:
    """Refuses, before any work, an output folder that cannot be written, that is (or is in)
    the checkpoint, or that holds results.json already (unless ``force``)."""
    out, ckpt = out_dir.expanduser().absolute(), checkpoint.absolute()
    if out == ckpt or out.is_relative_to(ckpt):
        raise EvaluationError(f"--out {out_dir} is inside the checkpoint {checkpoint}; choose "
                              f"a folder outside it (orbax owns the checkpoint folder)")
    problem = cli.output_folder_problem(out)
    if problem:
        raise EvaluationError(f"--out: {problem}")
    if (out / RESULTS_FILE).exists() and not force:
        raise EvaluationError(f"{out / RESULTS_FILE} exists already; give --force to replace "
                              f"it, or another --out")


def evaluate_checkpoint(ckpt: str | os.PathLike, data_config: Any, *,
                        splits: str | None = None, step: int | None = None,
                        protocol: str = "official", out_dir: str | os.PathLike | None = None,
                        num_pictures: int = 4, num_worst: int = 4,
                        batch_size: int | None = None, mesh: jax.sharding.Mesh | None = None,
                        synthetic_scenes: int | None = None, synthetic_seed: int | None = None,
                        synthetic_sensors: str | None = None,
                        selected_by: str | None = None, force: bool = False,
                        progress: bool = False) -> CheckpointEvaluation:
    """evaluate.py's work: a checkpoint (ours or converted) on test sets, results on disk.

    data_config: ``config.data`` giving the dataset locations (data_dir, manual_dir,
      store_resized) and reading settings; image_size and the depth range come from the
      checkpoint (``checkpointing.eval_data_config``).
    splits: comma-separated test sets; None: the checkpoint config's ``data.eval`` (a converted
      official checkpoint has none: then EvaluationError).
    batch_size: None: the checkpoint config's ``eval_batch_size``, else 16.
    synthetic_scenes, synthetic_seed, synthetic_sensors: the built-in synthetic dataset's
      generator settings (``ensure_prepared``); each None: the checkpoint config's
      ``data.synthetic``, else ``SYNTHETIC_DEFAULTS``.
    mesh: default ``sharding.create_mesh()`` (every device).
    Writes ``out_dir/results.json``, ``report.html``, ``per_image_<set>.csv``,
    ``rmse_histogram_<set>.png`` and ``pictures/<set>/*.png`` (the first ``num_pictures`` and
    the ``num_worst`` highest-RMSE frames; out_dir default: ``default_out_dir``; a results.json
    there is replaced only with ``force``). Wrong use raises checkpointing.CheckpointError,
    EvaluationError (an out_dir that cannot be written included) or the data layer's errors
    (files.DatasetNotFoundError, ...), before anything is evaluated.
    """
    if protocol not in metrics.PROTOCOLS:
        raise EvaluationError(f"protocol {protocol!r}: expected one of {metrics.PROTOCOLS}")
    checkpoint = checkpointing.resolve(ckpt, step)
    config = checkpointing.load_config(checkpoint)
    if splits is None:
        splits = (config.get("data") or {}).get("eval")
        if not splits:
            raise EvaluationError(
                f"{checkpoint}: its config names no test sets (data.eval), as for a converted "
                "official checkpoint; give --split name:split[,...] or a --config with data.eval")
    try:
        specs = sources.parse_eval_specs(splits)
    except ValueError as e:
        raise EvaluationError(f"--split {splits!r}: {e}") from e
    try:
        data = checkpointing.eval_data_config(data_config, config, str(checkpoint))
    except checkpointing.CheckpointError as e:
        raise EvaluationError(str(e)) from e
    if batch_size is None:
        batch_size = int(config.get("eval_batch_size") or DEFAULT_EVAL_BATCH)
    if batch_size < 1:
        raise EvaluationError(f"batch size {batch_size}: expected >= 1")
    mesh = sharding.create_mesh() if mesh is None else mesh
    out_dir = default_out_dir(checkpoint) if out_dir is None else pathlib.Path(out_dir)
    check_out_dir(out_dir, checkpoint, force)
    if jax.process_index() == 0:
        check_writable(out_dir)
    model, variables, _ = checkpointing.load(checkpoint)
    try:
        given = {"num_scenes": synthetic_scenes, "seed": synthetic_seed,
                 "sensors": synthetic_sensors}
        prepare.ensure_prepared(data, specs, **prepare.synthetic_settings(
            (config.get("data") or {}).get("synthetic"), given))
        # Every set opens before anything is evaluated: wrong use fails early.
        evaluator = Evaluator.for_test_sets(
            model, data, specs, batch_size, mesh=mesh, protocol=protocol,
            picture_dir=out_dir / PICTURES_FOLDER, num_pictures=num_pictures, out_dir=out_dir,
            num_worst=num_worst, progress=progress)
    except (files.DatasetNotFoundError, files.CorruptFileError, files.DepthUnitError):
        raise
    except (ValueError, FileNotFoundError) as e:  # spec parsing, unknown names, missing splits
        raise EvaluationError(str(e)) from e

    results = evaluator.run(variables)
    step_number = int(checkpoint.name) if checkpoint.name.isdigit() else None
    metadata = {"checkpoint": checkpoint, "step": step_number, "protocol": protocol,
                "selected_by": selected_by, "image_size": list(data.image_size),
                "source": config.get("source")}
    path = write_results(out_dir / RESULTS_FILE, results, **metadata)
    page = evaluator.write_report(metadata)
    pictures = sorted(p.path for s in evaluator.sections for p in [*s.first, *s.worst]
                      if p.path.is_file())
    per_image = [s.per_image_file for s in evaluator.sections if s.per_image_file is not None]
    return CheckpointEvaluation(results, checkpoint, step_number, path, pictures, per_image, page)
