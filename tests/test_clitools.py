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
    assert (
        result.output
        == "error: settings.toml: [filters] voxel_size = inf: must be a finite number > 0\n"
    )


def test_an_unwritable_file_is_a_user_error_naming_it():
    result = CliRunner().invoke(cli, ["unwritable"])
    assert result.exit_code == 2
    assert result.output == "error: /data/out/v2/08/config.toml: Permission denied\n"


def test_a_bug_shows_its_traceback_and_says_it_is_a_bug():
    result = CliRunner().invoke(cli, ["bug"])
    assert result.exit_code == 1
    assert "Traceback" in result.output and "ZeroDivisionError: division by zero" in result.output
    assert "this is a bug" in result.output


def test_an_old_spelling_is_read_as_the_new_one_with_a_notice() -> None:
    from gtrefine.clitools import name_option, names_of, renamed

    @cli.command()
    @name_option(default=None, several=True)
    @click.option("--scans", type=int, default=60)
    @renamed({"--names": "--name", "--frames": "--scans"})
    def take(names, scans) -> None:
        click.echo(f"{names_of(names)} {scans}")

    runner = CliRunner()
    old = runner.invoke(cli, ["take", "--names", "v1,v3", "--frames=7"])
    assert old.exit_code == 0, old.output
    assert old.stdout.strip() == "['v1', 'v3'] 7"
    assert (
        "take --names is now --name" in old.stderr and "take --frames is now --scans" in old.stderr
    )
    new = runner.invoke(cli, ["take", "--name", "v1", "--name", "v2,oracle"])
    assert new.stdout.strip() == "['v1', 'v2', 'oracle'] 60" and new.stderr == ""
    after_separator = runner.invoke(cli, ["take", "--", "--names"])
    assert after_separator.exit_code != 0  # an argument after -- is never rewritten
