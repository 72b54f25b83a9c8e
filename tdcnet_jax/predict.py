"""Depth completion of a user's own RGB-D frames: the ``DepthCompleter`` API and its CLI.

    completer = DepthCompleter.from_checkpoint("checkpoints/transcg_official")
    depth_m = completer(rgb, depth, depth_scale=0.001)   # (H, W) float32 metres, input size

    python -m tdcnet_jax.predict --ckpt DIR --rgb A.png --depth B.png --out C.png
    python -m tdcnet_jax.predict --ckpt DIR --rgb rgb/ --depth depth/ --out out/ \\
        --depth_scale 0.00025 --intrinsics 608.4,608.2,321.5,243.9

Inputs. ``rgb``: (H, W, 3) uint8, R, G, B order, any size. ``depth``: (H, W) raw depth of the
same camera, registered to the colour image (e.g. RealSense ``align`` to colour), in the sensor's
units: integers (uint16 PNG) times ``depth_scale`` metres per unit (RealSense's
``get_depth_scale()`` convention: 0.001 = millimetres, a D435; 0.00025 = quarter millimetres, an
L515), or floats in metres. ``depth_scale=None`` means 0.001 for integer depth and 1 (metres) for
float depth. 0 = missing.

Steps, as in training (tdcnet_jax.data.preprocess): units -> metres with the strict range cut
of the checkpoint's ``data`` config (depth outside [depth_min, depth_max] becomes missing), RGB
bilinear and depth nearest resize (OpenCV) to the checkpoint's ``image_size``, rgb / 255, depth /
depth_norm; the jitted model (compiled once per batch shape: every frame is resized to one size,
so frames of any sizes share a batch); the prediction times depth_norm, resized bilinearly back
to the input size. Optionally the measured depth is kept where it is valid and outside a
user mask (``keep_measured=True``, ``mask`` True where the prediction must be used, e.g. the
transparent objects).

Bad input raises ``InputError`` (the CLI prints it as one line and exits with status 2, having
written nothing): RGB and depth of different sizes, 4-channel or grayscale RGB, 8-bit or
multi-channel depth, NaN or inf, float depth that is plainly millimetres (or a depth scale that
puts the median depth outside [2 cm, 50 m]), depth with no pixel in the trained range, empty,
unreadable or missing files, intrinsics that do not fit the frame.

CLI outputs, beside ``--out``: ``C.png`` the completed depth as a 16-bit PNG in the input's units
(millimetres for float-metre input; values that do not fit 16 bits are written as 0),
``C_preview.png`` RGB | raw depth | completed depth colourised over one range, and ``C.ply`` a
coloured point cloud (metres, camera frame: x right, y down, z forward) when ``--intrinsics``
is given. With folders, frames are paired by file stem and the outputs are named after it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import io
import json
import pathlib
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tdcnet_jax import checkpointing, compiler_options, host_memory, visualize
from tdcnet_jax.data import preprocess
from tdcnet_jax.data.preprocess import cv2  # imported there with the EXR codec enabled

INTEGER_DEFAULT_SCALE = 0.001  # metres per unit assumed for integer depth without a scale
# The median valid depth (metres) of a real RGB-D frame lies in this range; outside it the
# units are wrong (e.g. float millimetres read as metres gives a median of hundreds of metres).
PLAUSIBLE_MEDIAN_M = (0.02, 50.0)
RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy", ".exr")
MASK_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".npy")
PREVIEW_SUFFIX = "_preview.png"
EXIT_BAD_INPUT = 2


class InputError(ValueError):
    """Bad user input; the message is one line naming the file (or array) and the fix."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """One validated frame at its own resolution.

    rgb: (H, W, 3) uint8 R, G, B. depth: (H, W) float32 metres after the range cut, 0 = missing.
    mask: (H, W) bool or None, True = use the prediction even where depth is measured.
    unit: metres per unit of the depth the user gave (0.001 for float-metre input: the unit the
    CLI writes).
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray | None = None
    unit: float = INTEGER_DEFAULT_SCALE

    @property
    def hw(self) -> tuple[int, int]:
        return self.depth.shape


# ------------------------------------------------------------------------------ validation


def _hw_text(shape: Sequence[int]) -> str:
    return f"{shape[1]}x{shape[0]}"  # W x H, as image sizes are usually written


def check_rgb(rgb: Any, name: str = "rgb") -> np.ndarray:
    """(H, W, 3) uint8 R, G, B or InputError; ``name`` (a file or an argument) is in the message."""
    rgb = np.asarray(rgb)
    if rgb.ndim == 2 or (rgb.ndim == 3 and rgb.shape[-1] == 1):
        raise InputError(f"{name}: grayscale image {rgb.shape}; TDCNet needs a colour image: "
                         f"give the camera's 3-channel RGB frame")
    if rgb.ndim == 3 and rgb.shape[-1] == 4:
        raise InputError(f"{name}: 4-channel image (with alpha) {rgb.shape}; drop the alpha "
                         f"channel and give 3-channel RGB (e.g. cv2.cvtColor(x, "
                         f"cv2.COLOR_BGRA2BGR) before saving)")
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise InputError(f"{name}: shape {rgb.shape}; expected one (H, W, 3) RGB image")
    if rgb.dtype != np.uint8:
        raise InputError(f"{name}: dtype {rgb.dtype}; expected uint8 (8 bits per channel): "
                         f"convert it, e.g. (x / 257).astype(np.uint8) for 16-bit images")
    if min(rgb.shape[:2]) < 1:
        raise InputError(f"{name}: empty image {rgb.shape}")
    return rgb


def check_depth_scale(depth_scale: float, name: str = "depth_scale") -> float:
    """A positive metres-per-unit scale of the form 1/k (k an integer), or InputError."""
    try:
        scale = float(depth_scale)
    except (TypeError, ValueError):
        raise InputError(f"{name} {depth_scale!r}: expected a number of metres per depth unit, "
                         f"e.g. 0.001 for millimetres") from None
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"{name} {depth_scale}: expected a positive number of metres per depth "
                         f"unit, e.g. 0.001 for millimetres")
    if scale > 1:
        raise InputError(f"{name} {scale:g}: this is metres per unit, not units per metre; "
                         f"use {1 / scale:g}")
    try:
        preprocess.units_per_metre(scale)
    except ValueError:
        raise InputError(f"{name} {scale:g}: expected 1/k metres per unit for an integer k "
                         f"(0.001, 0.00025, 0.0001, ...)") from None
    return scale


def _scale_fix(scale: float) -> str:
    return f"depth_scale={scale:g} (CLI: --depth_scale {scale:g})"


def raw_depth_to_metres(depth: Any, depth_scale: float | None, depth_range: tuple[float, float],
                    name: str = "depth") -> tuple[np.ndarray, float]:
    """Raw depth -> ((H, W) float32 metres after the strict range cut, metres per input unit).

    depth: (H, W) or (H, W, 1); integers (not 8-bit) in units of ``depth_scale`` metres, or
    floats in metres (``depth_scale`` None or 1) or in units of ``depth_scale``. Raises InputError
    for NaN/inf, implausible units (median valid depth outside PLAUSIBLE_MEDIAN_M) and frames
    with no depth inside ``depth_range`` (metres).
    """
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim == 3 and depth.shape[-1] in (3, 4):
        raise InputError(f"{name}: {depth.shape[-1]}-channel depth {depth.shape} (a colourised "
                         f"picture?); give the raw single-channel depth (16-bit PNG or .npy)")
    if depth.ndim != 2 or min(depth.shape) < 1:
        raise InputError(f"{name}: shape {depth.shape}; expected one (H, W) depth map")
    is_int = np.issubdtype(depth.dtype, np.integer)
    if depth.dtype.itemsize == 1 or not (is_int or np.issubdtype(depth.dtype, np.floating)):
        raise InputError(f"{name}: dtype {depth.dtype}; raw depth must be 16-bit integers "
                         f"(sensor units) or floats (metres): an 8-bit depth image is a preview, "
                         f"give the sensor's 16-bit depth")
    if not is_int and not np.all(np.isfinite(depth)):
        bad = int(np.sum(~np.isfinite(depth)))
        raise InputError(f"{name}: {bad} NaN/inf pixels; mark missing depth with 0 instead "
                         f"(e.g. np.nan_to_num(depth, nan=0, posinf=0, neginf=0))")
    if depth_scale is None:
        depth_scale = INTEGER_DEFAULT_SCALE if is_int else 1.0
    scale = check_depth_scale(depth_scale)
    positive = depth[depth > 0]
    if positive.size == 0:
        raise InputError(f"{name}: no valid depth (every pixel is 0 or negative); give the "
                         f"sensor's depth frame")
    median = float(np.median(positive.astype(np.float64))) * scale
    if not PLAUSIBLE_MEDIAN_M[0] <= median <= PLAUSIBLE_MEDIAN_M[1]:
        if not is_int and scale == 1.0 and median > PLAUSIBLE_MEDIAN_M[1]:
            fix = (f"float depth is read as metres and this looks like millimetres: pass "
                   f"{_scale_fix(0.001)} or divide it by 1000")
        elif not is_int and median < PLAUSIBLE_MEDIAN_M[0] and median / scale >= 0.1:
            fix = "this float depth looks like metres already: drop the depth scale"
        else:
            fix = ("pass the sensor's metres per unit, e.g. " + _scale_fix(0.001) +
                   " for millimetres, 0.00025 for an L515")
        raise InputError(f"{name}: median depth {median:.4g} m with depth scale {scale:g} is "
                         f"not a plausible RGB-D depth; {fix}")
    metres = preprocess.depth_to_metres(depth, scale, *depth_range)
    if not np.any(metres > 0):
        raise InputError(f"{name}: no depth inside the range [{depth_range[0]:g}, "
                         f"{depth_range[1]:g}] m this checkpoint was trained on (depth scale "
                         f"{scale:g} m per unit); check the depth scale (CLI: --depth_scale)")
    unit = INTEGER_DEFAULT_SCALE if (not is_int and scale == 1.0) else scale
    return metres, unit


def check_mask(mask: Any, hw: tuple[int, int], name: str = "mask") -> np.ndarray:
    """(H, W) bool (non-zero = True; a colour mask is True where any channel is) or InputError."""
    mask = np.asarray(mask)
    if mask.ndim == 3:
        mask = np.any(mask != 0, axis=-1)
    if mask.ndim != 2:
        raise InputError(f"{name}: shape {mask.shape}; expected an (H, W) mask")
    if mask.shape != tuple(hw):
        raise InputError(f"{name}: size {_hw_text(mask.shape)} differs from the frame's "
                         f"{_hw_text(hw)}; give the mask at the frame's resolution")
    return mask != 0


def prepare_frame(rgb: Any, depth: Any, depth_scale: float | None,
                  depth_range: tuple[float, float], mask: Any = None,
                  names: tuple[str, str, str] = ("rgb", "depth", "mask")) -> Frame:
    """Validates one frame and converts its depth to metres (range cut); InputError if bad.

    ``names`` (files or argument names) appear in the messages.
    """
    rgb = check_rgb(rgb, names[0])
    metres, unit = raw_depth_to_metres(depth, depth_scale, depth_range, names[1])
    if metres.shape != rgb.shape[:2]:
        raise InputError(
            f"{names[1]}: size {_hw_text(metres.shape)} differs from {names[0]} "
            f"{_hw_text(rgb.shape)}; give depth registered to the colour image at its "
            f"resolution (e.g. RealSense rs.align to colour)")
    if mask is not None:
        mask = check_mask(mask, metres.shape, names[2])
    return Frame(rgb=rgb, depth=metres, mask=mask, unit=unit)


# ----------------------------------------------------------------------------- the completer


def _data_config(config: Mapping[str, Any], where: str) -> dict:
    data = config.get("data")
    missing = [k for k in ("image_size", "depth_min", "depth_max") if not data or k not in data]
    if missing:
        raise checkpointing.CheckpointError(
            f"{where}: its config has no data.{', data.'.join(missing)}; a checkpoint written by "
            f"tdcnet_jax.convert or train.py stores them")
    return {"image_size": tuple(int(s) for s in data["image_size"]),
            "depth_min": float(data["depth_min"]), "depth_max": float(data["depth_max"]),
            "depth_norm": float(data.get("depth_norm", 1.0))}


# Traces of the jitted forward pass by (model, depth_norm, rgb batch shape): one each if every
# batch shape compiles once.
_TRACES: collections.Counter = collections.Counter()


@functools.lru_cache(maxsize=8)
def _jitted_forward(model, depth_norm: float):
    """One jitted forward pass per (model, depth_norm), shared by every completer that has them
    (flax modules compare by their attributes), so reloading a checkpoint does not recompile."""

    def forward(variables, rgb, depth):
        _TRACES[(model, depth_norm, tuple(rgb.shape))] += 1
        return model.apply(variables, rgb, depth, train=False) * jnp.float32(depth_norm)

    return jax.jit(forward, compiler_options=compiler_options.for_platform())


class DepthCompleter:
    """A TDCNet with the resizing and range rules of the checkpoint it was trained with.

    ``completer(rgb, depth, depth_scale=None, keep_measured=False, mask=None, batch_size=None)``:
      rgb: (H, W, 3) uint8, or (B, H, W, 3), or a list of frames of any sizes.
      depth: (H, W) raw depth (see the module docstring), or (B, H, W), or a list.
      returns: (H, W) / (B, H, W) / a list of float32 metres at each input's resolution.
    """

    def __init__(self, model, variables: Mapping[str, Any], *, image_size: Sequence[int],
                 depth_min: float = 0.0, depth_max: float = 10.0, depth_norm: float = 1.0):
        self.model = model
        self.variables = {"params": variables["params"],
                          "batch_stats": variables.get("batch_stats", {})}
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.depth_range = (float(depth_min), float(depth_max))
        self.depth_norm = float(depth_norm)
        self._forward = _jitted_forward(model, self.depth_norm)

    @classmethod
    def from_checkpoint(cls, path, step: int | None = None) -> DepthCompleter:
        """From a model checkpoint, a ``checkpoints/`` folder or a training workdir."""
        model, variables, config = checkpointing.load(path, step)
        return cls(model, variables, **_data_config(config, str(path)))

    @property
    def traces(self) -> dict[tuple[int, ...], int]:
        """How often the model was traced (compiled) for each (B, h, w, 3) input shape."""
        return {key[2]: n for key, n in _TRACES.items()
                if key[:2] == (self.model, self.depth_norm)}

    def prepare(self, rgb: Any, depth: Any, depth_scale: float | None = None, mask: Any = None,
                *, names: tuple[str, str, str] = ("rgb", "depth", "mask")) -> Frame:
        """``prepare_frame`` with this checkpoint's depth range."""
        return prepare_frame(rgb, depth, depth_scale, self.depth_range, mask, names)

    def model_inputs(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """(h, w, 3) float32 RGB in [0, 1] and (h, w) float32 depth / depth_norm, model size."""
        rgb = preprocess.resize_rgb(frame.rgb, self.image_size) / np.float32(255.0)
        depth = preprocess.resize_nearest(frame.depth, self.image_size)
        return rgb.astype(np.float32), (depth / np.float32(self.depth_norm)).astype(np.float32)

    def predict_model_size(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The jitted model: (B, h, w, 3), (B, h, w) model inputs -> (B, h, w) metres."""
        return np.asarray(self._forward(self.variables, jnp.asarray(rgb), jnp.asarray(depth)))

    def complete(self, frames: Sequence[Frame], batch_size: int | None = None,
                 keep_measured: bool = False) -> list[np.ndarray]:
        """Completed depth, (H, W) float32 metres at each frame's resolution.

        Frames run in batches of ``batch_size`` (default: all at once); a short last batch is
        padded with copies of its last frame, so one compiled shape serves every batch.
        keep_measured: the measured depth replaces the prediction wherever it is valid (inside
        the trained range) and outside the frame's mask. Without a mask that keeps every valid
        pixel, including readings through transparent surfaces: give the objects' mask.
        """
        frames = list(frames)
        if not frames:
            return []
        batch_size = len(frames) if batch_size is None else int(batch_size)
        if batch_size < 1:
            raise ValueError(f"batch_size {batch_size}: expected >= 1")
        outputs = []
        for start in range(0, len(frames), batch_size):
            chunk = frames[start:start + batch_size]
            inputs = [self.model_inputs(f) for f in chunk]
            inputs += [inputs[-1]] * (batch_size - len(chunk))
            pred = self.predict_model_size(np.stack([i[0] for i in inputs]),
                                           np.stack([i[1] for i in inputs]))
            for frame, p in zip(chunk, pred):
                h, w = frame.hw
                out = p if (h, w) == p.shape else cv2.resize(
                    p, (w, h), interpolation=cv2.INTER_LINEAR)
                if keep_measured:
                    keep = frame.depth > 0
                    if frame.mask is not None:
                        keep &= ~frame.mask
                    out = np.where(keep, frame.depth, out)
                outputs.append(np.maximum(out, 0).astype(np.float32))
        return outputs

    def __call__(self, rgb: Any, depth: Any, depth_scale: float | None = None, *,
                 keep_measured: bool = False, mask: Any = None,
                 batch_size: int | None = None):
        """Completed depth in metres at the input resolution (see the class docstring).

        mask: like depth (one (H, W) per frame), True where the prediction must be used; only
        with keep_measured=True.
        """
        if mask is not None and not keep_measured:
            raise ValueError("mask is only used with keep_measured=True (the prediction is "
                             "returned everywhere otherwise)")
        listed = isinstance(rgb, (list, tuple))
        rgb_arr = None if listed else np.asarray(rgb)
        batched = listed or rgb_arr.ndim == 4
        if not batched:
            frame = self.prepare(rgb_arr, depth, depth_scale, mask)
            return self.complete([frame], keep_measured=keep_measured)[0]
        rgbs = list(rgb) if listed else list(rgb_arr)
        depths = list(depth) if isinstance(depth, (list, tuple)) else list(np.asarray(depth))
        masks = [None] * len(rgbs) if mask is None else (
            list(mask) if isinstance(mask, (list, tuple)) else list(np.asarray(mask)))
        if not len(depths) == len(rgbs) == len(masks):
            raise InputError(f"{len(rgbs)} rgb frames but {len(depths)} depth frames"
                             + ("" if mask is None else f" and {len(masks)} masks")
                             + "; give one of each per frame")
        frames = [self.prepare(r, d, depth_scale, m,
                               names=(f"rgb[{i}]", f"depth[{i}]", f"mask[{i}]"))
                  for i, (r, d, m) in enumerate(zip(rgbs, depths, masks))]
        out = self.complete(frames, batch_size, keep_measured)
        return out if listed else np.stack(out)


# ------------------------------------------------------------------------------------ files


def _read_bytes(path: pathlib.Path, what: str) -> bytes:
    if not path.exists():
        raise InputError(f"{path}: no such file; check the {what} path")
    if not path.is_file():
        raise InputError(f"{path}: not a file; give the {what} image file")
    data = path.read_bytes()
    if not data:
        raise InputError(f"{path}: empty file (0 bytes); re-save the {what} frame")
    return data


def read_image(path: pathlib.Path, what: str) -> np.ndarray:
    """Any image OpenCV decodes, unchanged (bit depth and channels kept), or .npy for depth and
    masks. Colour images come back in R, G, B(, A) order."""
    data = _read_bytes(path, what)
    if path.suffix.lower() == ".npy":
        try:
            return np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError):
            raise InputError(f"{path}: not a readable .npy array; save it with "
                             f"np.save(path, array) from a numeric array") from None
    # OpenCV logs its own lines on a corrupt file; the InputError below is the one message.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if image is None:
        raise InputError(f"{path}: not a readable image (corrupt or unsupported format); "
                         f"re-save the {what} as PNG")
    if image.ndim == 3 and image.shape[-1] == 3:
        image = image[..., ::-1]  # OpenCV decodes colour as B, G, R
    elif image.ndim == 3 and image.shape[-1] == 4:
        image = image[..., [2, 1, 0, 3]]
    return np.ascontiguousarray(image)


def parse_intrinsics(text: str) -> np.ndarray:
    """``fx,fy,cx,cy``, or a .npy holding a 3x3 matrix, or a .json holding a 3x3 (or flat 9)
    list or an object with fx, fy, cx, cy -> (3, 3) float64. InputError if unusable."""
    path = pathlib.Path(text)
    if path.suffix.lower() in (".npy", ".json"):
        data = _read_bytes(path, "intrinsics")
        try:
            if path.suffix.lower() == ".npy":
                value = np.load(io.BytesIO(data), allow_pickle=False)
            else:
                value = json.loads(data)
                if isinstance(value, dict):
                    value = [[value["fx"], 0, value["cx"]], [0, value["fy"], value["cy"]],
                             [0, 0, 1]]
            k = np.asarray(value, np.float64)
            if k.size == 9:
                k = k.reshape(3, 3)
        except (ValueError, OSError, EOFError, KeyError, TypeError) as e:
            raise InputError(f"{path}: cannot read intrinsics ({type(e).__name__}: {e}); expected "
                             f"a 3x3 matrix or {{\"fx\", \"fy\", \"cx\", \"cy\"}}") from None
        name = str(path)
    else:
        try:
            fx, fy, cx, cy = (float(v) for v in text.split(","))
        except ValueError:
            raise InputError(f"--intrinsics {text!r}: expected fx,fy,cx,cy (pixels) or a "
                             f".npy/.json file with a 3x3 camera matrix") from None
        k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
        name = "--intrinsics"
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0 or (
            not np.allclose(k[2], (0, 0, 1))):
        raise InputError(f"{name}: {k.tolist() if k.size <= 9 else k.shape} is not a camera "
                         f"matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return k


def check_intrinsics(k: np.ndarray, hw: tuple[int, int], frame_name: str) -> None:
    """The principal point must lie inside the frame: K belongs to this resolution."""
    cx, cy = k[0, 2], k[1, 2]
    if not (0 <= cx <= hw[1] and 0 <= cy <= hw[0]):
        raise InputError(f"intrinsics: principal point ({cx:g}, {cy:g}) lies outside the "
                         f"{_hw_text(hw)} frame {frame_name}; give K for this resolution "
                         f"(scale fx, cx by W/W0 and fy, cy by H/H0)")


def write_ply(path: pathlib.Path, depth: np.ndarray, rgb: np.ndarray, k: np.ndarray) -> int:
    """Binary PLY of the pixels with depth > 0: x, y, z float32 metres, red, green, blue uchar.

    Back-projection of tdcnet_jax.geometry: X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z
    with 0-based integer pixel coordinates. Returns the number of points.
    """
    from tdcnet_jax import geometry  # noqa: PLC0415

    points = np.asarray(geometry.backproject(jnp.asarray(depth[None]),
                                             jnp.asarray(k[None], jnp.float32)))[0]
    valid = depth > 0
    vertices = np.empty(int(valid.sum()), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                 ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, axis in enumerate("xyz"):
        vertices[axis] = points[..., i][valid]
    for i, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = rgb[..., i][valid]
    header = ("ply\nformat binary_little_endian 1.0\n"
              "comment tdcnet_jax completed depth; metres, camera frame x right, y down, z ahead\n"
              f"element vertex {len(vertices)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())
    return len(vertices)


# -------------------------------------------------------------------------------------- CLI


@dataclasses.dataclass(frozen=True)
class Job:
    """The files of one frame: inputs and the outputs it will write."""

    rgb: pathlib.Path
    depth: pathlib.Path
    mask: pathlib.Path | None
    out: pathlib.Path

    @property
    def preview(self) -> pathlib.Path:
        return self.out.with_name(self.out.stem + PREVIEW_SUFFIX)

    @property
    def ply(self) -> pathlib.Path:
        return self.out.with_suffix(".ply")


def _by_stem(folder: pathlib.Path, suffixes: tuple[str, ...], what: str) -> dict:
    files = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in suffixes:
            if p.stem in files:
                raise InputError(f"{p}: two {what} files named {p.stem!r} ({files[p.stem].name}, "
                                 f"{p.name}); keep one per frame")
            files[p.stem] = p
    if not files:
        raise InputError(f"{folder}: no {what} files ({', '.join(suffixes)}); check the folder")
    return files


def plan_jobs(rgb: str, depth: str, out: str, mask: str | None) -> list[Job]:
    """The frames to process: one file each, or folders paired by file stem."""
    rgb_p, depth_p, out_p = pathlib.Path(rgb), pathlib.Path(depth), pathlib.Path(out)
    mask_p = pathlib.Path(mask) if mask else None
    for p, what in ((rgb_p, "--rgb"), (depth_p, "--depth"), (mask_p, "--mask")):
        if p is not None and not p.exists():
            raise InputError(f"{p}: no such file or folder; check the {what} path")
    if rgb_p.is_dir() != depth_p.is_dir() or (mask_p is not None
                                              and mask_p.is_dir() != rgb_p.is_dir()):
        raise InputError(f"{rgb_p}, {depth_p}: give --rgb, --depth (and --mask) either all as "
                         f"files or all as folders")
    if not rgb_p.is_dir():
        if out_p.is_dir():
            out_p = out_p / (rgb_p.stem + ".png")
        elif out_p.suffix.lower() != ".png":
            raise InputError(f"{out_p}: the output must be a .png file (or an existing folder)")
        if not out_p.parent.is_dir():
            raise InputError(f"{out_p}: folder {out_p.parent} does not exist; create it first")
        return [Job(rgb_p, depth_p, mask_p, out_p)]
    if out_p.exists() and not out_p.is_dir():
        raise InputError(f"{out_p}: exists and is not a folder; with --rgb and --depth folders "
                         f"--out is a folder")
    rgbs = _by_stem(rgb_p, RGB_SUFFIXES, "rgb")
    depths = _by_stem(depth_p, DEPTH_SUFFIXES, "depth")
    masks = _by_stem(mask_p, MASK_SUFFIXES, "mask") if mask_p is not None else {}
    for stem, p in list(rgbs.items()) + list(masks.items()):
        if stem not in depths:
            raise InputError(f"{p}: no depth file {stem}.* in {depth_p}; frames are paired by "
                             f"file name")
    for stem, p in depths.items():
        if stem not in rgbs:
            raise InputError(f"{p}: no rgb file {stem}.* in {rgb_p}; frames are paired by "
                             f"file name")
    if mask_p is not None:
        for stem, p in rgbs.items():
            if stem not in masks:
                raise InputError(f"{p}: no mask file {stem}.* in {mask_p}; give one per frame")
    return [Job(rgbs[s], depths[s], masks.get(s), out_p / f"{s}.png") for s in rgbs]


def check_outputs(jobs: Sequence[Job], with_ply: bool) -> None:
    """No output may overwrite an input or another frame's output."""
    inputs = {p.resolve() for j in jobs for p in (j.rgb, j.depth, j.mask) if p is not None}
    seen = set()
    for job in jobs:
        for p in (job.out, job.preview) + ((job.ply,) if with_ply else ()):
            r = p.resolve()
            if r in inputs:
                raise InputError(f"{p}: this output would overwrite an input file; choose "
                                 f"another --out")
            if r in seen:
                raise InputError(f"{p}: two frames would write this file; rename one frame")
            seen.add(r)


def load_frame(job: Job, depth_scale: float | None, depth_range: tuple[float, float]) -> Frame:
    """Reads and validates one job's files (InputError naming the file if bad)."""
    rgb = read_image(job.rgb, "rgb")
    depth = read_image(job.depth, "depth")
    mask = read_image(job.mask, "mask") if job.mask is not None else None
    return prepare_frame(rgb, depth, depth_scale, depth_range, mask,
                         (str(job.rgb), str(job.depth), str(job.mask)))


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m tdcnet_jax.predict",
        description="Complete the depth of RGB-D frames with a TDCNet checkpoint. Writes the "
                    "completed depth as a 16-bit PNG in the input's units (mm for float-metre "
                    "input), a colourised preview beside it and, with --intrinsics, a .ply.")
    parser.add_argument("--ckpt", required=True,
                        help="model checkpoint, checkpoints/ folder or training workdir")
    parser.add_argument("--step", type=int, default=None, help="training step (default latest)")
    parser.add_argument("--rgb", required=True, help="colour image (8-bit, 3 channels) or folder")
    parser.add_argument("--depth", required=True,
                        help="raw depth registered to the colour image: 16-bit PNG in sensor "
                             "units, or .npy (integers in sensor units or floats in metres), or "
                             "a folder of them (paired with --rgb by file name)")
    parser.add_argument("--out", required=True, help="output .png (or a folder for folders)")
    parser.add_argument("--depth_scale", type=float, default=None,
                        help="metres per depth unit (RealSense get_depth_scale()): 0.001 for mm "
                             "(D435, default for integer depth), 0.00025 for an L515; float "
                             "depth is read as metres unless given")
    parser.add_argument("--intrinsics", default=None,
                        help="fx,fy,cx,cy in pixels at the frames' resolution, or a .npy/.json "
                             "with a 3x3 camera matrix: also write a .ply point cloud")
    parser.add_argument("--keep_measured", action="store_true",
                        help="keep the measured depth where it is valid (and outside --mask)")
    parser.add_argument("--mask", default=None,
                        help="with --keep_measured: image (or folder) non-zero where the "
                             "prediction must be used, e.g. the transparent objects")
    parser.add_argument("--batch_size", type=int, default=1, help="frames per model call")
    parser.add_argument("--preview_range", default=None,
                        help="MIN,MAX metres of the preview colours (default: per frame, the "
                             "2nd-98th percentiles of the completed depth)")
    args = parser.parse_args(argv)
    if args.mask and not args.keep_measured:
        parser.error("--mask is only used with --keep_measured")
    if args.batch_size < 1:
        parser.error(f"--batch_size {args.batch_size}: expected >= 1")
    return args


def _preview_range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--preview_range {text!r}: expected MIN,MAX in metres") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise InputError(f"--preview_range {text!r}: expected finite MIN < MAX in metres")
    return lo, hi


def write_outputs(job: Job, frame: Frame, completed: np.ndarray, k: np.ndarray | None,
                  preview_range: tuple[float, float] | None) -> None:
    visualize.write_png(job.out, preprocess.metres_to_units(completed, frame.unit))
    lo, hi = preview_range or visualize.depth_range(completed)
    visualize.write_png(job.preview, visualize.side_by_side(
        frame.rgb, visualize.colorize_depth(frame.depth, lo, hi),
        visualize.colorize_depth(completed, lo, hi)))
    if k is not None:
        write_ply(job.ply, completed, frame.rgb, k)


def run(args: argparse.Namespace) -> None:
    """Validates every input, then completes and writes every frame (InputError on bad input)."""
    data = _data_config(checkpointing.load_config(args.ckpt, args.step), args.ckpt)
    if args.depth_scale is not None:
        check_depth_scale(args.depth_scale, "--depth_scale")
    preview_range = _preview_range(args.preview_range)
    k = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    jobs = plan_jobs(args.rgb, args.depth, args.out, args.mask)
    check_outputs(jobs, k is not None)
    depth_range = (data["depth_min"], data["depth_max"])
    for job in jobs:  # every frame is read and checked before anything is written
        frame = load_frame(job, args.depth_scale, depth_range)
        if k is not None:
            check_intrinsics(k, frame.hw, str(job.rgb))

    completer = DepthCompleter.from_checkpoint(args.ckpt, args.step)
    jobs[0].out.parent.mkdir(parents=True, exist_ok=True)
    for start in range(0, len(jobs), args.batch_size):
        chunk = jobs[start:start + args.batch_size]
        frames = [load_frame(job, args.depth_scale, depth_range) for job in chunk]
        completed = completer.complete(frames, args.batch_size, args.keep_measured)
        for job, frame, depth in zip(chunk, frames, completed):
            write_outputs(job, frame, depth, k, preview_range)
            print(f"{job.out}  ({_hw_text(frame.hw)}, completed depth "
                  f"{float(depth.min()):.3f}-{float(depth.max()):.3f} m)")


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI; returns the exit status (2 on bad input, with one line on stderr)."""
    args = parse_args(argv)
    host_memory.retain_freed_memory()
    try:
        run(args)
    except (InputError, checkpointing.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
