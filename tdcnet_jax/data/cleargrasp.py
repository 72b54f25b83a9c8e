"""TFDS builder ``cleargrasp``: ClearGrasp synthetic and real (docs/datasets.md 2, 3).

Splits and folders (ClearGrasp's ``*-val`` folders hold the training objects, ``*-test`` novel
ones, hence the paper's columns in brackets):

| split | folder | paper |
|---|---|---|
| synthetic_train | cleargrasp-dataset-train/<scene>/ | training |
| synthetic_val | cleargrasp-dataset-test-val/synthetic-val/<scene>/ | Syn-known |
| synthetic_test | cleargrasp-dataset-test-val/synthetic-test/<scene>/ | Syn-novel |
| real_val | cleargrasp-dataset-test-val/real-val/d435/ | Real-known |
| real_test | cleargrasp-dataset-test-val/real-test/{d415,d435}/ | Real-novel |

The test-val folders are required; ``cleargrasp-dataset-train`` is optional (it is a separate,
large download), and without it ``synthetic_train`` is not written. A download without some
test-val folders is refused naming all of them; ``splits=`` (``--splits``) prepares the present
ones alone. Scenes are taken in sorted
order (the official code takes ``os.listdir`` order, which depends on the file system), frames
in sorted order within a scene or camera folder.

Depth: EXR metres (channel R), stored in units of 0.2 mm (depth_scale 1/5000: at most 0.1 mm
rounding, up to 13.1 m). Synthetic raw depth is the GT with the mask punched out. The native RGB
JPEG is stored as it is (decoded later by OpenCV's libjpeg-turbo; the official code decodes with
PIL, which may differ by one level on some pixels).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Sequence

import numpy as np

from tdcnet_jax.data import builder, files, preprocess

UNITS_PER_METRE = 5000
TRAIN_FOLDER = "cleargrasp-dataset-train"
TEST_VAL_FOLDER = "cleargrasp-dataset-test-val"
# Synthetic json without camera.field_of_view: the official fallback (radians).
FALLBACK_FOV = (1.2112585306167603, 0.7428327202796936)
SYNTHETIC_SPLITS = {
    "synthetic_train": TRAIN_FOLDER,
    "synthetic_val": f"{TEST_VAL_FOLDER}/synthetic-val",
    "synthetic_test": f"{TEST_VAL_FOLDER}/synthetic-test",
}
REAL_SPLITS = {
    "real_val": (f"{TEST_VAL_FOLDER}/real-val", ("d435",)),
    "real_test": (f"{TEST_VAL_FOLDER}/real-test", ("d415", "d435")),
}


@dataclasses.dataclass(frozen=True)
class Frame:
    kind: str  # "synthetic" or "real"
    folder: str  # scene folder (synthetic) or camera folder (real), relative to manual_dir
    frame: str  # the 9-digit frame id
    scene: str
    camera: str


def synthetic_intrinsics(meta: dict, rgb_hw: tuple[int, int]) -> tuple[np.ndarray, tuple]:
    """The official ClearGrasp synthetic K from the json's field of view; (K, (H0, W0))."""
    fov = meta.get("camera", {}).get("field_of_view")
    fov_x, fov_y = ((fov["x_axis_rads"], fov["y_axis_rads"]) if fov is not None
                    else FALLBACK_FOV)
    image = meta.get("image")
    h, w = (image["height_px"], image["width_px"]) if image is not None else rgb_hw
    k = np.array([[w * 0.5 / math.tan(fov_x * 0.5), 0, w * 0.5],
                  [0, h * 0.5 / math.tan(fov_y * 0.5), h * 0.5],
                  [0, 0, 1]], np.float32)
    return k, (int(h), int(w))


class ClearGrasp(builder.DepthDatasetBuilder):
    """ClearGrasp (Sajjan et al. 2020): synthetic and real RGB-D of transparent objects."""

    name = "cleargrasp"
    DATASET = "ClearGrasp"
    HOMEPAGE = "https://sites.google.com/view/cleargrasp"
    DOWNLOAD_URL = "https://sites.google.com/view/cleargrasp/data"
    CITATION = ("@inproceedings{sajjan2020clear, title={Clear Grasp: 3D Shape Estimation of "
                "Transparent Objects for Manipulation}, author={Sajjan, Shreeyak and others}, "
                "booktitle={ICRA}, year={2020}}")
    LAYOUT = """\
  MANUAL_DIR/cleargrasp-dataset-train/<scene>/rgb-imgs/NNNNNNNNN-rgb.jpg   (optional)
      .../segmentation-masks/NNNNNNNNN-segmentation-mask.png
      .../depth-imgs-rectified/NNNNNNNNN-depth-rectified.exr
      .../json-files/NNNNNNNNN-masks.json
  MANUAL_DIR/cleargrasp-dataset-test-val/synthetic-val/<scene>/...     (same four folders)
  MANUAL_DIR/cleargrasp-dataset-test-val/synthetic-test/<scene>/...
  MANUAL_DIR/cleargrasp-dataset-test-val/real-val/d435/
  MANUAL_DIR/cleargrasp-dataset-test-val/real-test/d415/, d435/
      NNNNNNNNN-transparent-rgb-img.jpg, -transparent-depth-img.exr, -opaque-depth-img.exr,
      -mask.png, and camera_intrinsics.yaml (fx, fy, cx, cy) per camera folder"""
    SPLITS = tuple(SYNTHETIC_SPLITS) + tuple(REAL_SPLITS)
    OPTIONAL_SPLITS = ("synthetic_train",)

    @classmethod
    def check_layout(cls, root: pathlib.Path) -> None:
        """Nothing beyond each split's folders (``missing_by_split``)."""

    @classmethod
    def missing_by_split(cls, root: pathlib.Path) -> dict[str, list[pathlib.Path]]:
        root = pathlib.Path(root)
        missing = {split: [root / folder] for split, folder in SYNTHETIC_SPLITS.items()
                   if not (root / folder).is_dir()}
        for split, (folder, cameras) in REAL_SPLITS.items():
            present = [c for c in cameras if (root / folder / c).is_dir()]
            lack = [] if present else [root / folder / cameras[-1] if (root / folder).is_dir()
                                       else root / folder]
            lack += [root / folder / c / "camera_intrinsics.yaml" for c in present
                     if not (root / folder / c / "camera_intrinsics.yaml").is_file()]
            if lack:
                missing[split] = lack
        return missing

    @classmethod
    def list_samples(cls, root: pathlib.Path,
                     splits: Sequence[str] | None = None) -> dict[str, list[Frame]]:
        root = pathlib.Path(root)
        samples: dict[str, list[Frame]] = {}
        for split, folder in SYNTHETIC_SPLITS.items():
            if splits is not None and split not in splits:
                continue
            frames = []
            base = root / folder
            scenes = sorted(p for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
            for scene in scenes:
                for rgb in sorted((scene / "rgb-imgs").glob("*-rgb.jpg")):
                    frames.append(Frame("synthetic", str(scene.relative_to(root)),
                                        rgb.name[: -len("-rgb.jpg")], scene.name, "synthetic"))
            samples[split] = frames
        for split, (folder, cameras) in REAL_SPLITS.items():
            if splits is not None and split not in splits:
                continue
            frames = []
            for camera in cameras:
                base = root / folder / camera
                suffix = "-transparent-rgb-img.jpg"
                for rgb in sorted(base.glob(f"*{suffix}")) if base.is_dir() else []:
                    frames.append(Frame("real", str(base.relative_to(root)),
                                        rgb.name[: -len(suffix)], pathlib.Path(folder).name,
                                        camera))
            samples[split] = frames
        return samples

    def _real_intrinsics(self, path: pathlib.Path) -> np.ndarray:
        cache = self.__dict__.setdefault("_yaml_cache", {})
        if path not in cache:
            meta = files.read_yaml(path)
            try:
                fx, fy, cx, cy = (float(meta[key]) for key in ("fx", "fy", "cx", "cy"))
            except (KeyError, TypeError, ValueError) as e:
                raise files.CorruptFileError(
                    f"{path}: expected numeric keys fx, fy, cx, cy ({e!r})") from e
            cache[path] = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float32)
        return cache[path]

    def _read_depth(self, path: pathlib.Path) -> np.ndarray:
        """EXR metres -> uint16 units of 1/5000 m, after the unit check."""
        metres = files.read_exr_r(path)
        self.check_depth(metres, path, "metres (EXR)")
        return preprocess.metres_to_units(metres, 1.0 / UNITS_PER_METRE)

    def load_example(self, root: pathlib.Path, frame: Frame) -> tuple[str, dict]:
        folder = root / frame.folder
        if frame.kind == "synthetic":
            rgb_path = folder / "rgb-imgs" / f"{frame.frame}-rgb.jpg"
            mask_path = folder / "segmentation-masks" / f"{frame.frame}-segmentation-mask.png"
            gt_path = folder / "depth-imgs-rectified" / f"{frame.frame}-depth-rectified.exr"
            rgb, rgb_bytes = files.read_rgb(rgb_path)
            mask = files.read_mask(mask_path)
            depth_gt = self._read_depth(gt_path)
            files.check_same_size(f"{self.DATASET} {frame.folder}/{frame.frame}",
                                  [(rgb_path, rgb), (gt_path, depth_gt), (mask_path, mask)])
            depth = preprocess.punch_holes(depth_gt, mask)
            k, native_hw = synthetic_intrinsics(
                files.read_json(folder / "json-files" / f"{frame.frame}-masks.json"),
                rgb.shape[:2])
        else:
            prefix = folder / frame.frame
            rgb_path = pathlib.Path(f"{prefix}-transparent-rgb-img.jpg")
            depth_path = pathlib.Path(f"{prefix}-transparent-depth-img.exr")
            gt_path = pathlib.Path(f"{prefix}-opaque-depth-img.exr")
            mask_path = pathlib.Path(f"{prefix}-mask.png")
            rgb, rgb_bytes = files.read_rgb(rgb_path)
            depth = self._read_depth(depth_path)
            depth_gt = self._read_depth(gt_path)
            mask = files.read_mask(mask_path)
            files.check_same_size(f"{self.DATASET} {frame.folder}/{frame.frame}",
                                  [(rgb_path, rgb), (depth_path, depth), (gt_path, depth_gt),
                                   (mask_path, mask)])
            k, native_hw = self._real_intrinsics(folder / "camera_intrinsics.yaml"), rgb.shape[:2]
        ids = {"scene": frame.scene, "view": frame.frame, "camera": frame.camera,
               "source": str(rgb_path.relative_to(root))}
        example = self.finish_example(
            rgb=rgb, depth=depth, depth_gt=depth_gt, depth_scale=1.0 / UNITS_PER_METRE,
            mask=mask, k_native=k, native_hw=native_hw, ids=ids, rgb_bytes=rgb_bytes)
        return f"{frame.folder}/{frame.frame}", example
