"""How much v2's ground truth changes between ``[speed]`` modes, scored against the truth.

For each synthetic street (the demo's, ``make demo-gt``: 40 frames, seed 0; and ``--seeds``
more of 40 frames), builds v2 once per mode (``--modes``, the first is the baseline, "exact" by
default), scores every build with ``gtrefine score`` (``score_builds``, what the command prints:
accuracy = mean squared distance of the GT points to the true surfaces, ghost share = the share
farther than 0.2 m), and compares the ICP logs row by row: for every (anchor, scan), whether the
decision (accepted, or the rejection reason) is the same as the baseline's; every difference is
printed with both modes' numbers (fitness, inlier RMSE, translation, rotation, displacement), and
the largest difference between the corrections where both accepted.

    python benchmarks/bench_speed_modes.py [--out out/bench/modes] [--seeds 1,2,3] \
        [--modes exact,compiled]

Prints a table per street, the differences, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
DECISION_NUMBERS = ("fitness", "inlier_rmse", "translation", "rotation_deg", "displacement")


def street(root: Path, frames: int, seed: int) -> Path:
    from gtrefine.synth import synthesize

    velodyne = root / "sequences" / "00" / "velodyne"
    if not velodyne.is_dir() or len(list(velodyne.glob("*.bin"))) != frames:
        print(f"synthesizing {frames} frames, seed {seed}, into {root} ...", flush=True)
        synthesize(root, "00", frames=frames, seed=seed, overwrite=True)
    return root


def build(root: Path, out: Path, mode: str, workers: int) -> Path:
    from gtrefine.config import GtConfig
    from gtrefine.pipeline.build import build_sequence

    config = GtConfig(variant="v2").replace(speed={"mode": mode})
    summary = build_sequence(
        root, "00", out, config, workers=workers, name=f"v2-{mode}", progress=False
    )
    return Path(summary.folder)


def decisions(folder: Path) -> dict[tuple[int, int], dict]:
    table = pq.read_table(folder / "icp_log.parquet").to_pylist()
    return {(row["anchor"], row["scan"]): row for row in table}


def compare_logs(baseline: dict, other: dict) -> dict:
    """Same decision share, every differing row with both modes' numbers, and the largest change
    of an accepted correction (translation m, rotation rad of base^-1 @ other)."""
    from gtrefine.core.geometry import rotation_angle_deg, translation_norm

    keys = sorted(baseline)
    assert keys == sorted(other), "the two builds logged other (anchor, scan) pairs"
    differences, largest_t, largest_r, both_accepted = [], 0.0, 0.0, 0
    for key in keys:
        a, b = baseline[key], other[key]
        if (a["accepted"], a["reason"]) != (b["accepted"], b["reason"]):
            numbers = {n: [a[n], b[n]] for n in DECISION_NUMBERS}
            differences.append(
                {"anchor": key[0], "scan": key[1], "reasons": [a["reason"], b["reason"]], **numbers}
            )
        elif a["accepted"]:
            both_accepted += 1
            base, mine = (np.reshape(row["correction"], (4, 4)) for row in (a, b))
            change = np.linalg.inv(base) @ mine
            largest_t = max(largest_t, translation_norm(change))
            largest_r = max(largest_r, np.radians(rotation_angle_deg(change)))
    same = len(keys) - len(differences)
    return {
        "rows": len(keys),
        "same_decision": same,
        "same_decision_share": same / len(keys),
        "both_accepted": both_accepted,
        "largest_accepted_change_m": largest_t,
        "largest_accepted_change_rad": largest_r,
        "differences": differences,
    }


def score(out: Path, root: Path) -> dict[str, dict]:
    from gtrefine.report.score import score_builds

    return {row["name"]: row for row in score_builds(out, root, "00", 0.2)}


def relative_change(value: float, baseline: float) -> float:
    return value / baseline - 1 if baseline else 0.0


def street_row(name: str, seed: int, args: argparse.Namespace, modes: list[str]) -> dict:
    """Builds one street in every mode; its scores and ICP decisions against the first mode's."""
    root = street(args.out / name / "kitti", args.frames, seed)
    out = args.out / name / "gt"
    folders = {mode: build(root, out, mode, args.workers) for mode in modes}
    scores = score(out, root)
    logs = {mode: decisions(folder) for mode, folder in folders.items()}
    row: dict = {"seed": seed, "score": {}, "logs": {}}
    base = scores[f"v2-{modes[0]}"]
    for mode in modes:
        mine = scores[f"v2-{mode}"]
        row["score"][mode] = {
            "accuracy_m2": mine["accuracy_m2"],
            "ghost_share": mine["ghost_share"],
            "accuracy_change": relative_change(mine["accuracy_m2"], base["accuracy_m2"]),
            "ghost_share_change": relative_change(mine["ghost_share"], base["ghost_share"]),
            "placement_error_after_m": mine["placement_error_after_m"],
        }
        if mode != modes[0]:
            row["logs"][mode] = compare_logs(logs[modes[0]], logs[mode])
    return row


def print_street(name: str, row: dict, modes: list[str], frames: int) -> None:
    print(f"\n{name} (seed {row['seed']}, {frames} frames), v2, against {modes[0]}:")
    for mode in modes:
        s = row["score"][mode]
        line = (
            f"  {mode:9s} accuracy {s['accuracy_m2']:.6f} m2 ({s['accuracy_change']:+.3%}), "
            f"ghost share {s['ghost_share']:.5f} ({s['ghost_share_change']:+.3%})"
        )
        if mode in row["logs"]:
            log = row["logs"][mode]
            line += (
                f", same ICP decision {log['same_decision']}/{log['rows']} "
                f"({log['same_decision_share']:.2%}); "
                f"accepted in both {log['both_accepted']}, "
                f"largest change {log['largest_accepted_change_m']:.2e} m, "
                f"{log['largest_accepted_change_rad']:.2e} rad"
            )
        print(line)
        for difference in row["logs"].get(mode, {}).get("differences", []):
            print(f"    differs: {json.dumps(difference)}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench" / "modes")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument(
        "--seeds", default="1,2,3", help="synthetic streets besides the demo's (seed 0)"
    )
    parser.add_argument(
        "--modes", default="exact,compiled", help="[speed] modes; the first is the baseline"
    )
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    modes = args.modes.split(",")
    streets = {"demo": 0, **{f"seed{s}": int(s) for s in args.seeds.split(",") if s}}
    report: dict = {
        "benchmark": "speed_modes",
        "frames": args.frames,
        "modes": modes,
        "streets": {},
    }
    for name, seed in streets.items():
        report["streets"][name] = street_row(name, seed, args, modes)
        print_street(name, report["streets"][name], modes, args.frames)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
