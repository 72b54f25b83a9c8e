"""Picture helpers: colourised depth maps and PNG writing (numpy and OpenCV, host side).

Every picture is an (H, W, 3) uint8 array in R, G, B order; ``write_png`` converts to OpenCV's
B, G, R on the way out. Depth is colourised over a range the caller fixes (not per image), so
pictures made with the same range compare pixel for pixel (raw vs completed depth, one frame vs
the next).
"""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Sequence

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
    valid = np.isfinite(depth) & (depth > 0)
    return _colour_levels(_levels(depth, valid, vmin, vmax), valid, colormap, invalid_color)


def _levels(values: np.ndarray, valid: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """(H, W) uint8 colour-map levels: [vmin, vmax] -> 0..255 (clipped, rounded half to
    even), 0 where not ``valid``; float32 in place, about four times faster than float64."""
    level = np.asarray(values, np.float32) - np.float32(vmin)
    level *= np.float32(255.0 / (vmax - vmin))
    np.clip(level, 0.0, 255.0, out=level)
    level[~valid] = 0.0
    return np.rint(level, out=level).astype(np.uint8)


def _colour_levels(level: np.ndarray, valid: np.ndarray, colormap: str,
                   outside: np.ndarray | tuple[int, int, int]) -> np.ndarray:
    """(H, W, 3) uint8 R, G, B of ``colormap`` at ``level``, ``outside`` (a colour, or an
    (H, W, 3) picture) where not ``valid``."""
    if COLORMAPS[colormap] is None:
        rgb = cv2.cvtColor(level, cv2.COLOR_GRAY2RGB)
    else:
        rgb = cv2.cvtColor(cv2.applyColorMap(level, COLORMAPS[colormap]), cv2.COLOR_BGR2RGB)
    invalid = ~valid
    if isinstance(outside, np.ndarray):
        rgb[invalid] = outside[invalid]
    else:
        rgb[invalid] = np.asarray(outside, np.uint8)
    return rgb


def depth_range(*depths: np.ndarray, percentiles: tuple[float, float] = (2.0, 98.0),
                fallback: tuple[float, float] = (0.0, 1.0)) -> tuple[float, float]:
    """A colour range shared by several depth maps: the given percentiles of their valid pixels
    (> 0 and finite) pooled; ``fallback`` when there are none."""
    values = np.concatenate([np.asarray(d, np.float32).reshape(-1) for d in depths])
    values = values[np.isfinite(values) & (values > 0)]
    if values.size == 0:
        return fallback
    # float32 values, float64 interpolation between them: half the time of float64 values
    lo, hi = (float(v) for v in np.percentile(values, percentiles).astype(np.float64))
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


# ------------------------------------------------------------------------- error-map figures

TITLE_HEIGHT = 18  # pixels of the white band ``add_title`` puts above a picture
ERROR_COLORMAP = "jet"  # relative error: blue = 0, red = the range's top (saturated beyond)


def colorize_values(values: np.ndarray, valid: np.ndarray, vmin: float, vmax: float,
                    colormap: str = ERROR_COLORMAP, background: np.ndarray | None = None,
                    invalid_color: tuple[int, int, int] = INVALID_COLOR) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 R, G, B picture, coloured only where ``valid``.

    Unlike ``colorize_depth`` a value of 0 is a value (zero error), not a hole: validity comes
    from ``valid`` (H, W) bool. Values map linearly from [vmin, vmax] (clipped) to ``colormap``.
    Pixels outside ``valid`` show ``background`` (an (H, W, 3) uint8 picture, e.g. the RGB,
    dimmed to a third and greyed so the colours stand out) or else ``invalid_color``.
    """
    values = np.asarray(values, np.float32)
    valid = np.asarray(valid, bool)
    if values.ndim != 2 or valid.shape != values.shape:
        raise ValueError(f"colorize_values: values and valid must be (H, W) of one shape, got "
                         f"{values.shape} and {valid.shape}")
    if colormap not in COLORMAPS or COLORMAPS[colormap] is None:
        raise ValueError(f"colorize_values: colormap {colormap!r}: expected one of "
                         f"{sorted(k for k, v in COLORMAPS.items() if v is not None)}")
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmax > vmin):
        raise ValueError(f"colorize_values: range [{vmin}, {vmax}]: expected finite vmin < vmax")
    valid = valid & np.isfinite(values)
    outside: np.ndarray | tuple[int, int, int] = invalid_color
    if background is not None:
        background = np.asarray(background)
        if background.shape != (*values.shape, 3) or background.dtype != np.uint8:
            raise ValueError(f"colorize_values: background must be {(*values.shape, 3)} uint8, "
                             f"got {background.shape} {background.dtype}")
        grey = background.astype(np.float32).mean(axis=-1, keepdims=True) / 3
        outside = np.repeat(np.round(grey).astype(np.uint8), 3, axis=-1)
    return _colour_levels(_levels(values, valid, vmin, vmax), valid, colormap, outside)


def add_title(image: np.ndarray, text: str, height: int = TITLE_HEIGHT) -> np.ndarray:
    """(H, W, 3) uint8 -> (H + height, W, 3): a white band with ``text`` in black above it.

    The font is shrunk until the text fits the width (it may become small on small pictures).
    """
    image = np.asarray(image, np.uint8)
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"add_title: expected an (H, W, 3) picture, got {image.shape}")
    w = image.shape[1]
    band = np.full((height, w, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = 0.45 * height / TITLE_HEIGHT  # a taller band gets a bigger font
    thickness = max(1, int(round(scale * 2)) - 1)
    while scale > 0.2:
        (tw, th), _ = cv2.getTextSize(text, font, scale, thickness)
        if tw <= w - 4 and th <= height - 4:
            break
        scale -= 0.05
    (tw, th), _ = cv2.getTextSize(text, font, scale, thickness)
    cv2.putText(band, text, (2, (height + th) // 2), font, scale, (0, 0, 0), thickness,
                cv2.LINE_AA)
    return np.concatenate([band, image], axis=0)


def relative_error(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray,
                   min_depth: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """|pred - gt| / gt and where it is defined: (H, W) float32, (H, W) bool.

    pred, gt: (H, W) metres; mask: (H, W) bool, the transparent objects. Defined on the
    evaluation mask mask AND gt >= min_depth (metrics.MIN_DEPTH, the official rule).
    """
    pred, gt = np.asarray(pred, np.float32), np.asarray(gt, np.float32)
    where = np.asarray(mask, bool) & (gt >= min_depth)
    err = np.where(where, np.abs(pred - gt) / np.where(where, gt, 1.0), 0.0)
    return err.astype(np.float32), where


def error_map_figure(rgb: np.ndarray, depth: np.ndarray, pred: np.ndarray, gt: np.ndarray,
                     mask: np.ndarray, depth_range: tuple[float, float],
                     error_max: float = 0.10, titles: bool = True,
                     colormap: str = "turbo", whole_frame: bool = False,
                     prediction_title: str = "prediction") -> np.ndarray:
    """The paper's figure row for one sample: RGB | raw depth | prediction | ground truth |
    relative error |d - d*| / d* on the mask (``whole_frame``: on every valid ground-truth
    pixel, as the whole-frame metrics).

    rgb: (H, W, 3) float32 in [0, 1] or uint8; depth, pred, gt: (H, W) metres (0 = missing);
    mask: (H, W) bool, the transparent objects. The three depth panels share ``depth_range``
    (metres; pass one range for every figure of a test set so they compare), the error panel
    spans [0, error_max] (0.10 = the delta 1.10 threshold; larger errors saturate red) and
    shows the dimmed RGB outside the mask. Returns (TITLE_HEIGHT + H, 5 W + 16, 3) uint8 with
    titles, (H, 5 W + 16, 3) without.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        rgb = np.round(np.clip(np.asarray(rgb, np.float32), 0.0, 1.0) * 255).astype(np.uint8)
    lo, hi = depth_range
    err, where = relative_error(pred, gt, np.ones_like(mask, bool) if whole_frame else mask)
    panels = [
        ("RGB", rgb),
        ("raw depth", colorize_depth(depth, lo, hi, colormap)),
        (prediction_title, colorize_depth(pred, lo, hi, colormap)),
        (f"ground truth ({lo:.2f}-{hi:.2f} m)", colorize_depth(gt, lo, hi, colormap)),
        (f"|d-d*|/d* (0-{100 * error_max:.0f}%)",
         colorize_values(err, where, 0.0, error_max, ERROR_COLORMAP, background=rgb)),
    ]
    if titles:
        panels = [(t, add_title(p, t)) for t, p in panels]
    return side_by_side(*(p for _, p in panels))


# ------------------------------------------------------------------------------ previews

_percentile_range = depth_range  # the function; preview_figure's argument shadows the name
HOLE_COLOR = (150, 150, 150)  # neutral grey: no depth (outside every colour map's range)
DIFF_COLORMAP = "inferno"  # |completed - raw|: black = 0, yellow = the range's top


def metres_label(value: float) -> str:
    """A colour-bar label: ``0.45 m``, ``1.2 m``, ``0 m`` (4 decimals at most)."""
    text = f"{round(float(value), 4):.4f}".rstrip("0").rstrip(".")
    return f"{'0' if text in ('-0', '') else text} m"


def rounded_range(lo: float, hi: float, step: float = 0.01) -> tuple[float, float]:
    """[lo, hi] widened to multiples of ``step`` (metres), so its labels state it exactly."""
    lo_r = math.floor(lo / step + 1e-9) * step
    hi_r = math.ceil(hi / step - 1e-9) * step
    if hi_r <= lo_r:
        hi_r = lo_r + step
    return round(lo_r, 6), round(hi_r, 6)


def _nice_ceiling(value: float) -> float:
    """The smallest of 1, 2, 5 x 10^k at or above value (> 0)."""
    exponent = math.floor(math.log10(value))
    for m in (1, 2, 5, 10):
        if m * 10.0 ** exponent >= value * (1 - 1e-9):
            return round(m * 10.0 ** exponent, 12)
    return 10.0 ** (exponent + 1)


def _text(image: np.ndarray, text: str, x: int, baseline: int, scale: float,
          align: str = "left") -> None:
    font, thickness = cv2.FONT_HERSHEY_SIMPLEX, max(1, int(round(scale * 2)))
    (tw, _), _ = cv2.getTextSize(text, font, scale, thickness)
    if align == "right":
        x -= tw
    elif align == "center":
        x -= tw // 2
    x = int(np.clip(x, 0, max(0, image.shape[1] - tw)))
    cv2.putText(image, text, (x, baseline), font, scale, (0, 0, 0), thickness, cv2.LINE_AA)


def colour_bar(width: int, vmin: float, vmax: float, colormap: str, labels: Sequence[str],
               bar_height: int, text_scale: float) -> np.ndarray:
    """A horizontal colour bar (vmin at the left, vmax at the right) with ``labels`` spread
    evenly under it (first left-aligned at the left end, last right-aligned at the right
    end). Returns (bar_height + label band, width, 3) uint8; the bar is the top bar_height
    rows."""
    ramp = np.repeat(np.linspace(vmin, vmax, width)[None, :], bar_height, axis=0)
    if COLORMAPS[colormap] is None:  # grey levels, as colorize_depth draws them
        level = np.round((ramp - vmin) / (vmax - vmin) * 255).astype(np.uint8)
        bar = np.repeat(level[..., None], 3, axis=-1)
    else:
        bar = colorize_values(ramp, np.ones(ramp.shape, bool), vmin, vmax, colormap)
    (_, th), base = cv2.getTextSize("0.0 m", cv2.FONT_HERSHEY_SIMPLEX, text_scale, 1)
    band = np.full((th + base + int(6 * text_scale / 0.45), width, 3), 255, np.uint8)
    n = len(labels)
    for i, label in enumerate(labels):
        x = 0 if n == 1 else round(i * (width - 1) / (n - 1))
        align = "left" if i == 0 else "right" if i == n - 1 else "center"
        _text(band, label, x, th + int(3 * text_scale / 0.45), text_scale, align)
    return np.concatenate([bar, band], axis=0)


def preview_figure(rgb: np.ndarray, raw: np.ndarray, completed: np.ndarray,
                   depth_range: tuple[float, float] | None = None, *,
                   diff_max: float | None = None, colormap: str = "turbo",
                   hole_color: tuple[int, int, int] = HOLE_COLOR,
                   panel_width: int | None = None) -> tuple[np.ndarray, dict]:
    """The predict preview: titled panels RGB | raw depth | completed depth | |completed - raw|
    (where raw is valid), a colour bar in metres under the two depth panels (one shared
    range) and one under the difference panel.

    rgb: (H, W, 3) uint8 or float in [0, 1]; raw, completed: (H, W) metres (raw 0 / NaN =
    missing). depth_range: metres; None: the 2nd-98th percentiles of raw and completed pooled,
    widened to whole centimetres (``rounded_range``) so the labels state it exactly.
    diff_max: the difference panel's top (metres); None: the 98th percentile of the
    difference rounded up to 1, 2 or 5 x 10^k. Missing depth is ``hole_color`` in every
    panel. Returns the picture ((H, W) panels plus a title band above and colour bars below,
    uint8 R, G, B) and its metadata: depth_range, depth_labels, diff_range, diff_labels,
    hole_color and the colour bars' pixel boxes (``depth_bar``, ``diff_bar``: (y0, y1, x0,
    x1) rows and columns of the bar, end exclusive). ``panel_width``: frames wider than it
    are shown at that width (RGB and completed depth area-averaged, raw depth by nearest
    pixel, so that holes stay holes); None: the frame's width.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        rgb = np.round(np.clip(np.asarray(rgb, np.float32), 0.0, 1.0) * 255).astype(np.uint8)
    raw = np.asarray(raw, np.float32)
    completed = np.asarray(completed, np.float32)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or raw.shape != rgb.shape[:2] or \
            completed.shape != raw.shape:
        raise ValueError(f"preview_figure: expected rgb (H, W, 3), raw and completed (H, W) of "
                         f"one size; got {rgb.shape}, {raw.shape}, {completed.shape}")
    if panel_width is not None and 0 < int(panel_width) < raw.shape[1]:
        size = (int(panel_width), max(1, round(raw.shape[0] * int(panel_width) / raw.shape[1])))
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        raw = cv2.resize(raw, size, interpolation=cv2.INTER_NEAREST)
        completed = cv2.resize(completed, size, interpolation=cv2.INTER_AREA)
    if depth_range is None:
        depth_range = rounded_range(*_percentile_range(raw, completed))
    lo, hi = (float(v) for v in depth_range)
    raw_valid = np.isfinite(raw) & (raw > 0)
    done_valid = np.isfinite(completed) & (completed > 0)
    where = raw_valid & done_valid
    diff = np.where(where, np.abs(completed - raw), 0.0)
    if diff_max is None:
        top = float(np.percentile(diff[where], 98)) if where.any() else 0.0
        diff_max = _nice_ceiling(top) if top > 0 else 0.01
    diff_max = float(diff_max)

    h, w = raw.shape
    unit = max(1.0, min(h, w) / 240)  # text and bars grow with big frames
    scale, gap = 0.45 * unit, int(round(4 * unit))
    title_h, bar_h = int(round(TITLE_HEIGHT * unit)), int(round(10 * unit))
    panels = [
        ("RGB", rgb),
        ("raw depth", colorize_depth(raw, lo, hi, colormap, hole_color)),
        ("completed depth", colorize_depth(completed, lo, hi, colormap, hole_color)),
        ("|completed - raw| (raw valid)", colorize_values(diff, where, 0.0, diff_max,
                                                            DIFF_COLORMAP,
                                                            invalid_color=hole_color)),
    ]
    top_row = side_by_side(*(add_title(p, t, title_h) for t, p in panels), gap=gap)
    depth_labels = [metres_label(lo), metres_label((lo + hi) / 2), metres_label(hi)]
    diff_labels = [metres_label(0.0), metres_label(diff_max / 2), metres_label(diff_max)]
    margin = w // 16  # keeps the two bars' end labels apart
    depth_bar = colour_bar(2 * w + gap - margin, lo, hi, colormap, depth_labels, bar_h, scale)
    diff_bar = colour_bar(w - margin, 0.0, diff_max, DIFF_COLORMAP, diff_labels, bar_h, scale)
    bottom_row = np.full((depth_bar.shape[0], top_row.shape[1], 3), 255, np.uint8)
    bottom_row[:bar_h, :bar_h] = hole_color
    _text(bottom_row, "no depth", bar_h + gap, bar_h, scale)
    depth_x, diff_x = w + gap, 3 * (w + gap) + margin
    bottom_row[:, depth_x:depth_x + depth_bar.shape[1]] = depth_bar
    bottom_row[:, diff_x:diff_x + diff_bar.shape[1]] = diff_bar
    pad = np.full((gap, top_row.shape[1], 3), 255, np.uint8)
    figure = np.concatenate([top_row, pad, bottom_row], axis=0)
    y0 = top_row.shape[0] + gap
    info = {
        "depth_range": (lo, hi), "depth_labels": depth_labels,
        "diff_range": (0.0, diff_max), "diff_labels": diff_labels,
        "hole_color": tuple(int(c) for c in hole_color),
        "depth_bar": (y0, y0 + bar_h, depth_x, depth_x + depth_bar.shape[1]),
        "diff_bar": (y0, y0 + bar_h, diff_x, diff_x + diff_bar.shape[1]),
        "panels": [(title_h, title_h + h, i * (w + gap), i * (w + gap) + w) for i in range(4)],
    }
    return figure, info


def preview_sheet(rgb: np.ndarray, raw: np.ndarray, completed: np.ndarray,
                  depth_range: tuple[float, float] | None = None,
                  diff_max: float | None = None) -> tuple[np.ndarray, dict]:
    """``preview_figure`` of N frames stacked top to bottom, all on one depth range and one
    difference range (the TensorBoard image of a fixed set of validation frames).

    rgb: (N, H, W, 3); raw, completed: (N, H, W) metres. depth_range / diff_max: None: from
    all N frames pooled (``preview_figure``'s rules). Returns the picture and the first
    figure's metadata.
    """
    raw, completed = np.asarray(raw, np.float64), np.asarray(completed, np.float64)
    if raw.ndim != 3 or len(raw) == 0:
        raise ValueError(f"preview_sheet: expected (N, H, W) depth with N >= 1, got {raw.shape}")
    if depth_range is None:
        depth_range = rounded_range(*_percentile_range(raw, completed))
    if diff_max is None:
        where = np.isfinite(raw) & (raw > 0) & np.isfinite(completed) & (completed > 0)
        diff = np.abs(completed - raw)[where]
        top = float(np.percentile(diff, 98)) if diff.size else 0.0
        diff_max = _nice_ceiling(top) if top > 0 else 0.01
    figures = [preview_figure(rgb[i], raw[i], completed[i], depth_range, diff_max=diff_max)
               for i in range(len(raw))]
    gap = np.full((4, figures[0][0].shape[1], 3), 255, np.uint8)
    parts = []
    for i, (figure, _) in enumerate(figures):
        parts += ([gap] if i else []) + [figure]
    return np.concatenate(parts, axis=0), figures[0][1]
