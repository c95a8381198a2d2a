"""What both command lines share: the error policy, one vocabulary of options, old spellings.

Errors: a user error (``gtrefine.errors.UserError``, or a file that cannot be read or written)
ends the command with ``error: <message>`` on one line and exit code 2, no traceback. Anything
else is a bug: its traceback is shown, followed by a line saying so, and the exit code is 1.

Vocabulary (docs/cli.md): the options several commands share are declared here once, so that
each means the same everywhere: ``--frames`` is always a ``START:STOP`` range of frames, a count
has its own name (``--scans``); ``--json`` always prints the result as JSON on stdout instead of
the table; ``--name`` always selects a built folder ``OUT/<name>/<seq>/`` by name (repeat it, or
give a comma list, where a command takes several). A renamed option keeps its old spelling for a
release: ``@renamed({"--old": "--new"})`` rewrites it, with a notice on stderr.
"""

from __future__ import annotations

import math
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from gtrefine.errors import (
    EXIT_USER_ERROR,
    OptionError,
    UserError,
    UserFacingError,
    user_error_message,
)
from gtrefine.io.safe import check_writable, refuse_link

RENAMED_ATTRIBUTE = "__renamed_options__"


def notice(message: str) -> None:
    click.echo(f"notice: {message}", err=True)


def renamed(spellings: dict[str, str]) -> Callable[[Callable], Callable]:
    """Marks a command's old option spellings (``{"--old": "--new"}``), still read for a release."""

    def mark(function: Callable) -> Callable:
        setattr(
            function, RENAMED_ATTRIBUTE, {**getattr(function, RENAMED_ATTRIBUTE, {}), **spellings}
        )
        return function

    return mark


class VocabularyCommand(click.Command):
    """A command that reads the old spellings ``@renamed`` lists as their new ones, with a
    notice."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        spellings = getattr(self.callback, RENAMED_ATTRIBUTE, {})
        rewritten = []
        for position, arg in enumerate(args):
            if arg == "--":
                rewritten += args[position:]
                break
            key, equals, value = arg.partition("=")
            if key in spellings:
                new = spellings[key]
                notice(
                    f"{self.name} {key} is now {new}; {key} is still read in this release, not in "
                    "the next"
                )
                arg = f"{new}{equals}{value}"
            rewritten.append(arg)
        return super().parse_args(ctx, rewritten)


class GuardedGroup(click.Group):
    """A click group whose commands follow the error policy above and read old spellings."""

    command_class = VocabularyCommand

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except click.BadParameter as error:  # a value out of range: one line, as every user error
            raise UserFacingError(error.format_message()) from error
        except click.ClickException:
            raise
        except (click.exceptions.Exit, click.Abort, KeyboardInterrupt):
            raise
        except Exception as error:
            message = user_error_message(error)
            if message is None:
                raise
            failure = UserFacingError(message)
            failure.exit_code = getattr(error, "exit_code", EXIT_USER_ERROR)
            raise failure from error

    def main(self, *args: Any, **kwargs: Any) -> Any:
        try:
            return super().main(*args, **kwargs)
        except (SystemExit, KeyboardInterrupt):
            raise
        except Exception:
            traceback.print_exc()
            click.echo(
                f"{self.name}: this is a bug, not a problem with your input or settings; "
                "please report it with the traceback above",
                err=True,
            )
            sys.exit(1)


def names_of(values: tuple[str, ...] | str | None) -> list[str] | None:
    """The build names of a repeated ``--name`` (each value may be a comma list); None if none
    given."""
    if not values:
        return None
    items = [values] if isinstance(values, str) else list(values)
    names = [name.strip() for item in items for name in item.split(",") if name.strip()]
    if not names:
        raise OptionError(
            f"--name {','.join(items)!r}: names no build; give one or more built folder names"
        )
    return names


def frames_option(
    help: str = "Frames START:STOP (half-open, either end may be left out; default: all).",
) -> Callable:
    """``--frames START:STOP``: the one meaning of ``--frames`` (parsed by
    ``gtrefine.pipeline.options.parse_frame_range``)."""
    return click.option("--frames", default=None, metavar="START:STOP", help=help)


JSON_OPTION = click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print the result as one JSON document on stdout instead of the table.",
)
QUIET_OPTION = click.option("--quiet", is_flag=True, help="No progress bar.")
SEQ_OPTION = click.option("--seq", required=True, help="Sequence.")
WORKERS_OPTION = click.option(
    "--workers", default=1, show_default=True, type=int, help="Parallel worker processes."
)
BACKEND_OPTION = click.option(
    "--backend",
    type=click.Choice(["local", "dask"]),
    default="local",
    show_default=True,
    help="local: a process pool on this machine; dask: a Dask cluster (see docs/scaling.md).",
)
SCHEDULER_OPTION = click.option(
    "--scheduler",
    default=None,
    help="Dask scheduler address tcp://HOST:PORT (default: start a local cluster).",
)
POSES_OPTION = click.option(
    "--poses",
    "poses_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="Camera-frame KITTI poses file replacing the sequence's poses.txt.",
)


def name_option(default: str | None = "v2", several: bool = False) -> Callable:
    """``--name NAME``: the built folder ``OUT/<name>/<seq>/`` a command reads (the variant, or a
    build's ``--name``); with ``several``, repeat it or give a comma list."""
    if several:
        return click.option(
            "--name",
            "names",
            multiple=True,
            default=(default,) if default else (),
            show_default=bool(default),
            metavar="NAME[,NAME...]",
            help="Built folders under OUT (variants or build names); repeat, or comma-separate."
            + ("" if default else " Default: every build of the sequence."),
        )
    return click.option(
        "--name",
        default=default,
        show_default=True,
        help="Built folder under OUT (the variant, or the build's --name).",
    )


class FiniteFloat(click.ParamType):
    """A float option that must be finite (``nan`` and ``inf`` are refused) and within bounds:
    ``low``/``high`` inclusive, or exclusive where ``open_low``/``open_high``."""

    name = "float"

    def __init__(
        self,
        low: float | None = None,
        high: float | None = None,
        open_low: bool = False,
        open_high: bool = False,
    ):
        self.low, self.high, self.open_low, self.open_high = low, high, open_low, open_high

    def convert(self, value: Any, param: Any, ctx: Any) -> float:
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        too_low = self.low is not None and (
            number <= self.low if self.open_low else number < self.low
        )
        too_high = self.high is not None and (
            number >= self.high if self.open_high else number > self.high
        )
        if too_low or too_high:
            self.fail(f"{number:g} is outside {self._bounds()}", param, ctx)
        return number

    def _bounds(self) -> str:
        low = "" if self.low is None else f"{self.low:g} {'<' if self.open_low else '<='} "
        high = "" if self.high is None else f" {'<' if self.open_high else '<='} {self.high:g}"
        return f"{low}x{high}"


POSITIVE = FiniteFloat(0.0, open_low=True)
NON_NEGATIVE = FiniteFloat(0.0)
COUNT = click.IntRange(min=1)  # a number of frames, points, steps or workers
INDEX = click.IntRange(min=0)  # a frame or scan number


def output_file(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
    """Click callback of an option naming a file to write: checked before any work (its folder made
    and
    writable, no link, folder or pipe at its place)."""
    if value is None:
        return value
    path = Path(value)
    try:
        refuse_link(path)
        check_writable(path.parent if str(path.parent) else Path("."), f"--{param.name}")
    except UserError as error:
        raise click.BadParameter(str(error), ctx, param) from None
    return value


def output_folder(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
    """Click callback of an option naming a folder to write into: made and checked writable before
    any work."""
    if value is not None:
        try:
            check_writable(value, f"--{param.name}")
        except UserError as error:
            raise click.BadParameter(str(error), ctx, param) from None
    return value
