"""What both command lines share: the error policy, as a click group.

A user error (``gtrefine.errors.UserError``, or a file that cannot be read or written) ends the
command with ``error: <message>`` on one line and exit code 2, no traceback. Anything else is a
bug: its traceback is shown, followed by a line saying so, and the exit code is 1.
"""

from __future__ import annotations

import sys
import traceback
from typing import Any

import click

from gtrefine.errors import UserFacingError, user_error_message


class GuardedGroup(click.Group):
    """A click group whose commands follow the error policy above."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except click.ClickException:
            raise
        except (click.exceptions.Exit, click.Abort, KeyboardInterrupt):
            raise
        except Exception as error:
            message = user_error_message(error)
            if message is None:
                raise
            raise UserFacingError(message) from error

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
