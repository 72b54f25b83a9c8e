"""The one check of an output folder, before any work: can this process make it and write in it?

``os.access`` answers yes to root on a read-only mount, a full disk or a pseudo file system, so
the check writes for real: it creates, writes, syncs and removes a small file in the nearest
folder that exists (the folder itself, or the parent it would be made in). It makes no folder.

    problem = output_folder_problem("runs/x")   # None, or one line saying why not
    check_output_folder("runs/x", "--workdir")   # raises UsageError naming the flag
"""

from __future__ import annotations

import os
import pathlib
import tempfile

from tdcnet_jax.errors import UsageError

PROBE_PREFIX = ".tdcnet-write-probe-"


def write_problem(folder: pathlib.Path) -> str | None:
    """Why a file cannot be written in the existing ``folder`` (a real write), or None."""
    try:
        fd, name = tempfile.mkstemp(prefix=PROBE_PREFIX, dir=folder)
    except OSError as e:
        return f"cannot write in {folder} ({e.strerror or e})"
    try:
        os.write(fd, b"\0" * 4096)  # a data block: a full disk refuses here or at the sync
        os.fsync(fd)
    except OSError as e:
        return f"cannot write in {folder} ({e.strerror or e})"
    finally:
        os.close(fd)
        try:
            os.unlink(name)
        except OSError:
            pass
    return None


def output_folder_problem(folder: str | os.PathLike) -> str | None:
    """Why ``folder`` cannot be made or written in, or None. Makes no folder."""
    folder = pathlib.Path(folder).expanduser().absolute()
    if folder.exists() and not folder.is_dir():
        return f"{folder} is a file, not a folder"
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        return f"{folder} cannot be made: {existing} is a file"
    problem = write_problem(existing)
    return f"{folder}: {problem}" if problem else None


def check_output_folder(folder: str | os.PathLike, flag: str) -> None:
    """``output_folder_problem`` as a UsageError naming ``flag`` (e.g. "--workdir")."""
    problem = output_folder_problem(folder)
    if problem:
        raise UsageError(f"{flag}: {problem}")
