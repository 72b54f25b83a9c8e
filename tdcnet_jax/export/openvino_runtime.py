"""Runs an exported TDCNet (``python -m tdcnet_jax.export``) with OpenVINO, e.g. on a robot's CPU.

    model = OpenVINOModel("model.onnx", precision="bf16")
    depth = model(rgb, depth)   # (B, H, W, 3), (B, H, W) float32 model inputs -> (B, H, W)

Needs only ``openvino`` and numpy at run time (neither JAX nor the exporter's ``onnx``).
``precision``: "f32", "bf16" (the CPU's bf16 units, AMX or AVX512-BF16, where it has them),
"auto" (OpenVINO's default for the device, bf16 on such CPUs), "int8" (a model quantized by
``python -m tdcnet_jax.export --int8``: its quantized layers in int8, the rest in f32) or None
(the file's own: int8 for a quantized file, else f32). A quantized file runs only as "int8" or
"auto", a float one never as "int8". The graph's batch dimension is
free; each batch size gets its own compiled (static-shape) model, the first call per size
compiling it. ``metadata`` holds what the exporter stored: image size, depth range and norm,
the model config.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from tdcnet_jax.errors import UserError
from tdcnet_jax.export.precision import check_precision

PRECISIONS = {"f32": "f32", "bf16": "bf16", "auto": None, "int8": "f32", None: None}
METADATA_KEY = "tdcnet_jax"  # the exporter's metadata_props entry (JSON)
MISSING = ("the OpenVINO backend needs the openvino package: pip install -e \".[openvino]\" in "
           "the tdcnet_jax checkout (or pip install 'tdcnet_jax[openvino]')")


def _openvino():
    try:
        import openvino  # noqa: PLC0415
    except ImportError as e:
        raise ImportError(MISSING) from e
    return openvino


def available() -> bool:
    """Whether openvino can be imported (checked before any work by the predict CLI)."""
    try:
        _openvino()
    except ImportError:
        return False
    return True


class OpenVINOModel:
    """An exported TDCNet compiled by OpenVINO for ``device`` (default "CPU")."""

    def __init__(self, path: str | os.PathLike, precision: str | None = "auto",
                 device: str = "CPU", num_threads: int | None = None):
        if precision not in PRECISIONS:
            raise UserError(f"precision {precision!r}; expected one of "
                            f"{tuple(k for k in PRECISIONS if k)}")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: no exported model there (python -m "
                                    f"tdcnet_jax.export --ckpt DIR --out {path})")
        ov = _openvino()
        self.path = os.fspath(path)
        self.device = device
        self._core = ov.Core()
        try:
            self._model = self._core.read_model(self.path)
        except RuntimeError:  # OpenVINO's reader raises a multi-line C++ trace
            raise UserError(f"{path}: OpenVINO cannot read it as a model (damaged, cut short or "
                             f"not an ONNX file); write it again with python -m "
                             f"tdcnet_jax.export") from None
        names = sorted(p.get_any_name() for p in self._model.inputs)
        if names != ["depth", "rgb"]:
            raise UserError(f"{path}: inputs {names}; expected 'rgb' and 'depth' (a model "
                             f"written by tdcnet_jax.export)")
        self.metadata = self._read_metadata()
        self.quantized = self.metadata.get("precision") == "int8"
        self.precision = precision = check_precision(self.path, precision, self.quantized)
        shape = self._model.input("depth").get_partial_shape()  # (batch, H, W), H, W static
        self.image_size = (shape[1].get_length(), shape[2].get_length())
        self._config: dict[str, Any] = {}
        if PRECISIONS[precision] and not (self.quantized and precision == "auto"):
            self._config["INFERENCE_PRECISION_HINT"] = PRECISIONS[precision]
        if num_threads:
            self._config["INFERENCE_NUM_THREADS"] = int(num_threads)
        self._compiled: dict[int, Any] = {}
        self._requests: dict[int, Any] = {}

    def _read_metadata(self) -> dict:
        if not self._model.has_rt_info(["framework", METADATA_KEY]):
            return {}
        return json.loads(self._model.get_rt_info(["framework", METADATA_KEY]).astype(str))

    def compiled(self, batch: int):
        """The model compiled for batch size ``batch`` (compiled on first use)."""
        if batch not in self._compiled:
            model = self._model.clone()
            h, w = self.image_size
            model.reshape({"rgb": [batch, h, w, 3], "depth": [batch, h, w]})
            self._compiled[batch] = self._core.compile_model(model, self.device, self._config)
            self._requests[batch] = self._compiled[batch].create_infer_request()
        return self._compiled[batch]

    @property
    def execution_precision(self) -> str:
        """The precision OpenVINO chose (of the first compiled batch size), e.g. "bf16"; "int8"
        for a quantized model."""
        if self.quantized:
            return "int8"
        compiled = next(iter(self._compiled.values()), None) or self.compiled(1)
        return compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()

    def __call__(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """rgb (B, H, W, 3) in [0, 1], depth (B, H, W) / depth_norm -> (B, H, W) float32."""
        rgb = np.ascontiguousarray(rgb, np.float32)
        depth = np.ascontiguousarray(depth, np.float32)
        h, w = self.image_size
        if rgb.shape[1:] != (h, w, 3) or depth.shape != rgb.shape[:3]:
            raise UserError(f"OpenVINO model {self.path}: inputs rgb {rgb.shape} and depth "
                             f"{depth.shape}; expected (B, {h}, {w}, 3) and (B, {h}, {w})")
        self.compiled(rgb.shape[0])
        out = self._requests[rgb.shape[0]].infer({"rgb": rgb, "depth": depth})
        return np.array(next(iter(out.values())), np.float32)  # a copy: the request reuses it
