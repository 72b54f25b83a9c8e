"""``python -m tdcnet_jax.export --ckpt DIR --out model.onnx [--image_size H,W] [--step N]
[--int8 --calibration SPEC]`` (``tdcnet-export``): a checkpoint as one ONNX file
(``tdcnet_jax.export.onnx_file``), and with ``--int8`` also its INT8 quantization beside it
(``model_int8.xml`` and ``.bin``, an OpenVINO model: ``tdcnet_jax.export.quantize``).

The file holds the checkpoint's eval-mode network (weights inside) at the checkpoint's
``data.image_size`` (or ``--image_size``), with the settings the runtimes need in its metadata.
``--calibration``: ``NAME:SPLIT`` (a prepared dataset split, in the checkpoint's
``data.data_dir`` or ``--data_dir``) or a folder of frames (``rgb/`` and ``depth/`` paired by
stem, or an ``rgbd_folder`` root); ``--calibration_frames`` of them, spread over it, are used.
The INT8 model is refused (nothing written) when its error on those frames passes
``--max_int8_error``. Bad input ends with one ``error:`` line and status 2, having written
nothing.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
import tempfile
from collections.abc import Sequence

from tdcnet_jax.commands import cli

DEFAULT_FRAMES = 100  # = quantize.DEFAULT_FRAMES (not imported: --help stays fast)
DEFAULT_MAX_ERROR = 0.02  # = quantize.DEFAULT_MAX_ERROR


@dataclasses.dataclass(frozen=True)
class ExportOptions:
    """The command's options (``parse_options``)."""

    ckpt: str
    out: pathlib.Path
    step: int | None = None
    image_size: str = ""
    int8: bool = False
    calibration: str | None = None
    calibration_frames: int = DEFAULT_FRAMES
    max_int8_error: float = DEFAULT_MAX_ERROR
    depth_scale: str | None = None
    data_dir: str | None = None


def parse_options(argv: Sequence[str] | None) -> ExportOptions:
    p = cli.ArgumentParser(prog="python -m tdcnet_jax.export",
                           description="Export a TDCNet checkpoint to ONNX.")
    p.add_argument("--ckpt", required=True, help="model checkpoint, checkpoints/ or workdir")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: best)")
    p.add_argument("--image_size", default="",
                   help="H,W the graph runs at (default: the checkpoint's data.image_size)")
    p.add_argument("--int8", action="store_true",
                   help="also write the INT8 quantization (an OpenVINO model, OUT's name + "
                        "_int8.xml and .bin; the [int8] extra)")
    p.add_argument("--calibration", default=None,
                   help="--int8's calibration frames: NAME:SPLIT of a prepared dataset, or a "
                        "folder with rgb/ and depth/ (or an rgbd_folder root)")
    p.add_argument("--calibration_frames", type=int, default=DEFAULT_FRAMES,
                   help=f"how many calibration frames, spread over the source "
                        f"(default {DEFAULT_FRAMES})")
    p.add_argument("--max_int8_error", type=float, default=DEFAULT_MAX_ERROR,
                   help=f"refuse an INT8 model whose RMS difference to the float32 model on the "
                        f"calibration frames passes this fraction of the mean depth (default "
                        f"{DEFAULT_MAX_ERROR})")
    p.add_argument("--depth_scale", default=None,
                   help="metres per depth unit of a calibration folder's frames (default: its "
                        "camera.json, else predict's default)")
    p.add_argument("--data_dir", default=None,
                   help="where a NAME:SPLIT calibration set is prepared (default: the "
                        "checkpoint's data.data_dir)")
    args = p.parse_args(argv)
    if args.int8 != (args.calibration is not None):
        p.error("--int8 and --calibration go together: the INT8 model is calibrated on frames")
    if args.calibration_frames < 1:
        p.error(f"--calibration_frames {args.calibration_frames}: expected >= 1")
    if not args.max_int8_error > 0:
        p.error(f"--max_int8_error {args.max_int8_error}: expected > 0")
    return ExportOptions(args.ckpt, pathlib.Path(args.out), args.step, args.image_size,
                         args.int8, args.calibration, args.calibration_frames,
                         args.max_int8_error, args.depth_scale, args.data_dir)


def _calibration(options: ExportOptions, size: tuple[int, int] | None):
    from tdcnet_jax import checkpoints  # noqa: PLC0415
    from tdcnet_jax.predict import calibration  # noqa: PLC0415

    config = checkpoints.load_config(options.ckpt, options.step)
    data = checkpoints.eval_data_config(config.get("data"), config, options.ckpt)
    if options.data_dir is not None:
        data.data_dir = options.data_dir
    image_size = size or tuple(data.image_size)
    return calibration.calibration_inputs(
        options.calibration, image_size, float(data.depth_norm), data,
        options.calibration_frames, options.depth_scale,
        (float(data.depth_min), float(data.depth_max)))


def run(options: ExportOptions) -> None:
    from tdcnet_jax.export import onnx_file, quantize  # noqa: PLC0415 (after the flags)

    size = onnx_file.parse_image_size(options.image_size) if options.image_size else None
    onnx_file.check_out_file(options.out)
    if options.int8 and not quantize.available():
        raise cli.UserError(quantize.MISSING)
    cli.check_output_folder(options.out.parent, "--out")
    if not options.int8:
        path = onnx_file.export_checkpoint(options.ckpt, options.out, options.step, size)
        print(f"{path}  ({path.stat().st_size / 2**20:.1f} MiB)")
        return
    calibration = _calibration(options, size)
    print(f"calibration: {len(calibration)} frames of {calibration.source}", flush=True)
    int8_out = quantize.int8_path(options.out)
    # The float32 file is made in a temporary folder beside --out and moved in only once the
    # INT8 model passed its check (which writes it): a refusal leaves nothing.
    with tempfile.TemporaryDirectory(prefix=".tdcnet_export_", dir=options.out.parent) as tmp:
        f32 = onnx_file.export_checkpoint(options.ckpt, pathlib.Path(tmp) / options.out.name,
                                          options.step, size)
        settings = quantize.quantize_int8(f32, int8_out, calibration, options.max_int8_error)
        f32.replace(options.out)
    for path in (options.out, int8_out, int8_out.with_suffix(".bin")):
        print(f"{path}  ({path.stat().st_size / 2**20:.1f} MiB)")
    print(f"int8 error on the calibration frames: {100 * settings['int8_error']:.2f} % of the "
          f"mean depth (RMS; bound {100 * options.max_int8_error:g} %)")


def main(argv: Sequence[str] | None = None) -> int:
    """Bad input ends with one ``error:`` line, status 2."""
    return cli.run_main(lambda a: run(parse_options(a)), argv)


if __name__ == "__main__":
    sys.exit(main())
