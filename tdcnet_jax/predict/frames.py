"""Checks and conversions of one user RGB-D frame, before the model sees it.

What a frame must be (``DepthCompleter`` and the predict CLI both call these):

- ``rgb``: (H, W, 3) uint8, any size, in R, G, B order or with ``color_order="bgr"`` in B, G, R
  order (RealSense ``bgr8``, ``cv2.imread``).
- ``depth``: (H, W) raw depth of the same camera, registered to the colour image (e.g.
  RealSense ``align`` to colour), in the sensor's units: integers (uint16 PNG) times
  ``depth_scale`` metres per unit (RealSense's ``get_depth_scale()`` convention: 0.001 =
  millimetres, a D435; 0.00025 = quarter millimetres, an L515; 0.0001, a D405; a RealSense
  model name such as ``"d405"`` is accepted too), or floats in metres. ``depth_scale=None``
  means 0.001 for integer depth and 1 (metres) for float depth. 0, NaN and inf = missing (NaN
  and inf are counted in ``Frame.nonfinite``, as ROS REP 118 and the official code treat them).
  EXR files are read through the project's OpenEXR reader (the ``R`` channel).
- ``mask`` (optional): (H, W), non-zero where the prediction must be used.

Bad input raises ``InputError`` with one line naming the array or file and the fix: RGB and
depth of different sizes, 4-channel or grayscale RGB, 8-bit or multi-channel depth, float depth
that is plainly millimetres (or a depth scale that puts the median depth outside [2 cm, 50 m]),
depth with no pixel in the trained range, empty, unreadable or missing files, intrinsics that do
not fit the frame.
"""

from __future__ import annotations

import dataclasses
import io
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from tdcnet_jax.data import camera, preprocess
from tdcnet_jax.data.preprocess import cv2  # imported there with the EXR codec enabled
from tdcnet_jax.errors import UserError

INTEGER_DEFAULT_SCALE = 0.001  # metres per unit assumed for integer depth without a scale
# The median valid depth (metres) of a real RGB-D frame lies in this range; outside it the
# units are wrong (e.g. float millimetres read as metres gives a median of hundreds of metres).
PLAUSIBLE_MEDIAN_M = (0.02, 50.0)
RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy", ".exr")
MASK_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".npy")


class InputError(UserError):
    """Bad user input; the message is one line naming the file (or array) and the fix."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """One validated frame at its own resolution.

    rgb: (H, W, 3) uint8 R, G, B. depth: (H, W) float32 metres after the range cut, 0 = missing.
    mask: (H, W) bool or None, True = use the prediction even where depth is measured.
    unit: metres per unit of the depth the user gave (0.001 for float-metre input: the unit the
    CLI writes). scale: the metres per unit the depth was read with (1 for float metres).
    nonfinite: how many NaN/inf depth pixels were read as missing.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray | None = None
    unit: float = INTEGER_DEFAULT_SCALE
    scale: float = INTEGER_DEFAULT_SCALE
    nonfinite: int = 0

    @property
    def hw(self) -> tuple[int, int]:
        return self.depth.shape

    @property
    def nbytes(self) -> int:
        return self.rgb.nbytes + self.depth.nbytes + (0 if self.mask is None else
                                                      self.mask.nbytes)


# ------------------------------------------------------------------------------ validation


def hw_text(shape: Sequence[int]) -> str:
    return f"{shape[1]}x{shape[0]}"  # W x H, as image sizes are usually written


def check_rgb(rgb: Any, name: str = "rgb", color_order: str = "rgb") -> np.ndarray:
    """(H, W, 3) uint8 in ``color_order`` ("rgb" | "bgr") -> R, G, B, or InputError; ``name``
    (a file or an argument) is in the message."""
    if color_order not in camera.COLOR_ORDERS:
        raise InputError(f"color_order {color_order!r}: expected one of {camera.COLOR_ORDERS}")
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
    return camera.to_rgb(rgb, color_order)


def check_depth_scale(depth_scale: float | str, name: str = "depth_scale") -> float:
    """A positive metres-per-unit scale of the form 1/k (k an integer), or a RealSense model
    name (``camera.REALSENSE_DEPTH_SCALES``), -> metres per unit, or InputError."""
    try:
        scale = camera.parse_depth_scale(depth_scale, name)
    except camera.CameraError as e:
        raise InputError(str(e)) from None
    try:
        preprocess.units_per_metre(scale)
    except ValueError:
        raise InputError(f"{name} {scale:g}: expected 1/k metres per unit for an integer k "
                         f"(0.001, 0.00025, 0.0001, ...)") from None
    return scale


def _scale_fix(scale: float) -> str:
    return f"depth_scale={scale:g} (CLI: --depth_scale {scale:g})"


def raw_depth_to_metres(depth: Any, depth_scale: float | None, depth_range: tuple[float, float],
                        name: str = "depth", scale_from: str = "the depth scale"
                        ) -> tuple[np.ndarray, float, float, int]:
    """Raw depth -> ((H, W) float32 metres after the strict range cut, metres per input unit
    for writing, the scale it was read with, the number of NaN/inf pixels read as missing).

    depth: (H, W) or (H, W, 1); integers (not 8-bit) in units of ``depth_scale`` metres, or
    floats in metres (``depth_scale`` None or 1) or in units of ``depth_scale``; NaN/inf =
    missing. Raises InputError for implausible units (median valid depth outside
    PLAUSIBLE_MEDIAN_M) and frames with no depth inside ``depth_range`` (metres).
    ``scale_from`` names where a given ``depth_scale`` was stated (the fix may be to drop it).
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
    depth, nonfinite = camera.missing_to_zero(depth)
    if depth_scale is None:
        depth_scale = INTEGER_DEFAULT_SCALE if is_int else 1.0
    scale = check_depth_scale(depth_scale)
    positive = depth[depth > 0]
    if positive.size == 0:
        raise InputError(f"{name}: no valid depth (every pixel is 0, negative, NaN or inf); "
                         f"give the sensor's depth frame")
    median = float(np.median(positive.astype(np.float64))) * scale
    if not PLAUSIBLE_MEDIAN_M[0] <= median <= PLAUSIBLE_MEDIAN_M[1]:
        if not is_int and scale == 1.0 and median > PLAUSIBLE_MEDIAN_M[1]:
            fix = (f"float depth is read as metres and this looks like millimetres: pass "
                   f"{_scale_fix(0.001)} or divide it by 1000")
        elif not is_int and median < PLAUSIBLE_MEDIAN_M[0] and median / scale >= 0.1:
            fix = (f"this float depth looks like metres already: drop {scale_from} (float "
                   f"depth is read as metres without one)")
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
    return metres, unit, scale, nonfinite


def check_mask(mask: Any, hw: tuple[int, int], name: str = "mask") -> np.ndarray:
    """(H, W) bool (non-zero = True; a colour mask is True where any channel is) or InputError."""
    mask = np.asarray(mask)
    if mask.ndim == 3:
        mask = np.any(mask != 0, axis=-1)
    if mask.ndim != 2:
        raise InputError(f"{name}: shape {mask.shape}; expected an (H, W) mask")
    if mask.shape != tuple(hw):
        raise InputError(f"{name}: size {hw_text(mask.shape)} differs from the frame's "
                         f"{hw_text(hw)}; give the mask at the frame's resolution")
    return mask != 0


def prepare_frame(rgb: Any, depth: Any, depth_scale: float | None,
                  depth_range: tuple[float, float], mask: Any = None,
                  names: tuple[str, str, str] = ("rgb", "depth", "mask"),
                  color_order: str = "rgb", scale_from: str = "the depth scale") -> Frame:
    """Validates one frame and converts its depth to metres (range cut); InputError if bad.

    ``names`` (files or argument names) and ``scale_from`` (where ``depth_scale`` was stated)
    appear in the messages.
    """
    rgb = check_rgb(rgb, names[0], color_order)
    metres, unit, scale, nonfinite = raw_depth_to_metres(depth, depth_scale, depth_range,
                                                         names[1], scale_from)
    if metres.shape != rgb.shape[:2]:
        raise InputError(
            f"{names[1]}: size {hw_text(metres.shape)} differs from {names[0]} "
            f"{hw_text(rgb.shape)}; give depth registered to the colour image at its "
            f"resolution (e.g. RealSense rs.align to colour)")
    if mask is not None:
        mask = check_mask(mask, metres.shape, names[2])
    return Frame(rgb=rgb, depth=metres, mask=mask, unit=unit, scale=scale, nonfinite=nonfinite)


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
    masks, or .exr (its ``R`` channel) for depth. Colour images come back in R, G, B(, A)
    order (as the file stores them)."""
    data = _read_bytes(path, what)
    if path.suffix.lower() == ".exr":
        try:
            return camera.read_exr_depth(path)
        except (camera.CameraError, ImportError) as e:
            raise InputError(str(e).splitlines()[0]) from None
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


def parse_camera(text: str) -> camera.Camera:
    """``--intrinsics``: ``fx,fy,cx,cy``; a .npy holding a 3x3 matrix; or a .json / .yaml camera
    file in any form ``tdcnet_jax.camera`` reads (fx, fy, cx, cy; pyrealsense2's fx, fy, ppx,
    ppy, width, height; a ROS CameraInfo's K / k or camera_matrix.data; Open3D's column-major
    intrinsic_matrix; a 3x3 list), optionally with ``depth_scale``, ``name`` and the image size
    (``fit_intrinsics`` scales K to the frames). InputError if unusable."""
    path = pathlib.Path(text)
    suffix = path.suffix.lower()
    if suffix in (".json", ".yaml", ".yml"):
        _read_bytes(path, "intrinsics")
        try:
            content = camera.read_structured(path)
            if isinstance(content, (list, tuple)):
                return camera.Camera(k=camera.intrinsics_from_mapping(content, str(path))[0],
                                     source=str(path))
            return camera.camera_from_mapping(content, str(path))
        except camera.CameraError as e:
            raise InputError(str(e)) from None
    if suffix == ".npy":
        data = _read_bytes(path, "intrinsics")
        try:
            value = np.load(io.BytesIO(data), allow_pickle=False)
            return camera.Camera(k=camera.intrinsics_from_mapping(
                np.asarray(value, np.float64), str(path))[0], source=str(path))
        except (ValueError, OSError, EOFError) as e:
            raise InputError(f"{path}: cannot read intrinsics ({e}); expected a 3x3 camera "
                             f"matrix") from None
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--intrinsics {text!r}: expected fx,fy,cx,cy (pixels) or a .npy / "
                         f".json / .yaml camera file") from None
    try:
        return camera.Camera(k=camera.intrinsics_from_mapping(
            {"fx": fx, "fy": fy, "cx": cx, "cy": cy}, "--intrinsics")[0])
    except camera.CameraError as e:
        raise InputError(str(e)) from None


def parse_intrinsics(text: str) -> np.ndarray:
    """The (3, 3) K of ``parse_camera(text)``."""
    return parse_camera(text).k


def fit_intrinsics(cam: camera.Camera, hw: tuple[int, int], frame_name: str
                   ) -> tuple[np.ndarray, str | None]:
    """``camera.fit_intrinsics`` (K for the (H, W) frame, and a note when it was scaled), then
    :func:`check_intrinsics`; InputError naming the camera file and both sizes if unusable."""
    try:
        k, note = camera.fit_intrinsics(cam, hw, frame_name)
    except camera.CameraError as e:
        raise InputError(str(e)) from None
    check_intrinsics(k, hw, frame_name)
    return k, note


def check_intrinsics(k: np.ndarray, hw: tuple[int, int], frame_name: str) -> None:
    """The principal point must lie inside the frame: K belongs to this resolution."""
    cx, cy = k[0, 2], k[1, 2]
    if not (0 <= cx <= hw[1] and 0 <= cy <= hw[0]):
        raise InputError(f"intrinsics: principal point ({cx:g}, {cy:g}) lies outside the "
                         f"{hw_text(hw)} frame {frame_name}; give K for this resolution "
                         f"(scale fx, cx by W/W0 and fy, cy by H/H0)")


def model_inputs(frame: Frame, image_size: Sequence[int], depth_norm: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 3) float32 RGB in [0, 1] and (h, w) float32 depth / depth_norm at the model's
    ``image_size``: RGB bilinear, depth nearest (``preprocess``), as in training."""
    hw = (int(image_size[0]), int(image_size[1]))
    rgb = preprocess.resize_rgb(frame.rgb, hw) / np.float32(255.0)
    depth = preprocess.resize_nearest(frame.depth, hw)
    return rgb.astype(np.float32), (depth / np.float32(depth_norm)).astype(np.float32)
