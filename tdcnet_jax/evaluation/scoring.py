"""Scoring: the metrics of the model and of two no-learning baselines over a loader.

    per_method = evaluate(predict_fn, loader, protocol="official")   # {method: {metric: value}}

Every method is scored twice with ``metrics.per_image_metrics`` (docs/protocol.md section 4:
per image, then averaged uniformly over the images; ``valid=False`` padding left out), one image
at a time and summed in float64, so the numbers are the same for any batch size: over the
transparent mask (the paper's metrics) and over every valid ground-truth pixel (``WHOLE_FRAME``,
what a grasp planner or an occupancy map reads). Methods (``METHODS``):

- ``model``: ``predict_fn(batch)``, (B, H, W) in the batch's depth units (metres / depth_norm);
- ``predict``: what ``predict`` writes, the model's output composed with the raw depth by
  ``inference.compose_depth`` (rule ``compose``, "agreeing" by default) at model resolution;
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

import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tdcnet_jax import inference
from tdcnet_jax.data.preprocess import cv2  # imported there with the EXR codec enabled
from tdcnet_jax.evaluation import metrics, set_outputs
from tdcnet_jax.runtime import progress, sharding

METHODS = ("model", "predict", "raw_depth", "inpainted_raw_depth")
BASELINES = ("raw_depth", "inpainted_raw_depth")
METHOD_LABELS = {"model": "TDCNet", "predict": "predict's output", "raw_depth": "raw depth",
                 "inpainted_raw_depth": "inpainted raw depth"}
WHOLE_FRAME, whole_frame_name = metrics.WHOLE_FRAME, metrics.whole_frame_name
INPAINT_RADIUS = 5  # pixels

Batch = Mapping[str, Any]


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


def local_rows(x: Any) -> np.ndarray:
    """This process's rows of a batch array: host numpy as is; a global jax.Array's
    addressable shards in row order (replicas counted once)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        rows = {}
        for shard in x.addressable_shards:
            rows.setdefault(shard.index[0].start or 0, shard.data)
        return np.concatenate([np.asarray(rows[k]) for k in sorted(rows)])
    return np.asarray(x)


def local_row_positions(x: Any) -> np.ndarray:
    """The positions in the batch of ``local_rows(x)``'s rows (0..B-1 for host numpy)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        rows = {}
        for shard in x.addressable_shards:
            start = shard.index[0].start or 0
            rows.setdefault(start, np.arange(start, start + shard.data.shape[0]))
        return np.concatenate([rows[k] for k in sorted(rows)])
    return np.arange(np.shape(x)[0])


ID_BYTES = 256  # a sample id's UTF-8 bytes gathered across processes (longer ones are cut)


def _batch_ids(ids: Sequence[Any] | None, row_positions: np.ndarray, size: int) -> list | None:
    """The sample ids of the whole (global) batch, in batch order: this process's ``ids`` (at
    ``row_positions``) and, with several JAX processes, the others' (gathered as bytes)."""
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
    every_row = np.asarray(multihost_utils.process_allgather(np.asarray(row_positions))).reshape(-1)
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
                  methods: tuple[str, ...] = METHODS,
                  compose: str = inference.DEFAULT_COMPOSE) -> Callable:
    """Jitted: per-image metrics of every method, masked and whole-frame
    (``whole_frame_name``), and the evaluation mask's pixel count per image, gathered
    (replicated) to every process.

    ``lax.map`` runs one image at a time through one compiled body, so an image's metrics are
    bit-identical whatever the batch it came in (a batched reduction is not: XLA vectorizes it
    differently for other batch sizes, ~1e-7 apart).
    """

    def one_image(args):
        pred, raw, inpainted_m, gt_m, mask = (a[None] for a in args)
        composed = inference.compose_depth(pred, raw, compose)
        everywhere = jnp.ones_like(mask)
        out = {}
        for method, p in (("model", pred), ("predict", composed), ("raw_depth", raw),
                          ("inpainted_raw_depth", inpainted_m)):
            if method not in methods:
                continue
            for name, region in ((method, mask), (whole_frame_name(method), everywhere)):
                per_image = metrics.per_image_metrics(p, gt_m, region, protocol=protocol)
                out[name] = {k: v[0] for k, v in per_image.items()}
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
             progress: str | None = None, methods: Sequence[str] = METHODS,
             record: set_outputs.SetOutputs | None = None,
             compose: str = inference.DEFAULT_COMPOSE) -> dict[str, Any]:
    """Metrics of the model and of the two baselines over every image of ``loader``.

    predict_fn: batch -> (B, H, W) prediction in the batch's depth units (e.g.
      ``lambda b: inference.make_forward_fn(model)(variables, b["rgb"], b["depth"])``).
    loader: yields Batch dicts (host numpy or global jax.Arrays) or (batch, ids) pairs
      (``pipeline.make_eval_loader``); ``batch["valid"]`` (B,) marks the padding to leave out.
    protocol: ``metrics.PROTOCOLS`` ("official": 144 x 256 nearest, docs/protocol.md 4).
    depth_norm: the batches' depths are metres / depth_norm (``config.data.depth_norm``); the
      metrics are in metres.
    progress: a progress bar with this description (``progress.bar``; None: no bar).
    methods: the ones of ``METHODS`` to score ("model" first; validation scores only it).
    record: gets every batch's per-image metrics (masked and ``whole_frame_name``),
      masked-pixel counts, validity and ids (the whole batch) and, when it draws pictures
      (``record.wants_samples``), this process's rows as host numpy in metres: rgb, depth,
      depth_gt, mask, valid, model, predict, inpainted_raw_depth (``set_outputs.SetOutputs.add``).
    compose: the ``inference.compose_depth`` rule of the "predict" method.
    Returns {method: {metric: value}, "whole_frame": {method: {metric: value}}} for
    ``methods`` and ``metrics.METRIC_NAMES`` (mse, rmse in m^2, m; rel; mae in m; delta_1.05 /
    1.10 / 1.25 in %). Raises ValueError when the loader yields no valid image.
    """
    if protocol not in metrics.PROTOCOLS:
        raise ValueError(f"protocol must be one of {metrics.PROTOCOLS}, got {protocol!r}")
    methods = tuple(m for m in METHODS if m in methods)
    if "model" not in methods:
        raise ValueError(f"methods {methods}: 'model' is always scored")
    scale = np.float32(depth_norm)
    names = [n for m in methods for n in (m, whole_frame_name(m))]
    accumulators = {n: metrics.MetricAccumulator() for n in names}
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
        recorded_samples = record is not None and record.wants_samples
        if "inpainted_raw_depth" in methods or recorded_samples:
            inpainted = _map_rows(lambda d, m, v: inpaint_batch(d * scale, m, v), depth, mask,
                                  valid)
        else:  # not scored: any array of the batch's shape and placement
            inpainted = depth
        fn = _per_image_fn(protocol, _mesh_of(pred, depth), methods, compose)
        per_method, masked_pixels, valid_all = fn(pred, depth, inpainted, batch["depth_gt"],
                                                  mask, valid, scale)
        keep = np.asarray(valid_all, bool)
        for method, per_image in per_method.items():
            sums = {k: np.sum(np.asarray(v, np.float64)[keep]) for k, v in per_image.items()}
            sums["count"] = float(keep.sum())
            accumulators[method].update(sums)
        samples = None
        if recorded_samples:
            samples = {k: local_rows(batch[k]) for k in ("rgb", "depth", "depth_gt", "mask")}
            for k in ("depth", "depth_gt"):
                samples[k] = samples[k] * scale
            samples["valid"] = local_rows(valid).astype(bool)
            samples["model"] = local_rows(pred) * scale
            samples["predict"] = inference.compose_depth(samples["model"], samples["depth"],
                                                         compose)
            samples["inpainted_raw_depth"] = local_rows(inpainted)
        if record is not None:
            rows = local_row_positions(depth)
            record.add({m: {k: np.asarray(v) for k, v in d.items()}
                        for m, d in per_method.items()},
                       np.asarray(masked_pixels), keep,
                       _batch_ids(ids, rows, keep.shape[0]), samples, rows)
    if accumulators["model"].count == 0:
        raise ValueError("evaluate: the loader yielded no valid image")
    out: dict[str, Any] = {m: accumulators[m].result() for m in methods}
    out[WHOLE_FRAME] = {m: accumulators[whole_frame_name(m)].result() for m in methods}
    return out


