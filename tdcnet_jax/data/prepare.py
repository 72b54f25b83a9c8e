"""Prepares one dataset: reads the user's download and writes TFDS ArrayRecords.

    python -m tdcnet_jax.data.prepare --dataset transcg --manual_dir ~/data/transcg \\
        --data_dir ~/tensorflow_datasets [--config resized|native|all]
    python -m tdcnet_jax.data.prepare --dataset synthetic --data_dir DST [--num_scenes N --seed S]

Datasets: transcg, cleargrasp, omniverse_object, and synthetic (the built-in procedural scenes,
``tdcnet_jax.data.synthetic.prepare``). TFDS shows a progress bar per split; a dataset already
prepared under data_dir is left as it is (nothing is read or written).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

from tdcnet_jax.data import builder_class, files
from tdcnet_jax.data.builder import CONFIG_NATIVE, CONFIG_RESIZED

REAL_DATASETS = ("transcg", "cleargrasp", "omniverse_object")
CONFIG_CHOICES = (CONFIG_RESIZED, CONFIG_NATIVE, "all")


def _configs(config: str) -> list[str]:
    if config not in CONFIG_CHOICES:
        raise ValueError(f"config {config!r}: expected one of {CONFIG_CHOICES}")
    return [CONFIG_RESIZED, CONFIG_NATIVE] if config == "all" else [config]


def prepare(dataset: str, *, manual_dir: str | os.PathLike, data_dir: str | os.PathLike,
            config: str = CONFIG_RESIZED, num_threads: int | None = None) -> list[pathlib.Path]:
    """Prepares ``dataset`` (each of ``config``'s builder configs); returns the dataset folders.

    Raises files.DatasetNotFoundError (naming what is missing and where to download it) when
    manual_dir lacks the layout; nothing is read when the data is already prepared.
    """
    import tensorflow_datasets as tfds  # noqa: PLC0415

    cls = builder_class(dataset)
    data_dir = pathlib.Path(data_dir).expanduser()
    manual_dir = pathlib.Path(manual_dir).expanduser()
    prepared = []
    for name in _configs(config):
        builder = cls(config=name, data_dir=os.fspath(data_dir), num_threads=num_threads)
        if builder.is_prepared():
            print(f"{dataset}/{name}: already prepared in {builder.data_dir}; nothing to do")
        else:
            cls.check_layout(manual_dir)
            builder.download_and_prepare(
                download_config=tfds.download.DownloadConfig(manual_dir=os.fspath(manual_dir)))
            splits = {k: v.num_examples for k, v in builder.info.splits.items()}
            print(f"{dataset}/{name}: wrote {splits} to {builder.data_dir}")
        prepared.append(pathlib.Path(builder.data_dir))
    return prepared


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", required=True, choices=REAL_DATASETS + ("synthetic",))
    parser.add_argument("--data_dir", required=True, help="TFDS folder to write to")
    parser.add_argument("--manual_dir", help="the extracted download (real datasets)")
    parser.add_argument("--config", default=CONFIG_RESIZED, choices=CONFIG_CHOICES,
                        help="store the 240x320 resize, the native resolution, or both")
    parser.add_argument("--num_threads", type=int, default=None,
                        help="decoding threads (default: min(8, CPUs))")
    parser.add_argument("--num_scenes", type=int, default=None, help="synthetic only")
    parser.add_argument("--seed", type=int, default=None, help="synthetic only")
    args = parser.parse_args(argv)
    if args.dataset == "synthetic":
        from tdcnet_jax.data import synthetic  # noqa: PLC0415 (only this dataset needs it)

        kwargs = {k: v for k, v in (("num_scenes", args.num_scenes), ("seed", args.seed))
                  if v is not None}
        synthetic.prepare(args.data_dir, **kwargs)
        return 0
    if args.num_scenes is not None or args.seed is not None:
        parser.error("--num_scenes and --seed apply to --dataset synthetic only")
    if not args.manual_dir:
        parser.error(f"--manual_dir (the extracted {args.dataset} download) is required")
    try:
        prepare(args.dataset, manual_dir=args.manual_dir, data_dir=args.data_dir,
                config=args.config, num_threads=args.num_threads)
    except (files.DatasetNotFoundError, files.CorruptFileError, files.DepthUnitError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
