"""The one error path of every command line (train, evaluate, predict, convert, prepare, export).

Bad input ends a command with one line on stderr, ``error: <what is wrong and the fix>``, and
exit status 2 (``EXIT_BAD_INPUT``); nothing else is printed, no traceback. With the environment
variable ``TDCNET_DEBUG=1`` the error is raised instead, with its traceback. Errors a command
does not expect (bugs) always keep their traceback.

A command routes through it in one of three ways:

- ``run_main(main_fn, argv, expected=(SomeError, ...))``: calls ``main_fn(argv)`` and turns
  ``UserError`` (and the listed error types) into the one line; returns the exit status.
- ``fail(message)`` / ``raise UsageError(message)`` inside a command: wrong use found by hand.
- ``ArgumentParser`` (argparse) and ``parse_flags`` (absl): flag errors in the same format;
  ``--help`` exits with status 0 in both (absl's own help flags exit with 1).

The errors themselves (``UserError``, ``UsageError``) live in ``tdcnet_jax.errors``, below every
layer, so that the library raises them without knowing the commands; the output-folder check is
``tdcnet_jax.runtime.output_folder``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pathlib
import re
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from tdcnet_jax.errors import (
    DEBUG_ENV,
    EXIT_BAD_INPUT,
    USER_ERRORS,
    UsageError,
    UserError,
    debug,
    one_line,
)
from tdcnet_jax.runtime.output_folder import check_output_folder, output_folder_problem

__all__ = ["DEBUG_ENV", "EXIT_BAD_INPUT", "UsageError", "UserError", "check_output_folder",
           "output_folder_problem"]


def report(error: BaseException | str) -> int:
    """Prints ``error: ...`` as one line on stderr; returns ``EXIT_BAD_INPUT``."""
    print(f"error: {one_line(error)}", file=sys.stderr, flush=True)
    return EXIT_BAD_INPUT


def fail(message: BaseException | str) -> NoReturn:
    """Prints ``error: message`` as one line and exits with status 2."""
    sys.exit(report(message))


def run_main(main_fn: Callable[[Any], int | None], argv: Any = None, *,
             expected: Sequence[type[BaseException]] = ()) -> int:
    """``main_fn(argv)`` with the errors in ``expected`` (and UsageError) as one line.

    Returns main_fn's status (None counts as 0), or EXIT_BAD_INPUT after one ``error:`` line.
    """
    try:
        status = main_fn(argv)
    except (*USER_ERRORS, *expected) as e:
        if debug():
            raise
        return report(e)
    return 0 if status is None else int(status)


@contextlib.contextmanager
def clean_errors(expected: Sequence[type[BaseException]] = ()):
    """``run_main``'s rule for a block: the ``expected`` errors end the program with one line."""
    try:
        yield
    except (*USER_ERRORS, *expected) as e:
        if debug():
            raise
        fail(e)


class ArgumentParser(argparse.ArgumentParser):
    """argparse with the one-line format (argparse prints the whole usage before its error)."""

    def error(self, message: str) -> NoReturn:
        if debug():
            self.print_usage(sys.stderr)
        fail(f"{self.prog}: {message}")


def parse_flags(argv: list[str]) -> list[str]:
    """absl flag parsing with one-line errors (absl would print the whole usage); a
    ``--config.<field>=...`` override of a field the config lacks is named with
    ml_collections' "Did you mean ..." suggestion (``flag_error_line``). ``--help`` and the
    other help flags print absl's help and exit 0 (``help_flags_exit_zero``)."""
    from absl import flags  # noqa: PLC0415 (absl only for the absl commands)

    help_flags_exit_zero()
    try:
        return flags.FLAGS(argv)
    except flags.Error as e:
        if debug():
            raise
        fail(str(e))
    except (KeyError, AttributeError, TypeError, ValueError) as e:  # ml_collections overrides
        if debug():
            raise
        fail(flag_error_line(e, argv))


HELP_FLAGS = ("help", "helpshort", "helpfull", "helpxml")


def help_flags_exit_zero() -> None:
    """absl's help flags (``--help``/``-?``, ``--helpshort``, ``--helpfull``, ``--helpxml``),
    with the same help, exiting with status 0 as argparse's ``--help`` does (absl exits with 1,
    which reads as a failure). Idempotent; ``app.run`` keeps flags already defined."""
    from absl import app, flags  # noqa: PLC0415

    app.define_help_flags()  # absl's own, replaced below
    for name in HELP_FLAGS:
        flag = flags.FLAGS[name]
        if getattr(flag, "exits_zero", False):
            continue
        for key in (name, flag.short_name):
            if key and key in flags.FLAGS:
                delattr(flags.FLAGS, key)
        # registered for absl.app, so that --helpfull lists them where absl does
        flags.DEFINE_flag(_exiting_zero(type(flag))(), module_name=app.__name__)


def _exiting_zero(help_flag: type) -> type:
    """``help_flag`` (an absl help flag class) whose ``parse`` exits 0 after absl's help."""

    class ExitsZero(help_flag):
        exits_zero = True

        def parse(self, arg) -> None:
            try:
                super().parse(arg)  # prints the help, then exits with 1
            except SystemExit:
                sys.exit(0)

    ExitsZero.__name__ = ExitsZero.__qualname__ = help_flag.__name__
    return ExitsZero


def flag_error_line(error: BaseException, argv: Sequence[str] = ()) -> str:
    """One line for an error ml_collections raised while applying ``--config.x=...`` overrides:
    an unknown field keeps ml_collections' "Did you mean ..." text; quotes and line breaks are
    folded. ``argv``: the command line, to name the whole flag of a nested field."""
    text = str(error.args[0]) if error.args else str(error)
    for _ in range(2):  # AttributeError(KeyError(...)) quotes the text once or twice
        text = text.strip()
        if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
            text = text[1:-1]
        text = text.replace("\\'", "'").replace("\\n", "\n")
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if lines and re.fullmatch(r"'?[\w.]+'?", lines[0]):
        field = lines[0].strip("'")
        flag = f"--config.{field}"
        for arg in argv:
            name = arg.split("=", 1)[0].lstrip("-")
            if name.startswith("config.") and field in name.split(".")[1:]:
                flag = "--" + name
                break
        rest = " ".join(lines[1:])
        return f"{flag}: no such config field" + (f". {rest}" if rest else "")
    return " ".join(lines) or type(error).__name__


def list_flags_in_help(module_name: str) -> None:
    """Makes absl's ``--help`` list the flags defined in ``module_name``: it shows the flags of
    the program's own file (``sys.argv[0]``), which for ``train.py`` and the console scripts is
    a thin wrapper around the command's module."""
    from absl import flags  # noqa: PLC0415

    for flag in flags.FLAGS.flags_by_module_dict().get(module_name, []):
        flags.FLAGS.register_key_flag_for_module(sys.argv[0], flag)


def config_flag_value(name: str = "config"):
    """The ConfigDict of the ``--<name>`` config-file flag (None when not given).

    ml_collections loads the file lazily and reports a failure over several lines on first use;
    here a file that does not load ends the program with one line naming it.
    """
    from absl import flags  # noqa: PLC0415
    from ml_collections import config_flags  # noqa: PLC0415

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


def enable_compilation_cache(directory: str | os.PathLike) -> None:
    """JAX's persistent compilation cache in ``directory`` (reused by reruns and resumes),
    unless ``JAX_COMPILATION_CACHE_DIR`` already names one (e.g. shared between runs)."""
    import jax  # noqa: PLC0415

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        directory = os.environ["JAX_COMPILATION_CACHE_DIR"]
    pathlib.Path(directory).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", os.fspath(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
