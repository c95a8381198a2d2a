"""Rerun recordings of teacher completions: ``cdmodels complete --rrd`` and ``eval-teacher --rrd``.

One timeline, ``frame``. Per frame, each cloud is its own entity the viewer toggles:
``completion/scan`` (the partial scan the model saw), ``completion/scaffold``,
``completion/noised_scaffold`` (the scaffold noised to t and mapped back with eps_hat = 0),
``completion/completion`` and ``completion/reference`` (the target, where there is one); the
frame's metrics are series ``metrics/<cloud>/<metric>`` and a table in ``completion/metrics``.
At most ``point_budget`` points of each cloud are kept (every k-th point beyond).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from gtrefine.api import DEFAULT_POINT_BUDGET, Recording, cloud

APPLICATION = "clouddiffusion-cdmodels"
CLOUD_COLORS = {
    "scan": (255, 255, 255),
    "scaffold": (140, 140, 140),
    "noised_scaffold": (250, 160, 30),
    "completion": (40, 200, 80),
    "reference": (60, 140, 255),
}


class CompletionRecording:
    """A ``.rrd`` of completions, a frame at a time; a context manager (an error leaves no file)."""

    def __init__(self, path: str | Path, point_budget: int = DEFAULT_POINT_BUDGET):
        self.recording = Recording(path, APPLICATION)
        self.point_budget = point_budget

    def log_frame(
        self, frame: int, clouds: dict[str, np.ndarray | None], metrics: dict[str, dict[str, float]]
    ) -> None:
        """``clouds`` by name (``CLOUD_COLORS``; None: absent this frame, cleared); ``metrics``:
        {cloud: {metric: value}} of the clouds scored against the reference."""
        rr = self.recording.rr
        self.recording.at(frame)
        for name, color in CLOUD_COLORS.items():
            points = clouds.get(name)
            entity = f"completion/{name}"
            if points is None:
                self.recording.log(entity, rr.Clear(recursive=False))
                continue
            self.recording.log(
                entity, cloud(rr, np.asarray(points), self.point_budget, color=color, radius=0.05)
            )
        for name, values in metrics.items():
            for key, value in values.items():
                if isinstance(value, (int, float)) and np.isfinite(value):
                    self.recording.log(f"metrics/{name}/{key}", rr.Scalars(float(value)))
        self.recording.log(
            "completion/metrics",
            rr.TextDocument(metrics_markdown(frame, metrics), media_type="text/markdown"),
        )

    def log_scored(self, frame: int, scored: dict[str, Any]) -> None:
        """One frame of ``eval-teacher`` (``eval.score_frame``'s result): its clouds and metrics."""
        clouds = {"scan": scored["scan"], "reference": scored["reference"]}
        clouds.update({name: result["cloud"] for name, result in scored["clouds"].items()})
        metrics = {
            name: {k: v for k, v in result.items() if k != "cloud"}
            for name, result in scored["clouds"].items()
        }
        self.log_frame(frame, clouds, metrics)

    def close(self) -> Path:
        return self.recording.close()

    def __enter__(self) -> CompletionRecording:
        return self

    def __exit__(self, kind: Any, value: Any, traceback: Any) -> None:
        self.recording.__exit__(kind, value, traceback)


def metrics_markdown(frame: int, metrics: dict[str, dict[str, float]]) -> str:
    if not metrics:
        return f"frame {frame}: no reference, no scores"
    keys = [
        k
        for k in next(iter(metrics.values()))
        if isinstance(next(iter(metrics.values()))[k], (int, float))
    ]
    lines = [
        f"frame {frame}",
        "",
        "| metric | " + " | ".join(metrics) + " |",
        "|---|" + "---:|" * len(metrics),
    ]
    lines += [
        f"| {key} | "
        + " | ".join(f"{metrics[name].get(key, float('nan')):.4g}" for name in metrics)
        + " |"
        for key in keys
    ]
    return "\n".join(lines)


@contextmanager
def optional_recording(path: str | Path | None) -> Iterator[CompletionRecording | None]:
    """A ``CompletionRecording`` of ``path`` (opened first, so a missing extra or a bad name stops
    before any work), or None without a path."""
    if path is None:
        yield None
        return
    with CompletionRecording(path) as recording:
        yield recording
