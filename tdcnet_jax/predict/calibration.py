"""Calibration frames for INT8 quantization (``export --int8 --calibration SPEC``): model inputs
from a prepared dataset split or from a folder of frames, preprocessed as ``DepthCompleter`` does.

    frames = calibration_inputs("synthetic_transparent:train", (240, 320), 1.0, data_config)
    frames = calibration_inputs("captures/", (240, 320), 1.0, None, frames=100)
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from tdcnet_jax.export.quantize import DEFAULT_FRAMES, Calibration, QuantizationError

__all__ = ["Calibration", "calibration_inputs"]


def _evenly(n_total: int, n: int) -> list[int]:
    """``n`` indices spread over ``range(n_total)`` (all of them when n >= n_total)."""
    if n >= n_total:
        return list(range(n_total))
    return sorted({int(i) for i in np.linspace(0, n_total - 1, n).round()})


def calibration_inputs(spec: str, image_size: Sequence[int], depth_norm: float,
                       data_config: Mapping[str, Any] | None, frames: int = DEFAULT_FRAMES,
                       depth_scale: str | None = None,
                       depth_range: tuple[float, float] = (0.0, 10.0)) -> Calibration:
    """The model inputs of up to ``frames`` calibration frames, spread evenly over ``spec``:

    - ``NAME:SPLIT`` (e.g. ``synthetic_transparent:train``, ``rgbd_folder:train``): a prepared
      TFDS split in ``data_config``'s ``data_dir``, read as evaluation reads it;
    - a folder of frames as ``predict --rgb DIR/rgb --depth DIR/depth`` reads them
      (``DIR/rgb/<frame>.png|.jpg``, ``DIR/depth/<frame>.png|...`` paired by stem; the depth
      scale from ``depth_scale``, else ``DIR/camera.json`` if there, else the default), or an
      ``rgbd_folder`` root whose scene folders each hold such ``rgb/`` and ``depth/``.

    Folder frames get the preprocessing of ``DepthCompleter`` (range cut, resizes, scaling).
    """
    if frames < 1:
        raise QuantizationError(f"--calibration_frames {frames}: expected >= 1")
    path = pathlib.Path(spec)
    if path.is_dir():
        return _folder_inputs(path, image_size, depth_norm, frames, depth_scale, depth_range)
    if ":" not in spec:
        raise QuantizationError(f"--calibration {spec}: no such folder, and not a dataset "
                                f"split NAME:SPLIT (e.g. synthetic_transparent:train)")
    return _split_inputs(spec, image_size, data_config, frames)


def _split_inputs(spec: str, image_size: Sequence[int], data_config: Mapping[str, Any] | None,
                  frames: int) -> Calibration:
    import ml_collections  # noqa: PLC0415

    from tdcnet_jax.data import pipeline  # noqa: PLC0415 (TFDS, for a split only)

    data = ml_collections.ConfigDict(dict(data_config or {}))
    data.image_size = tuple(int(s) for s in image_size)
    loader = pipeline.make_eval_loader(data, spec, 1, with_ids=True)
    keep = set(_evenly(int(loader.num_examples), frames))
    rgbs, depths = [], []
    for i, (batch, _ids) in enumerate(loader):
        if i in keep:
            rgbs.append(np.asarray(batch["rgb"], np.float32)[0])
            depths.append(np.asarray(batch["depth"], np.float32)[0])
        if len(rgbs) == len(keep):
            break
    if not rgbs:
        raise QuantizationError(f"--calibration {spec}: the split holds no frames")
    return Calibration(np.stack(rgbs), np.stack(depths), spec)


def _frame_folders(root: pathlib.Path) -> list[pathlib.Path]:
    if (root / "rgb").is_dir() and (root / "depth").is_dir():
        return [root]
    scenes = [p for p in sorted(root.iterdir())
              if p.is_dir() and (p / "rgb").is_dir() and (p / "depth").is_dir()]
    if not scenes:
        raise QuantizationError(f"--calibration {root}: no rgb/ and depth/ folders in it or in "
                                f"its subfolders (a folder of frames or an rgbd_folder root)")
    return scenes


def _folder_inputs(root: pathlib.Path, image_size: Sequence[int], depth_norm: float,
                   count: int, depth_scale: str | None,
                   depth_range: tuple[float, float]) -> Calibration:
    from tdcnet_jax.data import camera  # noqa: PLC0415
    from tdcnet_jax.data.rgbd_folder import CAMERA_FILES  # noqa: PLC0415
    from tdcnet_jax.predict import frame_files, frames  # noqa: PLC0415

    def camera_file(folder: pathlib.Path) -> pathlib.Path | None:
        return next((folder / n for n in CAMERA_FILES if (folder / n).is_file()), None)

    jobs, scales = [], []
    for folder in _frame_folders(root):
        cam_file = camera_file(folder) or (camera_file(root) if folder != root else None)
        cam = camera.read_camera_file(cam_file) if cam_file is not None else None
        found = frame_files.plan_jobs(folder / "rgb", folder / "depth", folder / "rgb", None)
        jobs += found
        scales += [frame_files.scales_for(depth_scale, str(cam_file) if cam_file else None,
                                          cam)] * len(found)
    inputs = [frames.model_inputs(frame_files.load_frame(jobs[i], scales[i], depth_range)[0],
                                  image_size, depth_norm)
              for i in _evenly(len(jobs), count)]
    return Calibration(np.stack([r for r, _ in inputs]), np.stack([d for _, d in inputs]),
                       str(root))
