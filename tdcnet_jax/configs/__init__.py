"""The experiment configs: each module's ``get_config()`` returns an ``ml_collections``
ConfigDict (``default`` holds every field; the others change what their experiment needs).

A command takes one by path, ``--config configs/transcg.py`` (a clone's top-level ``configs/``
is this folder), or by name, ``--config transcg`` or ``--config ablation:fusion_none``, which
works from an installed package as well. This package imports nothing from ``tdcnet_jax``.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence

from tdcnet_jax.errors import UsageError

FOLDER = pathlib.Path(__file__).resolve().parent


def names() -> list[str]:
    """The configs' names (the modules here that define ``get_config``; ``validation`` is the
    configs' checker, not a config), sorted."""
    return sorted(p.stem for p in FOLDER.glob("*.py")
                  if not p.stem.startswith("_") and "\ndef get_config(" in p.read_text())


def config_file(value: str) -> str:
    """A ``--config`` value as ml_collections takes it: ``NAME[:ARG]`` becomes this folder's
    ``NAME.py[:ARG]``; a path (or anything naming an existing file) is returned as it is.

    Raises ValueError for a value that is neither a file nor a config's name.
    """
    name, sep, arg = value.partition(":")
    if os.path.exists(name) or "/" in name or name.endswith(".py"):
        return value
    if name not in names():
        raise UsageError(f"--config {value}: no such file, nor a config name (one of "
                         f"{', '.join(names())}; or a path such as configs/transcg.py)")
    return f"{FOLDER / name}.py{sep}{arg}"


def with_config_files(argv: Sequence[str], flag: str = "config") -> list[str]:
    """``argv`` with the value of ``--<flag> VALUE`` / ``--<flag>=VALUE`` put through
    ``config_file`` (other arguments untouched; ``--<flag>.field=...`` overrides too)."""
    out, argv = [], list(argv)
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == f"--{flag}" and i + 1 < len(argv):
            out += [arg, config_file(argv[i + 1])]
            i += 2
            continue
        if arg.startswith(f"--{flag}="):
            arg = f"--{flag}={config_file(arg.split('=', 1)[1])}"
        out.append(arg)
        i += 1
    return out
