from __future__ import annotations

import click
from click.testing import CliRunner

from gtrefine.clitools import GuardedGroup
from gtrefine.errors import EXIT_USER_ERROR, ConfigError


@click.group(cls=GuardedGroup)
def cli() -> None:
    pass


@cli.command()
def user() -> None:
    raise ConfigError("settings.toml: [filters] voxel_size = inf: must be a finite number > 0")


@cli.command()
def unwritable() -> None:
    raise PermissionError(13, "Permission denied", "/data/out/v2/08/config.toml")


@cli.command()
def bug() -> None:
    raise ZeroDivisionError("division by zero")


def test_a_user_error_is_one_line_with_exit_code_2():
    result = CliRunner().invoke(cli, ["user"])
    assert result.exit_code == EXIT_USER_ERROR == 2
    assert result.output == "error: settings.toml: [filters] voxel_size = inf: must be a finite number > 0\n"


def test_an_unwritable_file_is_a_user_error_naming_it():
    result = CliRunner().invoke(cli, ["unwritable"])
    assert result.exit_code == 2
    assert result.output == "error: /data/out/v2/08/config.toml: Permission denied\n"


def test_a_bug_shows_its_traceback_and_says_it_is_a_bug():
    result = CliRunner().invoke(cli, ["bug"])
    assert result.exit_code == 1
    assert "Traceback" in result.output and "ZeroDivisionError: division by zero" in result.output
    assert "this is a bug" in result.output
