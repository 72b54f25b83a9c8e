"""Training objective: masked depth loss plus the surface-normal smooth loss (docs/protocol.md 2).

Every function is a pure function of a prediction and a batch (the dict of ``tdcnet_jax.batch``).
Reductions pool all selected pixels of the whole batch (images with larger masks weigh more),
as the official criterion does; an empty selection gives 0 and a zero gradient, never NaN.
Padding examples (``batch["valid"]`` False) are left out of both terms when ``valid`` is present.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from tdcnet_jax.objective import geometry

DEPTH_LOSSES = ("l2", "l1", "huber")
COS_EPS = 1e-8  # PyTorch cosine_similarity's eps
MIN_GT_DEPTH = 0.01  # metres: ground truth below it is invalid (loss_mask's rule)


def masked_mean(values: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Mean of ``values`` over the True pixels of ``mask``, pooled over every axis; 0 if none.

    values: float array; mask: bool array of the same shape. Masked-out values may be NaN or
    inf: they never reach the result, and their cotangent is 0 (a NaN derivative upstream of
    them still reaches the gradient, hence the NaN-safe geometry).
    """
    count = jnp.sum(mask, dtype=jnp.float32)
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return jnp.where(count > 0, total / jnp.maximum(count, 1.0), 0.0)


def _pred_and_mask(pred: jnp.ndarray, batch: Mapping[str, Any], mask_key: str,
                   mask: jnp.ndarray | None = None):
    """(ground truth, selected pixels): ``batch[mask_key]`` (or ``mask``) without padding."""
    gt = batch["depth_gt"]
    if pred.shape != gt.shape:
        raise ValueError(
            f"losses: pred must have the shape of batch['depth_gt'] (B, H, W) = {gt.shape}, "
            f"got {pred.shape}"
        )
    mask = batch[mask_key] if mask is None else mask
    if mask.shape != gt.shape:
        raise ValueError(f"losses: batch[{mask_key!r}] must be {gt.shape}, got {mask.shape}")
    mask = mask.astype(bool)
    if "valid" in batch:
        mask = mask & batch["valid"].astype(bool)[:, None, None]
    return gt, mask


def depth_error(pred: jnp.ndarray, gt: jnp.ndarray, kind: str = "l2",
                huber_k: float = 0.1) -> jnp.ndarray:
    """Per-pixel depth error, e = pred - gt (metres).

    ``"l2"``: e^2 (the paper's squared loss); ``"l1"``: |e| (the official configs);
    ``"huber"``: e^2 / 2 if |e| <= k else k |e| - k^2 / 2 (the official ``huber_loss``).
    """
    e = pred - gt
    if kind == "l2":
        return e * e
    if kind == "l1":
        return jnp.abs(e)
    if kind == "huber":
        a = jnp.abs(e)
        return jnp.where(a <= huber_k, 0.5 * e * e, huber_k * a - 0.5 * huber_k * huber_k)
    raise ValueError(f"losses: unknown depth loss {kind!r}; expected one of {DEPTH_LOSSES}")


def depth_loss(pred: jnp.ndarray, batch: Mapping[str, Any], kind: str = "l2",
               huber_k: float = 0.1) -> jnp.ndarray:
    """Masked depth loss over ``batch["loss_mask"]`` pooled over the batch (official
    ``custom_masked_{mse,l1,huber}_loss``).

    pred: (B, H, W) float32 metres. Returns a float32 scalar.
    """
    gt, mask = _pred_and_mask(pred, batch, "loss_mask")
    return masked_mean(depth_error(pred, gt, kind, huber_k), mask)


def outside_mask(batch: Mapping[str, Any]) -> jnp.ndarray:
    """The pixels the paper's loss leaves unconstrained: valid ground truth (>= 1 cm, as
    ``loss_mask``'s rule) outside the transparent ``mask``. (B, H, W) bool."""
    return (batch["depth_gt"] >= MIN_GT_DEPTH) & ~batch["mask"].astype(bool)


def outside_depth_loss(pred: jnp.ndarray, batch: Mapping[str, Any], kind: str = "l2",
                       huber_k: float = 0.1) -> jnp.ndarray:
    """The depth loss over ``outside_mask(batch)`` (the rest of the frame), pooled like
    ``depth_loss``. pred: (B, H, W) float32 metres. Returns a float32 scalar."""
    gt, mask = _pred_and_mask(pred, batch, "outside", outside_mask(batch))
    return masked_mean(depth_error(pred, gt, kind, huber_k), mask)


def cosine_similarity(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Cosine over the last axis: a.b / max(||a|| ||b||, 1e-8); 0 (with zero gradient) where
    either vector is zero."""
    na = geometry.safe_norm(a)
    nb = geometry.safe_norm(b)
    nonzero = (na > 0) & (nb > 0)
    dot = jnp.sum(a * b, axis=-1)
    return jnp.where(nonzero, dot / jnp.maximum(na * nb, COS_EPS), 0.0)


def smooth_loss(pred: jnp.ndarray, batch: Mapping[str, Any]) -> jnp.ndarray:
    """Surface-normal loss 1 - cos(n_pred, n_gt) over ``batch["loss_mask_dilated"]``, pooled.

    Normals: ``geometry.surface_normals`` of pred and of ``batch["depth_gt"]`` with the batch's
    per-sample intrinsics (already scaled to (H, W), as the official TDCNet pipeline ends up
    using for both maps). Official behaviour kept: on the last row and column the forward
    differences vanish, the normal is the zero vector, its cosine is 0 and the pixel adds a
    constant 1 with no gradient wherever the dilated mask covers it. So a perfect prediction
    has zero loss everywhere except there. One deliberate difference from PyTorch's autograd:
    at pixels whose predicted normal is exactly zero (e.g. a ReLU-zero prediction) PyTorch's
    1 / eps slopes give gradients of order 1e16; here such pixels have zero gradient.

    pred: (B, H, W) float32 metres. Returns a float32 scalar.
    """
    gt, mask = _pred_and_mask(pred, batch, "loss_mask_dilated")
    intrinsics = batch["intrinsics"]
    n_pred = geometry.surface_normals(pred, intrinsics)
    n_gt = jax.lax.stop_gradient(geometry.surface_normals(gt, intrinsics))
    return masked_mean(1.0 - cosine_similarity(n_pred, n_gt), mask)


def total_loss(pred: jnp.ndarray, batch: Mapping[str, Any], beta: jnp.ndarray | float,
               loss_config: Any) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """L = L_depth + w * L_outside + beta * L_smooth (the paper's, docs/protocol.md 2c, at w = 0).

    loss_config: ``config.loss`` (fields ``depth_loss``, ``huber_k`` and ``outside_weight`` w,
    0 when absent: the paper's loss). L_outside is the same depth loss over the valid pixels
    outside the transparent mask (``outside_depth_loss``), which the paper leaves unconstrained.
    beta: scalar, may be traced. Returns (loss, parts) with parts ``loss``, ``depth_loss``,
    ``smooth_loss`` (the unweighted smooth term the loss-ratio scheduler consumes) and, when
    w > 0, ``outside_depth_loss``.
    """
    d = depth_loss(pred, batch, loss_config.depth_loss, loss_config.huber_k)
    s = smooth_loss(pred, batch)
    loss = d + jnp.asarray(beta, jnp.float32) * s
    parts = {"depth_loss": d, "smooth_loss": s}
    outside_weight = float(loss_config.get("outside_weight", 0.0) or 0.0)
    if outside_weight > 0:
        o = outside_depth_loss(pred, batch, loss_config.depth_loss, loss_config.huber_k)
        loss = loss + jnp.float32(outside_weight) * o
        parts["outside_depth_loss"] = o
    return loss, {"loss": loss, **parts}


def loss_sums(pred: jnp.ndarray, batch: Mapping[str, Any],
              loss_config: Any) -> dict[str, jnp.ndarray]:
    """Numerators and pixel counts of both terms, for pooling losses over a whole eval set.

    Summing these over batches and dividing gives the dataset's pooled L_depth and L_smooth
    (what the official loop's test loss is, up to its per-batch averaging).
    """
    gt, mask = _pred_and_mask(pred, batch, "loss_mask")
    err = depth_error(pred, gt, loss_config.depth_loss, loss_config.huber_k)
    _, mask_d = _pred_and_mask(pred, batch, "loss_mask_dilated")
    n_pred = geometry.surface_normals(pred, batch["intrinsics"])
    n_gt = geometry.surface_normals(gt, batch["intrinsics"])
    smooth = 1.0 - cosine_similarity(n_pred, n_gt)
    return {
        "depth_loss_sum": jnp.sum(jnp.where(mask, err, 0.0)),
        "depth_loss_pixels": jnp.sum(mask, dtype=jnp.float32),
        "smooth_loss_sum": jnp.sum(jnp.where(mask_d, smooth, 0.0)),
        "smooth_loss_pixels": jnp.sum(mask_d, dtype=jnp.float32),
    }
