"""``python -m tdcnet_jax.data.prepare`` (``tdcnet-prepare``): one dataset as TFDS ArrayRecords.

    python -m tdcnet_jax.data.prepare --dataset transcg --manual_dir ~/data/transcg \\
        --data_dir ~/tensorflow_datasets [--config resized|native|all] [--splits train,test]
    python -m tdcnet_jax.data.prepare --dataset synthetic --data_dir DST [--num_scenes N --seed S]
    python -m tdcnet_jax.data.prepare --dataset synthetic --rgbd_folder DIR --sensors L515 \
        --glass see_through [--num_scenes N --seed S]

``--rgbd_folder DIR`` writes the synthetic scenes as one sensor's captures in the ``rgbd_folder``
layout instead (``scenes.write_rgbd_folder``: one view per scene, 240 x 320, camera.json), a set
to fine-tune on with configs/finetune.py.

The work is ``tdcnet_jax.data.prepare``. Bad input ends with one ``error:`` line and exit status
2, before anything is read or written. ``--splits`` (comma-separated split names of the dataset)
prepares only those, e.g. the complete ones of a partial download.
"""

from __future__ import annotations

import logging
import pathlib
import sys

from tdcnet_jax.commands import cli
from tdcnet_jax.data import real_datasets
from tdcnet_jax.data.builder import CONFIG_RESIZED
from tdcnet_jax.data.prepare import CONFIG_CHOICES, PreparationError, prepare


def _prepare(argv: list[str] | None) -> None:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True, choices=real_datasets() + ("synthetic",))
    parser.add_argument("--data_dir", help="TFDS folder to write to")
    parser.add_argument("--rgbd_folder", default=None,
                        help="synthetic only: write one sensor's views as an rgbd_folder here "
                             "instead of a TFDS dataset")
    parser.add_argument("--manual_dir", help="the extracted download (real datasets)")
    parser.add_argument("--config", default=CONFIG_RESIZED, choices=CONFIG_CHOICES,
                        help="store the 240x320 resize, the native resolution, or both")
    parser.add_argument("--splits", default=None,
                        help="comma-separated splits to prepare (default: all), e.g. real_val; "
                             "the others are skipped")
    parser.add_argument("--num_threads", type=int, default=None,
                        help="decoding threads (default: min(8, CPUs))")
    parser.add_argument("--num_scenes", type=int, default=None, help="synthetic only")
    parser.add_argument("--seed", type=int, default=None, help="synthetic only")
    parser.add_argument("--sensors", default=None,
                        help="synthetic only: sensor models that record each view, e.g. D435 or "
                             "L515 (default D435,L515)")
    parser.add_argument("--glass", default=None,
                        help="synthetic only: what the sensors read over the glass: holes "
                             "(default), see_through, refracted or partial")
    args = parser.parse_args(argv)
    # TFDS warns through absl about the folders it creates; errors reach the user as one line.
    logging.getLogger("absl").setLevel(logging.ERROR)
    for flag, value, low in (("--num_scenes", args.num_scenes, 1), ("--seed", args.seed, 0)):
        if args.dataset == "synthetic" and value is not None and value < low:
            raise cli.UsageError(f"{flag} {value}: expected an integer >= {low}")
    if args.rgbd_folder is not None:
        if args.dataset != "synthetic" or args.data_dir is not None:
            parser.error("--rgbd_folder writes --dataset synthetic, without --data_dir")
        _write_rgbd_folder(args)
        return
    if args.data_dir is None:
        parser.error("--data_dir (the TFDS folder to write to) is required")
    cli.check_output_folder(args.data_dir, "--data_dir")  # before any reading or generating
    if args.dataset == "synthetic":
        if args.splits is not None:
            parser.error("--splits applies to the real datasets only (synthetic is generated "
                         "whole)")
        from tdcnet_jax.data import synthetic  # noqa: PLC0415 (only this dataset needs it)

        kwargs = {k: v for k, v in (("num_scenes", args.num_scenes), ("seed", args.seed),
                                    ("sensors", args.sensors), ("glass", args.glass))
                  if v is not None}
        try:
            synthetic.prepare(args.data_dir, **kwargs)
        except ValueError as e:  # prepared already with other generator settings
            raise PreparationError(str(e)) from e
        return
    if any(v is not None for v in (args.num_scenes, args.seed, args.sensors, args.glass)):
        parser.error("--num_scenes, --seed, --sensors and --glass apply to --dataset synthetic "
                     "only")
    if not args.manual_dir:
        parser.error(f"--manual_dir (the extracted {args.dataset} download) is required")
    splits = None if args.splits is None else args.splits.split(",")
    prepare(args.dataset, manual_dir=args.manual_dir, data_dir=args.data_dir,
            config=args.config, num_threads=args.num_threads, splits=splits)


def _write_rgbd_folder(args) -> None:
    from tdcnet_jax.data import SYNTHETIC_DEFAULTS  # noqa: PLC0415
    from tdcnet_jax.data.synthetic import scenes, sensor  # noqa: PLC0415

    by_name = {s.name.lower(): s for s in sensor.SENSORS}
    name = (args.sensors or "").strip().lower()
    if name not in by_name:
        raise cli.UsageError(f"--sensors {args.sensors!r}: --rgbd_folder records one sensor, "
                             f"one of {[s.name for s in sensor.SENSORS]}")
    glass = args.glass or "holes"
    if glass not in sensor.GLASS_KINDS:
        raise cli.UsageError(f"--glass {glass!r}: expected one of {sensor.GLASS_KINDS}")
    root = pathlib.Path(args.rgbd_folder)
    cli.check_output_folder(root, "--rgbd_folder")  # a real write, before any rendering
    if root.is_dir() and any(root.iterdir()):
        raise cli.UsageError(f"--rgbd_folder {root}: not empty; give a new folder")
    root.mkdir(parents=True, exist_ok=True)
    n = scenes.write_rgbd_folder(
        root, by_name[name], args.num_scenes or SYNTHETIC_DEFAULTS["num_scenes"],
        SYNTHETIC_DEFAULTS["seed"] if args.seed is None else args.seed, glass)
    print(f"{n} {by_name[name].name} frames ({glass}) in {root}")


def main(argv: list[str] | None = None) -> int:
    """Bad input ends with one ``error:`` line and status 2 (``tdcnet_jax.commands.cli``)."""
    return cli.run_main(_prepare, argv)


if __name__ == "__main__":
    sys.exit(main())
