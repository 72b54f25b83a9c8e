"""``python -m tdcnet_jax.convert`` (``tdcnet-convert``): an official PyTorch checkpoint as ours.

    python -m tdcnet_jax.convert --torch TransCG_checkpoint.7z --out checkpoints/transcg_official
    python -m tdcnet_jax.convert --torch checkpoint.tar --out DIR     # .tar / .pth / .pt / .npz

The conversion is ``tdcnet_jax.checkpoints.convert``. Bad input ends with one ``error:`` line and
exit status 2, before anything is read or written.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

from tdcnet_jax.commands import cli


@dataclasses.dataclass(frozen=True)
class ConvertOptions:
    """The command's options (``parse_options``)."""

    torch: pathlib.Path
    out: pathlib.Path
    force: bool = False


def parse_options(argv: list[str] | None) -> ConvertOptions:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--torch", required=True, help="official checkpoint (.7z/.tar/.pth/.npz)")
    parser.add_argument("--out", required=True, help="output checkpoint directory")
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    args = parser.parse_args(argv)
    return ConvertOptions(pathlib.Path(args.torch), pathlib.Path(args.out), args.force)


def check_output(out: pathlib.Path, source: pathlib.Path, force: bool) -> None:
    """Refuses --out before any work: an input, a file, occupied without --force, unwritable."""
    if out.resolve() == source.resolve() or source.resolve().is_relative_to(out.resolve()):
        raise cli.UsageError(f"--out {out} is (or holds) the input {source}; choose another "
                             f"folder")
    if out.exists() and not out.is_dir():
        raise cli.UsageError(f"--out {out} is a file; expected a folder for the checkpoint")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise cli.UsageError(f"{out} exists and is not empty (use --force to overwrite)")
    cli.check_output_folder(out.parent if not out.exists() else out, "--out")


def run(options: ConvertOptions) -> None:
    from tdcnet_jax.checkpoints import convert  # noqa: PLC0415 (after the flags: --help is fast)

    check_output(options.out, options.torch, options.force)
    n = convert.convert_file(options.torch, options.out)
    print(f"converted {options.torch} -> {options.out} ({n:,} parameters)")


def main(argv: list[str] | None = None) -> int:
    """Bad input ends with one ``error:`` line, status 2."""
    return cli.run_main(lambda a: run(parse_options(a)), argv)


if __name__ == "__main__":
    sys.exit(main())
