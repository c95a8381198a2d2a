"""Scores a teacher checkpoint on frames of one sequence against one ground truth, under one
scaffold.

For each frame (spread evenly over the sequence): its validation item (``teacher_data``, epoch 0:
the reference target, the scaffold, the fixed t and eps), then three clouds, each densified to
``[model] output_points`` the same way, cropped with the reference to the evaluation volume (the
``[scaffold] crop_radius`` sphere, named in every output; ``scaffolds.evaluation_volume``) and
scored with every metric of ``cdmodels.evaluation.metrics.frame_metrics`` against the reference.
The ``scan`` scaffold is the one ``cdmodels complete`` builds from the frame's partial scan:

- ``completion``: the model's x0 from the scaffold noised to t = 200 with that eps (one step, or K
  DDIM steps);
- ``noised_scaffold``: what the same formula returns when the model predicts no noise (eps_hat = 0),
  x_t / sqrt(alpha_bar): the scaffold plus noise of std sqrt(1 - ab) / sqrt(ab) = 0.34 m. The model
  helps where it scores better than this. (x_t itself is also shrunk towards the sensor by
  sqrt(alpha_bar), 5 %, which alone would cost about 0.3 m^2 at 15 m: a baseline too easy to beat.)
- ``scaffold``: the clean scaffold, no noise and no model. For ``target`` it is the answer itself;
  for ``scan`` it is what the partial scan alone gives.

and the validation loss (eps-MSE at the frame's fixed t and eps). Mean and population std over
frames; the scaffold is named in the table title, the JSON (``"scaffold"``) and the Parquet
metadata.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from tqdm import tqdm

from cdmodels.data import FrameIndex, reference_view, spread_frames
from cdmodels.evaluation.evaluate import UNITS, summarize
from cdmodels.evaluation.metrics import METRIC_KEYS, frame_metrics
from cdmodels.options import RunOptions
from cdmodels.teacher.data import ScanTargetPairs
from cdmodels.teacher.model import Teacher
from cdmodels.teacher.scaffolds import (
    SCAFFOLDS,
    ScaffoldError,
    densify,
    evaluation_volume,
    in_evaluation_volume,
)
from cdmodels.teacher.train import load_teacher
from cdmodels.train import code_version, resolve_device, to_device
from cdmodels.vae.eval import device_name
from gtrefine.api import atomic_write_json, atomic_write_parquet, json_text

CLOUDS = ("completion", "noised_scaffold", "scaffold")
CLOUD_TITLES = {
    "completion": "completion",
    "noised_scaffold": "noised scaffold (eps_hat = 0)",
    "scaffold": "scaffold, no noise",
}
METADATA_KEY = "cdmodels.eval_teacher"
# Sees each frame's scores and clouds as they are made (a Rerun recording keeps them).
FrameHook = Callable[[int, dict[str, Any]], None]
# What the per-frame table's metadata repeats of the result.
METADATA_FIELDS = (
    "scaffold",
    "evaluation_volume",
    "checkpoint",
    "epoch",
    "step",
    "trained_on",
    "reference",
    "data",
    "kitti_root",
    "sequence",
    "t",
    "steps",
    "output_points",
    "code_version",
)


@torch.no_grad()
def frame_clouds(
    model: Teacher, item: dict[str, Any], scaffold: str, steps: int
) -> tuple[float, dict[str, Any]]:
    """The validation loss and the three clouds of one item, each densified to ``output_points``."""
    config = model.config
    view = item["views"][scaffold]
    scan = item["scan"]
    loss = model(
        [scan], [view["scaffold"]], [view["x0"]], [view["noise"]], [view["t"]], [view["loss"]]
    )["frame_loss"][0]
    t = config.diffusion.inference_t
    signal, sigma = model.schedule.signal_noise(t, view["scaffold"])
    clouds = {
        "completion": model.predict(scan, view["scaffold"], t=t, steps=steps, noise=view["noise"]),
        "noised_scaffold": view["scaffold"]
        + (sigma / signal) * view["noise"] * config.diffusion.data_scale,
        "scaffold": view["scaffold"],
    }
    sizes = (config.model.output_points, config.model.densify_neighbours, config.model.seed)
    dense = {name: densify(cloud.float(), *sizes).cpu().numpy() for name, cloud in clouds.items()}
    return float(loss), dense


@torch.no_grad()
def score_frame(model: Teacher, item: dict[str, Any], scaffold: str, steps: int) -> dict[str, Any]:
    """The validation loss and the three clouds' metrics of one item (on the model's device)."""
    loss, dense = frame_clouds(model, item, scaffold, steps)
    # both sides cropped alike
    reference = in_evaluation_volume(item["target"].cpu().numpy(), model.config.scaffold)
    scored = {}
    for name, cloud in dense.items():
        cloud = in_evaluation_volume(cloud, model.config.scaffold)
        scored[name] = {"points": len(cloud), **frame_metrics(cloud, reference), "cloud": cloud}
    scan = item["scan"].cpu().numpy()
    return {
        "val_loss": loss,
        "reference_points": len(reference),
        "clouds": scored,
        "scan": scan,
        "reference": reference,
    }


@dataclass(frozen=True)
class TeacherEvaluation:
    """What a teacher is scored on: frames of one sequence of ``data`` against the reference ``gt``,
    with the partial scans of the SemanticKITTI ``root``, under one scaffold."""

    data: str | Path
    root: str | Path
    gt: str
    sequence: str = "08"
    scaffold: str = "target"
    frames: int = 50  # spread evenly over the sequence
    steps: int | None = None  # x0 in K DDIM steps [default: the checkpoint's]


def _provenance(
    what: TeacherEvaluation,
    config: Any,
    tables: dict[str, Any],
    state: dict[str, Any],
    ckpt: str | Path,
) -> dict[str, Any]:
    """The first fields of an evaluation's result: what was evaluated, on what it was trained."""
    return {
        "scaffold": what.scaffold,
        "evaluation_volume": evaluation_volume(config.scaffold),
        "reference_view": reference_view(Path(what.data) / what.gt / what.sequence),
        "trained_on_sequences": list(tables["data"].train_sequences),
        "held_out": what.sequence not in tables["data"].train_sequences,
        "checkpoint": str(ckpt),
        "epoch": int(state["epoch"]),
        "step": int(state["step"]),
        "trained_on": tables["data"].variant,
        "reference": what.gt,
        "data": str(Path(what.data) / what.gt / what.sequence),
        "kitti_root": str(what.root),
        "sequence": what.sequence,
    }


def evaluate_model(
    model: Teacher,
    tables: dict[str, Any],
    state: dict[str, Any],
    ckpt: str | Path,
    what: TeacherEvaluation,
    options: RunOptions = RunOptions(),
    on_frame: FrameHook | None = None,
) -> tuple[dict[str, Any], pa.Table]:
    """The evaluation of a loaded checkpoint: (result for JSON and Markdown, per-frame table);
    ``on_frame(frame, scored)`` sees each frame's clouds and metrics."""
    if what.scaffold not in SCAFFOLDS:
        raise ScaffoldError(f"scaffold {what.scaffold!r}: choose one of {', '.join(SCAFFOLDS)}")
    torch_device = resolve_device(options.device)
    model.to(torch_device).eval()
    steps = model.config.diffusion.inference_steps if what.steps is None else what.steps
    index = FrameIndex(what.data, what.gt, (what.sequence,), "eval", options.allow_partial)
    pairs = ScanTargetPairs(
        index, what.root, model.config, tables["data"].seed, kinds=(what.scaffold,), fixed_epoch=0
    )
    chosen = spread_frames(what.frames, len(index))
    started = time.perf_counter()
    bar = tqdm(
        chosen,
        desc=f"eval-teacher {what.gt}/{what.sequence}, scaffold {what.scaffold}",
        unit="frame",
        disable=not options.progress,
    )
    table, losses = _score_frames(model, pairs, bar, what.scaffold, steps, torch_device, on_frame)
    config = model.config
    result: dict[str, Any] = {
        **_provenance(what, model.config, tables, state, ckpt),
        "frames": [int(index.items[int(i)][1]) for i in chosen],
        "t": config.diffusion.inference_t,
        "steps": steps,
        "output_points": config.model.output_points,
        "reference_points_mean": float(np.mean(table.column("reference_points").to_numpy()))
        if len(chosen)
        else 0.0,
        "val_loss": {"mean": float(np.mean(losses)), "std": float(np.std(losses))},
        "val_loss_per_frame": losses,
        "metrics": {},
        "squared_cd_per_frame_m2": {},
        "device": device_name(torch_device),
        "code_version": code_version(),
        "seconds": round(time.perf_counter() - started, 2),
    }
    for name in CLOUDS:
        rows = table.filter(pc.equal(table.column("cloud"), name))
        result["metrics"][name] = summarize(rows)
        result["squared_cd_per_frame_m2"][name] = rows.column("squared_cd").to_pylist()
    metadata = {key: result[key] for key in METADATA_FIELDS}
    return result, table.replace_schema_metadata({METADATA_KEY: json_text(metadata, None)})


def _score_frames(
    model: Teacher,
    pairs: ScanTargetPairs,
    chosen: Any,
    scaffold: str,
    steps: int,
    device: torch.device,
    on_frame: FrameHook | None = None,
) -> tuple[pa.Table, list[float]]:
    """The per-frame table (a row per frame and cloud) and the frames' validation losses."""
    columns: dict[str, list[Any]] = {
        "frame": [],
        "cloud": [],
        "points": [],
        "reference_points": [],
        "val_loss": [],
    }
    columns.update({key: [] for key in METRIC_KEYS})
    losses = []
    for i in chosen:
        item = to_device(pairs[int(i)], device)
        frame = score_frame(model, item, scaffold, steps)
        if on_frame is not None:
            on_frame(int(item["frame"]), frame)
        losses.append(frame["val_loss"])
        for name in CLOUDS:
            cloud = frame["clouds"][name]
            for key, value in (
                ("frame", item["frame"]),
                ("cloud", name),
                ("points", cloud["points"]),
                ("reference_points", frame["reference_points"]),
                ("val_loss", frame["val_loss"]),
            ):
                columns[key].append(value)
            for key in METRIC_KEYS:
                columns[key].append(cloud[key])
    types = {
        "frame": pa.int32(),
        "cloud": pa.string(),
        "points": pa.int32(),
        "reference_points": pa.int32(),
    }
    table = pa.table(
        {key: pa.array(values, types.get(key, pa.float64())) for key, values in columns.items()}
    )
    return table, losses


def evaluate_teacher(
    ckpt: str | Path,
    what: TeacherEvaluation,
    options: RunOptions = RunOptions(),
    on_frame: FrameHook | None = None,
) -> tuple[dict[str, Any], pa.Table]:
    """``cdmodels eval-teacher``: loads the checkpoint and evaluates it (see ``evaluate_model``)."""
    model, tables, state = load_teacher(ckpt, options)
    return evaluate_model(model, tables, state, ckpt, what, options, on_frame)


def split_line(result: dict[str, Any]) -> str:
    """The streets the model was trained on, the one it is scored on, what the reference covers."""
    trained = ", ".join(result.get("trained_on_sequences", [])) or "not recorded"
    held = (
        "held out"
        if result.get("held_out")
        else "a TRAINING sequence: this measures fit, not generalisation"
    )
    return (
        f"trained on sequences {trained}; scored on sequence {result['sequence']} ({held}); "
        f"reference covers: {result.get('reference_view', 'not recorded')}"
    )


def title(result: dict[str, Any]) -> str:
    return (
        f"Teacher trained on {result['trained_on']} ({split_line(result)}), "
        f"scored against {result['data']} ({len(result['frames'])} "
        f"frames), scaffold: {result['scaffold']}; x0 in {result['steps']} step(s) from t = "
        f"{result['t']}, "
        f"{result['output_points']:,} points; checkpoint {result['checkpoint']} (epoch "
        f"{result['epoch']}, "
        f"step {result['step']}); scored in the evaluation volume: "
        f"{result.get('evaluation_volume', 'not recorded (an older result)')}"
    )


def table_markdown(result: dict[str, Any]) -> str:
    """Every metric, mean ± std over frames, for the completion and the two no-model baselines."""
    header = "| metric | " + " | ".join(CLOUD_TITLES[name] for name in CLOUDS) + " |"
    lines = [title(result), "", header, "|---|" + "---:|" * len(CLOUDS)]
    summaries = [result["metrics"][name] for name in CLOUDS]
    for key in METRIC_KEYS:
        if key.startswith("iou_"):
            size = key.removeprefix("iou_")
            cells = [
                f"{s['iou']['mean'][size]:.4g} ± {s['iou']['std'][size]:.2g}" for s in summaries
            ]
        else:
            cells = [f"{s[key]['mean']:.4g} ± {s[key]['std']:.2g}" for s in summaries]
        unit = f" ({UNITS[key]})" if key in UNITS else ""
        lines.append(f"| {key}{unit} | " + " | ".join(cells) + " |")
    loss = result["val_loss"]
    lines += [
        "",
        "validation loss (eps-MSE at each frame's fixed t and eps, scaffold "
        f"{result['scaffold']}): "
        f"{loss['mean']:.4g} ± {loss['std']:.2g}",
    ]
    return "\n".join(lines) + "\n"


def write_json(path: str | Path, result: dict[str, Any]) -> None:
    atomic_write_json(path, result)


def write_frames(path: str | Path, table: pa.Table) -> None:
    atomic_write_parquet(path, table)
