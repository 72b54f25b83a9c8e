"""INT8 post-training quantization of an exported TDCNet (``python -m tdcnet_jax.export --int8``).

    frames = calibration_inputs("synthetic_transparent:train", image_size, depth_norm, data)
    settings = quantize_int8("exported/model.onnx", "exported/model_int8.xml", frames)

NNCF (OpenVINO's quantizer, ``nncf.quantize``) turns the exported float32 graph into an OpenVINO
model (``.xml`` with its ``.bin``): int8 weights and activations for the convolutions, the
linear layers and the attention's matrix products, scales taken from the calibration frames'
minimum and maximum (NNCF's default, a mean of per-frame extremes, clipped the far depths and
cost 12 % of whole-frame RMSE); softmax, the norms and the group convolutions stay float32.
docs/int8.md has the measurements behind these choices (ONNX Runtime's static quantization was
as accurate but slower under both runtimes).

The quantized model keeps the exporter's metadata, plus ``precision: "int8"``, the calibration
source and frame count, and its error on those frames (``int8_error``). The check: the int8 and
the float32 model run on the calibration frames under OpenVINO; ``int8_error`` is the RMS of
their difference over the mean float32 depth; above ``max_error`` nothing is written and
``QuantizationError`` says so in one line.

Needs the ``[int8]`` extra (nncf, openvino); running the result needs only ``[openvino]``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import tempfile
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from tdcnet_jax.errors import UserError

METADATA_KEY = "tdcnet_jax"
DEFAULT_FRAMES = 100
DEFAULT_MAX_ERROR = 0.02  # 2 % of the mean depth, RMS (docs/int8.md)
INT8_SUFFIX = "_int8"
MISSING = ("quantization needs nncf and openvino: pip install -e \".[int8]\" in the "
           "tdcnet_jax checkout (or pip install 'tdcnet_jax[int8]')")


class QuantizationError(UserError):
    """A calibration source that gives no frames, or a quantized model that misses the bound."""


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Model inputs for calibration: rgb (N, h, w, 3) in [0, 1], depth (N, h, w) / depth_norm."""

    rgb: np.ndarray
    depth: np.ndarray
    source: str

    def __len__(self) -> int:
        return int(self.rgb.shape[0])


def int8_path(f32_path: str | os.PathLike) -> pathlib.Path:
    """Where ``--int8`` writes the quantized model: ``model.onnx`` -> ``model_int8.xml`` (and
    ``model_int8.bin``)."""
    path = pathlib.Path(f32_path)
    return path.with_name(path.stem + INT8_SUFFIX + ".xml")


def available() -> bool:
    """Whether nncf and openvino can be imported (checked before any work)."""
    try:
        import nncf  # noqa: F401, PLC0415
        import openvino  # noqa: F401, PLC0415
    except ImportError:
        return False
    return True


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
                   frames: int, depth_scale: str | None,
                   depth_range: tuple[float, float]) -> Calibration:
    from tdcnet_jax.data import camera, preprocess  # noqa: PLC0415
    from tdcnet_jax.predict import frame_files  # noqa: PLC0415

    jobs, scales = [], []
    for folder in _frame_folders(root):
        cam_file = next((folder / n for n in ("camera.json", "camera.yaml", "camera.yml")
                         if (folder / n).is_file()), None)
        if cam_file is None and folder != root:
            cam_file = next((root / n for n in ("camera.json", "camera.yaml", "camera.yml")
                             if (root / n).is_file()), None)
        cam = camera.read_camera_file(cam_file) if cam_file is not None else None
        found = frame_files.plan_jobs(folder / "rgb", folder / "depth", folder / "rgb", None)
        jobs += found
        scales += [frame_files.scales_for(depth_scale, str(cam_file) if cam_file else None,
                                          cam)] * len(found)
    hw = (int(image_size[0]), int(image_size[1]))
    rgbs, depths = [], []
    for i in _evenly(len(jobs), frames):
        frame, _ = frame_files.load_frame(jobs[i], scales[i], depth_range)
        rgbs.append(preprocess.resize_rgb(frame.rgb, hw) / np.float32(255.0))
        depths.append(preprocess.resize_nearest(frame.depth, hw) / np.float32(depth_norm))
    return Calibration(np.stack(rgbs).astype(np.float32), np.stack(depths).astype(np.float32),
                       str(root))


def int8_error(f32_out: np.ndarray, int8_out: np.ndarray) -> float:
    """RMS of (int8 - f32) over the mean float32 depth, every pixel of every frame."""
    f32_out = np.asarray(f32_out, np.float64)
    diff = np.asarray(int8_out, np.float64) - f32_out
    return float(np.sqrt(np.mean(diff ** 2)) / max(np.mean(np.abs(f32_out)), 1e-12))


def _outputs(core: Any, model: Any, calibration: Calibration) -> np.ndarray:
    compiled = core.compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    request = compiled.create_infer_request()
    return np.concatenate([
        np.array(request.infer({"rgb": calibration.rgb[i:i + 1],
                                "depth": calibration.depth[i:i + 1]})[0])
        for i in range(len(calibration))])


def quantize_int8(f32_path: str | os.PathLike, out: str | os.PathLike,
                  calibration: Calibration,
                  max_error: float = DEFAULT_MAX_ERROR) -> dict[str, Any]:
    """Quantizes the exported float32 model at ``f32_path`` into the OpenVINO model ``out``
    (``.xml``, its weights in the ``.bin`` beside it; never a partial or an unchecked file under
    those names); returns the metadata written (with ``int8_error``)."""
    try:
        import nncf  # noqa: PLC0415
        import openvino as ov  # noqa: PLC0415
        from nncf.quantization.advanced_parameters import (  # noqa: PLC0415
            AdvancedQuantizationParameters,
        )
        from nncf.quantization.range_estimator import (  # noqa: PLC0415
            RangeEstimatorParametersSet,
        )
    except ImportError as e:
        raise ImportError(MISSING) from e
    if len(calibration) == 0:
        raise QuantizationError(f"--calibration {calibration.source}: no frames")
    out = pathlib.Path(out)
    core = ov.Core()
    model = core.read_model(os.fspath(f32_path))
    h, w = calibration.rgb.shape[1:3]
    model.reshape({"rgb": [1, h, w, 3], "depth": [1, h, w]})
    frames = [{"rgb": calibration.rgb[i:i + 1], "depth": calibration.depth[i:i + 1]}
              for i in range(len(calibration))]
    quantized = nncf.quantize(
        model, nncf.Dataset(frames), subset_size=len(frames),
        target_device=nncf.TargetDevice.CPU,
        advanced_parameters=AdvancedQuantizationParameters(
            activations_range_estimator_params=RangeEstimatorParametersSet.MINMAX))
    error = int8_error(_outputs(core, model, calibration),
                       _outputs(core, quantized, calibration))
    if not error <= max_error:
        raise QuantizationError(
            f"{out}: not written; the INT8 model's error on the {len(calibration)} calibration "
            f"frames of {calibration.source} is {100 * error:.2f} % of the mean depth (RMS), "
            f"above --max_int8_error {100 * max_error:g} %; calibrate on frames like the "
            f"deployment's, or run the float32 model")
    settings = {}
    if model.has_rt_info(["framework", METADATA_KEY]):
        settings = json.loads(model.get_rt_info(["framework", METADATA_KEY]).astype(str))
    settings.update(precision="int8", calibration=calibration.source,
                    calibration_frames=len(calibration), int8_error=error)
    quantized.set_rt_info(json.dumps(settings), ["framework", METADATA_KEY])
    quantized.reshape({"rgb": [-1, h, w, 3], "depth": [-1, h, w]})  # the batch free again
    with tempfile.TemporaryDirectory(prefix=".tdcnet_int8_", dir=out.parent) as tmp:
        xml = pathlib.Path(tmp) / out.name
        ov.save_model(quantized, xml, compress_to_fp16=False)
        xml.with_suffix(".bin").replace(out.with_suffix(".bin"))
        xml.replace(out)
    return settings
