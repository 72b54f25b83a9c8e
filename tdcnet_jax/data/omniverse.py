"""TFDS builder ``omniverse_object``: Omniverse Object (implicit_depth / LIDF), docs/datasets.md 4.

manual_dir is the dataset's ``train`` folder (the official configs point there); every
``*/*.h5`` below it, sorted by path, is one sample. Split ``train`` = the first int(0.9 n) files
(as the official code), ``test`` = the rest.

Per file: ``rgb_glass`` (H0, W0, 3) uint8 R, G, B (kept in R, G, B order; the official loader
flips it to B, G, R, a quirk we do not copy); GT depth = 0.01 / (disparity + 1e-8) clipped to
[0, 10] m, stored in 0.2 mm units (depth_scale 1/5000, so the 10 m background is exactly 50000);
the instance label map sum_k (k + 1) * instance_seg[k] (uint8, as the official code) and, per
instance, whether it is transparent (semantic label 2 at its first row-major pixel). Both are
kept at native resolution, because the training mask is redrawn from them at every read
(``preprocess.omniverse_train_mask``). The stored ``mask`` is the deterministic test mask (the
union of the transparent instances) and ``depth`` the GT with that mask punched out.
"""

from __future__ import annotations

import dataclasses
import pathlib

import h5py
import numpy as np
import tensorflow_datasets as tfds

from tdcnet_jax.data import builder, files, preprocess

UNITS_PER_METRE = 5000
SPLIT_RATIO = 0.9
MAX_DEPTH_M = 10.0
TRANSPARENT_LABEL = 2
EPSILON = 1e-8


@dataclasses.dataclass(frozen=True)
class Frame:
    path: str  # relative to manual_dir


def label_map(planes: np.ndarray) -> np.ndarray:
    """(K, H, W) binary planes -> (H, W) uint8 label map sum_k (k + 1) * planes[k] (official)."""
    ids = np.arange(1, planes.shape[0] + 1, dtype=np.int64).reshape(-1, 1, 1)
    return np.sum(planes.astype(np.int64) * ids, axis=0).astype(np.uint8)


def transparent_flags(instances: np.ndarray, semantics: np.ndarray, num: int) -> np.ndarray:
    """(num,) bool: instance k transparent iff the semantic label at its first row-major pixel is
    2; instances without pixels are False."""
    flat_instances = instances.reshape(-1)
    flat_semantics = semantics.reshape(-1)
    flags = np.zeros(num, bool)
    for k in range(num):
        first = np.flatnonzero(flat_instances == k + 1)[:1]
        flags[k] = bool(first.size) and flat_semantics[first[0]] == TRANSPARENT_LABEL
    return flags


def transparent_union(instances: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """The deterministic (test-split) mask: union of the transparent instances, (H, W) bool."""
    transparent_labels = np.flatnonzero(flags) + 1
    return np.isin(instances, transparent_labels)


def disparity_to_depth(disparity: np.ndarray) -> np.ndarray:
    """Official GT depth in metres: 0.01 / (disparity + 1e-8), clipped to [0, 10]."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        depth = 0.01 / (disparity.astype(np.float64) + EPSILON)
    return np.clip(depth, 0.0, MAX_DEPTH_M)


class OmniverseObject(builder.DepthDatasetBuilder):
    """Omniverse Object (Zhu et al. 2021): synthetic transparent and opaque objects."""

    name = "omniverse_object"
    DATASET = "Omniverse Object"
    HOMEPAGE = "https://research.nvidia.com/publication/2021-03_RGB-D-Local-Implicit"
    DOWNLOAD_URL = ("the implicit_depth (LIDF) project's dataset release, linked from "
                    "https://github.com/NVlabs/implicit_depth")
    CITATION = ("@inproceedings{zhu2021rgbd, title={RGB-D Local Implicit Function for Depth "
                "Completion of Transparent Objects}, author={Zhu, Luyang and others}, "
                "booktitle={CVPR}, year={2021}}")
    LAYOUT = """\
  MANUAL_DIR/<folder>/<name>.h5   (the release's train/ folder; keys rgb_glass, depth
                                   (disparity), instance_seg, semantic_seg, camera/...)"""
    SPLITS = ("train", "test")
    PLAUSIBLE_MEDIAN_DEPTH_M = (0.05, MAX_DEPTH_M)

    def _extra_features(self):
        return {
            "instance_map": tfds.features.Image(shape=(None, None, 1), dtype=np.uint8,
                                                encoding_format="png"),
            "instance_transparent": tfds.features.Tensor(shape=(None,), dtype=np.bool_),
        }

    @classmethod
    def _h5_files(cls, root: pathlib.Path) -> list[pathlib.Path]:
        return sorted(pathlib.Path(root).glob("*/*.h5"), key=str)

    @classmethod
    def check_layout(cls, root: pathlib.Path) -> None:
        if not cls._h5_files(root):
            raise files.DatasetNotFoundError(files.missing_message(
                cls.DATASET, [pathlib.Path(root) / "*" / "*.h5"], root, cls.DOWNLOAD_URL,
                cls.LAYOUT))

    @classmethod
    def list_samples(cls, root: pathlib.Path, splits=None) -> dict[str, list[Frame]]:
        """Every split (they share one folder); the builder writes the asked ones."""
        paths = [Frame(str(p.relative_to(root))) for p in cls._h5_files(root)]
        cut = int(len(paths) * SPLIT_RATIO)
        return {"train": paths[:cut], "test": paths[cut:]}

    @staticmethod
    def _read_h5(path: pathlib.Path) -> dict[str, np.ndarray]:
        try:
            with h5py.File(path, "r") as f:
                out = {key: f[key][()] for key in
                       ("rgb_glass", "instance_seg", "semantic_seg", "depth")}
                out.update({key: np.asarray(f["camera"][key][()]).reshape(-1)[0]
                            for key in ("focal_length", "horizontal_aperture",
                                        "vertical_aperture")})
        except KeyError as e:
            raise files.CorruptFileError(f"{path}: missing HDF5 dataset ({e})") from e
        except OSError as e:
            raise files.CorruptFileError(f"{path}: cannot be read as HDF5 ({e})") from e
        return out

    def load_example(self, root: pathlib.Path, frame: Frame) -> tuple[str, dict]:
        path = root / frame.path
        data = self._read_h5(path)
        rgb = data["rgb_glass"]
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise files.CorruptFileError(
                f"{path}: rgb_glass is {rgb.shape} {rgb.dtype}; expected (H, W, 3) uint8")
        h0, w0 = rgb.shape[:2]
        for key in ("instance_seg", "semantic_seg"):
            if data[key].ndim != 3 or data[key].shape[1:] != (h0, w0):
                raise files.CorruptFileError(
                    f"{path}: {key} is {data[key].shape}; expected (K, {h0}, {w0})")
        if data["depth"].shape != (h0, w0):
            raise files.CorruptFileError(
                f"{path}: depth is {data['depth'].shape}; expected ({h0}, {w0})")
        gt_m = disparity_to_depth(data["depth"])
        self.check_depth(gt_m, path, "0.01 / disparity metres")
        depth_gt = preprocess.metres_to_units(gt_m, 1.0 / UNITS_PER_METRE)
        instances = label_map(data["instance_seg"])
        num = data["instance_seg"].shape[0]
        flags = transparent_flags(instances, label_map(data["semantic_seg"]), num)
        mask = transparent_union(instances, flags)
        k = np.array([[data["focal_length"] / data["horizontal_aperture"] * w0, 0, w0 // 2],
                      [0, data["focal_length"] / data["vertical_aperture"] * h0, h0 // 2],
                      [0, 0, 1]], np.float32)
        rel = pathlib.Path(frame.path)
        ids = {"scene": rel.parent.name, "view": rel.stem, "camera": "omniverse",
               "source": frame.path}
        extra = {"instance_map": builder.encode_png(instances),
                 "instance_transparent": flags}
        example = self.finish_example(
            rgb=rgb, depth=preprocess.punch_holes(depth_gt, mask), depth_gt=depth_gt,
            depth_scale=1.0 / UNITS_PER_METRE, mask=mask, k_native=k, native_hw=(h0, w0),
            ids=ids, extra=extra)
        return frame.path, example
