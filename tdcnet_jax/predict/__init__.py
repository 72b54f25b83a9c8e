"""Depth completion of a user's own RGB-D frames: the ``DepthCompleter`` API.

    completer = DepthCompleter.from_checkpoint("checkpoints/transcg_official")
    depth_m = completer(rgb, depth, depth_scale=0.001)   # (H, W) float32 metres, input size

What the frames must be, and the errors bad ones raise (``InputError``), are in
``tdcnet_jax.predict.frames``; the command line (``python -m tdcnet_jax.predict``) is
``tdcnet_jax.commands.predict``.

Steps, as in training (tdcnet_jax.data.preprocess): units -> metres with the strict range cut
of the checkpoint's ``data`` config (depth outside [depth_min, depth_max] becomes missing), RGB
bilinear and depth nearest resize (OpenCV) to the checkpoint's ``image_size``, rgb / 255, depth /
depth_norm; the jitted model of ``tdcnet_jax.inference`` (compiled once per batch shape: every
frame is resized to one size, so frames of any sizes share a batch; ``warmup`` compiles ahead);
the prediction times depth_norm, resized back to the input size, bilinearly by default
(``upsampling="nearest"`` or ``"edge_aware"`` keep depth edges sharp: ``point_cloud`` uses
nearest, so no "flying pixels" lie between an object and the surface behind it). Last, the
model's output and the measured depth are composed by ``compose`` (``inference.compose_depth``):
``"agreeing"`` (the default) keeps the measured depth where it is valid and agrees with the
model, ``"measured"`` (or ``keep_measured=True``) wherever it is valid, ``"model"`` returns the
network's output alone (the official code's); ``mask``, True where the prediction must be used
(e.g. the transparent objects), overrides the measurement in either of the first two.

CPU deployment without JAX compute: ``DepthCompleter.from_checkpoint(path, backend="openvino")``
runs a model exported by ``python -m tdcnet_jax.export`` (``path``: the .onnx file, or a folder
holding ``model.onnx``) with OpenVINO (``tdcnet_jax.export.openvino_runtime``; ``precision`` "bf16"
uses the CPU's bf16 units), with the same steps around it; the image size, depth range and
depth_norm come from the exported file. On the command line: ``--backend openvino --precision
bf16``. ``backend="onnxruntime"`` runs the same file with ONNX Runtime
(``tdcnet_jax.export.onnxruntime_runtime``: the TensorRT or CUDA execution provider where
onnxruntime-gpu has them, else the CPU; f32 only; ``providers=[...]`` forces a list).
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from tdcnet_jax import checkpoints, inference
from tdcnet_jax.data import camera
from tdcnet_jax.errors import UserError
from tdcnet_jax.export import onnxruntime_runtime, openvino_runtime
from tdcnet_jax.predict.frames import Frame, InputError, prepare_frame
from tdcnet_jax.predict.frames import model_inputs as frame_model_inputs

__all__ = ["DepthCompleter", "Frame", "InputError", "compose_rule", "completer_options"]


def completer_options(checkpoint_config: Mapping[str, Any], where: str) -> dict:
    """The ``DepthCompleter`` keywords a checkpoint's config fixes: image_size, depth_min,
    depth_max, depth_norm (CheckpointError naming ``where`` if the config lacks them)."""
    data = checkpoints.eval_data_config(None, checkpoint_config, where)
    return {key: data[key] for key in ("image_size", "depth_min", "depth_max", "depth_norm")}


EXPORTED_NAME = "model.onnx"  # what an exported model's folder holds
INT8_NAME = "model_int8.xml"  # and its INT8 quantization (export --int8), an OpenVINO model
BACKENDS = ("jax", "openvino", "onnxruntime")
EXPORTED_BACKENDS = ("openvino", "onnxruntime")  # what runs an exported model


def exported_file(path, precision: str | None = None) -> pathlib.Path:
    """The file of an exported model ``path`` names: ``path`` itself, or a folder's model.onnx
    (its model_int8.xml for ``precision="int8"``)."""
    path = pathlib.Path(path)
    if not path.is_dir():
        return path
    return path / (INT8_NAME if precision == "int8" else EXPORTED_NAME)


def compose_rule(compose: str | None, keep_measured: bool = False, mask: Any = None) -> str:
    """The composition rule of ``compose`` (None: ``inference.DEFAULT_COMPOSE``) and the older
    ``keep_measured=True`` (= "measured"); UserError for a conflict, an unknown rule or a mask
    with "model" (which ignores the measurement)."""
    if keep_measured:
        if compose not in (None, "measured"):
            raise UserError(f"keep_measured=True is compose='measured', not {compose!r}")
        compose = "measured"
    rule = inference.DEFAULT_COMPOSE if compose is None else compose
    if rule not in inference.COMPOSE_RULES:
        raise UserError(f"compose {rule!r}: expected one of {inference.COMPOSE_RULES}")
    if mask is not None and rule == "model":
        raise UserError("mask: compose='model' returns the prediction everywhere; the mask "
                        "only marks where the measurement is overridden")
    return rule


class DepthCompleter:
    """A TDCNet with the resizing and range rules of the checkpoint it was trained with.

    ``completer(rgb, depth, depth_scale=None, compose="agreeing", mask=None, batch_size=None,
    color_order="rgb", upsampling="bilinear")``:
      rgb: (H, W, 3) uint8, or (B, H, W, 3), or a list of frames of any sizes.
      depth: (H, W) raw depth (see tdcnet_jax.predict.frames), or (B, H, W), or a list.
      depth_scale: metres per unit, or a RealSense model name ("d435", "d405", "l515").
      returns: (H, W) / (B, H, W) / a list of float32 metres at each input's resolution.
    ``completer.point_cloud(rgb, depth, k, ...)``: (N, 3) metres and (N, 3) colours.
    """

    def __init__(self, model, variables: Mapping[str, Any], *, image_size: Sequence[int],
                 depth_min: float = 0.0, depth_max: float = 10.0, depth_norm: float = 1.0):
        self.model = model
        self.variables = inference.eval_variables(variables)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.depth_range = (float(depth_min), float(depth_max))
        self.depth_norm = float(depth_norm)
        self._forward = inference.make_forward_fn(model, depth_norm=self.depth_norm)
        self._runner = None  # an exported model's runner in place of the JAX forward
        self._backend = "jax"

    @classmethod
    def from_checkpoint(cls, path, step: int | None = None, *, backend: str = "jax",
                        precision: str | None = "auto",
                        providers: Sequence[str] | None = None) -> DepthCompleter:
        """From a model checkpoint, a ``checkpoints/`` folder or a training workdir
        (``backend="jax"``), or from an exported model (``backend="openvino"`` or
        ``"onnxruntime"``, see ``from_exported``; ``precision`` and ``providers`` apply to
        them only)."""
        if backend in EXPORTED_BACKENDS:
            if step is not None:
                raise UserError("step: an exported model holds one set of weights")
            return cls.from_exported(path, precision, backend=backend, providers=providers)
        if backend != "jax":
            raise UserError(f"backend {backend!r}; expected one of {BACKENDS}")
        if providers is not None:
            raise UserError("providers: ONNX Runtime's execution providers, for "
                            "backend='onnxruntime' only")
        if precision == "int8":
            raise UserError("precision 'int8' runs a model exported with --int8: give "
                            "backend='openvino' or 'onnxruntime' and the exported file or folder")
        model, variables, config = checkpoints.load(path, step)
        return cls(model, variables, **completer_options(config, str(path)))

    @classmethod
    def from_exported(cls, path, precision: str | None = "auto", *, backend: str = "openvino",
                      providers: Sequence[str] | None = None) -> DepthCompleter:
        """An exported model (``python -m tdcnet_jax.export``: the .onnx file or a folder
        holding ``model.onnx``) run by OpenVINO (precision "f32", "bf16" or "auto") or by ONNX
        Runtime (``backend="onnxruntime"``: precision "f32" or "auto", which is f32;
        "int8" (OpenVINO) runs the INT8 model of ``export --int8``, a folder's
        ``model_int8.xml``; None runs a file at its own precision (int8 or f32);
        ``providers`` forces ONNX Runtime's execution providers, default TensorRT, CUDA, CPU
        as installed)."""
        file = exported_file(path, precision)
        if backend == "onnxruntime":
            runner = onnxruntime_runtime.OnnxRuntimeModel(file, precision, providers)
        elif backend == "openvino":
            if providers is not None:
                raise UserError("providers: ONNX Runtime's execution providers, for "
                                "backend='onnxruntime' only")
            runner = openvino_runtime.OpenVINOModel(file, precision)
        else:
            raise UserError(f"backend {backend!r}; an exported model runs with one of "
                            f"{EXPORTED_BACKENDS}")
        meta = runner.metadata
        missing = [k for k in ("depth_min", "depth_max", "depth_norm") if k not in meta]
        if missing:
            raise checkpoints.CheckpointError(
                f"{file}: no {', '.join(missing)} in its metadata; export it with python -m "
                f"tdcnet_jax.export")
        self = cls.__new__(cls)
        self.model = self.variables = self._forward = None
        self.image_size = runner.image_size
        self.depth_range = (float(meta["depth_min"]), float(meta["depth_max"]))
        self.depth_norm = float(meta["depth_norm"])
        self._runner = runner
        self._backend = backend
        return self

    @property
    def backend(self) -> str:
        """What runs the model: "jax", "openvino" or "onnxruntime"."""
        return self._backend

    @property
    def providers(self) -> list[str]:
        """ONNX Runtime's execution providers the session uses, first the main one (e.g.
        ["CUDAExecutionProvider", "CPUExecutionProvider"]); [] for the other backends."""
        return list(getattr(self._runner, "providers", []))

    @property
    def precision(self) -> str:
        """The precision the model computes in: OpenVINO's choice for the CPU (compiling the
        model for batch 1 if nothing is compiled yet), ONNX Runtime's f32, or the JAX model's
        dtype; "f32", "bf16" or "f16"."""
        if self._runner is not None:
            return self._runner.execution_precision
        name = jnp.dtype(getattr(self.model, "dtype", jnp.float32)).name
        return {"float32": "f32", "bfloat16": "bf16", "float16": "f16"}.get(name, name)

    @property
    def traces(self) -> dict[tuple[int, ...], int]:
        """How often the model was traced (compiled) for each (B, h, w, 3) input shape."""
        if self._runner is not None:
            return {}
        return inference.traces(self.model, self.depth_norm)

    def prepare(self, rgb: Any, depth: Any, depth_scale: float | str | None = None,
                mask: Any = None, *, names: tuple[str, str, str] = ("rgb", "depth", "mask"),
                color_order: str = "rgb") -> Frame:
        """``prepare_frame`` with this checkpoint's depth range."""
        return prepare_frame(rgb, depth, depth_scale, self.depth_range, mask, names,
                             color_order)

    def warmup(self, shape: Sequence[int] = (1,)) -> None:
        """Compiles the model for batches of ``shape[0]`` frames (``shape``: (B,), (B, H, W) or
        (H, W) = one frame), so that the first real call does not wait for it. Every frame is
        resized to the model's size, so only the batch size matters."""
        b = int(shape[0]) if len(shape) != 2 else 1
        h, w = self.image_size
        self.predict_model_size(np.zeros((b, h, w, 3), np.float32),
                                np.zeros((b, h, w), np.float32))

    def model_inputs(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """(h, w, 3) float32 RGB in [0, 1] and (h, w) float32 depth / depth_norm, model size."""
        return frame_model_inputs(frame, self.image_size, self.depth_norm)

    def predict_model_size(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The jitted model: (B, h, w, 3), (B, h, w) model inputs -> (B, h, w) metres."""
        if self._runner is not None:
            return self._runner(rgb, depth) * np.float32(self.depth_norm)
        return np.asarray(self._forward(self.variables, jnp.asarray(rgb), jnp.asarray(depth)))

    def predict_frames(self, frames: Sequence[Frame], batch_size: int | None = None
                       ) -> list[np.ndarray]:
        """The model's (h, w) float32 metres at its own size, one per frame.

        Frames run in batches of ``batch_size`` (default: all at once); a short last batch is
        padded with copies of its last frame, so one compiled shape serves every batch.
        """
        frames = list(frames)
        if not frames:
            return []
        batch_size = len(frames) if batch_size is None else int(batch_size)
        if batch_size < 1:
            raise UserError(f"batch_size {batch_size}: expected >= 1")
        outputs = []
        for start in range(0, len(frames), batch_size):
            chunk = frames[start:start + batch_size]
            inputs = [self.model_inputs(f) for f in chunk]
            inputs += [inputs[-1]] * (batch_size - len(chunk))
            pred = self.predict_model_size(np.stack([i[0] for i in inputs]),
                                           np.stack([i[1] for i in inputs]))
            outputs += list(pred[:len(chunk)])
        return outputs

    def finish(self, frame: Frame, prediction: np.ndarray, compose: str | None = None,
               upsampling: str = "bilinear") -> np.ndarray:
        """A model-size prediction -> (H, W) float32 metres at the frame's resolution
        (``upsampling``: "bilinear", "nearest" or "edge_aware", ``camera.upsample_depth``),
        composed with the frame's measured depth by ``compose`` (``inference.COMPOSE_RULES``,
        None: ``inference.DEFAULT_COMPOSE``); the frame's mask marks where the prediction is
        used whatever the measurement says.
        """
        rule = compose_rule(compose)
        if upsampling not in camera.UPSAMPLING:
            raise UserError(f"upsampling {upsampling!r}: expected one of {camera.UPSAMPLING}")
        out = camera.upsample_depth(prediction, frame.hw, upsampling).astype(np.float32)
        out = inference.compose_depth(out, frame.depth, rule, use_prediction=frame.mask)
        return np.maximum(out, 0).astype(np.float32)

    def complete(self, frames: Sequence[Frame], batch_size: int | None = None,
                 compose: str | None = None, upsampling: str = "bilinear") -> list[np.ndarray]:
        """Completed depth, (H, W) float32 metres at each frame's resolution:
        ``finish(frame, p, compose, upsampling)`` of each of ``predict_frames``."""
        rule = compose_rule(compose)
        if upsampling not in camera.UPSAMPLING:
            raise UserError(f"upsampling {upsampling!r}: expected one of {camera.UPSAMPLING}")
        frames = list(frames)
        return [self.finish(f, p, rule, upsampling)
                for f, p in zip(frames, self.predict_frames(frames, batch_size))]

    def point_cloud(self, rgb: Any, depth: Any, k: Any, depth_scale: float | str | None = None,
                    *, color_order: str = "rgb", clip: tuple[float, float] | None = None,
                    upsampling: str = "nearest", compose: str | None = None,
                    keep_measured: bool = False,
                    mask: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """One frame's completed depth as a point cloud: ((N, 3) float32 metres, camera frame
        x right, y down, z forward; (N, 3) uint8 R, G, B). k: (3, 3) at the frame's resolution;
        clip: (min, max) metres kept. Nearest upsampling by default, so every point lies on a
        surface the model predicted (no points between an object and what is behind it)."""
        rule = compose_rule(compose, keep_measured, mask)
        frame = self.prepare(rgb, depth, depth_scale, mask, color_order=color_order)
        completed = self.complete([frame], compose=rule, upsampling=upsampling)[0]
        return camera.point_cloud(completed, frame.rgb, np.asarray(k, np.float64), clip)

    def __call__(self, rgb: Any, depth: Any, depth_scale: float | str | None = None, *,
                 compose: str | None = None, keep_measured: bool = False, mask: Any = None,
                 batch_size: int | None = None, color_order: str = "rgb",
                 upsampling: str = "bilinear"):
        """Completed depth in metres at the input resolution (see the class docstring).

        compose: ``inference.COMPOSE_RULES`` (None: "agreeing"); keep_measured=True is
        compose="measured". mask: like depth (one (H, W) per frame), True where the prediction
        must be used (not with compose="model"). NaN / inf depth is missing (as 0).
        """
        compose = compose_rule(compose, keep_measured, mask)
        listed = isinstance(rgb, (list, tuple))
        rgb_arr = None if listed else np.asarray(rgb)
        batched = listed or rgb_arr.ndim == 4
        if not batched:
            frame = self.prepare(rgb_arr, depth, depth_scale, mask, color_order=color_order)
            return self.complete([frame], compose=compose, upsampling=upsampling)[0]
        rgbs = list(rgb) if listed else list(rgb_arr)
        depths = list(depth) if isinstance(depth, (list, tuple)) else list(np.asarray(depth))
        masks = [None] * len(rgbs) if mask is None else (
            list(mask) if isinstance(mask, (list, tuple)) else list(np.asarray(mask)))
        if not len(depths) == len(rgbs) == len(masks):
            raise InputError(f"{len(rgbs)} rgb frames but {len(depths)} depth frames"
                             + ("" if mask is None else f" and {len(masks)} masks")
                             + "; give one of each per frame")
        frames = [self.prepare(r, d, depth_scale, m, color_order=color_order,
                               names=(f"rgb[{i}]", f"depth[{i}]", f"mask[{i}]"))
                  for i, (r, d, m) in enumerate(zip(rgbs, depths, masks))]
        out = self.complete(frames, batch_size, compose, upsampling)
        return out if listed else np.stack(out)
