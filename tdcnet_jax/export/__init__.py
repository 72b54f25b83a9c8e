"""Export of a TDCNet checkpoint to ONNX, and the runtime for the exported model without JAX.

    tdcnet_onnx      the ONNX graph built from the flax variables (``tdcnet_to_onnx``)
    graph            the small graph builder it uses
    onnx_file        a checkpoint as one self-describing .onnx file (``export_checkpoint``)
    openvino_runtime the exported model under OpenVINO (``DepthCompleter(backend="openvino")``)
    onnxruntime_runtime  the same under ONNX Runtime, TensorRT / CUDA / CPU execution providers
                     (``DepthCompleter(backend="onnxruntime")``)

    python -m tdcnet_jax.export --ckpt DIR --out model.onnx

Exporting needs the ``onnx`` package (``pip install 'tdcnet_jax[export]'``); running an exported
model needs only OpenVINO or ONNX Runtime, so ``tdcnet_to_onnx`` is loaded on first use, not on
import.
"""

from __future__ import annotations

import importlib

__all__ = ["tdcnet_to_onnx"]


def __getattr__(name: str):
    if name == "tdcnet_to_onnx":
        return importlib.import_module(f"{__name__}.tdcnet_onnx").tdcnet_to_onnx
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
