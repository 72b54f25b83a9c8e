"""Camera conventions: intrinsics files, depth scales, colour order, missing depth, point clouds.

What RGB-D cameras, their SDKs and ROS give, turned into what the model and the datasets use:

- Intrinsics (:func:`intrinsics_from_mapping`, :func:`read_camera_file`) -> (3, 3) K in pixels,
  from any of: ``fx, fy, cx, cy``; pyrealsense2's ``rs.intrinsics`` fields ``fx, fy, ppx, ppy,
  width, height``; a ROS ``sensor_msgs/CameraInfo`` as a dict or YAML (``K`` in ROS 1, ``k`` in
  ROS 2, or ``camera_matrix: {data: [...]}`` of camera_calibration's YAML, with
  ``image_width``/``image_height`` or ``width``/``height``; ``xres``/``yres`` elsewhere); Open3D's
  ``PinholeCameraIntrinsic`` JSON (``intrinsic_matrix``, 9 numbers in column-major order, with
  ``width``, ``height``); or a 3x3 (or flat row-major 9) list.
- Depth scale (:func:`parse_depth_scale`): metres per depth unit, a number or a RealSense model
  name (``REALSENSE_DEPTH_SCALES``: the default ``get_depth_scale()`` of each model). A camera
  file's ``depth_scale`` (or ``depth_units``) is a scale the user states and applies to any depth;
  a RealSense model in its ``name`` / ``camera_name`` only implies the unit of integer depth
  (:meth:`Camera.scale_of`): float depth is metres unless a scale is stated.
- Image size (:func:`fit_intrinsics`): K at a camera file's ``width``/``height`` is scaled to a
  frame of another size with the same aspect ratio (with a one-line note), refused otherwise.
- Colour order (:func:`to_rgb`): ``"rgb"`` or ``"bgr"`` (RealSense ``bgr8``, ``cv2.imread``).
- Missing depth (:func:`missing_to_zero`): NaN and inf are "no measurement" (ROS REP 118), as 0
  is; they become 0 and are counted.
- EXR depth (:func:`read_exr_depth`): the ``R`` channel (ClearGrasp's 3-channel EXRs), float
  metres, through the project's OpenEXR reader.
- Upsampling a low-resolution depth to the frame (:func:`upsample_depth`): ``nearest`` or
  ``edge_aware`` give every output pixel a depth that one input pixel has near a depth edge,
  so a point cloud gets no "flying pixels" between an object and what is behind it;
  ``bilinear`` blends across edges.
- :func:`point_cloud`: depth + colour + K -> (N, 3) metres (camera frame: x right, y down,
  z forward; 0-based pixel coordinates, as ``tdcnet_jax.objective.geometry``) and (N, 3) colours.

Errors are ``CameraError`` (a ValueError) with one line naming the file or key.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from tdcnet_jax.data import files
from tdcnet_jax.errors import UserError

# Metres per depth unit of each RealSense model's depth stream by default (get_depth_scale()).
REALSENSE_DEPTH_SCALES = {
    "d400": 0.001, "d415": 0.001, "d435": 0.001, "d435i": 0.001, "d455": 0.001, "d457": 0.001,
    "d405": 0.0001, "l515": 0.00025,
}
# Keys of a camera file that state its depth scale (RealSense's option is "depth units").
SCALE_KEYS = ("depth_scale", "depth_units")
# A camera file's image size and a frame's may differ by this relative aspect ratio and still be
# one stream at two resolutions (K is then scaled).
ASPECT_TOLERANCE = 0.01
COLOR_ORDERS = ("rgb", "bgr")
UPSAMPLING = ("nearest", "edge_aware", "bilinear")
# Edge-aware upsampling treats neighbouring depths as one surface when they differ by less than
# this fraction of their depth.
EDGE_RELATIVE_JUMP = 0.03


class CameraError(UserError):
    """Unusable camera data; the message is one line naming the file or key and what was
    expected."""


@dataclasses.dataclass(frozen=True)
class Camera:
    """One camera's description: k (3, 3) float64 pixels at ``size``; size (width, height) or
    None when the source does not say; depth_scale: metres per unit the source states, or None;
    name (e.g. "D435"); model_scale: the default scale of the RealSense model ``name`` names
    (integer depth only), or None; source: the file it came from and scale_key: the key that
    stated depth_scale, for messages."""

    k: np.ndarray
    size: tuple[int, int] | None = None
    depth_scale: float | None = None
    name: str = ""
    model_scale: float | None = None
    source: str = ""
    scale_key: str = "depth_scale"

    def scale_of(self, integer: bool) -> float | None:
        """Metres per unit of depth of this kind: the stated scale; else, for integer depth, the
        model's; None = the reader's default (float depth: metres)."""
        if self.depth_scale is not None:
            return self.depth_scale
        return self.model_scale if integer else None

    def scale_origin(self, integer: bool) -> str:
        """Where ``scale_of(integer)`` comes from, e.g. "depth_scale in cam.yaml"."""
        if self.depth_scale is not None:
            return f"{self.scale_key} in {self.source or 'the camera file'}"
        if integer and self.model_scale is not None:
            return f"the {self.name} default, camera name in {self.source or 'the camera file'}"
        return ""


# ------------------------------------------------------------------------------ depth scale


def parse_depth_scale(value: Any, name: str = "depth_scale") -> float:
    """A number of metres per unit (0 < s <= 1), or a RealSense model name -> metres per unit."""
    if isinstance(value, str):
        key = value.strip().lower()
        if key in REALSENSE_DEPTH_SCALES:
            return REALSENSE_DEPTH_SCALES[key]
        try:
            value = float(key)
        except ValueError:
            raise CameraError(f"{name} {value!r}: expected metres per depth unit (e.g. 0.001) or "
                              f"a RealSense model ({', '.join(sorted(REALSENSE_DEPTH_SCALES))})"
                              ) from None
    try:
        scale = float(value)
    except (TypeError, ValueError):
        raise CameraError(f"{name} {value!r}: expected a number of metres per depth unit") from None
    if not np.isfinite(scale) or scale <= 0:
        raise CameraError(f"{name} {value!r}: expected a positive number of metres per unit")
    if scale > 1:
        raise CameraError(f"{name} {scale:g}: this is metres per unit, not units per metre; use "
                          f"{1 / scale:g}")
    return scale


def model_depth_scale(name: str) -> float | None:
    """The default scale of the RealSense model a camera name names ("D435", "Intel RealSense
    D435I", "d405_camera"), or None."""
    for token in re.split(r"[^a-z0-9]+", name.strip().lower()):
        if token in REALSENSE_DEPTH_SCALES:
            return REALSENSE_DEPTH_SCALES[token]
    return None


def depth_scale_name(scale: float) -> str:
    """The RealSense models whose default depth scale is ``scale`` (for messages), or ""."""
    names = [k.upper() for k, v in REALSENSE_DEPTH_SCALES.items() if np.isclose(v, scale)]
    return "/".join(names)


# ------------------------------------------------------------------------------- intrinsics


def _matrix(value: Any, key: str, where: str, column_major: bool = False) -> np.ndarray:
    try:
        k = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: {key} is not a list of numbers") from None
    if k.size != 9:
        raise CameraError(f"{where}: {key} has {k.size} numbers; expected 9 (a 3x3 matrix)")
    k = k.reshape(3, 3)
    return k.T if column_major else k


def _size(d: Mapping[str, Any], where: str) -> tuple[int, int] | None:
    for wk, hk in (("width", "height"), ("image_width", "image_height"), ("xres", "yres")):
        if wk in d and hk in d:
            try:
                w, h = int(d[wk]), int(d[hk])
            except (TypeError, ValueError):
                raise CameraError(f"{where}: {wk}/{hk} are not integers") from None
            if w < 1 or h < 1:
                raise CameraError(f"{where}: image size {w}x{h} is empty")
            return w, h
    return None


def check_matrix(k: np.ndarray, where: str) -> np.ndarray:
    """K must be [[fx, 0 or skew, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0."""
    if (k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0
            or not np.allclose(k[2], (0, 0, 1)) or abs(k[1, 0]) > 1e-9):
        raise CameraError(f"{where}: {np.round(k, 4).tolist()} is not a camera matrix "
                          f"[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return k


def intrinsics_from_mapping(d: Any, where: str = "intrinsics") -> tuple[np.ndarray,
                                                                        tuple[int, int] | None]:
    """Any supported description (see the module docstring) -> (K (3, 3), (width, height) or
    None). ``where`` names the source in errors."""
    if isinstance(d, (list, tuple, np.ndarray)):
        return check_matrix(_matrix(d, "matrix", where), where), None
    if not isinstance(d, Mapping):
        raise CameraError(f"{where}: expected a mapping of camera parameters or a 3x3 matrix, "
                          f"got {type(d).__name__}")
    size = _size(d, where)
    if "intrinsic_matrix" in d:  # Open3D PinholeCameraIntrinsic: column-major
        k = _matrix(d["intrinsic_matrix"], "intrinsic_matrix", where, column_major=True)
    elif "camera_matrix" in d:  # camera_calibration YAML
        cm = d["camera_matrix"]
        data = cm.get("data") if isinstance(cm, Mapping) else cm
        k = _matrix(data, "camera_matrix.data", where)
    elif "K" in d or "k" in d:  # sensor_msgs/CameraInfo (ROS 1: K, ROS 2: k)
        key = "K" if "K" in d else "k"
        k = _matrix(d[key], key, where)
    elif {"fx", "fy"} <= set(d) and ({"ppx", "ppy"} <= set(d) or {"cx", "cy"} <= set(d)):
        cx, cy = ("ppx", "ppy") if "ppx" in d else ("cx", "cy")
        try:
            fx, fy, px, py = (float(d[key]) for key in ("fx", "fy", cx, cy))
        except (TypeError, ValueError):
            raise CameraError(f"{where}: fx, fy, {cx}, {cy} must be numbers") from None
        k = np.array([[fx, 0, px], [0, fy, py], [0, 0, 1]], np.float64)
    else:
        raise CameraError(
            f"{where}: no intrinsics found (keys {sorted(map(str, d))}); expected fx, fy, cx, cy "
            f"or fx, fy, ppx, ppy (pyrealsense2), K / k (CameraInfo), camera_matrix.data "
            f"(ROS YAML) or intrinsic_matrix (Open3D)")
    return check_matrix(k, where), size


def read_structured(path: str | os.PathLike) -> Any:
    """A .json or .yaml/.yml file -> its content (CameraError naming the file if unreadable)."""
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CameraError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CameraError(f"{path}: cannot be read ({e})") from None
    if path.suffix.lower() == ".json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise CameraError(f"{path}: not valid JSON ({e})") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml  # noqa: PLC0415

        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise CameraError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    raise CameraError(f"{path}: expected a .json, .yaml or .yml camera file")


def camera_from_mapping(d: Any, where: str) -> Camera:
    """A camera description: the intrinsics (any supported form, at the top level or under
    ``intrinsics``), an optional stated scale (``depth_scale`` or ``depth_units``: a number or a
    RealSense name) and ``name`` / ``camera_name`` (a RealSense model there implies the scale of
    integer depth only)."""
    if not isinstance(d, Mapping):
        raise CameraError(f"{where}: expected a mapping with the camera's intrinsics")
    inner = d.get("intrinsics", d)
    k, size = intrinsics_from_mapping(inner, where)
    if size is None and isinstance(inner, Mapping) and inner is not d:
        size = _size(d, where)
    stated = {key: parse_depth_scale(d[key], f"{where}: {key}") for key in SCALE_KEYS
              if d.get(key) is not None}
    if len(set(stated.values())) > 1:
        raise CameraError(f"{where}: depth_scale {stated['depth_scale']:g} and depth_units "
                          f"{stated['depth_units']:g} differ; keep one")
    key = next(iter(stated), "depth_scale")
    name = str(d.get("name", d.get("camera_name", "")) or "")
    return Camera(k=k, size=size, depth_scale=stated.get(key), name=name,
                  model_scale=model_depth_scale(name), source=where, scale_key=key)


def read_camera_file(path: str | os.PathLike) -> Camera:
    """A camera .json / .yaml file (see :func:`camera_from_mapping`) -> Camera."""
    return camera_from_mapping(read_structured(path), str(path))


def scale_intrinsics(k: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]):
    """K of a (width, height) image resized to ``to_size`` (width, height): fx, cx by W1/W0 and
    fy, cy by H1/H0."""
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    return np.diag([sx, sy, 1.0]) @ np.asarray(k, np.float64)


def fit_intrinsics(cam: Camera, hw: tuple[int, int], frame: str = "the frame"
                   ) -> tuple[np.ndarray, str | None]:
    """K (3, 3) for a frame of (H, W) = ``hw``, and a one-line note when K had to be scaled.

    A camera without a size, or of the frame's size: its K. Another size of the same aspect
    ratio (within ASPECT_TOLERANCE): K scaled to the frame (:func:`scale_intrinsics`) and a
    note. Another aspect ratio: CameraError naming the camera file, its size and the frame's.
    """
    h, w = int(hw[0]), int(hw[1])
    if cam.size is None or tuple(cam.size) == (w, h):
        return cam.k, None
    w0, h0 = cam.size
    where = cam.source or "camera"
    if abs((w / h) / (w0 / h0) - 1) > ASPECT_TOLERANCE:
        raise CameraError(
            f"{where}: intrinsics for {w0}x{h0} images (aspect {w0 / h0:.4g}), but {frame} is "
            f"{w}x{h} (aspect {w / h:.4g}); a calibration scales only to a size of the same "
            f"aspect: give the camera file of the {w}x{h} stream")
    k = scale_intrinsics(cam.k, (w0, h0), (w, h))
    note = (f"{where}: intrinsics for {w0}x{h0} images scaled to the {w}x{h} frames "
            f"(x{w / w0:.4g}, y{h / h0:.4g}): fx {k[0, 0]:.6g}, fy {k[1, 1]:.6g}, "
            f"cx {k[0, 2]:.6g}, cy {k[1, 2]:.6g}")
    return k, note


# ---------------------------------------------------------------------------- colour, depth


def to_rgb(image: np.ndarray, color_order: str = "rgb") -> np.ndarray:
    """(H, W, 3) in ``color_order`` ("rgb" | "bgr") -> (H, W, 3) R, G, B (a view or a copy)."""
    if color_order not in COLOR_ORDERS:
        raise CameraError(f"color_order {color_order!r}: expected one of {COLOR_ORDERS}")
    image = np.asarray(image)
    if color_order == "bgr" and image.ndim == 3 and image.shape[-1] == 3:
        return np.ascontiguousarray(image[..., ::-1])
    return image


def missing_to_zero(depth: np.ndarray) -> tuple[np.ndarray, int]:
    """Float depth with NaN/inf as missing -> (the depth with them set to 0, how many there
    were). Integer depth comes back unchanged with count 0."""
    depth = np.asarray(depth)
    if not np.issubdtype(depth.dtype, np.floating):
        return depth, 0
    bad = ~np.isfinite(depth)
    count = int(bad.sum())
    return (np.where(bad, np.zeros((), depth.dtype), depth) if count else depth), count


def read_exr_depth(path: str | os.PathLike) -> np.ndarray:
    """An EXR depth file -> (H, W) float32, its ``R`` channel (single-channel files included)."""
    try:
        return files.read_exr_r(path)
    except files.CorruptFileError as e:
        raise CameraError(str(e)) from None


# -------------------------------------------------------------------------- upsampling, cloud


def _source_index(n_out: int, n_in: int) -> np.ndarray:
    """Pixel-centre aligned positions in the input of each output pixel (OpenCV's rule)."""
    return (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5


def upsample_depth(depth: np.ndarray, hw: tuple[int, int], mode: str = "nearest") -> np.ndarray:
    """(h, w) float depth -> (H, W) float32.

    ``nearest``: each output pixel takes the input pixel whose area holds its centre (OpenCV's
    INTER_NEAREST_EXACT). ``bilinear``: OpenCV's INTER_LINEAR. ``edge_aware``: bilinear where
    the four input pixels around an output pixel lie within EDGE_RELATIVE_JUMP of each other
    and are all valid, nearest elsewhere, so no output depth lies between two surfaces.
    """
    import cv2  # noqa: PLC0415

    if mode not in UPSAMPLING:
        raise CameraError(f"upsampling {mode!r}: expected one of {UPSAMPLING}")
    depth = np.asarray(depth, np.float32)
    h, w = depth.shape
    if (h, w) == tuple(hw):
        return depth.copy()
    size = (int(hw[1]), int(hw[0]))
    nearest = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
    if mode == "nearest":
        return nearest
    linear = cv2.resize(depth, size, interpolation=cv2.INTER_LINEAR)
    if mode == "bilinear":
        return linear
    ys = np.clip(_source_index(hw[0], h), 0, h - 1)
    xs = np.clip(_source_index(hw[1], w), 0, w - 1)
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    corners = np.stack([depth[y0][:, x0], depth[y0][:, x1], depth[y1][:, x0], depth[y1][:, x1]])
    lo, hi = corners.min(0), corners.max(0)
    smooth = (lo > 0) & (hi - lo <= EDGE_RELATIVE_JUMP * lo)
    return np.where(smooth, linear, nearest).astype(np.float32)


def point_cloud(depth: np.ndarray, rgb: np.ndarray | None, k: np.ndarray,
                clip: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-projects the pixels with depth > 0 (and inside ``clip`` = (min, max) metres).

    depth: (H, W) metres; rgb: (H, W, 3) uint8 or None; k: (3, 3) at (H, W). Returns
    (points (N, 3) float32 metres, X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z, with u, v
    0-based pixel indices; colours (N, 3) uint8, zeros when ``rgb`` is None).
    """
    depth = np.asarray(depth, np.float32)
    k = np.asarray(k, np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if clip is not None:
        valid &= (depth >= clip[0]) & (depth <= clip[1])
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    x = (u - k[0, 2]) * z / k[0, 0]
    y = (v - k[1, 2]) * z / k[1, 1]
    points = np.stack([x, y, z], -1).astype(np.float32)
    colors = (np.asarray(rgb, np.uint8)[v, u] if rgb is not None
              else np.zeros((len(z), 3), np.uint8))
    return points, colors


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray) -> int:
    """Binary little-endian PLY: x, y, z float32 and red, green, blue uchar per point."""
    n = len(points)
    vertices = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                  ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, axis in enumerate("xyz"):
        vertices[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = colors[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n"
              "comment tdcnet_jax completed depth; metres, camera frame x right, y down, z ahead\n"
              f"element vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())
    return n


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The points and colours of a PLY written by :func:`write_ply`."""
    data = pathlib.Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    vertices = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    points = np.stack([vertices["x"], vertices["y"], vertices["z"]], -1)
    colors = np.stack([vertices["red"], vertices["green"], vertices["blue"]], -1)
    return points, colors
