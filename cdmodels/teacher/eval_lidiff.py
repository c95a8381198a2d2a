"""``cdmodels eval-teacher --protocol lidiff``: the teacher's clouds on the published protocol.

The frames, items and clouds are those of ``cdmodels.teacher.eval`` (completion, noised scaffold,
clean scaffold, each densified to ``[model] output_points``); each cloud is cropped to 50 m and
scored against the frame's reference cut from the whole-sequence static map about the sensor
(:mod:`cdmodels.evaluation.lidiff_protocol`), not against the gtrefine target.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
from tqdm import tqdm

from cdmodels.data import FrameIndex, spread_frames
from cdmodels.evaluation.lidiff_protocol import (
    PROTOCOL,
    VOLUME,
    SequenceMap,
    format_lidiff_table,
    frame_scores,
    summarize_lidiff,
    within_range,
)
from cdmodels.teacher.data import ScanTargetPairs
from cdmodels.teacher.eval import CLOUD_TITLES, CLOUDS, METADATA_KEY, frame_clouds
from cdmodels.teacher.train import load_teacher
from cdmodels.train import code_version, resolve_device, to_device


@dataclass(frozen=True)
class LidiffEvaluation:
    """What ``eval-teacher --protocol lidiff`` evaluates: a checkpoint on frames of one sequence."""

    ckpt: str | Path
    data: str | Path  # gtrefine output folder: the items (scaffolds) come from <gt>/<sequence>
    root: str | Path  # SemanticKITTI root: the partial scans
    gt: str
    sequence: str = "08"
    scaffold: str = "target"
    frames: int = 50
    device: str = "auto"
    steps: int | None = None
    allow_partial: bool = False


# The result's fields kept in the per-frame table's metadata.
_METADATA_KEYS = (
    "protocol",
    "volume",
    "scaffold",
    "checkpoint",
    "trained_on",
    "map",
    "sequence",
    "steps",
    "code_version",
)


def _score_frames(
    model: Any,
    pairs: ScanTargetPairs,
    bar: Any,
    run: tuple[str, int],
    torch_device: Any,
    sequence_map: SequenceMap,
) -> pa.Table:
    """One row a frame (of ``bar``) and cloud: its points within range scored against the map's
    reference; ``run`` is (scaffold, steps)."""
    scaffold, steps = run
    rows: list[dict[str, Any]] = []
    for i in bar:
        item = to_device(pairs[int(i)], torch_device)
        _, dense = frame_clouds(model, item, scaffold, steps)
        _, reference = sequence_map.frame(item["frame"])
        for name in CLOUDS:
            cloud = within_range(dense[name])
            rows.append(
                {
                    "frame": item["frame"],
                    "cloud": name,
                    "points": len(cloud),
                    "reference_points": len(reference),
                    **frame_scores(cloud, reference),
                }
            )
    return pa.Table.from_pylist(rows)


def evaluate_teacher_lidiff(
    request: LidiffEvaluation, sequence_map: SequenceMap, progress: bool = True
) -> tuple[dict[str, Any], pa.Table]:
    """(result for JSON and Markdown, per-frame table of every cloud's protocol scores)."""
    model, tables, state = load_teacher(request.ckpt)
    torch_device = resolve_device(request.device)
    model.to(torch_device).eval()
    steps = model.config.diffusion.inference_steps if request.steps is None else request.steps
    index = FrameIndex(
        request.data,
        request.gt,
        (request.sequence,),
        split="eval",
        allow_partial=request.allow_partial,
    )
    pairs = ScanTargetPairs(
        index,
        request.root,
        model.config,
        tables["data"].seed,
        kinds=(request.scaffold,),
        fixed_epoch=0,
    )
    chosen = spread_frames(request.frames, len(index))
    started = time.perf_counter()
    bar = tqdm(
        chosen, desc=f"eval-teacher (lidiff) {request.sequence}", unit="frame", disable=not progress
    )
    table = _score_frames(model, pairs, bar, (request.scaffold, steps), torch_device, sequence_map)
    data_tables = tables["data"]
    result = {
        "protocol": PROTOCOL,
        "volume": VOLUME,
        "scaffold": request.scaffold,
        "checkpoint": str(request.ckpt),
        "epoch": int(state["epoch"]),
        "step": int(state["step"]),
        "trained_on": f"{data_tables.variant} of sequences "
        f"{', '.join(data_tables.train_sequences)}",
        "variant": data_tables.variant,
        "trained_sequences": list(data_tables.train_sequences),
        "map": str(sequence_map.folder),
        "sequence": request.sequence,
        "frames": [int(index.items[int(i)][1]) for i in chosen],
        "steps": steps,
        "metrics": {
            name: summarize_lidiff(table.filter(pc.equal(table.column("cloud"), name)))
            for name in CLOUDS
        },
        "code_version": code_version(),
        "seconds": round(time.perf_counter() - started, 2),
    }
    metadata = {key: result[key] for key in _METADATA_KEYS}
    return result, table.replace_schema_metadata({METADATA_KEY: json.dumps(metadata)})


def table_markdown_lidiff(result: dict[str, Any]) -> str:
    rows = [
        (f"teacher: {CLOUD_TITLES[name]}, scaffold {result['scaffold']}", result["metrics"][name])
        for name in CLOUDS
    ]
    evaluation = f"sequence {result['sequence']}, map {result['map']}"
    return format_lidiff_table(rows, evaluation, result["trained_on"]) + "\n"
