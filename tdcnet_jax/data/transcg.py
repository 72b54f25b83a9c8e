"""TFDS builder ``transcg``: TransCG in its official layout (docs/datasets.md).

Splits ``train`` and ``test``: for each scene id listed under the split in ``metadata.json``, in
list order, first the D435 perspectives (camera 1), then the L515 ones (camera 2), each in the
order of the scene's ``*_valid_perspective_list``. Depth PNGs are stored unchanged, in each
camera's unit: 1 mm (D435, depth_scale 1/1000) and 0.25 mm (L515, depth_scale 1/4000).

To reuse this reader for another dataset in the TransCG layout, subclass it and set ``name``
(and DATASET, DOWNLOAD_URL, LAYOUT, SPLITS, PLAUSIBLE_MEDIAN_DEPTH_M as needed). The reader
accepts any number of scenes, splits without samples (they are not written), scenes without
L515 or D435 perspectives, a ``metadata.json`` without the ``{split}_samples`` counts, and the
pre-2022 intrinsics names (``camIntrinsics-D435.npy``). A download without some scene folders
is refused naming all of them; ``splits=`` (``--splits``) prepares the complete splits alone.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence

from tdcnet_jax.data import builder, files, layouts
from tdcnet_jax.data.layouts import TRANSCG_CAMERA_FILES, TRANSCG_INTRINSICS_FOLDER


@dataclasses.dataclass(frozen=True)
class Camera:
    index: int  # the digit in the file names (rgb1.png, depth2-gt.png, ...)
    name: str
    units_per_metre: int
    intrinsics_files: tuple[str, ...]  # under camera_intrinsics/, first existing one is used


CAMERAS = (
    Camera(1, "D435", 1000, (TRANSCG_CAMERA_FILES[1], "camIntrinsics-D435.npy")),
    Camera(2, "L515", 4000, (TRANSCG_CAMERA_FILES[2], "camIntrinsics-L515.npy")),
)


@dataclasses.dataclass(frozen=True)
class Frame:
    scene: str  # folder name, e.g. "scene12"
    view: str  # perspective id (folder name)
    camera: Camera


class TransCG(builder.DepthDatasetBuilder):
    """TransCG (Fang et al. 2022): real RGB-D of transparent objects, D435 + L515."""

    name = "transcg"
    DATASET = "TransCG"
    HOMEPAGE = "https://graspnet.net/transcg"
    DOWNLOAD_URL = "https://graspnet.net/transcg"
    CITATION = ("@article{fang2022transcg, title={TransCG: A Large-Scale Real-World Dataset for "
                "Transparent Object Depth Completion and a Grasping Baseline}, author={Fang, "
                "Hongjie and Fang, Hao-Shu and Xu, Sheng and Lu, Cewu}, journal={IEEE Robotics "
                "and Automation Letters}, year={2022}}")
    LAYOUT = """\
  MANUAL_DIR/metadata.json                      (keys train, test: lists of scene ids)
  MANUAL_DIR/camera_intrinsics/1-camIntrinsics-D435.npy, 2-camIntrinsics-L515.npy
  MANUAL_DIR/scene{k}/metadata.json             (D435_valid_perspective_list, ...)
  MANUAL_DIR/scene{k}/{perspective}/rgb{c}.png, depth{c}.png, depth{c}-gt.png,
                                    depth{c}-gt-mask.png   (c = 1 D435, 2 L515)"""
    SPLITS = ("train", "test")
    CAMERAS = CAMERAS

    @classmethod
    def _metadata(cls, root: pathlib.Path) -> dict:
        return files.read_json(root / "metadata.json")

    @classmethod
    def _scene_folders(cls, root: pathlib.Path,
                       splits: Sequence[str] | None = None) -> dict[str, list[str]]:
        meta = cls._metadata(root)
        return {split: [f"scene{int(k)}" for k in meta.get(split, [])] for split in cls.SPLITS
                if splits is None or split in splits}

    @classmethod
    def intrinsics_path(cls, root: pathlib.Path, camera: Camera) -> pathlib.Path:
        candidates = [root / TRANSCG_INTRINSICS_FOLDER / name for name in camera.intrinsics_files]
        for path in candidates:
            if path.is_file():
                return path
        raise cls.missing_error(root, candidates[:1])

    @classmethod
    def check_layout(cls, root: pathlib.Path) -> None:
        root = pathlib.Path(root)
        if not (root / "metadata.json").is_file():
            raise cls.missing_error(root, [root / "metadata.json"])

    @classmethod
    def missing_by_split(cls, root: pathlib.Path) -> dict[str, list[pathlib.Path]]:
        root = pathlib.Path(root)
        missing = {split: [root / s / "metadata.json" for s in scenes
                           if not (root / s / "metadata.json").is_file()]
                   for split, scenes in cls._scene_folders(root).items()}
        return {split: paths for split, paths in missing.items() if paths}

    @classmethod
    def list_samples(cls, root: pathlib.Path,
                     splits: Sequence[str] | None = None) -> dict[str, list[Frame]]:
        root = pathlib.Path(root)
        meta = cls._metadata(root)
        samples = {}
        for split, scenes in cls._scene_folders(root, splits).items():
            frames = []
            for scene in scenes:
                scene_meta_path = root / scene / "metadata.json"
                scene_meta = files.read_json(scene_meta_path)
                if scene_meta.get("split", split) != split:
                    raise files.CorruptFileError(
                        f"{scene_meta_path}: split {scene_meta['split']!r}, but metadata.json "
                        f"lists {scene} under {split!r}")
                for camera in cls.CAMERAS:
                    views = scene_meta.get(f"{camera.name}_valid_perspective_list", [])
                    frames += [Frame(scene, str(int(v)), camera) for v in views]
            expected = meta.get(f"{split}_samples")
            if expected is not None and int(expected) != len(frames):
                raise files.CorruptFileError(
                    f"{root / 'metadata.json'}: {split}_samples is {expected}, but the scenes "
                    f"list {len(frames)} {split} perspectives")
            samples[split] = frames
        for camera in {f.camera for frames in samples.values() for f in frames}:
            cls.intrinsics_path(root, camera)  # fail early, naming the missing file
        return samples

    def _intrinsics(self, root: pathlib.Path, camera: Camera):
        cache = self.__dict__.setdefault("_intrinsics_cache", {})
        if (root, camera) not in cache:
            cache[(root, camera)] = files.read_npy_matrix(self.intrinsics_path(root, camera))
        return cache[(root, camera)]

    def load_example(self, root: pathlib.Path, frame: Frame) -> tuple[str, dict]:
        folder = root / frame.scene / frame.view
        names = layouts.transcg_frame_files(frame.camera.index)
        rgb_path, depth_path = folder / names["rgb"], folder / names["depth"]
        gt_path, mask_path = folder / names["depth_gt"], folder / names["mask"]
        rgb, rgb_bytes = files.read_rgb(rgb_path)
        depth = files.read_depth_png(depth_path)
        depth_gt = files.read_depth_png(gt_path)
        mask = files.read_mask(mask_path)
        files.check_same_size(f"{self.DATASET} {frame.scene}/{frame.view} ({frame.camera.name})",
                              [(rgb_path, rgb), (depth_path, depth), (gt_path, depth_gt),
                               (mask_path, mask)])
        scale = 1.0 / frame.camera.units_per_metre
        unit = f"{1000 * scale:g} mm per PNG unit ({frame.camera.name})"
        self.check_depth(depth_gt * scale, gt_path, unit)
        ids = {"scene": frame.scene, "view": frame.view, "camera": frame.camera.name,
               "source": f"{frame.scene}/{frame.view}/{names['rgb']}"}
        example = self.finish_example(
            rgb=rgb, depth=depth, depth_gt=depth_gt, depth_scale=scale, mask=mask,
            k_native=self._intrinsics(root, frame.camera), native_hw=rgb.shape[:2], ids=ids,
            rgb_bytes=rgb_bytes)
        return f"{frame.scene}/{frame.view}/{frame.camera.name}", example

