"""Scores a teacher checkpoint on frames of one sequence against one ground truth, under one scaffold.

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
frames; the scaffold is named in the table title, the JSON (``"scaffold"``) and the Parquet metadata.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from tqdm import tqdm

from cdmodels.data import FrameIndex, spread_frames
from cdmodels.evaluation.evaluate import UNITS, summarize
from cdmodels.evaluation.metrics import METRIC_KEYS, frame_metrics
from cdmodels.teacher.scaffolds import SCAFFOLDS, ScaffoldError, densify, evaluation_volume, in_evaluation_volume
from cdmodels.teacher.model import Teacher
from cdmodels.teacher.data import ScanTargetPairs
from cdmodels.teacher.train import load_teacher
from cdmodels.train import code_version, resolve_device, to_device
from cdmodels.vae.eval import device_name
from gtrefine.api import atomic_write_parquet, atomic_write_text

CLOUDS = ("completion", "noised_scaffold", "scaffold")
CLOUD_TITLES = {"completion": "completion", "noised_scaffold": "noised scaffold (eps_hat = 0)",
                "scaffold": "scaffold, no noise"}
METADATA_KEY = "cdmodels.eval_teacher"


@torch.no_grad()
def score_frame(model: Teacher, item: dict[str, Any], scaffold: str, steps: int) -> dict[str, Any]:
    """The validation loss and the three clouds' metrics of one item (on the model's device)."""
    config = model.config
    view = item["views"][scaffold]
    scan, target = item["scan"], item["target"]
    loss = model([scan], [view["scaffold"]], [view["x0"]], [view["noise"]], [view["t"]])["frame_loss"][0]
    t = config.diffusion.inference_t
    signal, sigma = model.schedule.signal_noise(t, view["scaffold"])
    clouds = {
        "completion": model.predict(scan, view["scaffold"], t=t, steps=steps, noise=view["noise"]),
        "noised_scaffold": view["scaffold"] + (sigma / signal) * view["noise"] * config.diffusion.data_scale,
        "scaffold": view["scaffold"],
    }
    reference = in_evaluation_volume(target.cpu().numpy(), config.scaffold)  # both sides cropped alike
    scored = {}
    for name, cloud in clouds.items():
        dense = densify(cloud.float(), config.model.output_points, config.model.densify_neighbours, config.model.seed)
        dense = in_evaluation_volume(dense.cpu().numpy(), config.scaffold)
        scored[name] = {"points": len(dense), **frame_metrics(dense, reference)}
    return {"val_loss": float(loss), "reference_points": len(reference), "clouds": scored}


def evaluate_model(model: Teacher, tables: dict[str, Any], state: dict[str, Any], ckpt: str | Path,
                   data: str | Path, root: str | Path, gt: str, sequence: str = "08", scaffold: str = "target",
                   frames: int = 50, device: str = "auto", steps: int | None = None,
                   progress: bool = True, allow_partial: bool = False) -> tuple[dict[str, Any], pa.Table]:
    """The evaluation of a loaded checkpoint: (result for JSON and Markdown, per-frame table)."""
    if scaffold not in SCAFFOLDS:
        raise ScaffoldError(f"scaffold {scaffold!r}: choose one of {', '.join(SCAFFOLDS)}")
    torch_device = resolve_device(device)
    model.to(torch_device).eval()
    steps = model.config.diffusion.inference_steps if steps is None else steps
    index = FrameIndex(data, gt, (sequence,), split="eval", allow_partial=allow_partial)
    pairs = ScanTargetPairs(index, root, model.config, tables["data"].seed, kinds=(scaffold,), fixed_epoch=0)
    chosen = spread_frames(frames, len(index))
    started = time.perf_counter()
    columns: dict[str, list[Any]] = {"frame": [], "cloud": [], "points": [], "reference_points": [], "val_loss": []}
    columns.update({key: [] for key in METRIC_KEYS})
    losses = []
    for i in tqdm(chosen, desc=f"eval-teacher {gt}/{sequence}, scaffold {scaffold}", unit="frame", disable=not progress):
        item = to_device(pairs[int(i)], torch_device)
        frame = score_frame(model, item, scaffold, steps)
        losses.append(frame["val_loss"])
        for name in CLOUDS:
            cloud = frame["clouds"][name]
            for key, value in (("frame", item["frame"]), ("cloud", name), ("points", cloud["points"]),
                               ("reference_points", frame["reference_points"]), ("val_loss", frame["val_loss"])):
                columns[key].append(value)
            for key in METRIC_KEYS:
                columns[key].append(cloud[key])
    types = {"frame": pa.int32(), "cloud": pa.string(), "points": pa.int32(), "reference_points": pa.int32()}
    table = pa.table({key: pa.array(values, types.get(key, pa.float64())) for key, values in columns.items()})

    config = model.config
    result: dict[str, Any] = {
        "scaffold": scaffold,
        "evaluation_volume": evaluation_volume(model.config.scaffold),
        "checkpoint": str(ckpt),
        "epoch": int(state["epoch"]),
        "step": int(state["step"]),
        "trained_on": tables["data"].variant,
        "reference": gt,
        "data": str(Path(data) / gt / sequence),
        "kitti_root": str(root),
        "sequence": sequence,
        "frames": [int(index.items[int(i)][1]) for i in chosen],
        "t": config.diffusion.inference_t,
        "steps": steps,
        "output_points": config.model.output_points,
        "reference_points_mean": float(np.mean(table.column("reference_points").to_numpy())) if len(chosen) else 0.0,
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
    metadata = {key: result[key] for key in ("scaffold", "evaluation_volume", "checkpoint", "epoch", "step", "trained_on", "reference",
                                             "data", "kitti_root", "sequence", "t", "steps", "output_points",
                                             "code_version")}
    table = table.replace_schema_metadata({METADATA_KEY: json.dumps(metadata)})
    return result, table


def evaluate_teacher(ckpt: str | Path, data: str | Path, root: str | Path, gt: str, sequence: str = "08",
                     scaffold: str = "target", frames: int = 50, device: str = "auto", steps: int | None = None,
                     progress: bool = True, allow_partial: bool = False) -> tuple[dict[str, Any], pa.Table]:
    """``cdmodels eval-teacher``: loads the checkpoint and evaluates it (see ``evaluate_model``)."""
    model, tables, state = load_teacher(ckpt)
    return evaluate_model(model, tables, state, ckpt, data, root, gt, sequence, scaffold, frames, device, steps, progress,
                          allow_partial)


def title(result: dict[str, Any]) -> str:
    return (f"Teacher trained on {result['trained_on']}, scored against {result['data']} ({len(result['frames'])} "
            f"frames), scaffold: {result['scaffold']}; x0 in {result['steps']} step(s) from t = {result['t']}, "
            f"{result['output_points']:,} points; checkpoint {result['checkpoint']} (epoch {result['epoch']}, "
            f"step {result['step']}); scored in the evaluation volume: "
            f"{result.get('evaluation_volume', 'not recorded (an older result)')}")


def table_markdown(result: dict[str, Any]) -> str:
    """Every metric, mean ± std over frames, for the completion and the two no-model baselines."""
    header = "| metric | " + " | ".join(CLOUD_TITLES[name] for name in CLOUDS) + " |"
    lines = [title(result), "", header, "|---|" + "---:|" * len(CLOUDS)]
    summaries = [result["metrics"][name] for name in CLOUDS]
    for key in METRIC_KEYS:
        if key.startswith("iou_"):
            size = key.removeprefix("iou_")
            cells = [f"{s['iou']['mean'][size]:.4g} ± {s['iou']['std'][size]:.2g}" for s in summaries]
        else:
            cells = [f"{s[key]['mean']:.4g} ± {s[key]['std']:.2g}" for s in summaries]
        unit = f" ({UNITS[key]})" if key in UNITS else ""
        lines.append(f"| {key}{unit} | " + " | ".join(cells) + " |")
    loss = result["val_loss"]
    lines += ["", f"validation loss (eps-MSE at each frame's fixed t and eps, scaffold {result['scaffold']}): "
                  f"{loss['mean']:.4g} ± {loss['std']:.2g}"]
    return "\n".join(lines) + "\n"


def write_json(path: str | Path, result: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(result, indent=2) + "\n")


def write_frames(path: str | Path, table: pa.Table) -> None:
    atomic_write_parquet(path, table)

