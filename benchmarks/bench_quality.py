"""Validation of the no-reference sharpness measures (gtrefine quality) against the truth, the
smear alarm's calibration, and their speed.

    python benchmarks/bench_quality.py validate [--work DIR] [--seeds 0 1 2] [--drifts 0.5 1 2]
        [--frames 40] [--azimuth-steps 1000] [--radii 0.2 0.3 0.5] [--frame-step 2] [--window-step
        4] [--workers 2]
    python benchmarks/bench_quality.py speed [--work DIR] [--frames 40] [--azimuth-steps 1875]
    [--repeats 3] [--before CHECKOUT]

``validate``: for every seed and drift scale, a synthetic street (``gtrefine synth``, FRAMES
frames, BEAMS x AZIMUTH_STEPS rays) and its builds v1, v2, v3, oracle (true poses, pose-only) and
``still`` (every pose the identity: a KISS-ICP run that stalls, the deliberately broken build).
For every build and every FRAME_STEP-th frame: the accuracy of ``gtrefine score`` (mean squared
distance of the GT points to the true surfaces) and ghost share, and the quality measures at each
radius (MME, MPV, their values on the anchor scan alone, the ratio and the gain); at the middle
radius also the window before voxelization (every WINDOW_STEP-th frame). Then Spearman rank
correlations of each measure with the accuracy (over all builds: one point per street and build;
within each street across its builds; over the frames within a build), the build means, and the
alarm's values per build kind for the threshold. Builds and tables are kept in WORK (default
out/bench_quality), so a rerun only adds what is missing; defaults are the reduced size of
docs/quality.md (full size: --frames 60 --azimuth-steps 1875 --frame-step 1 --window-step 1).

``speed``: seconds a frame of the quality measures on the oracle build of a street at full size
(radius 0.2, 0.3, 0.5), measure alone and with the anchor scan's floor (``measure_build``), against
the build's own seconds an anchor (the median of its manifest, a fresh 1-worker build timed in the
same repeat), and the ratio; with --before, the other checkout's sharpness on the same frames too,
the two sides alternating.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import statistics
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.stats import spearmanr

from gtrefine.config import GtConfig
from gtrefine.core.geometry import transform_points
from gtrefine.datasets.semantickitti import Sequence, write_camera_poses
from gtrefine.io.shards import FrameStore
from gtrefine.pipeline.build import build_sequence
from gtrefine.report.quality import QualityConfig, measure_build
from gtrefine.report.score import load_truth
from gtrefine.synth import SynthConfig, synthesize

BUILDS = ("oracle", "v3", "v1", "v2", "still")
MEASURES = ("mme", "mpv", "mpv_ratio", "mme_gain")


def street(work: Path, seed: int, drift: float, frames: int, azimuth_steps: int) -> Path:
    root = work / f"s{seed}_d{drift:g}" / "kitti"
    if not (root / "sequences" / "00" / "surface.npz").is_file():
        synthesize(
            root,
            "00",
            frames,
            seed,
            SynthConfig(azimuth_steps=azimuth_steps, drift=drift),
            overwrite=True,
            progress=False,
        )
    return root


def make_builds(root: Path, out: Path, workers: int) -> None:
    folder = root / "sequences" / "00"
    still = folder.parent.parent.parent / "poses_still.txt"
    if not still.is_file():
        write_camera_poses(still, np.tile(np.eye(4), (len(Sequence(root, "00")), 1, 1)))
    plans = {
        "v1": (GtConfig(variant="v1"), None),
        "v2": (GtConfig(variant="v2"), None),
        "v3": (GtConfig(variant="v3"), None),
        "oracle": (GtConfig(variant="v1"), folder / "poses_true.txt"),
        "still": (GtConfig(variant="v1"), still),
    }
    for name, (config, poses) in plans.items():
        build_sequence(
            root, "00", out, config, workers=workers, poses_file=poses, name=name, progress=False
        )


def accuracy_rows(root: Path, out: Path, frames: list[int]) -> list[dict]:
    sequence = Sequence(root, "00")
    truth = load_truth(sequence)
    rows = []
    for name in BUILDS:
        store = FrameStore(out / name / "00")
        for frame in frames:
            points = store.read(frame).astype(np.float64)
            distance = truth.distance(transform_points(points, truth.poses[frame]))
            rows.append(
                {
                    "build": name,
                    "frame": frame,
                    "accuracy": float(np.mean(distance**2)),
                    "ghost": float(np.mean(distance > 0.2)),
                }
            )
    return rows


def quality_rows(
    out: Path, frames: list[int], radius: float, window_frames: list[int] | None
) -> list[dict]:
    rows = []
    floors: dict = {}
    for name in BUILDS:
        config = QualityConfig(radius=radius)
        mine, _ = measure_build(out / name / "00", config, frames, progress=False, floors=floors)
        if window_frames:
            window, _ = measure_build(
                out / name / "00",
                config.replace(window=True),
                window_frames,
                progress=False,
                floors=floors,
            )
            by_frame = {row["frame"]: row for row in window}
            for row in mine:
                extra = by_frame.get(row["frame"], {})
                row["window_mme"] = extra.get("window_mme", float("nan"))
                row["window_mpv"] = extra.get("window_mpv", float("nan"))
        for row in mine:
            row["radius"] = radius
        rows.extend(mine)
    return rows


def collect(args: argparse.Namespace) -> list[dict]:
    rows = []
    middle = sorted(args.radii)[len(args.radii) // 2]
    for seed, drift in itertools.product(args.seeds, args.drifts):
        started = time.perf_counter()
        root = street(args.work, seed, drift, args.frames, args.azimuth_steps)
        out = root.parent / "gt"
        make_builds(root, out, args.workers)
        table_path = (
            root.parent
            / f"table_f{args.frame_step}_w{args.window_step}_r{'_'.join(f'{r:g}' for r in args.radii)}.parquet"
        )
        if table_path.is_file():
            rows.extend(pq.read_table(table_path).to_pylist())
            print(f"seed {seed} drift {drift:g}: reused {table_path}", flush=True)
            continue
        frames = list(range(0, args.frames, args.frame_step))
        window_frames = list(range(0, args.frames, args.window_step)) if args.window_step else None
        accuracy = {(r["build"], r["frame"]): r for r in accuracy_rows(root, out, frames)}
        street_rows = []
        for radius in args.radii:
            for row in quality_rows(
                out, frames, radius, window_frames if radius == middle else None
            ):
                row.update(accuracy[(row["build"], row["frame"])], seed=seed, drift=drift)
                row.setdefault("window_mme", float("nan"))
                row.setdefault("window_mpv", float("nan"))
                street_rows.append(row)
        pq.write_table(pa.Table.from_pylist(street_rows), table_path)
        rows.extend(street_rows)
        print(f"seed {seed} drift {drift:g}: {time.perf_counter() - started:.0f} s", flush=True)
    return rows


def _rho(x, y) -> float:
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = np.isfinite(x) & np.isfinite(y)
    if keep.sum() < 3 or np.ptp(x[keep]) == 0 or np.ptp(y[keep]) == 0:
        return float("nan")
    return float(spearmanr(x[keep], y[keep]).statistic)


def analyse(rows: list[dict], radii: list[float]) -> dict:
    result: dict = {"radii": {}, "means": {}, "alarm": {}}
    streets = sorted({(r["seed"], r["drift"]) for r in rows})
    for radius in radii:
        mine = [r for r in rows if r["radius"] == radius]
        measures = list(MEASURES) + (
            ["window_mme", "window_mpv"] if any(np.isfinite(r["window_mme"]) for r in mine) else []
        )
        by_radius = {}
        for measure in measures:
            means = []  # one point per (street, build)
            across = []  # per street, across its builds
            for seed, drift in streets:
                points = []
                for name in BUILDS:
                    sel = [
                        r
                        for r in mine
                        if (r["seed"], r["drift"], r["build"]) == (seed, drift, name)
                    ]
                    values = np.array([r[measure] for r in sel], float)
                    values = values[np.isfinite(values)]
                    points.append(
                        (
                            np.mean([r["accuracy"] for r in sel]),
                            values.mean() if len(values) else np.nan,
                        )
                    )
                means.extend(points)
                across.append(_rho([p[1] for p in points], [p[0] for p in points]))
            within = {}
            for name in BUILDS:
                values = []
                for seed, drift in streets:
                    sel = [
                        r
                        for r in mine
                        if (r["seed"], r["drift"], r["build"]) == (seed, drift, name)
                    ]
                    values.append(_rho([r[measure] for r in sel], [r["accuracy"] for r in sel]))
                within[name] = (
                    float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
                )
            by_radius[measure] = {
                "all_builds": _rho([p[1] for p in means], [p[0] for p in means]),
                "across_builds_per_street_mean": float(np.nanmean(across)),
                "across_builds_per_street_min": float(np.nanmin(across)),
                "within_build_over_frames": within,
            }
        result["radii"][str(radius)] = by_radius
        for seed, drift in streets:
            for name in BUILDS:
                sel = [
                    r for r in mine if (r["seed"], r["drift"], r["build"]) == (seed, drift, name)
                ]
                key = f"s{seed}_d{drift:g}"
                entry = result["means"].setdefault(str(radius), {}).setdefault(key, {})
                entry[name] = {
                    m: float(np.nanmean([r[m] for r in sel]))
                    for m in ("accuracy", "ghost", "mme", "mpv")
                }
                entry[name]["mpv_ratio_median"] = float(np.nanmedian([r["mpv_ratio"] for r in sel]))
                entry[name]["mme_gain_median"] = float(np.nanmedian([r["mme_gain"] for r in sel]))
        result["alarm"][str(radius)] = {
            name: {
                stat: {
                    "min": float(
                        np.min(
                            [
                                result["means"][str(radius)][f"s{s}_d{d:g}"][name][stat]
                                for s, d in streets
                            ]
                        )
                    ),
                    "max": float(
                        np.max(
                            [
                                result["means"][str(radius)][f"s{s}_d{d:g}"][name][stat]
                                for s, d in streets
                            ]
                        )
                    ),
                }
                for stat in ("mpv_ratio_median", "mme_gain_median")
            }
            for name in BUILDS
        }
    return result


def print_report(result: dict) -> None:
    for radius, by_measure in result["radii"].items():
        print(f"\nradius {radius} m: Spearman rank correlation with the accuracy (m²)")
        print(
            f"  {'measure':<11} {'all builds':>10} {'per street':>10} {'(min)':>7}  within a build over frames: "
            + " ".join(f"{b:>7}" for b in BUILDS)
        )
        for measure, c in by_measure.items():
            within = " ".join(f"{c['within_build_over_frames'][b]:7.2f}" for b in BUILDS)
            print(
                f"  {measure:<11} {c['all_builds']:10.2f} {c['across_builds_per_street_mean']:10.2f} "
                f"{c['across_builds_per_street_min']:7.2f}  {' ' * 27}{within}"
            )
    for radius, streets in result["means"].items():
        print(
            f"\nradius {radius} m: build means (accuracy m², MME, MPV m², median MPV ratio, median MME gain)"
        )
        for key, builds in streets.items():
            print(
                f"  {key}: "
                + "; ".join(
                    f"{name} {b['accuracy']:.3g} {b['mme']:.3f} {b['mpv']:.3g} {b['mpv_ratio_median']:.3f} {b['mme_gain_median']:.3f}"
                    for name, b in builds.items()
                )
            )
    for radius, builds in result["alarm"].items():
        print(f"\nradius {radius} m: alarm values over the streets (min..max)")
        for name, stats in builds.items():
            print(
                f"  {name:<7} MPV ratio {stats['mpv_ratio_median']['min']:.3f}..{stats['mpv_ratio_median']['max']:.3f}   "
                f"MME gain {stats['mme_gain_median']['min']:.3f}..{stats['mme_gain_median']['max']:.3f}"
            )


def _sharpness_of(checkout: Path):
    """``sharpness`` and ``SharpnessParams`` of another checkout's gtrefine/core/sharpness.py."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(
        "before_sharpness", checkout / "gtrefine" / "core" / "sharpness.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module.sharpness, module.SharpnessParams


def speed(args: argparse.Namespace) -> None:
    """Per repeat, in turn: a fresh v1 build of the street (true poses, 1 worker; its manifest's
    median s an anchor), then the quality measures of every frame (this checkout and, with
    --before, the other one's sharpness on the same frames, the order of the two alternating)."""
    import shutil

    from gtrefine.core.sharpness import SharpnessParams, sharpness

    root = street(args.work, 0, 1.0, args.frames, args.azimuth_steps)
    out = root.parent / "gt"
    before = _sharpness_of(args.before) if args.before else None
    radii = (0.2, 0.3, 0.5)
    runs: dict[str, list[float]] = {"build_s_per_anchor": []}
    for repeat in range(args.repeats):
        shutil.rmtree(out / "oracle_speed", ignore_errors=True)
        build_sequence(
            root,
            "00",
            out,
            GtConfig(variant="v1"),
            workers=1,
            poses_file=root / "sequences/00/poses_true.txt",
            name="oracle_speed",
            progress=False,
        )
        manifest = json.loads((out / "oracle_speed" / "00" / "manifest.json").read_text())
        runs["build_s_per_anchor"].append(manifest["runs"][-1]["seconds_per_frame"]["median"])
        store = FrameStore(out / "oracle_speed" / "00")
        clouds = [points for _, points in store]
        for radius in radii:
            sides = [("after", sharpness, SharpnessParams)] + (
                [("before", *before)] if before else []
            )
            if repeat % 2:
                sides.reverse()
            for side, measure, params_type in sides:
                params = params_type(**dataclasses.asdict(QualityConfig(radius=radius).params()))
                started = time.perf_counter()
                for points in clouds:
                    measure(points, params)
                runs.setdefault(f"r{radius:g}_{side}_measure", []).append(
                    (time.perf_counter() - started) / len(clouds)
                )
            started = time.perf_counter()
            measure_build(
                out / "oracle_speed" / "00", QualityConfig(radius=radius), progress=False
            )  # reads, floor
            runs.setdefault(f"r{radius:g}_after_with_anchor_scan", []).append(
                (time.perf_counter() - started) / len(clouds)
            )
    build_s = statistics.median(runs["build_s_per_anchor"])
    figures = {
        "points_per_frame": float(np.mean([len(p) for p in clouds])),
        "repeats": args.repeats,
        "build_s_per_anchor_1_worker": build_s,
    }
    for key, values in runs.items():
        if key != "build_s_per_anchor":
            # Each repeat's ratio to the build timed just before it: load on shared cores moves
            # both.
            ratios = [v / b for v, b in zip(values, runs["build_s_per_anchor"])]
            figures[key] = {
                "s_per_frame": statistics.median(values),
                "to_build_per_anchor": statistics.median(ratios),
            }
    if before:
        for radius in radii:
            pairs = zip(runs[f"r{radius:g}_after_measure"], runs[f"r{radius:g}_before_measure"])
            figures[f"r{radius:g}_after_over_before_measure"] = statistics.median(
                a / b for a, b in pairs
            )
    print(json.dumps(figures, indent=2))
    print(
        f"\n{'radius':>6} {'measure s/frame':>16} {'+ anchor scan':>14} {'build s/anchor':>15} {'ratio':>6}"
    )
    for radius in radii:
        measure = figures[f"r{radius:g}_after_measure"]
        total = figures[f"r{radius:g}_after_with_anchor_scan"]
        print(
            f"{radius:6g} {measure['s_per_frame']:16.4f} {total['s_per_frame']:14.4f} {build_s:15.4f} {total['to_build_per_anchor']:6.2f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("validate", "speed"))
    parser.add_argument("--work", type=Path, default=Path("out/bench_quality"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--drifts", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--azimuth-steps", type=int, default=1000)
    parser.add_argument("--radii", type=float, nargs="+", default=[0.2, 0.3, 0.5])
    parser.add_argument("--frame-step", type=int, default=2)
    parser.add_argument("--window-step", type=int, default=4, help="0: no window view")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--before",
        type=Path,
        default=None,
        help="speed: also time this other checkout's gtrefine/core/sharpness.py on the same frames",
    )
    parser.add_argument(
        "--json",
        type=Path,
        default=None,
        help="Write the analysis here (default WORK/validation.json).",
    )
    args = parser.parse_args()
    if args.mode == "speed":
        speed(args)
        return
    rows = collect(args)
    result = analyse(rows, sorted(args.radii))
    print_report(result)
    path = args.json or args.work / "validation.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
