"""Picture helpers: colourised depth maps and PNG writing (numpy and OpenCV, host side).

Every picture is an (H, W, 3) uint8 array in R, G, B order; ``write_png`` converts to OpenCV's
B, G, R on the way out. Depth is colourised over a range the caller fixes (not per image), so
pictures made with the same range compare pixel for pixel (raw vs completed depth, one frame vs
the next).
"""

from __future__ import annotations

import os
import pathlib

import cv2
import numpy as np

COLORMAPS = {
    "turbo": cv2.COLORMAP_TURBO,
    "jet": cv2.COLORMAP_JET,
    "viridis": cv2.COLORMAP_VIRIDIS,
    "inferno": cv2.COLORMAP_INFERNO,
    "magma": cv2.COLORMAP_MAGMA,
    "gray": None,
}
INVALID_COLOR = (0, 0, 0)  # pixels with depth 0 (missing), NaN or inf


def colorize_depth(depth: np.ndarray, vmin: float, vmax: float, colormap: str = "turbo",
                   invalid_color: tuple[int, int, int] = INVALID_COLOR) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 R, G, B picture.

    Values are mapped linearly from [vmin, vmax] (clipped) to the 256 levels of ``colormap``
    (one of ``COLORMAPS``; "turbo": blue = near, red = far). Pixels that are 0, negative, NaN or
    inf (missing) get ``invalid_color``. Units are the caller's; vmin, vmax are in the same units.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"colorize_depth: depth must be (H, W), got shape {depth.shape}")
    if colormap not in COLORMAPS:
        raise ValueError(f"colorize_depth: colormap {colormap!r}: expected one of "
                         f"{sorted(COLORMAPS)}")
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmax > vmin):
        raise ValueError(f"colorize_depth: range [{vmin}, {vmax}]: expected finite vmin < vmax")
    depth = depth.astype(np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    level = np.clip((np.where(valid, depth, vmin) - vmin) / (vmax - vmin), 0.0, 1.0)
    level = np.round(level * 255).astype(np.uint8)
    if COLORMAPS[colormap] is None:
        rgb = np.repeat(level[..., None], 3, axis=-1)
    else:
        rgb = cv2.applyColorMap(level, COLORMAPS[colormap])[..., ::-1]
    return np.where(valid[..., None], rgb, np.asarray(invalid_color, np.uint8)).astype(np.uint8)


def depth_range(*depths: np.ndarray, percentiles: tuple[float, float] = (2.0, 98.0),
                fallback: tuple[float, float] = (0.0, 1.0)) -> tuple[float, float]:
    """A colour range shared by several depth maps: the given percentiles of their valid pixels
    (> 0 and finite) pooled; ``fallback`` when there are none."""
    values = np.concatenate([np.asarray(d, np.float64).reshape(-1) for d in depths])
    values = values[np.isfinite(values) & (values > 0)]
    if values.size == 0:
        return fallback
    lo, hi = (float(v) for v in np.percentile(values, percentiles))
    if hi <= lo:  # one value (a flat wall): widen by 10 % each side (values are > 0)
        return 0.9 * lo, 1.1 * hi
    return lo, hi


def side_by_side(*images: np.ndarray, gap: int = 4) -> np.ndarray:
    """(H, W_i, 3) uint8 pictures of one height joined left to right with ``gap`` white columns."""
    heights = {im.shape[0] for im in images}
    if len(heights) != 1 or any(im.ndim != 3 or im.shape[-1] != 3 for im in images):
        raise ValueError(f"side_by_side: expected (H, W, 3) pictures of one height, got "
                         f"{[im.shape for im in images]}")
    spacer = np.full((heights.pop(), gap, 3), 255, np.uint8)
    parts = []
    for i, im in enumerate(images):
        if i:
            parts.append(spacer)
        parts.append(np.asarray(im, np.uint8))
    return np.concatenate(parts, axis=1)


def write_png(path: str | os.PathLike, image: np.ndarray) -> pathlib.Path:
    """Writes (H, W, 3) uint8 R, G, B, or (H, W) uint8 / uint16, as a PNG; returns the path."""
    path = pathlib.Path(path)
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[-1] == 3 and image.dtype == np.uint8:
        image = np.ascontiguousarray(image[..., ::-1])
    elif not (image.ndim == 2 and image.dtype in (np.uint8, np.uint16)):
        raise ValueError(f"write_png {path}: expected (H, W, 3) uint8 RGB or (H, W) uint8/uint16, "
                         f"got {image.shape} {image.dtype}")
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")
    return path
