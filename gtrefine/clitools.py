"""What both command lines share: the error policy, as a click group.

A user error (``gtrefine.errors.UserError``, or a file that cannot be read or written) ends the
command with ``error: <message>`` on one line and exit code 2, no traceback. Anything else is a
bug: its traceback is shown, followed by a line saying so, and the exit code is 1.
"""

from __future__ import annotations

import math
import sys
import traceback
from pathlib import Path
from typing import Any

import click

from gtrefine.errors import EXIT_USER_ERROR, UserError, user_error_message
from gtrefine.io.safe import check_writable, refuse_link


class UserFacingError(click.ClickException):
    exit_code = EXIT_USER_ERROR

    def show(self, file: Any = None) -> None:
        click.echo(f"error: {self.format_message()}", err=True)


class GuardedGroup(click.Group):
    """A click group whose commands follow the error policy above."""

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
            click.echo(f"{self.name}: this is a bug, not a problem with your input or settings; "
                       "please report it with the traceback above", err=True)
            sys.exit(1)


class FiniteFloat(click.ParamType):
    """A float option that must be finite (``nan`` and ``inf`` are refused) and within bounds:
    ``low``/``high`` inclusive, or exclusive where ``open_low``/``open_high``."""

    name = "float"

    def __init__(self, low: float | None = None, high: float | None = None, open_low: bool = False,
                 open_high: bool = False):
        self.low, self.high, self.open_low, self.open_high = low, high, open_low, open_high

    def convert(self, value: Any, param: Any, ctx: Any) -> float:
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        too_low = self.low is not None and (number <= self.low if self.open_low else number < self.low)
        too_high = self.high is not None and (number >= self.high if self.open_high else number > self.high)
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
    """Click callback of an option naming a file to write: checked before any work (its folder made and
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
    """Click callback of an option naming a folder to write into: made and checked writable before any work."""
    if value is not None:
        try:
            check_writable(value, f"--{param.name}")
        except UserError as error:
            raise click.BadParameter(str(error), ctx, param) from None
    return value
