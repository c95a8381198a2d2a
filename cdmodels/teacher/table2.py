"""The paper's Table 2: teachers trained on different ground truths, each scored against each
reference.

``assemble`` turns eval-teacher results (``cdmodels.teacher.eval``) into one grid a scaffold: rows
the ground truth a checkpoint was trained on, columns the reference it is scored against; a cell
is the squared Chamfer distance (m², mean ± std over frames) and the validation loss. Under it,
per reference, the two no-model baselines, and the paired per-frame gain of matched supervision
(the checkpoint trained on the reference against each other one, on the same frames):
mean over frames of (CD_other - CD_matched) / CD_other. ``run_table2`` runs the evaluations.

``run_table2_lidiff`` (``table2 --protocol lidiff``) scores the same checkpoints on LiDiff's
protocol instead: against the whole-sequence static map of each reference, linear CD in m, BEV
JSD, IoU and F-score, with the published sequence-08 numbers beside them, labelled as quoted.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cdmodels.errors import CheckpointError, ConfigError
from cdmodels.evaluation.lidiff_protocol import SequenceMap, format_lidiff_table
from cdmodels.options import RunOptions
from cdmodels.teacher.eval import (
    CLOUD_TITLES,
    TeacherEvaluation,
    evaluate_model,
    split_line,
    write_json,
)
from cdmodels.teacher.eval_lidiff import LidiffEvaluation, evaluate_teacher_lidiff
from cdmodels.teacher.train import load_teacher
from gtrefine.api import DatasetError, atomic_write_json, atomic_write_text, plain_name

# The paper's Table 2, scaffold target, sequence 08 (4,071 frames): squared CD in m^2.
PAPER = {"v1": {"v1": 0.362, "v2": 0.026}, "v2": {"v1": 0.396, "v2": 0.024}}
BASELINES = {
    "noised_scaffold": "no model: noised scaffold (eps_hat = 0)",
    "scaffold": "no model: scaffold, no noise",
}


def _squared_cd(result: dict[str, Any], cloud: str) -> dict[str, float]:
    return dict(result["metrics"][cloud]["squared_cd"])


def paired_gain(matched: list[float], other: list[float]) -> float:
    """Mean over frames of (other - matched) / other: the share by which ``matched`` is lower, frame
    by frame."""
    matched_cd, other_cd = (
        np.asarray(matched, dtype=np.float64),
        np.asarray(other, dtype=np.float64),
    )
    return float(np.mean((other_cd - matched_cd) / other_cd))


def _new_grid(result: dict[str, Any]) -> dict[str, Any]:
    """An empty grid of ``result``'s scaffold, on its sequence and frames."""
    return {
        "sequence": result["sequence"],
        "frames": result["frames"],
        "rows": [],
        "columns": [],
        "cells": {},
        "evaluation_volume": result.get("evaluation_volume", "not recorded (an older result)"),
        "split": split_line(result),
    }


def _grid_cell(result: dict[str, Any]) -> dict[str, Any]:
    """The grid cell of one evaluation: its squared CD and those of the baselines, its loss."""
    return {
        "squared_cd_m2": _squared_cd(result, "completion"),
        "val_loss": dict(result["val_loss"]),
        "checkpoint": result["checkpoint"],
        "per_frame_m2": result["squared_cd_per_frame_m2"]["completion"],
        **{name: _squared_cd(result, name) for name in BASELINES},
    }


def assemble(results: list[dict[str, Any]]) -> dict[str, Any]:
    """``{scaffold: grid}`` from eval-teacher results; every (trained on, reference) once a
    scaffold,
    all on the same sequence and frames."""
    if not results:
        raise ValueError("table2: no evaluation to assemble")
    grids: dict[str, Any] = {}
    for result in results:
        grid = grids.setdefault(result["scaffold"], _new_grid(result))
        where = (
            f"{result['checkpoint']} against {result['reference']} (scaffold {result['scaffold']})"
        )
        if (result["sequence"], result["frames"]) != (grid["sequence"], grid["frames"]):
            raise ValueError(
                f"table2: {where} was scored on other frames than the rest of its table; "
                "evaluate every cell on the same sequence and frames"
            )
        row, column = result["trained_on"], result["reference"]
        if column in grid["cells"].get(row, {}):
            raise ValueError(
                f"table2: two evaluations of a {row}-trained checkpoint against {column} "
                f"(scaffold {result['scaffold']}): give one checkpoint per ground truth"
            )
        grid["rows"] += [row] if row not in grid["rows"] else []
        grid["columns"] += [column] if column not in grid["columns"] else []
        grid["cells"].setdefault(row, {})[column] = _grid_cell(result)
    for grid in grids.values():
        missing = [
            f"{row} against {column}"
            for row in grid["rows"]
            for column in grid["columns"]
            if column not in grid["cells"][row]
        ]
        if missing:
            raise ValueError(f"table2: the grid lacks {', '.join(missing)}")
        grid["paired_gain"] = {
            column: {
                other: paired_gain(
                    grid["cells"][column][column]["per_frame_m2"],
                    grid["cells"][other][column]["per_frame_m2"],
                )
                for other in grid["rows"]
                if other != column
            }
            for column in grid["columns"]
            if column in grid["rows"]
        }
    return grids


def _cell(values: dict[str, float]) -> str:
    return f"{values['mean']:.4g} ± {values['std']:.2g}"


def markdown(grids: dict[str, Any]) -> str:
    lines = []
    for scaffold, grid in grids.items():
        columns = grid["columns"]
        lines += [
            f"### Table 2, scaffold `{scaffold}`: squared CD (m², mean ± std over "
            f"{len(grid['frames'])} frames "
            f"of sequence {grid['sequence']}), validation loss in brackets",
            "",
            f"Scored in the evaluation volume: {grid['evaluation_volume']}.",
            f"Split: {grid.get('split', 'not recorded')}.",
            "",
            "| trained on \\ scored against | " + " | ".join(columns) + " |",
            "|---|" + "---:|" * len(columns),
        ]
        for row in grid["rows"]:
            cells = grid["cells"][row]
            lines.append(
                f"| {row} | "
                + " | ".join(
                    f"{_cell(cells[c]['squared_cd_m2'])} [{cells[c]['val_loss']['mean']:.4g}]"
                    for c in columns
                )
                + " |"
            )
        for name, label in BASELINES.items():
            first = {c: grid["cells"][grid["rows"][0]][c][name] for c in columns}
            differs = any(
                abs(grid["cells"][row][c][name]["mean"] - first[c]["mean"]) > 1e-9
                for row in grid["rows"]
                for c in columns
            )
            note = f" (from the {grid['rows'][0]}-trained run's seeds)" if differs else ""
            lines.append(
                f"| {label}{note} | " + " | ".join(_cell(first[c]) for c in columns) + " |"
            )
        gains = [
            f"against {column}: {column}-trained vs {other}-trained {100 * gain:+.1f} %"
            for column, others in grid["paired_gain"].items()
            for other, gain in others.items()
        ]
        if gains:
            lines += [
                "",
                "Paired per-frame gain of matched supervision, mean over frames of (CD_other - "
                "CD_matched) "
                "/ CD_other (positive: the checkpoint trained on the reference scores lower): "
                + "; ".join(gains)
                + ".",
            ]
        lines.append("")
    paper = "; ".join(
        f"{row}-trained " + " / ".join(f"{value}" for value in refs.values())
        for row, refs in PAPER.items()
    )
    lines.append(
        f"Paper (scaffold `target`, sequence 08, 4,071 frames): {paper} m² "
        "against the v1 / v2 references."
    )
    return "\n".join(lines) + "\n"


def run_table2(
    checkpoints: list[str | Path],
    references: list[str],
    scaffolds: list[str],
    frames: TeacherEvaluation,
    out: str | Path,
    options: RunOptions = RunOptions(),
) -> tuple[dict[str, Any], str]:
    """Evaluates every checkpoint against every reference under every scaffold (``frames`` says
    which data, sequence, frames and steps; its ``gt`` and ``scaffold`` are replaced), writes each
    evaluation (``OUT/eval_<scaffold>_<trained>-trained_vs_<reference>.json``) and
    ``OUT/table2.{md,json}``."""
    out = Path(out)
    models = [(ckpt, *load_teacher(ckpt, options)) for ckpt in checkpoints]
    # The variants become file names: a checkpoint's must be a plain name (CheckpointError
    # otherwise).
    trained = [
        plain_name(tables["data"].variant, f"{ckpt}: data.variant", CheckpointError)
        for ckpt, _, tables, _ in models
    ]
    for reference in references:
        plain_name(reference, "--gt", ConfigError)
    if len(set(trained)) < len(trained):
        raise ValueError(
            f"table2: the checkpoints were trained on {', '.join(trained)}; Table 2 compares "
            "ground truths, so give one checkpoint per ground truth"
        )
    results = []
    for scaffold in scaffolds:
        for ckpt, model, tables, state in models:
            for reference in references:
                what = replace(frames, gt=reference, scaffold=scaffold)
                result, _ = evaluate_model(model, tables, state, ckpt, what, options)
                write_json(
                    out / f"eval_{scaffold}_{result['trained_on']}-trained_vs_{reference}.json",
                    result,
                )
                results.append(result)
    grids = assemble(results)
    text = markdown(grids)
    atomic_write_text(out / "table2.md", text)
    atomic_write_json(out / "table2.json", {"tables": grids, "paper_target_scaffold_m2": PAPER})
    return grids, text


# ----------------------------------------------------------------------------- LiDiff's protocol


def map_folder(maps: str | Path, reference: str, sequence: str) -> Path:
    """The static map of ``reference`` for ``sequence`` in a ``gtrefine map`` output folder
    (``OUT/map``): ``<maps>/<reference>/sequences/<sequence>``."""
    folder = Path(maps) / reference / "sequences" / sequence
    if not folder.is_dir():
        raise DatasetError(
            f"{folder}: no static map of {reference} for sequence {sequence}; build it with "
            f"gtrefine map --variant {reference} --seq {sequence}, and pass its OUT/map as --maps"
        )
    return folder


def markdown_lidiff(results: list[dict[str, Any]]) -> str:
    """One table a scaffold and map: every checkpoint's completion, then the no-model rows of the
    first, in LiDiff's units, with the published sequence-08 rows beside them (quoted)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for result in results:
        groups.setdefault((result["scaffold"], result["reference"]), []).append(result)
    lines = []
    for (scaffold, reference), group in groups.items():
        first = group[0]
        rows = [
            (f"teacher trained on {r['trained_on']}: completion", r["metrics"]["completion"])
            for r in group
        ]
        rows += [
            (f"no model: {CLOUD_TITLES[name]}", first["metrics"][name])
            for name in ("noised_scaffold", "scaffold")
        ]
        held = all(r["sequence"] not in r["trained_sequences"] for r in group)
        split = (
            f"sequence {first['sequence']}, "
            f"{'held out' if held else 'a TRAINING sequence: fit, not generalisation'}"
        )
        lines += [
            f"### Table 2, protocol lidiff, scaffold `{scaffold}`, map of {reference}: "
            f"x0 in {first['steps']} step(s)",
            "",
            format_lidiff_table(rows, f"{split}, map {first['map']}", "see each row"),
            "",
        ]
    return "\n".join(lines)


def _lidiff_request(
    ckpt: str | Path, variant: str, scaffold: str, frames: TeacherEvaluation, options: RunOptions
) -> LidiffEvaluation:
    return LidiffEvaluation(
        ckpt,
        frames.data,
        frames.root,
        variant,
        frames.sequence,
        scaffold,
        frames.frames,
        options.device,
        frames.steps,
        options.allow_partial,
    )


def run_table2_lidiff(
    checkpoints: list[str | Path],
    references: list[str],
    scaffolds: list[str],
    frames: TeacherEvaluation,
    maps: str | Path,
    out: str | Path,
    options: RunOptions = RunOptions(),
) -> tuple[list[dict[str, Any]], str]:
    """Table 2 on LiDiff's protocol: every checkpoint under every scaffold, scored against the
    whole-sequence static map of every reference (``maps``/<reference>/sequences/<seq>, gtrefine
    map's output: v1 or v3); a checkpoint's scaffolds come from ``frames.data``/<the variant it
    was trained on>/<seq>, which the scan scaffold does not read. Writes
    ``OUT/eval_lidiff_<scaffold>_<trained>-trained_vs_<reference>.json``
    and ``OUT/table2_lidiff.{md,json}``."""
    out = Path(out)
    for reference in references:
        plain_name(reference, "--gt", ConfigError)
    scans = Path(frames.root) / "sequences" / frames.sequence / "velodyne"
    sequence_maps = {
        reference: SequenceMap.open(map_folder(maps, reference, frames.sequence), scans)
        for reference in references
    }
    # Each checkpoint's items (its target scaffold) come from the ground truth it was trained on.
    variants = {
        ckpt: plain_name(
            load_teacher(ckpt, options)[1]["data"].variant, f"{ckpt}: data.variant", CheckpointError
        )
        for ckpt in checkpoints
    }
    if len(set(variants.values())) < len(variants):
        raise ValueError(
            f"table2: the checkpoints were trained on {', '.join(variants.values())}; Table 2 "
            "compares ground truths, so give one checkpoint per ground truth"
        )
    results = []
    for scaffold in scaffolds:
        for ckpt in checkpoints:
            for reference in references:
                request = _lidiff_request(ckpt, variants[ckpt], scaffold, frames, options)
                result, _ = evaluate_teacher_lidiff(
                    request, sequence_maps[reference], options.progress
                )
                result = {**result, "reference": reference}
                name = f"eval_lidiff_{scaffold}_{variants[ckpt]}-trained_vs_{reference}.json"
                write_json(out / name, result)
                results.append(result)
    text = markdown_lidiff(results)
    atomic_write_text(out / "table2_lidiff.md", text)
    atomic_write_json(out / "table2_lidiff.json", {"protocol": "lidiff", "evaluations": results})
    return results, text
