"""Learning curves of a training run from its ``metrics.jsonl``: ``curves.csv`` and ``curves.png``.

``curves.csv`` has one row per training step: ``step``, ``epoch``, ``lr``, ``train_loss`` (the
step's loss, the mean over processes), ``train_<term>`` for each logged term of the loss, and at the
last step of each epoch the epoch's validation values ``val_<name>`` (empty cells elsewhere).
``curves.png`` (1000 x 400 pixels) plots the train loss per step with the validation losses
(``val_*loss*``) on the left, and the other validation values (Chamfer distances, KL) on the right.
Both are written from the log, so that a resumed run continues the same curve: the log keeps the
records up to the checkpoint it resumes from, and the resumed run appends to it. The training loop
rewrites the table at each epoch's end and draws the plot when the run finishes.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

from gtrefine.api import atomic_write_bytes, atomic_write_text

CURVES_CSV = "curves.csv"
CURVES_PNG = "curves.png"
FIGURE_INCHES = (10.0, 4.0)
FIGURE_DPI = 100  # 1000 x 400 pixels
# Fields of a step record that are not values of the loss.
STEP_FIELDS = (
    "type",
    "step",
    "epoch",
    "lr",
    "loss",
    "skipped",
    "skipped_steps",
    "seconds",
    "grad_norm",
)


def read_records(metrics: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]


def curve_rows(records: list[dict[str, Any]]) -> tuple[list[str], list[dict[str, Any]]]:
    """(columns, rows): one row per step; an epoch's validation values join its last step's row."""
    rows: dict[int, dict[str, Any]] = {}
    train_terms: list[str] = []
    val_names: list[str] = []
    for record in records:
        if record.get("type") == "step":
            terms = {
                f"train_{k}": v
                for k, v in record.items()
                if k not in STEP_FIELDS and isinstance(v, (int, float)) and not isinstance(v, bool)
            }
            train_terms += [name for name in terms if name not in train_terms]
            rows[record["step"]] = {
                "step": record["step"],
                "epoch": record["epoch"],
                "lr": record["lr"],
                "train_loss": record["loss"],
                **terms,
            }
        elif record.get("type") == "epoch":
            values = {k: v for k, v in record.items() if k.startswith("val_")}
            val_names += [name for name in values if name not in val_names]
            rows.setdefault(
                record["step"], {"step": record["step"], "epoch": record["epoch"]}
            ).update(values)
    columns = ["step", "epoch", "lr", "train_loss", *train_terms, *sorted(val_names)]
    return columns, [rows[step] for step in sorted(rows)]


def curves_csv(columns: list[str], rows: list[dict[str, Any]]) -> str:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue()


def curves_png(columns: list[str], rows: list[dict[str, Any]], title: str) -> bytes:
    """The two panels as PNG bytes (Agg canvas: no display, no global pyplot state)."""
    # matplotlib is imported here, as gtrefine's renderer does: the training loop imports this
    # module and most commands never draw.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=FIGURE_INCHES, dpi=FIGURE_DPI, layout="constrained")
    FigureCanvasAgg(figure)
    losses, others = figure.subplots(1, 2)
    val_columns = [name for name in columns if name.startswith("val_")]
    _plot(losses, rows, "train_loss", "-", linewidth=0.8)
    for name in (n for n in val_columns if "loss" in n):
        _plot(losses, rows, name, "o-")
    for name in (n for n in val_columns if "loss" not in n):
        _plot(others, rows, name, "o-")
    losses.set(title="loss", xlabel="step")
    others.set(
        title="validation values" if others.lines else "no other validation values", xlabel="step"
    )
    for axes in (losses, others):
        if axes.lines:
            axes.legend(fontsize=8)
            axes.grid(alpha=0.3)
            if all(min(line.get_ydata()) > 0 for line in axes.lines):
                axes.set_yscale("log")
    figure.suptitle(title, fontsize=10)
    out = io.BytesIO()
    figure.savefig(out, format="png", dpi=FIGURE_DPI)
    return out.getvalue()


def _plot(axes: Any, rows: list[dict[str, Any]], column: str, style: str, **kwargs: Any) -> None:
    points = [
        (row["step"], row[column])
        for row in rows
        if isinstance(row.get(column), (int, float)) and math.isfinite(row[column])
    ]
    if points:
        steps, values = zip(*points)
        axes.plot(steps, values, style, label=column, markersize=3, **kwargs)


def write_curves(folder: Path, title: str | None = None) -> None:
    """``curves.csv`` from ``metrics.jsonl`` in ``folder``; with a ``title``, ``curves.png`` too."""
    columns, rows = curve_rows(read_records(folder / "metrics.jsonl"))
    atomic_write_text(folder / CURVES_CSV, curves_csv(columns, rows))
    if title is not None:
        atomic_write_bytes(folder / CURVES_PNG, curves_png(columns, rows, title))
