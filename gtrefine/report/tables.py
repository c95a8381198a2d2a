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
        f"  frames {summary['frames']}, decisions {summary['decisions']}, registered "
        f"{summary['registered']}",
        f"  accepted {summary['accepted']} ({100 * summary['acceptance_rate']:.1f}% of "
        "registered), "
        f"rejected {summary['rejected']}",
        "  by reason: " + ", ".join(f"{k} {v}" for k, v in summary["by_reason"].items()),
        "  displacement of registered scans (m): "
        + ", ".join(f"{k} {v:.3f}" for k, v in summary["displacement_m"].items()),
        "  mean displacement of accepted corrections: "
        f"{summary['displacement_accepted_mean_m']:.3f} m",
    ]
    if summary["most_rejections"]:
        lines.append(
            "  frames with the most rejections: "
            + ", ".join(
                f"{item['frame']} ({item['rejected']})" for item in summary["most_rejections"]
            )
        )
    return "\n".join(lines)


def format_frame_rows(rows: list[dict[str, Any]]) -> str:
    headers = [
        "scan",
        "offset",
        "src",
        "ref",
        "fitness",
        "rmse",
        "t (m)",
        "r (deg)",
        "delta (m)",
        "accepted",
        "reason",
    ]
    keys = [
        "scan",
        "offset",
        "source_points",
        "reference_points",
        "fitness",
        "inlier_rmse",
        "translation",
        "rotation_deg",
        "displacement",
        "accepted",
        "reason",
    ]
    return table(headers, [[row[k] for k in keys] for row in rows])


def format_scores(rows: list[dict[str, Any]]) -> str:
    headers = [
        "build",
        "frames",
        "placement before (m)",
        "placement after (m)",
        "accuracy (m²)",
        "ghost (%)",
        "points/frame",
    ]
    body = [
        [
            row["name"],
            row["frames"],
            row["placement_error_before_m"],
            row["placement_error_after_m"],
            row["accuracy_m2"],
            100 * row["ghost_share"],
            round(row["points_per_frame"]),
        ]
        for row in rows
    ]
    ghost = rows[0]["ghost_distance_m"] if rows else 0.2
    return (
        table(headers, body)
        + "\n(accuracy: mean squared distance of GT points to the true surfaces; ghost: farther "
        f"than {ghost:g} m)"
    )


def format_refinement(result: Any) -> str:
    """One paragraph on a pose refinement (a ``gtrefine.pipeline.poses.PoseRefinement``)."""
    reasons = ", ".join(f"{k} {v}" for k, v in result.by_reason.items() if v)
    state = (
        "reused (same inputs and settings)"
        if result.reused
        else f"refined in {result.wall_s:.1f} s ({result.wall_s / max(result.scans, 1):.3f} s a "
        "scan)"
    )
    return "\n".join(
        [
            f"{result.poses_path}: {result.scans} scans, method {result.estimated_by}, {state}",
            f"  registrations {result.registrations}, accepted {result.accepted} ({reasons})",
            f"  the refined poses move the scans by up to {result.max_change_m:.3f} m and "
            f"{result.max_change_deg:.3f} deg",
            f"  registration log: {result.log_path}",
        ]
    )


def _spread(values: dict[str, float], scale: float = 1.0, digits: int = 4) -> str:
    return ", ".join(f"{k} {v * scale:.{digits}f}" for k, v in values.items()) if values else "none"


def format_registration_summary(summary: dict[str, Any]) -> str:
    lines = [
        f"Registrations of the pose refinement (method {summary['method']}, {summary['scans']} "
        "scans)",
        f"  registrations {summary['registrations']}, registered {summary['registered']}, accepted "
        f"{summary['accepted']} "
        f"({100 * summary['acceptance_rate']:.1f}% of registered), rejected {summary['rejected']}",
        "  by reason: " + ", ".join(f"{k} {v}" for k, v in summary["by_reason"].items()),
        f"  correction of the initial guess (m): {_spread(summary['correction_translation_m'])}",
        f"  correction of the initial guess (deg): {_spread(summary['correction_rotation_deg'])}",
        f"  mean displacement by the correction (m): {_spread(summary['displacement_m'])}",
        f"  fitness: {_spread(summary['fitness'], digits=3)}",
        "  accepted registrations vs the refined poses (m): "
        f"{_spread(summary['residual_translation_m'])}",
        "  accepted registrations vs the refined poses (deg): "
        f"{_spread(summary['residual_rotation_deg'])}",
    ]
    if summary["rejections"]:
        lines.append(
            "  rejected (largest displacement first): "
            + ", ".join(
                f"{r['source']}->{r['target']} {r['reason']} ({r['displacement']:.3f} m)"
                for r in summary["rejections"]
            )
        )
    return "\n".join(lines)


def format_registration_rows(rows: list[dict[str, Any]]) -> str:
    headers = [
        "source",
        "target",
        "scans",
        "src",
        "tgt",
        "fitness",
        "rmse",
        "t (m)",
        "r (deg)",
        "delta (m)",
        "accepted",
        "reason",
        "resid t (m)",
        "resid r (deg)",
    ]
    keys = [
        "source",
        "target",
        "target_scans",
        "source_points",
        "target_points",
        "fitness",
        "inlier_rmse",
        "translation",
        "rotation_deg",
        "displacement",
        "accepted",
        "reason",
        "residual_translation",
        "residual_rotation_deg",
    ]
    return table(headers, [[row[k] for k in keys] for row in rows])


def format_trajectories(report: dict[str, Any]) -> str:
    """The terminal table: one row per pose set."""
    headers = ["poses", "ATE rmse (m)", "ATE max (m)", "RPE 1 (m)"]
    span = next((k for k in report["rows"][0] if k.startswith("rpe_") and k != "rpe_1"), None)
    if span:
        headers.append(f"RPE {span[4:]} (m)")
    headers += ["KITTI t (%)", "KITTI r (deg/100 m)"]
    body = []
    for row in report["rows"]:
        kitti = row["kitti"]
        cells = [
            row["poses"],
            row["ate_m"]["rmse"],
            row["ate_m"]["max"],
            row["rpe_1"]["translation_m"]["mean"],
        ]
        if span:
            cells.append(row[span]["translation_m"]["mean"])
        cells += (
            ["-", "-"]
            if kitti is None
            else [
                kitti["translation_pct"],
                kitti["rotation_deg_per_100m"],
            ]
        )
        body.append(cells)
    note = (
        f"(against the {report['reference']}, {report['scans']} scans, "
        f"{report['path_length_m']:.0f} m; ATE after {report['rows'][0]['alignment']} alignment; "
        "RPE: mean over pairs N frames apart; KITTI: devkit, 100-800 m segments"
        + ("" if report["rows"][0]["kitti"] else ", none: the track is under 100 m")
        + ")"
    )
    return "\n".join(
        [
            table(headers, body),
            note,
            f"figures {report['files']['errors']}, plot {report['files']['plot']}",
        ]
    )
