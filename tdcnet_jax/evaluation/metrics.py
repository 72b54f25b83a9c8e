"""Evaluation metrics of the official protocol (docs/protocol.md section 4), in jnp so they jit.

Per image b, over the evaluation mask M_b (eps = 1e-8):
MSE = sum (p - g)^2 / (|M_b| + eps), RMSE = sqrt(MSE),
REL = sum |p - g| / (g + eps) / (|M_b| + eps), MAE = sum |p - g| / (|M_b| + eps),
delta_t = 100 #{max(p / (g + eps), g / p) < t} / (|M_b| + eps) for t in 1.05, 1.10, 1.25
(g / p has no eps: p = 0 fails). Every metric is then averaged uniformly over images; an image
with an empty mask contributes 0 to every metric and still counts. Depth in metres (depth_scale 1).

Protocols:
- ``"official"``: pred, gt and the transparent mask are first resized to 144 x 256 by nearest
  neighbour with the floor rule (output row i <- input row floor(i H / 144), column j <-
  floor(j W / 256)), then M = mask AND g >= 0.01 AND g > 0 on that grid.
- ``"full"``: the same masks at the input resolution.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

EPS = 1e-8
MIN_DEPTH = 0.01  # metres; the official zero_mask threshold
OFFICIAL_SIZE = (144, 256)  # (H, W) of the official evaluation grid
DELTAS = (1.05, 1.10, 1.25)
METRIC_NAMES = ("mse", "rmse", "rel", "mae", "delta_1.05", "delta_1.10", "delta_1.25")
PROTOCOLS = ("official", "full")
# Beside each method's masked metrics (the paper's), the same metrics over every valid
# ground-truth pixel (mask all True): results[set]["whole_frame"][method], per-image columns
# <method>_whole_frame_<metric>.
WHOLE_FRAME = "whole_frame"


def whole_frame_name(method: str) -> str:
    """The per-image table's name of ``method``'s whole-frame metrics."""
    return f"{method}_{WHOLE_FRAME}"


def nearest_resize(x: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """Nearest resize of (B, H, W) arrays by the floor rule (PyTorch ``interpolate`` nearest)."""
    h, w = x.shape[1], x.shape[2]
    ho, wo = size
    rows = (np.arange(ho) * h) // ho
    cols = (np.arange(wo) * w) // wo
    return x[:, rows][:, :, cols]


def evaluation_inputs(pred: jnp.ndarray, gt: jnp.ndarray, mask: jnp.ndarray,
                      protocol: str = "official"):
    """(pred, gt, M) on the protocol's grid; M = mask AND gt >= 0.01 AND gt > 0."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"metrics: protocol must be one of {PROTOCOLS}, got {protocol!r}")
    pred, gt, mask = jnp.asarray(pred), jnp.asarray(gt), jnp.asarray(mask)
    if pred.ndim != 3 or pred.shape != gt.shape or mask.shape != gt.shape:
        raise ValueError(
            "metrics: pred, gt and mask must all be (B, H, W); got "
            f"pred {pred.shape}, gt {gt.shape}, mask {mask.shape}"
        )
    mask = mask.astype(bool)
    if protocol == "official":
        pred, gt, mask = (nearest_resize(a, OFFICIAL_SIZE) for a in (pred, gt, mask))
    m = mask & (gt >= MIN_DEPTH) & (gt > 0)
    return pred, gt, m


def per_image_metrics(pred: jnp.ndarray, gt: jnp.ndarray, mask: jnp.ndarray, *,
                      protocol: str = "official") -> dict[str, jnp.ndarray]:
    """Every metric per image.

    pred, gt: (B, H, W) float32 metres; mask: (B, H, W) bool, the transparent-object mask
    (``batch["mask"]``; ``loss_mask`` gives the same result). Returns {name: (B,) float32}.
    """
    p, g, m = evaluation_inputs(pred, gt, mask, protocol)
    mf = m.astype(jnp.float32)
    denom = jnp.sum(mf, axis=(1, 2)) + EPS

    def mean(values):
        # where (not multiply): values outside M may be inf or NaN (g / p with p = 0).
        return jnp.sum(jnp.where(m, values, 0.0), axis=(1, 2)) / denom

    err = p - g
    mse = mean(err * err)
    out = {
        "mse": mse,
        "rmse": jnp.sqrt(mse),
        "rel": mean(jnp.abs(err) / (g + EPS)),
        "mae": mean(jnp.abs(err)),
    }
    ratio = jnp.maximum(p / (g + EPS), g / p)
    for t in DELTAS:
        out[f"delta_{t:.2f}"] = 100.0 * mean((ratio < t).astype(jnp.float32))
    return out


def masked_pixel_counts(gt: jnp.ndarray, mask: jnp.ndarray, *,
                        protocol: str = "official") -> jnp.ndarray:
    """|M_b| per image: the pixels ``per_image_metrics`` averages over, on the protocol's grid.

    gt: (B, H, W) metres; mask: (B, H, W) bool. Returns (B,) int32 (0: the image adds 0 to
    every metric).
    """
    _, _, m = evaluation_inputs(gt, gt, mask, protocol)
    return jnp.sum(m, axis=(1, 2), dtype=jnp.int32)


def compute_metrics(pred: jnp.ndarray, gt: jnp.ndarray, mask: jnp.ndarray, *,
                    protocol: str = "official") -> dict[str, jnp.ndarray]:
    """Metrics of one batch: per-image values averaged over the batch's images.

    Same arguments as ``per_image_metrics``; returns {name: float32 scalar}.
    """
    per_image = per_image_metrics(pred, gt, mask, protocol=protocol)
    return {k: jnp.mean(v) for k, v in per_image.items()}


def metric_sums(pred: jnp.ndarray, gt: jnp.ndarray, mask: jnp.ndarray,
                valid: jnp.ndarray | None = None, *,
                protocol: str = "official") -> dict[str, jnp.ndarray]:
    """Per-image metrics summed over the valid images, plus ``count`` (number of them).

    valid: (B,) bool, False for padding examples (they add nothing). Summing these dicts over
    batches and dividing by the summed count gives the dataset metrics for any batch size.
    """
    per_image = per_image_metrics(pred, gt, mask, protocol=protocol)
    if valid is None:
        valid = jnp.ones(pred.shape[0], bool)
    if valid.shape != (pred.shape[0],):
        raise ValueError(f"metrics: valid must be ({pred.shape[0]},) bool, got {valid.shape}")
    valid = valid.astype(bool)
    sums = {k: jnp.sum(jnp.where(valid, v, 0.0)) for k, v in per_image.items()}
    sums["count"] = jnp.sum(valid, dtype=jnp.float32)
    return sums


class MetricAccumulator:
    """Host-side accumulation (float64) of ``metric_sums`` dicts over a dataset.

    ``result()`` divides every metric sum by the image ``count``; a pair ``<name>_sum`` /
    ``<name>_pixels`` (``losses.loss_sums``, from ``steps.eval_step``) becomes the
    pixel-pooled ``<name>`` (0 when no pixel was selected).
    """

    def __init__(self):
        self.sums: dict[str, float] = {}

    def update(self, sums: Mapping[str, jnp.ndarray]) -> None:
        for k, v in sums.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(np.asarray(v, np.float64))

    @property
    def count(self) -> int:
        return int(round(self.sums.get("count", 0.0)))

    def result(self) -> dict[str, float]:
        """{name: dataset value}; needs at least one valid image."""
        if self.count == 0:
            raise ValueError("metrics: MetricAccumulator.result() before any valid image")
        out = {}
        for k, v in self.sums.items():
            if k == "count" or k.endswith("_pixels"):
                continue
            if k.endswith("_sum"):
                name = k[: -len("_sum")]
                pixels = self.sums.get(name + "_pixels", 0.0)
                out[name] = v / pixels if pixels > 0 else 0.0
            else:
                out[k] = v / self.sums["count"]
        return out
