"""The one error hierarchy of both packages.

A ``UserError`` is something the user can fix (a file, a setting, a folder): both command lines
print its message on one line, naming the file and the fix, and exit with ``EXIT_USER_ERROR``, no
traceback. Anything else is a bug and is shown with its traceback and a line saying so.
"""

from __future__ import annotations

EXIT_USER_ERROR = 2


class UserError(Exception):
    """A problem with the user's input, settings or folders; the message names the file and the fix."""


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


def user_error_message(error: BaseException) -> str | None:
    """The one-line message of a user error (an unreadable or unwritable file counts), else None."""
    if isinstance(error, UserError):
        return str(error)
    if isinstance(error, MemoryError):
        return (f"out of memory ({error or 'MemoryError'}); raise the memory limit (ulimit -v, the job's "
                "memory) or ask for less at once (fewer --workers, a smaller batch), then rerun")
    if isinstance(error, OSError) and error.filename is not None:
        return f"{error.filename}: {error.strerror or error}"
    return None
