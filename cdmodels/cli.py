"""Command line of cdmodels: parses arguments and hands over to the modules that do the work."""

from __future__ import annotations

import json

import click

from cdmodels import __version__

MODELS = ("teacher",)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cdmodels")
def main() -> None:
    """Point-cloud VAE and diffusion teacher for LiDAR scene completion."""


@main.command()
@click.option("--model", type=click.Choice(MODELS), required=True, help="Which model to describe.")
@click.option("--config", "config", default="paper", show_default=True, help="A preset (paper, demo, small) or a TOML file.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object instead of a table.")
def info(model: str, config: str, as_json: bool) -> None:
    """Parameters of a model's parts for a configuration (built on the meta device: no memory, no weights)."""
    from cdmodels.teacher import ConfigError, format_parameter_report, load_teacher_config, parameter_report

    try:
        report = parameter_report(load_teacher_config(config), config)
    except ConfigError as error:
        raise click.ClickException(str(error)) from None
    click.echo(json.dumps(report) if as_json else format_parameter_report(report))


if __name__ == "__main__":
    main()
