"""Reading the official datasets' files, with errors that name the file and what was expected.

Every reader takes a path and returns numpy arrays; a file that is missing, truncated or of the
wrong kind raises ``CorruptFileError`` naming its path. Depth that is plainly in the wrong unit for
its dataset raises ``DepthUnitError`` with the reason.

EXR: the official code reads the ``R`` channel as 32-bit float with the OpenEXR bindings. We use
the ``OpenEXR`` package when it is installed and otherwise OpenCV with
``OPENCV_IO_ENABLE_OPENEXR=1`` (set here before cv2 is imported; some OpenCV wheels, e.g. the
5.x ``opencv-python-headless`` builds, ship without the EXR codec at all).
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Sequence

from tdcnet_jax.errors import UserError

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

PathLike = str | os.PathLike


class DatasetNotFoundError(FileNotFoundError):
    """A dataset folder (or a file every sample needs) is not where the layout says."""


class CorruptFileError(UserError):
    """A file exists but cannot be decoded, or holds the wrong kind of array."""


class DepthUnitError(UserError):
    """Depth values are plainly not in the unit the dataset's layout prescribes."""


def _under(path: PathLike, root: PathLike) -> str:
    try:
        return os.fspath(pathlib.Path(path).relative_to(root))
    except ValueError:
        return os.fspath(path)


def missing_message(dataset: str, missing: Sequence[PathLike], root: PathLike, url: str,
                    layout: str, note: str = "") -> str:
    """A DatasetNotFoundError text: its first line names everything missing (relative to
    ``root``) and ``note``; then where to get the dataset and its layout."""
    names = ", ".join(dict.fromkeys(_under(p, root) for p in missing))
    first = f"{dataset}: the download under {os.fspath(root)} is incomplete; missing {names}"
    lines = [first + (f" ({note})" if note else ""),
             f"Download {dataset} from {url} and extract it so that:", layout.rstrip()]
    return "\n".join(lines)


def read_bytes(path: PathLike) -> bytes:
    try:
        return pathlib.Path(path).read_bytes()
    except FileNotFoundError as e:
        raise CorruptFileError(f"{os.fspath(path)}: file not found") from e
    except OSError as e:
        raise CorruptFileError(f"{os.fspath(path)}: cannot be read ({e})") from e


def decode_image(data: bytes, path: PathLike, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decodes PNG/JPEG bytes with OpenCV; raises CorruptFileError naming ``path`` on failure."""
    array = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if array is None:
        raise CorruptFileError(
            f"{os.fspath(path)}: cannot be decoded as an image (corrupt, truncated or not one)")
    return array


def read_rgb(path: PathLike) -> tuple[np.ndarray, bytes | None]:
    """A colour image file -> ((H, W, 3) uint8 in R, G, B order, the file's bytes or None).

    The bytes come back only when the file decodes straight to three 8-bit channels, so that they
    can be stored as they are. Grey images are expanded to three channels and alpha is dropped
    (PIL's ``convert("RGB")`` view); 16-bit colour is refused.
    """
    data = read_bytes(path)
    image = decode_image(data, path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint8:
        raise CorruptFileError(
            f"{os.fspath(path)}: colour image has dtype {image.dtype}; expected 8-bit channels")
    if image.ndim == 3 and image.shape[-1] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB), data
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=-1), None
    if image.shape[-1] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB), None
    raise CorruptFileError(
        f"{os.fspath(path)}: colour image has {image.shape[-1]} channels; expected 1, 3 or 4")


def read_depth_png(path: PathLike) -> np.ndarray:
    """A 16-bit single-channel depth PNG -> (H, W) uint16 integer units (no scaling)."""
    image = decode_image(read_bytes(path), path)
    if image.ndim != 2:
        raise CorruptFileError(
            f"{os.fspath(path)}: depth image has shape {image.shape}; expected one channel")
    if image.dtype != np.uint16:
        raise DepthUnitError(
            f"{os.fspath(path)}: depth PNG is {image.dtype} ({image.dtype.itemsize * 8}-bit); "
            "expected 16-bit integer depth units")
    return image


def read_mask(path: PathLike) -> np.ndarray:
    """A mask image -> (H, W) bool, any non-zero value (in any channel) = True."""
    image = decode_image(read_bytes(path), path)
    if image.ndim == 3:
        image = image.max(axis=-1)
    return image != 0


def _exr_support_in_opencv() -> bool:
    try:
        return bool(cv2.haveImageWriter(".exr"))
    except cv2.error:
        return False


def read_exr_r(path: PathLike) -> np.ndarray:
    """The ``R`` channel of an EXR file -> (H, W) float32 (half-float files are widened)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CorruptFileError(f"{path}: file not found")
    try:
        import OpenEXR  # noqa: PLC0415
    except ImportError:
        OpenEXR = None  # noqa: N806
    if OpenEXR is not None:
        try:
            with OpenEXR.File(path, separate_channels=True) as exr:
                channels = exr.channels()
                if "R" not in channels:
                    raise CorruptFileError(
                        f"{path}: EXR has channels {sorted(channels)}; expected an 'R' channel")
                pixels = np.asarray(channels["R"].pixels)
        except RuntimeError as e:
            raise CorruptFileError(f"{path}: cannot be decoded as EXR ({e})") from e
        if pixels.ndim != 2:
            raise CorruptFileError(f"{path}: EXR channel R has shape {pixels.shape}; expected 2-D")
        return pixels.astype(np.float32)
    if not _exr_support_in_opencv():
        raise ImportError(
            f"cannot read {path}: this OpenCV build has no OpenEXR codec; install the OpenEXR "
            "bindings (pip install OpenEXR)")
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise CorruptFileError(f"{path}: cannot be decoded as EXR")
    if image.ndim == 3:
        image = image[..., 2]  # OpenCV orders channels B, G, R
    return image.astype(np.float32)


def read_json(path: PathLike) -> dict:
    try:
        return json.loads(read_bytes(path).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CorruptFileError(f"{os.fspath(path)}: not valid JSON ({e})") from e


def read_yaml(path: PathLike) -> dict:
    import yaml  # noqa: PLC0415

    try:
        content = yaml.safe_load(read_bytes(path).decode("utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as e:
        raise CorruptFileError(f"{os.fspath(path)}: not valid YAML ({e})") from e
    if not isinstance(content, dict):
        raise CorruptFileError(f"{os.fspath(path)}: expected a YAML mapping, got {type(content)}")
    return content


def read_npy_matrix(path: PathLike, shape: tuple[int, ...] = (3, 3)) -> np.ndarray:
    """A ``.npy`` file holding a matrix of ``shape`` -> float64 array."""
    path = os.fspath(path)
    try:
        array = np.load(path, allow_pickle=False)
    except FileNotFoundError as e:
        raise CorruptFileError(f"{path}: file not found") from e
    except (OSError, ValueError) as e:
        raise CorruptFileError(f"{path}: not a valid .npy array ({e})") from e
    if array.shape != shape or not np.all(np.isfinite(array)):
        raise CorruptFileError(
            f"{path}: holds shape {array.shape}; expected a finite {shape} camera matrix")
    return array.astype(np.float64)


def check_depth_unit(depth_m: np.ndarray, path: PathLike, *, unit: str,
                     plausible_median_m: tuple[float, float]) -> None:
    """Refuses depth whose median valid value (metres) is far outside the dataset's working range.

    depth_m: depth already converted to metres with the unit the layout prescribes (``unit``
    describes it, e.g. "1 mm per PNG unit"). Pixels that are 0 or not finite are ignored; an
    image with no valid pixel passes (nothing to judge).
    """
    valid = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    if valid.size == 0:
        return
    median = float(np.median(valid))
    low, high = plausible_median_m
    if median > high:
        raise DepthUnitError(
            f"{os.fspath(path)}: median depth is {median:.4g} m when read as {unit}, above "
            f"{high} m, the most this dataset's scenes reach; the depth is in a finer unit than "
            "the layout prescribes (e.g. millimetres where metres are expected)")
    if median < low:
        raise DepthUnitError(
            f"{os.fspath(path)}: median depth is {median:.4g} m when read as {unit}, below "
            f"{low} m, the least this dataset's scenes reach; the depth is in a coarser unit "
            "than the layout prescribes (e.g. metres where integer millimetres are expected)")


def check_same_size(frame: str, arrays: Sequence[tuple[PathLike, np.ndarray]]) -> None:
    """Refuses a frame whose images disagree in size (a depth map would otherwise be stretched
    onto the colour image without a word). ``arrays``: (file, (H, W, ...) array) pairs."""
    (first_path, first), *others = arrays
    for path, array in others:
        if array.shape[:2] != first.shape[:2]:
            h0, w0 = first.shape[:2]
            h, w = array.shape[:2]
            raise CorruptFileError(
                f"{frame}: {os.fspath(path)} is {w}x{h} but {os.fspath(first_path)} is "
                f"{w0}x{h0} (W x H); the files of one frame must have one size")
