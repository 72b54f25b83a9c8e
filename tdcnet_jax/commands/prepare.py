"""``python -m tdcnet_jax.data.prepare`` (``tdcnet-prepare``): one dataset as TFDS ArrayRecords.

    python -m tdcnet_jax.data.prepare --dataset transcg --manual_dir ~/data/transcg \\
        --data_dir ~/tensorflow_datasets [--config resized|native|all] [--splits train,test]
    python -m tdcnet_jax.data.prepare --dataset synthetic --data_dir DST [--num_scenes N --seed S]

The work is ``tdcnet_jax.data.prepare``. Bad input ends with one ``error:`` line and exit status
2, before anything is read or written. ``--splits`` (comma-separated split names of the dataset)
prepares only those, e.g. the complete ones of a partial download.
"""

from __future__ import annotations

import logging
import sys

from tdcnet_jax.commands import cli
from tdcnet_jax.data import real_datasets
from tdcnet_jax.data.builder import CONFIG_RESIZED
from tdcnet_jax.data.prepare import CONFIG_CHOICES, PreparationError, prepare


def _prepare(argv: list[str] | None) -> None:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True, choices=real_datasets() + ("synthetic",))
    parser.add_argument("--data_dir", required=True, help="TFDS folder to write to")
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
    cli.check_output_folder(args.data_dir, "--data_dir")  # before any reading or generating
    if args.dataset == "synthetic":
        if args.splits is not None:
            parser.error("--splits applies to the real datasets only (synthetic is generated "
                         "whole)")
        from tdcnet_jax.data import synthetic  # noqa: PLC0415 (only this dataset needs it)

        for flag, value, low in (("--num_scenes", args.num_scenes, 1), ("--seed", args.seed, 0)):
            if value is not None and value < low:
                raise cli.UsageError(f"{flag} {value}: expected an integer >= {low}")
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


def main(argv: list[str] | None = None) -> int:
    """Bad input ends with one ``error:`` line and status 2 (``tdcnet_jax.commands.cli``)."""
    return cli.run_main(_prepare, argv)


if __name__ == "__main__":
    sys.exit(main())
