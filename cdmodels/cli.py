"""Command line of cdmodels: parses arguments and hands over to the modules that do the work."""

from __future__ import annotations

import json
from pathlib import Path

import click

from cdmodels import __version__
from cdmodels import evaluate as evaluation

MODELS = ("teacher",)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cdmodels")
def main() -> None:
    """Point-cloud VAE and diffusion teacher for LiDAR scene completion."""


@main.command()
@click.option("--pred", "pred", required=True, type=click.Path(exists=True, path_type=Path),
              help="Predicted cloud: .npz (key points), .ply, KITTI .bin, or a folder of frames.")
@click.option("--ref", "ref", required=True, type=click.Path(exists=True, path_type=Path),
              help="Reference cloud or folder (e.g. a gtrefine output OUT/<variant>/<seq>), matched frame by frame.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (mean and std of each metric) instead of the table.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), help="Write the per-frame metrics to this .parquet file.")
def evaluate(pred: Path, ref: Path, as_json: bool, out: Path | None) -> None:
    """Chamfer distances and LiDiff's metrics of PRED against REF, mean ± std over frames."""
    if out is not None and out.suffix != ".parquet":
        raise click.BadParameter(f"{out}: the per-frame table is written as Parquet; name it *.parquet", param_hint="--out")
    try:
        table = evaluation.evaluate(pred, ref)
        summary = evaluation.summarize(table)
    except (ValueError, FileNotFoundError) as error:
        raise click.ClickException(str(error)) from None
    if out is not None:
        evaluation.write_frames(table, out)
    click.echo(json.dumps(summary) if as_json else evaluation.format_summary(summary))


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
