"""Command line of cdmodels: parses arguments and hands over to the modules that do the work."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path

import click

from cdmodels import __version__
from cdmodels import evaluate as evaluation

DEVICES = click.Choice(["auto", "cuda", "cpu"])


def user_errors(command: Callable) -> Callable:
    """Wrong files, configs and diverged runs end with their message, not a traceback."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        from cdmodels.train import TrainingDiverged

        try:
            return command(*args, **kwargs)
        except (OSError, ValueError, TrainingDiverged) as error:
            raise click.ClickException(str(error)) from error

    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cdmodels")
def main() -> None:
    """Point-cloud VAE and diffusion teacher for LiDAR scene completion."""


@main.command("train-vae")
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="TOML with [model], [data], [train] tables, e.g. pipelines/vae/paper.toml (optional with --resume).")
@click.option("--data", type=click.Path(file_okay=False), help="gtrefine output folder holding <variant>/<seq>/ (sets data.root).")
@click.option("--device", type=DEVICES, default="auto", show_default=True, help="auto: cuda when available.")
@click.option("--out", type=click.Path(file_okay=False), help="Run folder [default: runs/vae-<timestamp>, linked as runs/latest].")
@click.option("--resume", is_flag=True, help="Continue the run in --out (default runs/latest) from its last checkpoint.")
@user_errors
def train_vae(config_path: str | None, data: str | None, device: str, out: str | None, resume: bool) -> None:
    """Train the multi-token Gaussian VAE (torchrun --nproc-per-node N ... for several GPUs)."""
    from cdmodels.vae_train import train_vae as run

    run(config_path, data=data, device=device, out=out, resume=resume)


@main.command("eval-vae")
@click.option("--ckpt", required=True, type=click.Path(dir_okay=False), help="Checkpoint of train-vae (e.g. RUN/checkpoints/best.pt).")
@click.option("--data", required=True, type=click.Path(file_okay=False), help="gtrefine output folder holding <variant>/<seq>/.")
@click.option("--seq", "sequence", default="08", show_default=True)
@click.option("--frames", default=50, show_default=True, help="Frames spread evenly over the sequence.")
@click.option("--variant", help="Ground-truth variant folder [default: the checkpoint's data.variant].")
@click.option("--reference", type=click.Choice(["input", "full"]), default="input", show_default=True,
              help="Score against the sampled input points or the full built frame.")
@click.option("--device", type=DEVICES, default="auto", show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the result as JSON here.")
@user_errors
def eval_vae(ckpt: str, data: str, sequence: str, frames: int, variant: str | None, reference: str, device: str,
             json_path: str | None) -> None:
    """Table 1 of the paper for a VAE checkpoint: squared CD (m²), parameters, ms/frame, shapes."""
    from cdmodels.vae_eval import evaluate_vae, table_markdown, write_json

    result = evaluate_vae(ckpt, data, sequence, frames, device=device, reference=reference, variant=variant)
    click.echo(table_markdown(result))
    if json_path:
        write_json(json_path, result)
        click.echo(f"wrote {json_path}")


@main.command("info")
@click.option("--model", "model", type=click.Choice(["vae", "teacher"]), required=True, help="Which model to describe.")
@click.option("--config", "config", default="paper", show_default=True, help="A preset (paper, demo, small) or a TOML file.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object instead of a table.")
@user_errors
def info(model: str, config: str, as_json: bool) -> None:
    """Parameters of a model's parts for a configuration (built on the meta device: no memory, no weights)."""
    from cdmodels.info import MODELS

    described = MODELS[model]
    report = described.report(config)
    click.echo(json.dumps(report, indent=2) if as_json else described.text(report))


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


if __name__ == "__main__":
    main()
