"""Command line of cdmodels: parses arguments and hands over to the modules that do the work."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path

import click

from cdmodels import __version__
from gtrefine.api import GuardedGroup, UserFacingError
from cdmodels.evaluation import evaluate as evaluation

DEVICES = click.Choice(["auto", "cuda", "cpu"])


def _trust_sonata(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    from cdmodels.teacher.train import trust_sonata_checkpoint

    trust_sonata_checkpoint(value)


ALLOW_PARTIAL = click.option(
    "--allow-partial", is_flag=True,
    help="Read gtrefine builds whose manifest is not complete (interrupted, failed frames) as they are.")
SONATA_CHECKPOINT = click.option(
    "--sonata-checkpoint", type=click.Path(exists=True, dir_okay=False), expose_value=False, callback=_trust_sonata,
    help="Your sonata.pth, for checkpoints of the sonata encoder (a path stored in a checkpoint is never loaded).")


def user_errors(command: Callable) -> Callable:
    """Wrong files, configs, missing encoder packages and diverged runs end with their message, not a traceback."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except (OSError, ValueError) as error:
            raise UserFacingError(str(error)) from error

    return wrapper


@click.group(cls=GuardedGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cdmodels")
def main() -> None:
    """Point-cloud VAE and diffusion teacher for LiDAR scene completion."""


@main.command("train-vae")
@ALLOW_PARTIAL
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="TOML with [model], [data], [train] tables, e.g. pipelines/vae/paper.toml (optional with --resume).")
@click.option("--data", type=click.Path(file_okay=False), help="gtrefine output folder holding <variant>/<seq>/ (sets data.root).")
@click.option("--device", type=DEVICES, default="auto", show_default=True, help="auto: cuda when available.")
@click.option("--out", type=click.Path(file_okay=False), help="Run folder [default: runs/vae-<timestamp>, linked as runs/latest].")
@click.option("--resume", is_flag=True, help="Continue the run in --out (default runs/latest) from its last checkpoint.")
@click.option("--deterministic", is_flag=True,
              help="Deterministic torch algorithms for a reproducible run (sets train.deterministic; slower on CUDA, see docs/vae.md, Training).")
@user_errors
def train_vae(config_path: str | None, data: str | None, device: str, out: str | None, resume: bool,
              deterministic: bool, allow_partial: bool) -> None:
    """Train the multi-token Gaussian VAE (torchrun --nproc-per-node N ... for several GPUs)."""
    from cdmodels.registry import MODELS
    from cdmodels.train import train_model

    train_model(MODELS["vae"].spec, config_path, {"data.root": data, "train.deterministic": True if deterministic else None}, device=device, out=out, resume=resume,
                allow_partial=allow_partial)


@main.command("eval-vae")
@ALLOW_PARTIAL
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
             json_path: str | None, allow_partial: bool) -> None:
    """Table 1 of the paper for a VAE checkpoint: squared CD (m²), parameters, ms/frame, shapes."""
    from cdmodels.vae.eval import evaluate_vae, table_markdown, write_json

    result = evaluate_vae(ckpt, data, sequence, frames, device=device, reference=reference, variant=variant,
                          allow_partial=allow_partial)
    click.echo(table_markdown(result))
    if json_path:
        write_json(json_path, result)
        click.echo(f"wrote {json_path}")


@main.command("train-teacher")
@ALLOW_PARTIAL
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="TOML with the model tables and [data], [train], e.g. pipelines/teacher/paper.toml (optional with --resume).")
@click.option("--gt", help="Ground truth to train on: v1, v2 or v3, a folder of --data (sets data.variant).")
@click.option("--data", type=click.Path(file_okay=False), help="gtrefine output folder holding <variant>/<seq>/ (sets data.root).")
@click.option("--root", type=click.Path(file_okay=False),
              help="SemanticKITTI root holding sequences/<seq>/velodyne, the partial scans (sets data.kitti_root).")
@click.option("--device", type=DEVICES, default="auto", show_default=True, help="auto: cuda when available.")
@click.option("--out", type=click.Path(file_okay=False), help="Run folder [default: runs/teacher-<timestamp>, linked as runs/latest].")
@click.option("--resume", is_flag=True, help="Continue the run in --out (default runs/latest) from its last checkpoint.")
@click.option("--init", type=click.Path(dir_okay=False),
              help="Start from this train-teacher checkpoint's weights (fine-tune, e.g. with data.scaffold_mix; sets init.checkpoint).")
@click.option("--deterministic", is_flag=True,
              help="Deterministic torch algorithms for a reproducible run (sets train.deterministic; slower on CUDA, see docs/vae.md, Training).")
@user_errors
def train_teacher(config_path: str | None, gt: str | None, data: str | None, root: str | None, device: str,
                  out: str | None, resume: bool, init: str | None, deterministic: bool, allow_partial: bool) -> None:
    """Train the diffusion teacher (torchrun --nproc-per-node N ... for several GPUs)."""
    from cdmodels.registry import MODELS
    from cdmodels.train import train_model

    overrides = {"data.variant": gt, "data.root": data, "data.kitti_root": root, "init.checkpoint": init,
                 "train.deterministic": True if deterministic else None}
    train_model(MODELS["teacher"].spec, config_path, overrides, device=device, out=out, resume=resume,
                allow_partial=allow_partial)


@main.command("complete")
@ALLOW_PARTIAL
@SONATA_CHECKPOINT
@click.option("--ckpt", required=True, type=click.Path(dir_okay=False), help="Checkpoint of train-teacher.")
@click.option("--scan", "scan_path", required=True, type=click.Path(dir_okay=False),
              help="The scan to complete: KITTI .bin (or .ply, .npz), x y z in its LiDAR frame, metres.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="The completion, written as PLY.")
@click.option("--scaffold", type=click.Choice(["scan", "target"]), default="scan", show_default=True,
              help="scan: from the scan alone; target: from --target (the answer: denoising, not completion).")
@click.option("--target", type=click.Path(exists=True),
              help="The completion target: a cloud file, or a gtrefine folder OUT/<variant>/<seq> with --frame.")
@click.option("--frame", type=int, help="The target's frame when --target is a gtrefine folder.")
@click.option("--steps", type=int, help="x0 in K DDIM steps from t = 200 [default: the checkpoint's, 1].")
@click.option("--points", type=int, help="Points of the completion [default: the checkpoint's output_points, 20,000].")
@click.option("--device", type=DEVICES, default="auto", show_default=True)
@click.option("--png", type=click.Path(dir_okay=False), help="Also render scan, completion (and target) from above.")
@user_errors
def complete(ckpt: str, scan_path: str, out: str, scaffold: str, target: str | None, frame: int | None,
             steps: int | None, points: int | None, device: str, png: str | None, allow_partial: bool) -> None:
    """Complete one scan: scaffold, noised to t = 200, one x0 step, densified; prints each stage's latency."""
    from cdmodels.teacher.complete import complete_scan, report

    result = complete_scan(ckpt, scan_path, out, scaffold, target, frame, steps, points, device, png, allow_partial)
    click.echo(report(result, out, scan_path, png))


@main.command("eval-teacher")
@ALLOW_PARTIAL
@SONATA_CHECKPOINT
@click.option("--ckpt", required=True, type=click.Path(dir_okay=False), help="Checkpoint of train-teacher.")
@click.option("--data", required=True, type=click.Path(file_okay=False), help="gtrefine output folder holding <variant>/<seq>/.")
@click.option("--root", required=True, type=click.Path(file_okay=False), help="SemanticKITTI root (the partial scans).")
@click.option("--gt", required=True, help="Reference ground truth: v1, v2 or v3 (a folder of --data).")
@click.option("--seq", "sequence", default="08", show_default=True)
@click.option("--scaffold", type=click.Choice(["target", "scan"]), required=True,
              help="target: the paper's protocol (needs the answer); scan: from the partial scan alone.")
@click.option("--frames", default=50, show_default=True, help="Frames spread evenly over the sequence.")
@click.option("--steps", type=int, help="x0 in K DDIM steps from t = 200 [default: the checkpoint's, 1].")
@click.option("--device", type=DEVICES, default="auto", show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the result as JSON here.")
@click.option("--out", "parquet_path", type=click.Path(dir_okay=False), help="Write the per-frame metrics to this .parquet file.")
@user_errors
def eval_teacher(ckpt: str, data: str, root: str, gt: str, sequence: str, scaffold: str, frames: int,
                 steps: int | None, device: str, json_path: str | None, parquet_path: str | None,
                 allow_partial: bool) -> None:
    """Every metric per frame and mean ± std of a teacher checkpoint, naming its scaffold."""
    from cdmodels.teacher.eval import evaluate_teacher, table_markdown, write_frames, write_json

    if parquet_path is not None and not parquet_path.endswith(".parquet"):
        raise click.BadParameter(f"{parquet_path}: the per-frame table is written as Parquet; name it *.parquet",
                                 param_hint="--out")
    result, table = evaluate_teacher(ckpt, data, root, gt, sequence, scaffold, frames, device, steps,
                                     allow_partial=allow_partial)
    click.echo(table_markdown(result))
    if json_path:
        write_json(json_path, result)
        click.echo(f"wrote {json_path}")
    if parquet_path:
        write_frames(parquet_path, table)
        click.echo(f"wrote {parquet_path}")


@main.command("table2")
@ALLOW_PARTIAL
@SONATA_CHECKPOINT
@click.option("--ckpt", "checkpoints", required=True, multiple=True, type=click.Path(dir_okay=False),
              help="A train-teacher checkpoint; once for each ground truth trained on (v1 and v2 for the paper's table).")
@click.option("--gt", "references", multiple=True, default=("v1", "v2"), show_default=True,
              help="A reference ground truth to score against; repeat for each.")
@click.option("--scaffold", "scaffolds", multiple=True, type=click.Choice(["target", "scan"]),
              default=("target", "scan"), show_default=True, help="One table for each scaffold.")
@click.option("--data", required=True, type=click.Path(file_okay=False), help="gtrefine output folder holding <variant>/<seq>/.")
@click.option("--root", required=True, type=click.Path(file_okay=False), help="SemanticKITTI root (the partial scans).")
@click.option("--seq", "sequence", default="08", show_default=True)
@click.option("--frames", default=50, show_default=True, help="Frames spread evenly over the sequence.")
@click.option("--steps", type=int, help="x0 in K DDIM steps from t = 200 [default: the checkpoints', 1].")
@click.option("--device", type=DEVICES, default="auto", show_default=True)
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Folder for table2.md, table2.json and each evaluation's JSON.")
@user_errors
def table2(checkpoints: tuple[str, ...], references: tuple[str, ...], scaffolds: tuple[str, ...], data: str, root: str,
           sequence: str, frames: int, steps: int | None, device: str, out: str, allow_partial: bool) -> None:
    """The paper's Table 2: each checkpoint scored against each reference, a table for each scaffold."""
    from cdmodels.teacher.table2 import run_table2

    _, text = run_table2(list(checkpoints), list(references), list(scaffolds), data, root, sequence, frames, device,
                         out, steps, allow_partial)
    click.echo(text)
    click.echo(f"wrote {Path(out) / 'table2.md'} and {Path(out) / 'table2.json'}")


@main.command("info")
@click.option("--model", "model", type=click.Choice(["vae", "teacher"]), required=True, help="Which model to describe.")
@click.option("--config", "config", default="paper", show_default=True, help="A preset (paper, demo, small) or a TOML file.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object instead of a table.")
@user_errors
def info(model: str, config: str, as_json: bool) -> None:
    """Parameters of a model's parts for a configuration (built on the meta device: no memory, no weights)."""
    from cdmodels.registry import MODELS

    described = MODELS[model]
    report = described.report(config)
    click.echo(json.dumps(report, indent=2) if as_json else described.text(report))


@main.command()
@ALLOW_PARTIAL
@click.option("--pred", "pred", required=True, type=click.Path(exists=True, path_type=Path),
              help="Predicted cloud: .npz (key points), .ply, KITTI .bin, or a folder of frames.")
@click.option("--ref", "ref", required=True, type=click.Path(exists=True, path_type=Path),
              help="Reference cloud or folder (e.g. a gtrefine output OUT/<variant>/<seq>), matched frame by frame.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (mean and std of each metric) instead of the table.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), help="Write the per-frame metrics to this .parquet file.")
def evaluate(pred: Path, ref: Path, as_json: bool, out: Path | None, allow_partial: bool) -> None:
    """Chamfer distances and LiDiff's metrics of PRED against REF, mean ± std over frames."""
    if out is not None and out.suffix != ".parquet":
        raise click.BadParameter(f"{out}: the per-frame table is written as Parquet; name it *.parquet", param_hint="--out")
    try:
        table = evaluation.evaluate(pred, ref, allow_partial=allow_partial)
        summary = evaluation.summarize(table)
    except (ValueError, FileNotFoundError) as error:
        raise UserFacingError(str(error)) from None
    if out is not None:
        evaluation.write_frames(table, out)
    click.echo(json.dumps(summary) if as_json else evaluation.format_summary(summary))


if __name__ == "__main__":
    main()
