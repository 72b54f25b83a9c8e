"""Runs an exported TDCNet (``python -m tdcnet_jax.export``) with ONNX Runtime, on an NVIDIA GPU
(TensorRT or CUDA execution provider) or the CPU.

    model = OnnxRuntimeModel("model.onnx")     # providers: TensorRT, CUDA, CPU, as installed
    depth = model(rgb, depth)   # (B, H, W, 3), (B, H, W) float32 model inputs -> (B, H, W)
    model.providers             # what runs it, e.g. ["CPUExecutionProvider"]

Needs only ``onnxruntime`` and numpy at run time (neither JAX nor the exporter's ``onnx``):
``pip install 'tdcnet_jax[onnxruntime]'`` for the CPU build; on an NVIDIA GPU install
``onnxruntime-gpu`` instead (the same ``import onnxruntime``), which brings the CUDA and
TensorRT execution providers. By default the session gets, in this order, those of
``TensorrtExecutionProvider``, ``CUDAExecutionProvider`` and ``CPUExecutionProvider`` that
``onnxruntime.get_available_providers()`` lists (ONNX Runtime gives each node to the first that
runs it); ``providers=[...]`` forces a list (an unavailable name is a one-line UserError).
``providers`` is what the session really uses (ONNX Runtime drops a provider whose libraries
fail to load). Precision: float32 only ("f32", "auto" or None); the INT8 model of ``export
--int8`` is an OpenVINO model (docs/int8.md: ONNX Runtime's own INT8 ran slower than its
float32 on CPUs). ``metadata`` holds what the exporter stored: image size,
depth range and norm, the model config.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import numpy as np

from tdcnet_jax.errors import UserError

PRECISIONS = ("f32", "auto", None)  # all float32
PREFERRED = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
METADATA_KEY = "tdcnet_jax"  # the exporter's metadata_props entry (JSON)
MISSING = ("the ONNX Runtime backend needs the onnxruntime package: pip install -e "
           "\".[onnxruntime]\" in the tdcnet_jax checkout (or pip install "
           "'tdcnet_jax[onnxruntime]'; onnxruntime-gpu on an NVIDIA GPU)")


def _onnxruntime():
    try:
        import onnxruntime  # noqa: PLC0415
    except ImportError as e:
        raise ImportError(MISSING) from e
    return onnxruntime


def available() -> bool:
    """Whether onnxruntime can be imported (checked before any work by the predict CLI)."""
    try:
        _onnxruntime()
    except ImportError:
        return False
    return True


def default_providers(available_providers: Sequence[str]) -> list[str]:
    """TensorRT, CUDA, CPU: those of them in ``available_providers``, in this order."""
    picked = [p for p in PREFERRED if p in available_providers]
    return picked or list(available_providers)


class OnnxRuntimeModel:
    """An exported TDCNet in an ONNX Runtime session (``providers``: None picks, see above)."""

    def __init__(self, path: str | os.PathLike, precision: str = "f32",
                 providers: Sequence[str] | None = None, num_threads: int | None = None):
        if precision not in PRECISIONS:
            raise UserError(f"precision {precision!r}: the onnxruntime backend runs f32 only "
                            f"({precision} runs with backend openvino)")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: no exported model there (python -m "
                                    f"tdcnet_jax.export --ckpt DIR --out {path})")
        ort = _onnxruntime()
        self.path = os.fspath(path)
        installed = list(ort.get_available_providers())
        if providers is None:
            asked = default_providers(installed)
        else:
            asked = [providers] if isinstance(providers, str) else list(providers)
            absent = [p for p in asked if p not in installed]
            if absent or not asked:
                what = f"{', '.join(absent)} not available" if absent else "none given"
                raise UserError(f"onnxruntime providers {asked}: {what}; this onnxruntime has "
                                f"{installed}")
        options = ort.SessionOptions()
        if num_threads:
            options.intra_op_num_threads = int(num_threads)
        try:
            self._session = ort.InferenceSession(self.path, options, providers=asked)
        except Exception as e:  # ONNX Runtime's pybind errors (InvalidProtobuf, Fail, ...)
            if type(e).__module__.split(".")[0] != "onnxruntime":
                raise
            raise UserError(f"{path}: ONNX Runtime cannot load it as a model (damaged, cut "
                            f"short or not an ONNX file); write it again with python -m "
                            f"tdcnet_jax.export") from None
        self.providers: list[str] = list(self._session.get_providers())
        inputs = {i.name: i for i in self._session.get_inputs()}
        if sorted(inputs) != ["depth", "rgb"]:
            raise UserError(f"{path}: inputs {sorted(inputs)}; expected 'rgb' and 'depth' (a "
                            f"model written by tdcnet_jax.export)")
        self._output = self._session.get_outputs()[0].name
        meta = self._session.get_modelmeta().custom_metadata_map
        self.metadata = json.loads(meta[METADATA_KEY]) if METADATA_KEY in meta else {}
        self.precision = "f32"
        shape = inputs["depth"].shape  # (batch, H, W): H, W static
        self.image_size = (int(shape[1]), int(shape[2]))

    @property
    def execution_precision(self) -> str:
        """The precision the session computes in: "f32"."""
        return self.precision

    def __call__(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """rgb (B, H, W, 3) in [0, 1], depth (B, H, W) / depth_norm -> (B, H, W) float32."""
        rgb = np.ascontiguousarray(rgb, np.float32)
        depth = np.ascontiguousarray(depth, np.float32)
        h, w = self.image_size
        if rgb.shape[1:] != (h, w, 3) or depth.shape != rgb.shape[:3]:
            raise UserError(f"ONNX Runtime model {self.path}: inputs rgb {rgb.shape} and depth "
                            f"{depth.shape}; expected (B, {h}, {w}, 3) and (B, {h}, {w})")
        out = self._session.run([self._output], {"rgb": rgb, "depth": depth})[0]
        return np.asarray(out, np.float32)
