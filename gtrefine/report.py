"""Plain-text tables for the terminal: the ICP acceptance picture and the score table."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def table(headers: list[str], rows: list[list[Any]]) -> str:
    cells = [headers] + [[_cell(value) for value in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    lines = ["  ".join(text.rjust(width) for text, width in zip(row, widths)) for row in cells]
    lines.insert(1, "  ".join("-" * width for width in widths))
    return "\n".join(lines)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def format_summary(folder: Path, summary: dict[str, Any]) -> str:
    lines = [
        f"ICP decisions in {folder}",
        f"  frames {summary['frames']}, decisions {summary['decisions']}, registered {summary['registered']}",
        f"  accepted {summary['accepted']} ({100 * summary['acceptance_rate']:.1f}% of registered), "
        f"rejected {summary['rejected']}",
        "  by reason: " + ", ".join(f"{k} {v}" for k, v in summary["by_reason"].items()),
        "  displacement of registered scans (m): "
        + ", ".join(f"{k} {v:.3f}" for k, v in summary["displacement_m"].items()),
        f"  mean displacement of accepted corrections: {summary['displacement_accepted_mean_m']:.3f} m",
    ]
    if summary["most_rejections"]:
        lines.append("  frames with the most rejections: " + ", ".join(
            f"{item['frame']} ({item['rejected']})" for item in summary["most_rejections"]
        ))
    return "\n".join(lines)


def format_frame_rows(rows: list[dict[str, Any]]) -> str:
    headers = ["scan", "offset", "src", "ref", "fitness", "rmse", "t (m)", "r (deg)", "delta (m)", "accepted", "reason"]
    keys = ["scan", "offset", "source_points", "reference_points", "fitness", "inlier_rmse", "translation",
            "rotation_deg", "displacement", "accepted", "reason"]
    return table(headers, [[row[k] for k in keys] for row in rows])


def format_scores(rows: list[dict[str, Any]]) -> str:
    headers = ["build", "frames", "placement before (m)", "placement after (m)", "accuracy (m²)",
               "ghost (%)", "points/frame"]
    body = [
        [row["name"], row["frames"], row["placement_error_before_m"], row["placement_error_after_m"],
         row["accuracy_m2"], 100 * row["ghost_share"], round(row["points_per_frame"])]
        for row in rows
    ]
    ghost = rows[0]["ghost_distance_m"] if rows else 0.2
    return table(headers, body) + f"\n(accuracy: mean squared distance of GT points to the true surfaces; ghost: farther than {ghost:g} m)"
