"""TFDS builder ``rgbd_folder``: a folder of your own RGB-D captures with ground-truth depth.

Layout (``manual_dir``; names of scenes and frames are yours, frames pair by file stem)::

    ROOT/camera.json (or .yaml)          the camera of every scene without its own
    ROOT/split.json                      optional: {"train": [scenes], "test": [scenes]}
    ROOT/<scene>/camera.json (or .yaml)  optional: this scene's camera
    ROOT/<scene>/rgb/<frame>.png|.jpg    colour, 8-bit, R, G, B as image files store it
    ROOT/<scene>/depth/<frame>.png       raw sensor depth registered to the colour image
    ROOT/<scene>/depth_gt/<frame>.png    ground-truth depth, same camera and size
    ROOT/<scene>/mask/<frame>.png        optional (all frames of a scene or none): non-zero on
                                         the transparent objects

Depth files: 16-bit PNG (or integer .npy) in units of the camera's depth scale, or float
metres as .exr (the ``R`` channel) or float .npy/.tiff; 0, NaN and inf = missing. A frame is
stored in one unit: the camera's scale when a file of the frame is integer, else the stated
``depth_scale`` or 0.0001 m (float metres are rounded to it). Camera file: the intrinsics in any
form ``tdcnet_jax.data.camera`` reads (``fx, fy, cx, cy``; pyrealsense2's ``fx, fy, ppx, ppy,
width, height``; a ROS CameraInfo ``K``/``k`` or ``camera_matrix.data``; Open3D's
``intrinsic_matrix``), plus ``depth_scale`` (metres per unit, or a RealSense model such as
``"d435"``) and optionally ``name``; a RealSense model as ``name`` / ``camera_name`` gives the
scale of integer depth only. An image size in the file other than the images' is scaled to
them when the aspect ratio is the same (one line says so), refused otherwise. E.g.
``{"fx": 615.2, "fy": 615.0, "ppx": 320.4, "ppy": 241.7, "width": 640, "height": 480,
"depth_scale": "d435", "name": "D435"}``.

Splits ``train`` and ``test`` by scene: as ``split.json`` lists them (every scene exactly once),
otherwise the scenes sorted by name, the last ``max(1, round(0.2 n))`` of them test (with one
scene, it is all train). Order within a split: scenes in that order, frames by name.

Without masks a frame's mask is every pixel: its loss and metrics cover the whole frame. Every
missing, extra, unreadable or mismatched (size, camera) file is refused with a message naming it.
"""

from __future__ import annotations

import dataclasses
import pathlib
import threading

import numpy as np

from tdcnet_jax.data import builder, files, preprocess
from tdcnet_jax.data import camera as cam

NAME = "rgbd_folder"
CAMERA_FILES = ("camera.json", "camera.yaml", "camera.yml")
SPLIT_FILE = "split.json"
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
DEPTH_SUFFIXES = (".png", ".npy", ".exr", ".tif", ".tiff")
MASK_SUFFIXES = (".png", ".npy", ".bmp")
FOLDERS = ("rgb", "depth", "depth_gt", "mask")
TEST_FRACTION = 0.2
FLOAT_UNIT = 0.0001  # metres per stored unit of float-metre depth without a stated scale

LAYOUT = """\
  MANUAL_DIR/camera.json (or .yaml)     intrinsics + depth_scale (or MANUAL_DIR/<scene>/camera.json)
  MANUAL_DIR/split.json                 optional {"train": [scenes], "test": [scenes]}
  MANUAL_DIR/<scene>/rgb/<frame>.png    (or .jpg)
  MANUAL_DIR/<scene>/depth/<frame>.png  raw depth, 16-bit in depth_scale units (or .exr/.npy)
  MANUAL_DIR/<scene>/depth_gt/<frame>.png
  MANUAL_DIR/<scene>/mask/<frame>.png   optional, non-zero = transparent"""


@dataclasses.dataclass(frozen=True)
class Frame:
    scene: str
    frame: str
    rgb: pathlib.Path
    depth: pathlib.Path
    depth_gt: pathlib.Path
    mask: pathlib.Path | None
    camera_file: pathlib.Path


def _by_stem(folder: pathlib.Path, suffixes: tuple[str, ...]) -> dict[str, pathlib.Path]:
    found: dict[str, pathlib.Path] = {}
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or not p.is_file():
            continue
        if p.suffix.lower() not in suffixes:
            raise files.CorruptFileError(
                f"{p}: unexpected file in {folder.name}/; expected {', '.join(suffixes)}")
        if p.stem in found:
            raise files.CorruptFileError(
                f"{p}: a second file for frame {p.stem!r} (also {found[p.stem].name}); keep one")
        found[p.stem] = p
    return found


def camera_file(root: pathlib.Path, scene: str) -> pathlib.Path:
    """The camera file that applies to ``scene``: its own, else the root's."""
    for folder in (root / scene, root):
        present = [folder / n for n in CAMERA_FILES if (folder / n).is_file()]
        if len(present) > 1:
            raise files.CorruptFileError(
                f"{present[1]}: two camera files in {folder} ({present[0].name}); keep one")
        if present:
            return present[0]
    raise files.DatasetNotFoundError(files.missing_message(
        NAME, [root / "camera.json", root / scene / "camera.json"], root,
        "your own captures", LAYOUT, "one of the two camera files"))


def read_camera(path: pathlib.Path) -> cam.Camera:
    try:
        camera = cam.read_camera_file(path)
    except cam.CameraError as e:
        raise files.CorruptFileError(str(e)) from None
    if camera.depth_scale is not None:
        try:
            preprocess.units_per_metre(camera.depth_scale)
        except ValueError:
            raise files.CorruptFileError(
                f"{path}: depth_scale {camera.depth_scale:g}: expected 1/k metres per unit for "
                f"an integer k (0.001, 0.00025, 0.0001, ...)") from None
    return camera


def scenes_of(root: pathlib.Path) -> list[str]:
    return sorted(p.name for p in root.iterdir()
                  if p.is_dir() and not p.name.startswith(".") and (p / "rgb").is_dir())


def split_scenes(root: pathlib.Path, scenes: list[str]) -> dict[str, list[str]]:
    """{"train": [...], "test": [...]}: split.json if present, else the last 20 % by name."""
    path = root / SPLIT_FILE
    if path.is_file():
        content = files.read_json(path)
        if not isinstance(content, dict) or set(content) - {"train", "test"}:
            raise files.CorruptFileError(
                f"{path}: expected {{\"train\": [scenes], \"test\": [scenes]}}, got keys "
                f"{sorted(content) if isinstance(content, dict) else type(content).__name__}")
        splits = {s: [str(x) for x in content.get(s, [])] for s in ("train", "test")}
        listed = splits["train"] + splits["test"]
        for scene in listed:
            if listed.count(scene) > 1:
                raise files.CorruptFileError(f"{path}: scene {scene!r} is listed twice")
            if scene not in scenes:
                raise files.CorruptFileError(
                    f"{path}: scene {scene!r} has no folder {root / scene / 'rgb'}")
        for scene in scenes:
            if scene not in listed:
                raise files.CorruptFileError(
                    f"{root / scene}: scene not listed in {path}; add it to train or test")
        return splits
    n_test = 0 if len(scenes) < 2 else max(1, round(TEST_FRACTION * len(scenes)))
    return {"train": scenes[:len(scenes) - n_test], "test": scenes[len(scenes) - n_test:]}


def scene_frames(root: pathlib.Path, scene: str) -> list[Frame]:
    """The frames of one scene; every file must have its partners."""
    folder = root / scene
    for name in ("depth", "depth_gt"):
        if not (folder / name).is_dir():
            raise files.DatasetNotFoundError(files.missing_message(
                NAME, [folder / name], root, "your own captures", LAYOUT))
    rgb = _by_stem(folder / "rgb", RGB_SUFFIXES)
    depth = _by_stem(folder / "depth", DEPTH_SUFFIXES)
    gt = _by_stem(folder / "depth_gt", DEPTH_SUFFIXES)
    mask = _by_stem(folder / "mask", MASK_SUFFIXES) if (folder / "mask").is_dir() else None
    if not rgb:
        raise files.DatasetNotFoundError(f"{folder / 'rgb'}: no colour images "
                                         f"({', '.join(RGB_SUFFIXES)})")
    partners = [("depth", depth), ("depth_gt", gt)] + ([("mask", mask)] if mask is not None
                                                        else [])
    for name, group in partners:
        for stem in rgb:
            if stem not in group:
                raise files.DatasetNotFoundError(
                    f"{folder / name / (stem + '.png')}: missing; frame {stem!r} has "
                    f"{rgb[stem].relative_to(root)} (every frame needs rgb, depth, depth_gt"
                    f"{', mask' if mask is not None else ''})")
        for stem, p in group.items():
            if stem not in rgb:
                raise files.CorruptFileError(
                    f"{p}: no colour image {folder / 'rgb' / (stem + '.png')} for this frame")
    cfile = camera_file(root, scene)
    return [Frame(scene, stem, rgb[stem], depth[stem], gt[stem],
                  mask[stem] if mask is not None else None, cfile) for stem in rgb]


def read_depth_file(path: pathlib.Path) -> np.ndarray:
    """A depth file -> (H, W) as stored: integers (units; 16-bit at most) or float metres
    (NaN, inf and negative values as 0)."""
    suffix = path.suffix.lower()
    if suffix == ".exr":
        try:
            depth = files.read_exr_r(path)
        except ImportError as e:
            raise files.CorruptFileError(str(e)) from None
    elif suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise files.CorruptFileError(f"{path}: not a valid .npy array ({e})") from None
    else:
        depth = files.decode_image(files.read_bytes(path), path)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise files.CorruptFileError(f"{path}: depth has shape {depth.shape}; expected (H, W)")
    if np.issubdtype(depth.dtype, np.floating):
        return np.maximum(cam.missing_to_zero(depth)[0], 0)
    if depth.dtype != np.uint16 and not (np.issubdtype(depth.dtype, np.integer)
                                         and depth.dtype.itemsize > 1
                                         and depth.min(initial=0) >= 0
                                         and depth.max(initial=0) <= 65535):
        raise files.DepthUnitError(
            f"{path}: depth is {depth.dtype}; expected 16-bit integer units or float metres "
            f"(an 8-bit depth image is a preview, not the sensor's depth)")
    return depth


def frame_unit(camera: cam.Camera, depths: list[tuple[pathlib.Path, np.ndarray]]) -> float:
    """The metres per unit a frame's depth files are stored in: the camera's scale of integer
    depth when one of them is integer, else its stated depth_scale or FLOAT_UNIT."""
    integer = [p for p, d in depths if not np.issubdtype(d.dtype, np.floating)]
    if not integer:
        return camera.scale_of(integer=False) or FLOAT_UNIT
    scale = camera.scale_of(integer=True)
    if scale is None:
        raise files.CorruptFileError(
            f"{integer[0]}: integer depth needs the camera's depth_scale (metres per unit, or a "
            f"RealSense model such as \"d435\") in its camera file {camera.source}")
    return scale


def to_units(depth: np.ndarray, path: pathlib.Path, scale: float) -> np.ndarray:
    """(H, W) integer units or float metres -> (H, W) uint16 units of ``scale`` metres."""
    if not np.issubdtype(depth.dtype, np.floating):
        return depth.astype(np.uint16)
    units = np.round(depth / scale)
    if units.max(initial=0) > np.iinfo(np.uint16).max:
        raise files.DepthUnitError(
            f"{path}: float depth up to {float(depth.max()):.4g} m does not fit 16 bits of "
            f"{scale:g} m; give depth in metres (or set a coarser depth_scale)")
    return units.astype(np.uint16)


class RgbdFolder(builder.DepthDatasetBuilder):
    """Your own RGB-D captures with ground truth, in the layout of the module docstring."""

    name = NAME
    DATASET = NAME
    HOMEPAGE = ""
    DOWNLOAD_URL = ""
    LAYOUT = LAYOUT
    SPLITS = ("train", "test")
    MANUAL_DOWNLOAD_INSTRUCTIONS = (
        "Put your captures in this layout (tdcnet_jax/data/rgbd_folder.py):\n" + LAYOUT)
    PLAUSIBLE_MEDIAN_DEPTH_M = (0.05, 20.0)

    @classmethod
    def check_layout(cls, root: pathlib.Path) -> None:
        root = pathlib.Path(root)
        if not root.is_dir():
            raise files.DatasetNotFoundError(f"{root}: no such folder; expected:\n{LAYOUT}")
        if not scenes_of(root):
            raise files.DatasetNotFoundError(
                f"{root}: no scene folders with an rgb/ folder inside; expected:\n{LAYOUT}")

    @classmethod
    def list_samples(cls, root: pathlib.Path, splits=None) -> dict[str, list[Frame]]:
        """Every split (they share the scene folders); the builder writes the asked ones."""
        root = pathlib.Path(root)
        scenes = scenes_of(root)
        return {split: [f for scene in names for f in scene_frames(root, scene)]
                for split, names in split_scenes(root, scenes).items()}

    def _camera(self, path: pathlib.Path) -> cam.Camera:
        cache = self.__dict__.setdefault("_camera_cache", {})
        if path not in cache:
            cache[path] = read_camera(path)
        return cache[path]

    def _intrinsics(self, camera: cam.Camera, hw: tuple[int, int], rgb: pathlib.Path):
        """K at the images' (H, W) (``camera.fit_intrinsics``); a scaled K's note is printed
        once per camera file and size."""
        with self.__dict__.setdefault("_k_lock", threading.Lock()):
            cache = self.__dict__.setdefault("_k_cache", {})
            key = (camera.source, tuple(hw))
            if key not in cache:
                try:
                    cache[key], note = cam.fit_intrinsics(camera, hw, str(rgb))
                except cam.CameraError as e:
                    raise files.CorruptFileError(str(e)) from None
                if note:
                    print(note, flush=True)
            return cache[key]

    def load_example(self, root: pathlib.Path, frame: Frame) -> tuple[str, dict]:
        camera = self._camera(frame.camera_file)
        rgb, rgb_bytes = files.read_rgb(frame.rgb)
        raw = [(p, read_depth_file(p)) for p in (frame.depth, frame.depth_gt)]
        scale = frame_unit(camera, raw)
        depth, depth_gt = (to_units(d, p, scale) for p, d in raw)
        hw = rgb.shape[:2]
        mask = (files.read_mask(frame.mask) if frame.mask is not None and
                frame.mask.suffix.lower() != ".npy" else None)
        if frame.mask is not None and mask is None:
            mask = np.load(frame.mask, allow_pickle=False) != 0
            mask = mask.any(-1) if mask.ndim == 3 else mask
        if mask is None:
            mask = np.ones(hw, bool)
        for path, array in ((frame.depth, depth), (frame.depth_gt, depth_gt),
                            (frame.mask, mask)):
            if array.shape[:2] != hw:
                raise files.CorruptFileError(
                    f"{path}: {array.shape[1]}x{array.shape[0]}, but {frame.rgb.name} is "
                    f"{hw[1]}x{hw[0]}; every file of a frame has the colour image's size")
        k = self._intrinsics(camera, hw, frame.rgb)
        cx, cy = k[0, 2], k[1, 2]
        if not (0 <= cx <= hw[1] and 0 <= cy <= hw[0]):
            raise files.CorruptFileError(
                f"{frame.camera_file}: principal point ({cx:g}, {cy:g}) lies outside the "
                f"{hw[1]}x{hw[0]} images of {frame.scene}; give K at the images' size")
        if not np.any(depth_gt):
            raise files.CorruptFileError(f"{frame.depth_gt}: no valid ground-truth depth")
        self.check_depth(depth_gt * scale, frame.depth_gt, f"{scale:g} m per unit")
        ids = {"scene": frame.scene, "view": frame.frame, "camera": camera.name or "camera",
               "source": str(frame.rgb.relative_to(root))}
        example = self.finish_example(
            rgb=rgb, depth=depth, depth_gt=depth_gt, depth_scale=scale, mask=mask,
            k_native=k, native_hw=hw, ids=ids, rgb_bytes=rgb_bytes)
        return f"{frame.scene}/{frame.frame}", example
