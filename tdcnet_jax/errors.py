"""The errors a user can fix, and how a command shows them.

``UserError`` is the base of every error about the user's input: a missing or damaged file, a
config value out of range, flags that do not go together. The commands (``tdcnet_jax.commands``)
catch it and end with one line on stderr, ``error: <what is wrong and the fix>``, and exit status
2 (``EXIT_BAD_INPUT``); any other exception is a bug and keeps its traceback. With the environment
variable ``TDCNET_DEBUG=1`` a UserError is raised too, with its traceback.

A UserError is a ValueError, so library callers that catch ValueError keep working.
This module imports nothing, so that every layer can raise these errors.
"""

from __future__ import annotations

import os

EXIT_BAD_INPUT = 2
DEBUG_ENV = "TDCNET_DEBUG"


class UserError(ValueError):
    """Bad input that the user can fix; the message is one line that names the file, the array
    or the key and what was expected."""


class UsageError(UserError):
    """Wrong use of a command (a missing flag, flags that do not go together)."""


def debug() -> bool:
    """True when ``TDCNET_DEBUG`` asks for tracebacks instead of one-line errors."""
    return os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


def one_line(error: BaseException | str) -> str:
    """A message on one line (multi-line data-layer messages keep their first lines and the
    download hint; the folder-tree diagram is left out)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    if len(lines) <= 1:
        return lines[0] if lines else type(error).__name__
    keep = lines[:2] + [line for line in lines[2:] if line.startswith("Download")][:1]
    return " ".join(keep)


# What a command reports in one line: a UserError, or a file the user named that is not there.
USER_ERRORS = (UserError, FileNotFoundError)
