"""A checkpoint as one ONNX file: the graph (``tdcnet_onnx``) with the settings it runs with.

    path = export_checkpoint("runs/synthetic", "exported/model.onnx")

The file holds the checkpoint's eval-mode network (weights inside) at the checkpoint's
``data.image_size`` (or ``image_size``), and in its metadata (key ``METADATA_KEY``, JSON) the
image size, depth range, depth norm and model config, which ``openvino_runtime`` reads.
"""

from __future__ import annotations

import json
import os
import pathlib

from tdcnet_jax import checkpoints
from tdcnet_jax.errors import UserError
from tdcnet_jax.export.tdcnet_onnx import tdcnet_to_onnx
from tdcnet_jax.models import model_config_dict

METADATA_KEY = "tdcnet_jax"


class ExportError(UserError):
    """An output path or image size that cannot be exported to (the message names it)."""


def parse_image_size(text: str) -> tuple[int, int]:
    """``"240,320"`` -> (240, 320); ExportError otherwise."""
    try:
        h, w = (int(s) for s in text.split(","))
    except ValueError:
        raise ExportError(f"--image_size {text!r}: expected H,W, e.g. 240,320") from None
    return h, w


def check_out_file(out: pathlib.Path) -> None:
    """Refuses an output that is not a ``.onnx`` file name (before any work)."""
    if out.suffix != ".onnx":
        raise ExportError(f"--out {out}: expected a file name ending in .onnx")
    if out.is_dir():
        raise ExportError(f"--out {out}: is a folder; expected a .onnx file name")


def export_checkpoint(ckpt: str | os.PathLike, out: str | os.PathLike, step: int | None = None,
                      image_size: tuple[int, int] | None = None) -> pathlib.Path:
    """Loads the checkpoint, builds the graph and writes it to ``out`` (never a partial file
    under that name); returns the path."""
    import onnx  # noqa: PLC0415 (the [export] extra)

    out = pathlib.Path(out)
    check_out_file(out)
    model, variables, config = checkpoints.load(ckpt, step)
    data = checkpoints.eval_data_config(None, config, str(ckpt))
    image_size = tuple(data.image_size) if image_size is None else image_size
    metadata = {"image_size": list(image_size), "depth_min": data.depth_min,
                "depth_max": data.depth_max, "depth_norm": data.depth_norm,
                "model": model_config_dict(model)}
    proto = tdcnet_to_onnx(model, variables, image_size, {METADATA_KEY: json.dumps(metadata)})
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    onnx.save(proto, tmp)
    tmp.replace(out)
    return out
