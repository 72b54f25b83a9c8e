"""Export of a TDCNet checkpoint to ONNX, for runtimes without JAX (e.g.
``tdcnet_jax.export.openvino_runtime``).

    python -m tdcnet_jax.export --ckpt DIR --out model.onnx

Needs the ``onnx`` package (``pip install 'tdcnet_jax[export]'``).
"""

from tdcnet_jax.export.tdcnet_onnx import tdcnet_to_onnx

__all__ = ["tdcnet_to_onnx"]
