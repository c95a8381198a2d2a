"""gtrefine view: the Rerun recording of a sequence's builds, read back with Rerun's own reader
(its dataframe API) and compared with the build's files and ICP log read by pyarrow."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from gtrefine.cli import main
from gtrefine.config import GtConfig
from gtrefine.datasets import open_sequence
from gtrefine.io.recording import viewer_env
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.preprocess import prepare_scan
from gtrefine.report.quality import QualityConfig, run_quality

FRAMES = "6:9"  # three anchors of the 16-frame drifting street
# Written out by hand from the issue: the decision (class id) each ICP reason is drawn as.
CLASS_OF_REASON = {
    "ok": 0,
    "motion": 1,
    "displacement": 2,
    "no_correspondences": 3,
    "too_few_points": 3,
    "no_reference": 4,
}


@pytest.fixture(scope="module")
def builds(drifting_root, tmp_path_factory) -> Path:
    """v1, v2 and v3 of anchors 6..8 and their quality report, alarm at 0 (every frame flagged)."""
    out = tmp_path_factory.mktemp("view") / "gt"
    for variant in ("v1", "v2", "v3"):
        build_sequence(
            drifting_root,
            "00",
            out,
            GtConfig(variant=variant),
            workers=1,
            frames=FRAMES,
            progress=False,
        )
    run_quality(out, "00", config=QualityConfig(smear_threshold=0.0), progress=False)
    return out


def rerun_table(path: Path, entity: str):
    """The recording's rows of ``entity`` on the frame timeline, through Rerun's dataframe API."""
    rr = pytest.importorskip("rerun")
    store = rr.chunk.RrdReader(path).stream().collect()
    return store.reader(
        index="frame", contents=entity, include_semantically_empty_columns=True
    ).to_arrow_table()


def column(table, entity: str, component: str) -> dict[int, list]:
    values = table.column(f"{entity}:{component}").to_pylist()
    return {int(f): v for f, v in zip(table.column("frame").to_pylist(), values) if v is not None}


def shard_points(folder: Path) -> dict[int, np.ndarray]:
    """Every frame's points, straight from the Parquet shards (not through gtrefine's reader)."""
    table = pq.read_table(next((folder / "frames").glob("frames_*.parquet")))
    return {
        int(f): np.array(p, np.float32).reshape(-1, 3)
        for f, p in zip(table.column("frame").to_pylist(), table.column("points").to_pylist())
    }


@pytest.fixture(scope="module")
def recording(builds, tmp_path_factory) -> Path:
    pytest.importorskip("rerun")
    path = tmp_path_factory.mktemp("rrd") / "view.rrd"
    result = CliRunner().invoke(
        main,
        [
            "view",
            str(builds),
            "--seq",
            "0",
            "--rrd",
            str(path),
            "--point-budget",
            "1000000",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert f"wrote {path}" in result.output
    return path


@pytest.mark.slow
def test_clouds_are_the_builds_points_exactly(recording, builds):
    for name in ("v1", "v2", "v3"):
        expected = shard_points(builds / name / "00")
        entity = f"/builds/{name}/gt"
        table = rerun_table(recording, entity)
        positions = column(table, entity, "Points3D:positions")
        assert sorted(positions) == [6, 7, 8]
        for frame, points in expected.items():
            np.testing.assert_array_equal(np.array(positions[frame], np.float32), points)
        counts = column(
            rerun_table(recording, f"/series/points/{name}"),
            f"/series/points/{name}",
            "Scalars:scalars",
        )
        assert {f: c[0] for f, c in counts.items()} == {f: len(p) for f, p in expected.items()}


@pytest.mark.slow
def test_window_scans_carry_the_logs_decisions(recording, builds, drifting_root):
    log = pq.read_table(builds / "v2" / "00" / "icp_log.parquet").to_pylist()
    entity = "/builds/v2/window/scans"
    table = rerun_table(recording, entity)
    labels, classes = (
        column(table, entity, "Points3D:labels"),
        column(table, entity, "Points3D:class_ids"),
    )
    for frame in (6, 8):
        rows = {r["scan"]: r for r in log if r["anchor"] == frame}
        shown = {
            int(label.split(":")[0]): (label, cls)
            for label, cls in zip(labels[frame], classes[frame])
        }
        assert set(shown) == set(rows) == set(range(0, 16))  # the whole 16-scan street is in reach
        for scan, row in rows.items():
            label, cls = shown[scan]
            assert cls == CLASS_OF_REASON[row["reason"]]
            assert label.startswith(f"{scan}: {row['reason']}")
            if row["reason"] in ("ok", "motion", "displacement"):
                assert f"Δ {row['displacement']:.3f} m" in label
    # pose-only builds: every scan of the window is drawn as pose only
    v1 = column(
        rerun_table(recording, "/builds/v1/window/scans"),
        "/builds/v1/window/scans",
        "Points3D:class_ids",
    )
    assert all(set(ids) == {4} for ids in v1.values())


@pytest.mark.slow
def test_window_clouds_hold_every_prepared_scan(recording, builds, drifting_root):
    """The decision clouds of one frame add up to the window's scans as the build prepared them."""
    config = GtConfig(variant="v2")
    sequence = open_sequence(drifting_root, "00")
    expected = sum(len(prepare_scan(sequence, j, config).icp_points) for j in range(0, 16))
    total = 0
    for name in (
        "accepted",
        "rejected_motion",
        "rejected_displacement",
        "no_correspondences",
        "pose_only",
    ):
        entity = f"/builds/v2/window/{name}"
        total += len(
            column(rerun_table(recording, entity), entity, "Points3D:positions").get(7, [])
        )
    assert total == expected


@pytest.mark.slow
def test_smear_events_and_quality_series_follow_the_report(recording, builds):
    rows = pq.read_table(builds / "quality" / "00" / "quality_frames.parquet").to_pylist()
    flagged = {(r["build"], r["frame"]) for r in rows if r["mpv_ratio"] > 0.0}
    seen = set()
    for name in ("v1", "v2", "v3"):
        events = column(
            rerun_table(recording, f"/events/smear/{name}"), f"/events/smear/{name}", "TextLog:text"
        )
        for frame, texts in events.items():
            match = re.match(r"(\w+) frame (\d+): mpv_ratio", texts[0])
            assert match.group(1) == name and int(match.group(2)) == frame
            seen.add((name, frame))
    assert seen == flagged and len(flagged) == 9
    mpv = column(rerun_table(recording, "/series/mpv/v2"), "/series/mpv/v2", "Scalars:scalars")
    assert {f: v[0] for f, v in mpv.items()} == {
        r["frame"]: r["mpv"] for r in rows if r["build"] == "v2"
    }


@pytest.mark.slow
def test_registrations_and_trajectories(recording):
    rr = pytest.importorskip("rerun")
    static = rr.chunk.RrdReader(recording).stream().collect().reader(index=None).to_arrow_table()
    names = set(static.column_names)
    for kind in ("dataset", "refined", "truth"):
        assert f"/world/trajectory/{kind}:LineStrips3D:strips" in names
    assert "/world/registrations/accepted:LineStrips3D:strips" in names


@pytest.mark.slow
def test_every_and_budget_bound_the_recording(builds, tmp_path):
    pytest.importorskip("rerun")
    path = tmp_path / "small.rrd"
    result = CliRunner().invoke(
        main,
        [
            "view",
            str(builds),
            "--seq",
            "00",
            "--name",
            "v1",
            "--every",
            "2",
            "--point-budget",
            "500",
            "--no-window",
            "--rrd",
            str(path),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    positions = column(rerun_table(path, "/builds/v1/gt"), "/builds/v1/gt", "Points3D:positions")
    expected = shard_points(builds / "v1" / "00")
    assert sorted(positions) == [6, 8]
    for frame, points in positions.items():
        step = -(-len(expected[frame]) // 500)
        np.testing.assert_array_equal(np.array(points, np.float32), expected[frame][::step])
        assert len(points) <= 500
    assert not list(tmp_path.glob("*.partial"))


def test_without_rerun_one_line_says_what_to_install(tmp_path, monkeypatch):
    """rerun-sdk absent (simulated: its import fails): exit 2, one line, nothing written."""
    monkeypatch.setitem(sys.modules, "rerun", None)
    (tmp_path / "gt").mkdir()
    result = CliRunner().invoke(
        main, ["view", str(tmp_path / "gt"), "--seq", "00", "--rrd", str(tmp_path / "v.rrd")]
    )
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "pip install 'clouddiffusion[view]'" in lines[0]
    assert list(tmp_path.iterdir()) == [tmp_path / "gt"]


def test_refuses_a_recording_name_that_is_not_rrd(tmp_path):
    pytest.importorskip("rerun")
    result = CliRunner().invoke(
        main, ["view", str(tmp_path), "--seq", "00", "--rrd", str(tmp_path / "v.txt")]
    )
    assert result.exit_code == 2 and "name it *.rrd" in result.output


def test_viewers_the_project_starts_have_analytics_off(monkeypatch):
    monkeypatch.setenv("FORCE_RERUN_ANALYTICS", "1")
    env = viewer_env()
    assert env["CI"] == "1" and "FORCE_RERUN_ANALYTICS" not in env
