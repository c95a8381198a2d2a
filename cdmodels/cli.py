"""Command line of cdmodels: parses arguments and hands over to the modules that do the work.

One vocabulary (docs/cli.md, section cdmodels): ``--name`` selects a ground-truth build by name,
``--num-frames`` is a count of frames spread over a sequence (``--frames`` is always a START:STOP
range), ``--json PATH`` writes the result as JSON and ``--json -`` prints it instead of the table.
Options shared by several commands are declared once below. The spellings of the previous release
(``--gt``, ``--variant``, ``--frames N``) still work, with a notice.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from cdmodels import __version__
from cdmodels.evaluation import evaluate as evaluation
from cdmodels.options import RunOptions
from gtrefine.api import (
    COUNT,
    INDEX,
    GuardedGroup,
    UserFacingError,
    atomic_write_text,
    json_text,
    output_file,
    output_folder,
)

DEVICES = click.Choice(["auto", "cuda", "cpu"])
DEFAULT_NUM_FRAMES = 50


# ---------------------------------------------------------------------------------------------
# Options shared by several commands, declared once


ALLOW_PARTIAL = click.option(
    "--allow-partial",
    is_flag=True,
    help="Read gtrefine builds whose manifest is not complete (interrupted, failed frames) "
    "as they are.",
)
SONATA_CHECKPOINT = click.option(
    "--sonata-checkpoint",
    type=click.Path(exists=True, dir_okay=False),
    help="Your sonata.pth, for checkpoints of the sonata encoder (a path stored in a checkpoint is "
    "never loaded).",
)
DEVICE = click.option(
    "--device", type=DEVICES, default="auto", show_default=True, help="auto: cuda when available."
)
SEQ = click.option(
    "--seq", "sequence", default="08", show_default=True, help="Sequence to evaluate on."
)
ROOT = click.option(
    "--root",
    required=True,
    type=click.Path(file_okay=False),
    help="SemanticKITTI root (the partial scans).",
)
DATA = click.option(
    "--data",
    required=True,
    type=click.Path(file_okay=False),
    help="gtrefine output folder holding <name>/<seq>/.",
)
TRAIN_DATA = click.option(
    "--data",
    type=click.Path(file_okay=False),
    help="gtrefine output folder holding <name>/<seq>/ (sets data.root).",
)
NUM_FRAMES = click.option(
    "--num-frames",
    type=COUNT,
    help=f"Frames spread evenly over the sequence [default: {DEFAULT_NUM_FRAMES}].",
)
STEPS = click.option(
    "--steps",
    type=COUNT,
    help="x0 in K DDIM steps from t = 200 [default: the checkpoint's, 1].",
)


def json_output(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
    """``--json -`` prints; any other value is a file to write, checked before any work."""
    return value if value in (None, "-") else output_file(ctx, param, value)


JSON_TO = click.option(
    "--json",
    "json_to",
    is_flag=False,
    flag_value="-",
    type=click.Path(dir_okay=False, allow_dash=True),
    callback=json_output,
    help="Write the result as JSON to this file; '--json -' (or --json alone) prints it instead "
    "of the table.",
)
RESUME = click.option(
    "--resume",
    is_flag=True,
    help="Continue the run in --out (default runs/latest) from its last checkpoint.",
)
DETERMINISTIC = click.option(
    "--deterministic",
    is_flag=True,
    help="Deterministic torch algorithms for a reproducible run (sets train.deterministic; "
    "slower on "
    "CUDA, see docs/vae.md, Training).",
)
# The spellings of the previous release, hidden; each is accepted with a notice.
OLD_FRAMES = click.option("--frames", "old_frames", hidden=True)
OLD_GT = click.option("--gt", "old_gt", multiple=True, hidden=True)
OLD_VARIANT = click.option("--variant", "old_variant", hidden=True)


def run_folder(kind: str) -> Callable:
    return click.option(
        "--out",
        type=click.Path(file_okay=False),
        help=f"Run folder [default: runs/{kind}-<timestamp>, linked as runs/latest].",
    )


def config_file(tables: str, example: str) -> Callable:
    return click.option(
        "--config",
        "config_path",
        type=click.Path(dir_okay=False),
        help=f"TOML with {tables}, e.g. {example} (optional with --resume).",
    )


def checkpoint(what: str) -> Callable:
    return click.option(
        "--ckpt", required=True, type=click.Path(dir_okay=False), help=f"Checkpoint of {what}."
    )


def build_name(help: str, multiple: bool = False) -> Callable:
    return click.option("--name", "names" if multiple else "name", multiple=multiple, help=help)


def renamed(value: Any, old_value: Any, old: str, new: str) -> Any:
    """The value of an option, or of its spelling of the previous release (with a notice)."""
    if old_value in (None, ()):
        return value
    if value not in (None, ()):
        raise UserFacingError(f"give {new} only: {old} is its old spelling")
    click.echo(
        f"note: {old} is now {new}; the old spelling is accepted until the next release", err=True
    )
    return old_value


def frame_count(count: int | None, old_frames: str | None) -> int:
    """``--num-frames``, or the old ``--frames N`` (``--frames`` now means a START:STOP range)."""
    if old_frames is not None and not re.fullmatch(
        r"[0-9]+", old_frames.strip()
    ):  # not isdigit: '²'
        raise UserFacingError(
            f"--frames {old_frames!r}: evaluations take a count of frames spread over the "
            "sequence, --num-frames N (--frames is a START:STOP range, in gtrefine)"
        )
    old = int(old_frames) if old_frames is not None else None
    if old is not None and old < 1:
        raise UserFacingError(f"--frames {old_frames}: give at least one frame (--num-frames N)")
    count = renamed(count, old, "--frames N", "--num-frames N")
    return DEFAULT_NUM_FRAMES if count is None else count


def show(text: str, result: Any, json_to: str | None) -> None:
    """The table, or with ``--json -`` the JSON in its place; ``--json PATH`` also writes it."""
    if json_to == "-":
        click.echo(json_text(result))
        return
    click.echo(text)
    if json_to:
        atomic_write_text(json_to, json_text(result) + "\n")
        click.echo(f"wrote {json_to}")


def parquet_path(path: str | Path | None) -> None:
    if path is not None and not str(path).endswith(".parquet"):
        raise click.BadParameter(
            f"{path}: the per-frame table is written as Parquet; name it *.parquet",
            param_hint="--out",
        )


@click.group(cls=GuardedGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cdmodels")
def main() -> None:
    """Point-cloud VAE and diffusion teacher for LiDAR scene completion."""


# ---------------------------------------------------------------------------------------------
# The VAE


@main.command("train-vae")
@ALLOW_PARTIAL
@config_file("[model], [data], [train] tables", "pipelines/vae/paper.toml")
@TRAIN_DATA
@build_name("Ground-truth build to train on, a folder of --data (sets data.variant).")
@DEVICE
@run_folder("vae")
@RESUME
@DETERMINISTIC
def train_vae(
    config_path: str | None,
    data: str | None,
    name: str | None,
    device: str,
    out: str | None,
    resume: bool,
    deterministic: bool,
    allow_partial: bool,
) -> None:
    """Train the multi-token Gaussian VAE (torchrun --nproc-per-node N ... for several GPUs)."""
    from cdmodels.registry import MODELS
    from cdmodels.train import train_model

    overrides = {
        "data.root": data,
        "data.variant": name,
        "train.deterministic": True if deterministic else None,
    }
    train_model(
        MODELS["vae"].spec, config_path, overrides, device, out, resume, allow_partial=allow_partial
    )


@main.command("eval-vae")
@ALLOW_PARTIAL
@checkpoint("train-vae (e.g. RUN/checkpoints/best.pt)")
@DATA
@SEQ
@NUM_FRAMES
@build_name(
    "Ground-truth build to score against, a folder of --data "
    "[default: the checkpoint's data.variant]."
)
@click.option(
    "--reference",
    type=click.Choice(["input", "full"]),
    default="input",
    show_default=True,
    help="Score against the sampled input points or the full built frame.",
)
@DEVICE
@JSON_TO
@OLD_FRAMES
@OLD_VARIANT
def eval_vae(
    ckpt: str,
    data: str,
    sequence: str,
    num_frames: int | None,
    name: str | None,
    reference: str,
    device: str,
    json_to: str | None,
    old_frames: str | None,
    old_variant: str | None,
    allow_partial: bool,
) -> None:
    """Table 1 of the paper for a VAE checkpoint: squared CD (m²), parameters, ms/frame, shapes."""
    from cdmodels.vae.eval import evaluate_vae, table_markdown

    frames = frame_count(num_frames, old_frames)
    name = renamed(name, old_variant, "--variant", "--name")
    result = evaluate_vae(
        ckpt, data, sequence, frames, device, reference, name, allow_partial=allow_partial
    )
    show(table_markdown(result), result, json_to)


# ---------------------------------------------------------------------------------------------
# The teacher


@main.command("train-teacher")
@ALLOW_PARTIAL
@config_file("the model tables and [data], [train]", "pipelines/teacher/paper.toml")
@build_name("Ground-truth build to train on: v1, v2 or v3, a folder of --data (sets data.variant).")
@TRAIN_DATA
@click.option(
    "--root",
    type=click.Path(file_okay=False),
    help="SemanticKITTI root holding sequences/<seq>/velodyne, the partial scans "
    "(sets data.kitti_root).",
)
@DEVICE
@run_folder("teacher")
@RESUME
@click.option(
    "--init",
    type=click.Path(dir_okay=False),
    help="Start from this train-teacher checkpoint's weights (fine-tune, e.g. with "
    "data.scaffold_mix; "
    "sets init.checkpoint).",
)
@DETERMINISTIC
@OLD_GT
def train_teacher(
    config_path: str | None,
    name: str | None,
    data: str | None,
    root: str | None,
    device: str,
    out: str | None,
    resume: bool,
    init: str | None,
    deterministic: bool,
    old_gt: tuple[str, ...],
    allow_partial: bool,
) -> None:
    """Train the diffusion teacher (torchrun --nproc-per-node N ... for several GPUs)."""
    from cdmodels.registry import MODELS
    from cdmodels.train import train_model

    name = renamed(name, old_gt[-1] if old_gt else None, "--gt", "--name")
    overrides = {
        "data.variant": name,
        "data.root": data,
        "data.kitti_root": root,
        "init.checkpoint": init,
        "train.deterministic": True if deterministic else None,
    }
    train_model(
        MODELS["teacher"].spec,
        config_path,
        overrides,
        device,
        out,
        resume,
        allow_partial=allow_partial,
    )


@main.command("complete")
@ALLOW_PARTIAL
@SONATA_CHECKPOINT
@checkpoint("train-teacher")
@click.option(
    "--scan",
    "scan_path",
    required=True,
    type=click.Path(dir_okay=False),
    help="The scan to complete: KITTI .bin (or .ply, .npz), x y z in its LiDAR frame, metres.",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(dir_okay=False),
    callback=output_file,
    help="The completion, written as PLY.",
)
@click.option(
    "--scaffold",
    type=click.Choice(["scan", "target"]),
    default="scan",
    show_default=True,
    help="scan: from the scan alone; target: from --target (the answer: denoising, "
    "not completion).",
)
@click.option(
    "--target",
    type=click.Path(exists=True),
    help="The completion target: a cloud file, or a gtrefine folder OUT/<name>/<seq> with --frame.",
)
@click.option("--frame", type=INDEX, help="The target's frame when --target is a gtrefine folder.")
@STEPS
@click.option(
    "--points",
    type=COUNT,
    help="Points of the completion [default: the checkpoint's output_points, 20,000].",
)
@DEVICE
@click.option(
    "--png",
    type=click.Path(dir_okay=False),
    callback=output_file,
    help="Also render scan, completion (and target) from above.",
)
@click.option(
    "--rrd",
    type=click.Path(dir_okay=False),
    callback=output_file,
    help="Also write a Rerun recording of the clouds and scores ([view] extra).",
)
def complete(
    ckpt: str,
    scan_path: str,
    out: str,
    scaffold: str,
    target: str | None,
    frame: int | None,
    steps: int | None,
    points: int | None,
    device: str,
    png: str | None,
    rrd: str | None,
    sonata_checkpoint: str | None,
    allow_partial: bool,
) -> None:
    """Complete one scan: scaffold, noised to t = 200, one x0 step, densified; prints each
    stage's latency."""
    from cdmodels.teacher.complete import CompletionRequest, complete_scan, report
    from cdmodels.teacher.recording import optional_recording

    request = CompletionRequest(scaffold, target, frame, steps, points)
    options = RunOptions(device, sonata_checkpoint, allow_partial=allow_partial)
    with optional_recording(rrd) as recording:
        result = complete_scan(ckpt, scan_path, out, request, options, png)
        if recording is not None:
            recording.log_frame(frame or 0, result.clouds(), result.metrics())
    click.echo(report(result, out, scan_path, png) + (f"\nwrote {rrd}" if rrd else ""))


@main.command("eval-teacher")
@ALLOW_PARTIAL
@SONATA_CHECKPOINT
@checkpoint("train-teacher")
@DATA
@ROOT
@build_name("Reference ground-truth build: v1, v2 or v3, a folder of --data (required).")
@SEQ
@click.option(
    "--scaffold",
    type=click.Choice(["target", "scan"]),
    required=True,
    help="target: the paper's protocol (needs the answer); scan: from the partial scan alone.",
)
@NUM_FRAMES
@STEPS
@DEVICE
@JSON_TO
@click.option(
    "--out",
    "parquet",
    type=click.Path(dir_okay=False),
    callback=output_file,
    help="Write the per-frame metrics to this .parquet file.",
)
@click.option(
    "--protocol",
    type=click.Choice(["direct", "lidiff"]),
    default="direct",
    show_default=True,
    help="direct: against the --name frames in the evaluation volume; lidiff: against --map, "
    "the published protocol.",
)
@click.option(
    "--map",
    "map_dir",
    type=click.Path(exists=True, file_okay=False),
    help="--protocol lidiff: folder of map_clean.npy, poses.txt, calib.txt (gtrefine map's, or "
    "LiDiff's).",
)
@click.option(
    "--rrd",
    type=click.Path(dir_okay=False),
    callback=output_file,
    help="Also write a Rerun recording of each frame's clouds and scores ([view] extra).",
)
@OLD_FRAMES
@OLD_GT
def eval_teacher(
    ckpt: str,
    data: str,
    root: str,
    name: str | None,
    sequence: str,
    scaffold: str,
    num_frames: int | None,
    steps: int | None,
    device: str,
    json_to: str | None,
    parquet: str | None,
    rrd: str | None,
    sonata_checkpoint: str | None,
    old_frames: str | None,
    old_gt: tuple[str, ...],
    allow_partial: bool,
    protocol: str,
    map_dir: str | None,
) -> None:
    """Every metric per frame and mean ± std of a teacher checkpoint, naming its scaffold."""
    from cdmodels.teacher.eval import (
        TeacherEvaluation,
        evaluate_teacher,
        table_markdown,
        write_frames,
    )

    parquet_path(parquet)
    name = renamed(name, old_gt[-1] if old_gt else None, "--gt", "--name")
    if name is None:
        raise UserFacingError("Missing option '--name': the reference build (v1, v2, v3)")
    frames = frame_count(num_frames, old_frames)
    what = TeacherEvaluation(data, root, name, sequence, scaffold, frames, steps)
    options = RunOptions(device, sonata_checkpoint, allow_partial=allow_partial)
    if protocol == "lidiff":
        result, table, text = _eval_teacher_lidiff(ckpt, what, options, map_dir)
    else:
        from cdmodels.teacher.recording import optional_recording

        with optional_recording(rrd) as recording:
            hook = recording.log_scored if recording is not None else None
            result, table = evaluate_teacher(ckpt, what, options, hook)
        if rrd:
            click.echo(f"wrote {rrd}")
        text = table_markdown(result)
    show(text, result, json_to)
    if parquet:
        write_frames(parquet, table)
        click.echo(f"wrote {parquet}")


def _eval_teacher_lidiff(
    ckpt: str, what: Any, options: RunOptions, map_dir: str | None
) -> tuple[Any, Any, str]:
    """``eval-teacher --protocol lidiff``: the teacher scored against the whole-sequence map."""
    from cdmodels.evaluation.lidiff_protocol import SequenceMap
    from cdmodels.teacher.eval_lidiff import (
        LidiffEvaluation,
        evaluate_teacher_lidiff,
        table_markdown_lidiff,
    )

    if map_dir is None:
        raise UserFacingError("--protocol lidiff needs --map (gtrefine map's or LiDiff's)")
    scans = Path(what.root) / "sequences" / what.sequence / "velodyne"
    request = LidiffEvaluation(
        ckpt,
        what.data,
        what.root,
        what.gt,
        what.sequence,
        what.scaffold,
        what.frames,
        options.device,
        what.steps,
        options.allow_partial,
    )
    result, table = evaluate_teacher_lidiff(request, SequenceMap.open(map_dir, scans))
    return result, table, table_markdown_lidiff(result)


@main.command("table2")
@ALLOW_PARTIAL
@SONATA_CHECKPOINT
@click.option(
    "--ckpt",
    "checkpoints",
    required=True,
    multiple=True,
    type=click.Path(dir_okay=False),
    help="A train-teacher checkpoint; once for each ground truth trained on "
    "(v1 and v2 for the paper's table).",
)
@build_name(
    "A reference ground-truth build to score against; repeat for each [default: v1 and v2].",
    multiple=True,
)
@click.option(
    "--scaffold",
    "scaffolds",
    multiple=True,
    type=click.Choice(["target", "scan"]),
    default=("target", "scan"),
    show_default=True,
    help="One table for each scaffold.",
)
@DATA
@ROOT
@SEQ
@NUM_FRAMES
@STEPS
@DEVICE
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False),
    callback=output_folder,
    help="Folder for table2.md, table2.json and each evaluation's JSON.",
)
@click.option(
    "--protocol",
    type=click.Choice(["direct", "lidiff"]),
    default="direct",
    show_default=True,
    help="direct: squared CD against each --name build in the evaluation volume; lidiff: the "
    "published protocol against each --name's static map (v1 or v3; table2_lidiff.md).",
)
@click.option(
    "--maps",
    type=click.Path(exists=True, file_okay=False),
    help="--protocol lidiff: gtrefine map's OUT/map, holding <name>/sequences/<seq>.",
)
@OLD_FRAMES
@OLD_GT
def table2(
    checkpoints: tuple[str, ...],
    names: tuple[str, ...],
    scaffolds: tuple[str, ...],
    data: str,
    root: str,
    sequence: str,
    num_frames: int | None,
    steps: int | None,
    device: str,
    out: str,
    sonata_checkpoint: str | None,
    old_frames: str | None,
    old_gt: tuple[str, ...],
    allow_partial: bool,
    protocol: str,
    maps: str | None,
) -> None:
    """The paper's Table 2: each checkpoint scored against each reference, a table for each
    scaffold."""
    from cdmodels.teacher.eval import TeacherEvaluation
    from cdmodels.teacher.table2 import run_table2, run_table2_lidiff

    references = renamed(names, old_gt, "--gt", "--name") or ("v1", "v2")
    frames = frame_count(num_frames, old_frames)
    what = TeacherEvaluation(data, root, references[0], sequence, scaffolds[0], frames, steps)
    options = RunOptions(device, sonata_checkpoint, allow_partial=allow_partial)
    if protocol == "lidiff":
        if maps is None:
            raise UserFacingError(
                "--protocol lidiff needs --maps (gtrefine map's OUT/map, holding "
                "<name>/sequences/<seq>)"
            )
        _, text = run_table2_lidiff(
            list(checkpoints), list(references), list(scaffolds), what, maps, out, options
        )
        written = "table2_lidiff.md and table2_lidiff.json"
    else:
        _, text = run_table2(
            list(checkpoints), list(references), list(scaffolds), what, out, options
        )
        written = "table2.md and table2.json"
    click.echo(text)
    click.echo(f"wrote {written} in {out}")


# ---------------------------------------------------------------------------------------------
# Any model, any cloud


@main.command("info")
@click.option(
    "--model",
    "model",
    type=click.Choice(["vae", "teacher"]),
    required=True,
    help="Which model to describe.",
)
@click.option(
    "--config",
    "config",
    default="paper",
    show_default=True,
    help="A preset (paper, demo, small) or a TOML file.",
)
@JSON_TO
def info(model: str, config: str, json_to: str | None) -> None:
    """Parameters of a model's parts for a configuration (built on the meta device: no memory,
    no weights)."""
    from cdmodels.registry import MODELS

    described = MODELS[model]
    report = described.report(config)
    show(described.text(report), report, json_to)


@main.command()
@ALLOW_PARTIAL
@click.option(
    "--pred",
    "pred",
    required=True,
    type=click.Path(exists=True, path_type=Path),
    help="Predicted cloud: .npz (key points), .ply, KITTI .bin, or a folder of frames.",
)
@click.option(
    "--ref",
    "ref",
    type=click.Path(exists=True, path_type=Path),
    help="Reference cloud or folder (e.g. a gtrefine output OUT/<name>/<seq>), matched frame "
    "by frame (--protocol direct).",
)
@click.option(
    "--protocol",
    type=click.Choice(["direct", "lidiff"]),
    default="direct",
    show_default=True,
    help="direct: PRED against REF as given; lidiff: the published protocol, the reference cut "
    "from --map about each frame's sensor (docs/metrics.md).",
)
@click.option(
    "--map",
    "map_dir",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="--protocol lidiff: folder of map_clean.npy, poses.txt, calib.txt (gtrefine map's, or "
    "LiDiff's).",
)
@click.option(
    "--scans",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="--protocol lidiff: the sequence's velodyne/ folder [default: MAP/velodyne].",
)
@click.option(
    "--train-split",
    default="not stated (pass --train-split)",
    show_default=True,
    help="--protocol lidiff: what the model was trained on, for the table.",
)
@JSON_TO
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    callback=output_file,
    help="Write the per-frame metrics to this .parquet file.",
)
def evaluate(
    pred: Path,
    ref: Path | None,
    protocol: str,
    map_dir: Path | None,
    scans: Path | None,
    train_split: str,
    json_to: str | None,
    out: Path | None,
    allow_partial: bool,
) -> None:
    """Chamfer distances and LiDiff's metrics of PRED against REF, mean ± std over frames."""
    parquet_path(out)
    if protocol == "lidiff":
        _evaluate_lidiff(pred, map_dir, scans, train_split, json_to, out, allow_partial)
        return
    if ref is None:
        raise UserFacingError("--protocol direct needs --ref (or --protocol lidiff with --map)")
    table = evaluation.evaluate(pred, ref, allow_partial=allow_partial)
    summary = evaluation.summarize(table)
    if out is not None:
        evaluation.write_frames(table, out)
    show(evaluation.format_summary(summary), summary, json_to)


def _evaluate_lidiff(
    pred: Path,
    map_dir: Path | None,
    scans: Path | None,
    train_split: str,
    json_to: str | None,
    out: Path | None,
    allow_partial: bool,
) -> None:
    from cdmodels.evaluation import lidiff_protocol as lidiff

    if map_dir is None:
        raise UserFacingError("--protocol lidiff needs --map (gtrefine map's folder, or LiDiff's)")
    sequence_map = lidiff.SequenceMap.open(map_dir, scans)
    table = lidiff.evaluate_lidiff(pred, sequence_map, allow_partial=allow_partial)
    summary = lidiff.summarize_lidiff(table)
    if out is not None:
        evaluation.write_frames(table, out)
    text = lidiff.format_lidiff_table([(pred.name, summary)], f"{map_dir}", train_split)
    show(text, summary, json_to)


if __name__ == "__main__":
    main()
