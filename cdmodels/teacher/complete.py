"""Completion of one scan with a trained teacher: ``cdmodels complete``.

The scan file (KITTI ``.bin``, ``.ply`` or ``.npz``; x, y, z in its LiDAR frame, metres) becomes
the partial scan (``[scan]`` ranges of the checkpoint; no labels, so moving objects stay), then a
scaffold: ``scan`` by default, built from the scan alone (the same with or without ``--target``:
the target only adds scores), or ``target`` from ``--target`` (the answer: denoising, not
completion). Scores are taken in the evaluation volume (``scaffolds.evaluation_volume``). The
scaffold is noised to t = 200 with the seeded eps of ``[model] seed``, x0 is predicted in one step
(or K DDIM steps) and densified to the requested count; the result is written as a binary PLY whose
header comments name the scaffold and the checkpoint. Every stage is timed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cdmodels.errors import CloudError
from cdmodels.evaluation.clouds import read_cloud, write_ply
from cdmodels.evaluation.metrics import squared_chamfer
from cdmodels.options import RunOptions
from cdmodels.teacher.model import StageTimer
from cdmodels.teacher.partial_scan import prepare_partial_scan
from cdmodels.teacher.scaffolds import (
    SCAFFOLDS,
    ScaffoldError,
    build_scaffold,
    densify,
    evaluation_volume,
    in_evaluation_volume,
    target_scaffold,
)
from cdmodels.teacher.train import load_teacher
from cdmodels.train import resolve_device
from cdmodels.vae.eval import device_name
from gtrefine.api import FrameStore

MODEL_STAGES = ("transfers", "encoder", "denoiser", "densification")
SCAFFOLD_NOTES = {
    "scan": "built from the partial scan alone: what a user can run",
    "target": "built from the target, the answer: this measures denoising, not completion",
}


@dataclass
class Completion:
    scaffold: str
    points: np.ndarray  # (P, 3) float32, the completion
    scan_points: int  # of the file
    partial_points: int  # after the range filter
    scaffold_points: int
    milliseconds: dict[str, float]
    device: str
    scaffold_cloud: np.ndarray | None = None  # (S, 3) float32, the scaffold that was noised
    squared_cd_m2: dict[str, float] = field(
        default_factory=dict
    )  # against the target, when one is given
    evaluation_volume: str = ""  # where the scores were taken, when a target is given
    notes: list[str] = field(default_factory=list)
    partial_cloud: np.ndarray | None = None  # (M, 3) the partial scan the model saw
    noised_cloud: np.ndarray | None = None  # (P, 3) scaffold noised to t, eps_hat = 0, densified
    reference_cloud: np.ndarray | None = None  # (R, 3) the target's scaffold, when one is given

    def clouds(self) -> dict[str, np.ndarray | None]:
        """The clouds a recording shows, by the names of ``cdmodels.teacher.recording``."""
        return {
            "scan": self.partial_cloud,
            "scaffold": self.scaffold_cloud,
            "noised_scaffold": self.noised_cloud,
            "completion": self.points,
            "reference": self.reference_cloud,
        }

    def metrics(self) -> dict[str, dict[str, float]]:
        return {name: {"squared_cd": value} for name, value in self.squared_cd_m2.items()}


def read_target(path: str | Path, frame: int | None, allow_partial: bool = False) -> np.ndarray:
    """(N, 3) of a cloud file, or of frame ``frame`` of a gtrefine output folder
    ``OUT/<variant>/<seq>``."""
    path = Path(path)
    if path.is_dir():
        if frame is None:
            raise CloudError(
                f"{path}: a ground-truth folder; say which frame is the target with --frame N"
            )
        store = FrameStore(path, allow_partial)
        if frame not in store:
            raise CloudError(
                f"{path}: holds no frame {frame} (it holds {len(store)} frames: "
                f"{', '.join(map(str, store.frames[:10]))}{' ...' if len(store) > 10 else ''})"
            )
        return store.read(frame)
    return read_cloud(path)


@dataclass(frozen=True)
class CompletionRequest:
    """How a scan is completed: its scaffold, the optional target (a cloud file, or a gtrefine
    folder with ``frame``), the DDIM steps and the points of the completion (None: the
    checkpoint's)."""

    scaffold: str = "scan"
    target: str | Path | None = None
    frame: int | None = None
    steps: int | None = None
    points: int | None = None


def _prepared_scan(
    raw: np.ndarray, config: Any, scan_path: str | Path, timer: StageTimer
) -> np.ndarray:
    """The scan prepared for the teacher (timed as "preparation"); one left empty is refused."""
    with timer.stage("preparation"):
        scan = prepare_partial_scan(raw, None, config.scan)
    if len(scan) == 0:
        raise ValueError(
            f"{scan_path}: no point lies within "
            f"{config.scan.min_range} .. {config.scan.max_range} m "
            "of the sensor; is it a scan in its own LiDAR frame, in metres?"
        )
    return scan


def complete_scan(
    ckpt: str | Path,
    scan_path: str | Path,
    out: str | Path,
    request: CompletionRequest = CompletionRequest(),
    options: RunOptions = RunOptions(),
    png: str | Path | None = None,
) -> Completion:
    _check_request(request, out)
    scaffold, target = request.scaffold, request.target
    torch_device = resolve_device(options.device)
    model, _, _ = load_teacher(ckpt, options)
    model.to(torch_device)
    config = model.config
    steps = config.diffusion.inference_steps if request.steps is None else request.steps
    count = request.points or config.model.output_points

    raw = read_cloud(scan_path)
    reference = (
        target_scaffold(read_target(target, request.frame, options.allow_partial), config.scaffold)
        if target is not None
        else None
    )
    timer = StageTimer(torch_device)
    scan = _prepared_scan(raw, config, scan_path, timer)
    with timer.stage("scaffold"):
        cloud = build_scaffold(scaffold, scan, reference, config.scaffold)
    noise = model.inference_noise(torch.from_numpy(cloud))
    completion = model.complete(scan, cloud, count, steps=steps, noise=noise, timer=timer)

    comments = (
        f"cdmodels teacher completion, scaffold {scaffold}",
        f"checkpoint {ckpt}",
        f"scan {scan_path}",
        f"t {config.diffusion.inference_t}, {steps} step(s), {len(completion)} points",
    )
    write_ply(out, completion, comments)
    milliseconds = {stage: 1000 * seconds for stage, seconds in timer.seconds.items()}
    result = Completion(
        scaffold,
        completion,
        len(raw),
        len(scan),
        len(cloud),
        milliseconds,
        device_name(torch_device),
        scaffold_cloud=cloud,
        partial_cloud=scan,
        noised_cloud=_noised(model, cloud, noise, count),
        reference_cloud=reference,
    )
    if reference is not None:
        _score(result, model, reference)
    if png is not None:
        title = (
            f"teacher completion of {Path(scan_path).name}, scaffold {scaffold}, "
            f"{steps} step(s) from t = {config.diffusion.inference_t}"
        )
        _render(png, title, scan, result, reference)
    return result


def _check_request(request: CompletionRequest, out: str | Path) -> None:
    if request.scaffold not in SCAFFOLDS:
        raise ScaffoldError(f"scaffold {request.scaffold!r}: choose one of {', '.join(SCAFFOLDS)}")
    if request.scaffold == "target" and request.target is None:
        raise ScaffoldError(
            "--scaffold target needs the completion target (the answer): give --target FILE, "
            "or use --scaffold scan, which needs the scan only"
        )
    if Path(out).suffix.lower() != ".ply":
        raise ValueError(f"{out}: the completion is written as PLY; name it *.ply")


def _render(
    png: str | Path, title: str, scan: np.ndarray, result: Completion, reference: np.ndarray | None
) -> None:
    """Scan, completion (and target) from above."""
    from gtrefine.api import render_bev

    clouds = [("scan", scan), (f"completion ({result.scaffold} scaffold)", result.points)]
    clouds += [("target", reference)] if reference is not None else []
    render_bev(clouds, png, title=title)


def _noised(model: Any, cloud: np.ndarray, noise: torch.Tensor, count: int) -> np.ndarray:
    """The scaffold noised to t and mapped back with eps_hat = 0, densified to ``count`` points."""
    config = model.config
    signal, sigma = model.schedule.signal_noise(config.diffusion.inference_t, noise)
    noised = torch.from_numpy(cloud) + (sigma / signal) * noise * config.diffusion.data_scale
    return densify(noised, count, config.model.densify_neighbours, config.model.seed).numpy()


def _score(result: Completion, model: Any, reference: np.ndarray) -> None:
    """Squared CD against the target: the completion, the noised scaffold, the clean scaffold."""
    config = model.config
    cloud, noised = result.scaffold_cloud, result.noised_cloud
    volume = config.scaffold
    scored_reference = in_evaluation_volume(reference, volume)
    result.squared_cd_m2 = {
        name: squared_chamfer(in_evaluation_volume(points, volume), scored_reference)
        for name, points in (
            ("completion", result.points),
            ("noised_scaffold", noised),
            ("scaffold", cloud),
        )
    }
    result.evaluation_volume = evaluation_volume(volume)


def report(
    result: Completion, out: str | Path, scan_path: str | Path, png: str | Path | None = None
) -> str:
    """What ``cdmodels complete`` prints: the scaffold, the sizes, the latency of each stage, the
    files."""
    lines = [f"scaffold: {result.scaffold} ({SCAFFOLD_NOTES[result.scaffold]})"]
    lines += [f"  note: {note}" for note in result.notes]
    lines.append(
        f"scan {scan_path}: {result.scan_points:,} points, {result.partial_points:,} in range; "
        f"scaffold {result.scaffold_points:,} points; completion {len(result.points):,} points"
    )
    lines.append(f"latency by stage ({result.device}):")
    for stage in ("preparation", "scaffold", *MODEL_STAGES):
        lines.append(f"  {stage:<14} {result.milliseconds.get(stage, 0.0):>10.1f} ms")
    model_ms = sum(result.milliseconds.get(stage, 0.0) for stage in MODEL_STAGES)
    lines.append(
        f"  {'model total':<14} {model_ms:>10.1f} ms (transfers + encoder + denoiser + "
        "densification)"
    )
    lines.append(f"  {'total':<14} {sum(result.milliseconds.values()):>10.1f} ms")
    if result.squared_cd_m2:
        cd = result.squared_cd_m2
        lines.append(
            f"squared CD against the target (scaffold {result.scaffold}): completion "
            f"{cd['completion']:.4g} m², "
            f"noised scaffold (eps_hat = 0) {cd['noised_scaffold']:.4g} m², scaffold without noise "
            f"{cd['scaffold']:.4g} m²"
        )
        lines.append(f"  evaluation volume: {result.evaluation_volume}")
    lines.append(f"wrote {out}" + (f" and {png}" if png else ""))
    return "\n".join(lines)
