"""Shared pieces of the command-line entry points (train.py, evaluate.py).

Wrong use ends with one ``error: ...`` line on stderr and exit status 2, not a traceback; set
``TDCNET_DEBUG=1`` to get the traceback instead.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import sys

from absl import flags

EXIT_USAGE = 2


def one_line(error: BaseException | str) -> str:
    """A message on one line (multi-line data-layer messages keep their first lines and the
    download hint; the folder-tree diagram is left out)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    if len(lines) <= 1:
        return lines[0] if lines else type(error).__name__
    keep = lines[:2] + [line for line in lines[2:] if line.startswith("Download")][:1]
    return " ".join(keep)


def fail(message: BaseException | str) -> None:
    """Prints ``error: message`` as one line and exits with status 2."""
    print(f"error: {one_line(message)}", file=sys.stderr, flush=True)
    sys.exit(EXIT_USAGE)


def parse_flags(argv: list[str]) -> list[str]:
    """absl flag parsing with one-line errors (absl would print the whole usage)."""
    try:
        return flags.FLAGS(argv)
    except flags.Error as e:
        fail(str(e))


def config_flag_value(name: str = "config"):
    """The ConfigDict of the ``--<name>`` config-file flag (None when not given).

    ml_collections loads the file lazily and reports a failure over several lines on first use;
    here a file that does not load ends the program with one line naming it.
    """
    from ml_collections import config_flags

    config = flags.FLAGS[name].value
    if config is None:
        return None
    try:
        config.get("seed")
    except OSError as e:
        path = config_flags.get_config_filename(flags.FLAGS[name])
        reason = [line.strip() for line in str(e).splitlines() if line.strip()][-1]
        fail(f"Failed loading config file {path}: {reason}")
    return config


def _expected_errors() -> tuple[type[BaseException], ...]:
    from tdcnet_jax.checkpointing import CheckpointError
    from tdcnet_jax.data.files import CorruptFileError, DatasetNotFoundError, DepthUnitError

    return (CheckpointError, DatasetNotFoundError, CorruptFileError, DepthUnitError,
            FileNotFoundError, ValueError)


@contextlib.contextmanager
def clean_errors():
    """Turns the library's errors about inputs (missing data or checkpoint, bad config values)
    into one line; anything else keeps its traceback."""
    try:
        yield
    except _expected_errors() as e:
        if os.environ.get("TDCNET_DEBUG"):
            raise
        fail(e)


def enable_compilation_cache(directory: str | os.PathLike) -> None:
    """JAX's persistent compilation cache in ``directory`` (reused by reruns and resumes),
    unless ``JAX_COMPILATION_CACHE_DIR`` already names one (e.g. shared between runs)."""
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        directory = os.environ["JAX_COMPILATION_CACHE_DIR"]
    pathlib.Path(directory).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", os.fspath(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
