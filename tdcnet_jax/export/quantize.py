"""INT8 post-training quantization of an exported TDCNet (``python -m tdcnet_jax.export --int8``).

    frames = calibration.calibration_inputs("synthetic_transparent:train", hw, norm, data)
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

The calibration frames (``Calibration``) come from ``tdcnet_jax.predict.calibration``: a
prepared dataset split, or a folder of frames read the way predict reads them.

Needs the ``[int8]`` extra (nncf, openvino); running the result needs only ``[openvino]``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import tempfile
from typing import Any

import numpy as np

from tdcnet_jax.errors import UserError
from tdcnet_jax.export.openvino_runtime import METADATA_KEY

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
