"""``python -m tdcnet_jax.export --ckpt DIR --out model.onnx [--image_size H,W] [--step N]``
(``tdcnet-export``): a checkpoint as one ONNX file (``tdcnet_jax.export.onnx_file``).

The file holds the checkpoint's eval-mode network (weights inside) at the checkpoint's
``data.image_size`` (or ``--image_size``), with the settings ``tdcnet_jax.export.openvino_runtime``
needs in its metadata. Bad input ends with one ``error:`` line and status 2, having written
nothing.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
from collections.abc import Sequence

from tdcnet_jax.commands import cli


@dataclasses.dataclass(frozen=True)
class ExportOptions:
    """The command's options (``parse_options``)."""

    ckpt: str
    out: pathlib.Path
    step: int | None = None
    image_size: str = ""


def parse_options(argv: Sequence[str] | None) -> ExportOptions:
    p = cli.ArgumentParser(prog="python -m tdcnet_jax.export",
                           description="Export a TDCNet checkpoint to ONNX.")
    p.add_argument("--ckpt", required=True, help="model checkpoint, checkpoints/ or workdir")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: best)")
    p.add_argument("--image_size", default="",
                   help="H,W the graph runs at (default: the checkpoint's data.image_size)")
    args = p.parse_args(argv)
    return ExportOptions(args.ckpt, pathlib.Path(args.out), args.step, args.image_size)


def run(options: ExportOptions) -> None:
    from tdcnet_jax.export import onnx_file  # noqa: PLC0415 (after the flags: --help is fast)

    size = onnx_file.parse_image_size(options.image_size) if options.image_size else None
    onnx_file.check_out_file(options.out)
    cli.check_output_folder(options.out.parent, "--out")
    path = onnx_file.export_checkpoint(options.ckpt, options.out, options.step, size)
    print(f"{path}  ({path.stat().st_size / 2**20:.1f} MiB)")


def main(argv: Sequence[str] | None = None) -> int:
    """Bad input ends with one ``error:`` line, status 2."""
    return cli.run_main(lambda a: run(parse_options(a)), argv)


if __name__ == "__main__":
    sys.exit(main())
