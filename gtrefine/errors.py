"""The one error hierarchy of both packages, and every error class of gtrefine.

A ``UserError`` is something the user can fix (a file, a setting, a folder): it is raised where
the cause is known, and both command lines print its message on one line, naming the file and the
fix, and exit with ``EXIT_USER_ERROR``, no traceback. A file the system cannot open or write (an
``OSError`` naming the file: permission denied, disk full) counts too. Anything else, a bare
``ValueError`` included, is a bug and is shown with its traceback and a line saying so (exit 1).
Classes that also derive from a built-in (``ValueError``, ``FileNotFoundError`` ...) keep working
where callers catch that built-in. cdmodels' own classes are in ``cdmodels/errors.py``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

EXIT_USER_ERROR = 2


class UserError(Exception):
    """A problem with the user's input, settings or folders; the message names the file and the
    fix."""


class ConfigError(UserError, ValueError):
    """A configuration value or file is wrong; the message names the key and the file."""


class DatasetError(UserError, ValueError):
    """A dataset file is missing or malformed; the message names the file."""


class BuildError(UserError, RuntimeError):
    """The build cannot start or continue; the message says why and what to do."""


class SmearedPosesError(BuildError):
    """Estimated poses failed their smear check: the build refuses them before writing any frame.
    Not a wrong input but a failed result, so the command line exits 1 rather than 2."""

    exit_code = 1


class PoseError(UserError, RuntimeError):
    """The once-per-sequence pose refinement cannot run or be reused; the message says why."""


class OutputError(UserError, RuntimeError):
    """An output folder or file is damaged, partial or not of the expected kind."""


class OptionError(UserError, ValueError):
    """A run option (a command-line value: --workers, --frames, --backend ...) is wrong."""


class DamagedFile(OutputError):
    """A frame file that does not read as one, or differs from its recorded checksum; names the
    file."""

    def __init__(self, path: Path, why: str):
        super().__init__(
            f"{path}: damaged frame file ({why}); rebuild it (rerunning the same gtrefine build "
            "rebuilds damaged files) or restore it"
        )
        self.path = path
        self.why = why


class DiskFullError(OutputError):
    """The disk (or a quota, or the file-size limit) ran out while writing a file; names the
    file."""


class UnsafePathError(OutputError):
    """A place the tools write to is a symbolic link, or not a folder or file of its own."""


class OutOfMemoryError(UserError, MemoryError):
    """Memory (or the address-space limit) ran out while reading or writing a file; names the
    file."""


class MissingOutput(OutputError, FileNotFoundError):
    """An output that should be there is not (a build folder, its ICP or registration log); the
    message says which command makes it."""


class MissingFrame(OutputError, KeyError):
    """A frame asked of a build that does not hold it; the message names the build and the frame."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class QualityError(UserError, ValueError):
    """The quality report cannot be made; the one-line message names the file or option."""


class SynthError(UserError, ValueError):
    """A synthetic sequence cannot be generated as asked (its settings, or its target folder)."""


def user_error_message(error: BaseException) -> str | None:
    """The one-line message of a user error (an unreadable or unwritable file counts), else None."""
    if isinstance(error, UserError):
        return str(error)
    if isinstance(error, MemoryError):
        return (
            f"out of memory ({error or 'MemoryError'}); raise the memory limit (ulimit -v, the "
            "job's "
            "memory) or ask for less at once (fewer --workers, a smaller batch), then rerun"
        )
    if isinstance(error, OSError) and error.filename is not None:
        return f"{error.filename}: {error.strerror or error}"
    return None


class UserFacingError(click.ClickException):
    """How a command line shows a user error: ``error: <message>`` on one line, exit code 2."""

    exit_code = EXIT_USER_ERROR

    def show(self, file: Any = None) -> None:
        click.echo(f"error: {self.format_message()}", err=True)


class RerunMissing(UserError, ImportError):
    """rerun-sdk, the optional extra behind recordings, is not installed."""


class ViewError(UserError, ValueError):
    """The recording cannot be made; the one-line message names the file or option."""
