"""gtrefine quality: the sharpness report of builds without truth, its smear alarm, the check after
a kiss-icp refinement, the real sample, and a 1,000-frame build read one frame at a time."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import without_poses

from gtrefine.cli import main
from gtrefine.config import GtConfig, WindowConfig
from gtrefine.core.sharpness import sharpness
from gtrefine.datasets.semantickitti import Sequence, write_camera_poses
from gtrefine.io.shards import FrameStore, shard_name, write_shard
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.pose_check import SmearAlarm
from gtrefine.report.quality import QualityConfig, check_poses, run_quality

FRAMES = "6:10"  # four anchors of the 16-frame street: the builds stay small


def still_poses(root: Path, name: str = "poses_still.txt") -> Path:
    """Every pose the identity: what a stalled odometry gives."""
    path = root / name
    write_camera_poses(path, np.tile(np.eye(4), (len(Sequence(root, "00")), 1, 1)))
    return path


@pytest.fixture(scope="session")
def builds(drifting_root, tmp_path_factory) -> Path:
    """v1, v3, oracle, still (identity poses) and one (a window of one scan) of anchors 6..9."""
    out = tmp_path_factory.mktemp("quality") / "gt"
    true = drifting_root / "sequences" / "00" / "poses_true.txt"
    plans = [
        ("v1", GtConfig(variant="v1"), None),
        ("v3", GtConfig(variant="v3"), None),
        ("oracle", GtConfig(variant="v1"), true),
        ("still", GtConfig(variant="v1"), still_poses(drifting_root)),
        ("one", GtConfig(variant="v1", window=WindowConfig(half_window=0)), true),
    ]
    for name, config, poses in plans:
        build_sequence(
            drifting_root,
            "00",
            out,
            config,
            workers=1,
            frames=FRAMES,
            poses_file=poses,
            name=name,
            progress=False,
        )
    return out


@pytest.fixture(scope="session")
def report(builds):
    result = CliRunner().invoke(
        main,
        [
            "quality",
            str(builds),
            "--seq",
            "0",
            "--name",
            "oracle,v3,v1,still,one",
            "--json",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


def by_name(summary: dict) -> dict[str, dict]:
    return {b["build"]: b for b in summary["builds"]}


def test_orders_oracle_v3_v1_and_flags_the_still_build(report):
    b = by_name(report)
    for key in ("mpv_mean", "mme_mean"):
        assert (
            b["oracle"][key] <= b["v3"][key] * 1.02
            if key == "mpv_mean"
            else b["oracle"][key] <= b["v3"][key] + 0.02
        )
        assert b["v3"][key] < b["v1"][key]
    assert b["still"]["smeared"] and b["still"]["smeared_frames"] == 4
    assert not b["oracle"]["smeared"] and not b["v3"]["smeared"]
    assert b["still"]["mpv_ratio_median"] > 2 * b["oracle"]["mpv_ratio_median"]


def test_floor_is_the_anchor_scan_alone(report, builds):
    """The floor of a frame is the build of a window of one scan: the same for every build, and a
    build of half_window = 0 has exactly its own floor (ratio 1, gain 0)."""
    table = pq.read_table(report["files"]["frames"]).to_pylist()
    floors = {}
    for row in table:
        floors.setdefault(row["frame"], set()).add((row["scan_mme"], row["scan_mpv"]))
    assert all(len(values) == 1 for values in floors.values())
    store = FrameStore(builds / "one" / "00")
    for row in (r for r in table if r["build"] == "one"):
        direct = sharpness(store.read(row["frame"]), QualityConfig().params())
        # Not to the last bit: the build placed its scan by inv(G_i) @ G_i, the identity only to
        # about 1e-16, which moves a few points across voxel boundaries.
        assert row["scan_mpv"] == pytest.approx(direct.mpv, rel=0.01)
        assert row["mpv_ratio"] == pytest.approx(1.0, rel=0.01) and row[
            "mme_gain"
        ] == pytest.approx(0.0, abs=0.01)


def test_report_files_open_in_the_usual_tools(report, builds):
    import matplotlib.image

    folder = builds / "quality" / "00"
    table = pq.read_table(folder / "quality_frames.parquet")
    assert table.num_rows == 5 * 4 and set(table.column("frame").to_pylist()) == {6, 7, 8, 9}
    assert {"build", "frame", "mme", "mpv", "scan_mpv", "mpv_ratio", "mme_gain", "seconds"} <= set(
        table.column_names
    )
    image = matplotlib.image.imread(folder / "quality.png")
    assert image.shape[0] > 400 and image.shape[1] > 800
    assert json.loads((folder / "quality_summary.json").read_text()) == report
    # The saved settings reproduce the run.
    again = CliRunner().invoke(
        main,
        [
            "quality",
            str(builds),
            "--seq",
            "00",
            "--name",
            "oracle",
            "--frames",
            "7:9",
            "--config",
            str(folder / "quality.toml"),
            "--report",
            str(folder.parent / "again"),
            "--json",
            "--quiet",
        ],
    )
    assert again.exit_code == 0, again.output
    oracle = json.loads(again.output)["builds"][0]
    assert oracle["frames"] == 2 and oracle["worst_frames"][0]["frame"] in (7, 8)


def test_text_table_and_window_view(builds):
    result = CliRunner().invoke(
        main,
        [
            "quality",
            str(builds),
            "--seq",
            "00",
            "--name",
            "oracle,still",
            "--frames",
            "8:9",
            "--window",
            "--radius",
            "0.5",
            "--report",
            str(builds / "q_window"),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "SMEARED" in result.output and "oracle" in result.output
    summary = json.loads((builds / "q_window" / "quality_summary.json").read_text())
    b = by_name(summary)
    assert summary["settings"]["radius"] == 0.5 and summary["settings"]["window"] is True
    assert b["oracle"]["window_mpv_mean"] < b["still"]["window_mpv_mean"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--name", "v9"], "v9/00/manifest.json: missing"),
        (["--frames", "x:y"], "--frames 'x:y'"),
        (["--radius", "-1"], "radius = -1.0"),
        (
            ["--root", "/nonexistent"],
            "/nonexistent/sequences/00: --root holds no such sequence folder",
        ),
    ],
)
def test_user_errors_are_one_line(builds, args, message):
    result = CliRunner().invoke(main, ["quality", str(builds), "--seq", "00", "--quiet", *args])
    assert result.exit_code == 2
    assert message in result.output and len(result.output.strip().splitlines()) == 1


def test_bad_config_file_names_the_file(builds, tmp_path):
    path = tmp_path / "q.toml"
    path.write_text("radius = 0.3\nradii = 2\n")
    result = CliRunner().invoke(
        main, ["quality", str(builds), "--seq", "00", "--config", str(path), "--quiet"]
    )
    assert result.exit_code == 2 and str(path) in result.output and "'radii'" in result.output


def test_check_poses_flags_still_poses_not_true_ones(drifting_root):
    true = drifting_root / "sequences" / "00" / "poses_true.txt"
    assert not check_poses(drifting_root, "00", true, GtConfig(variant="v1"), samples=2)["smeared"]
    assert check_poses(
        drifting_root,
        "00",
        still_poses(drifting_root, "still2.txt"),
        GtConfig(variant="v1"),
        samples=2,
    )["smeared"]


def test_poses_command_runs_the_check_after_kiss_icp(drifting_root, tmp_path, stalled_odometry):
    """A kiss-icp run that stalls (2 % of the true motion) is flagged by gtrefine poses."""
    root = without_poses(tmp_path, drifting_root)
    result = CliRunner().invoke(
        main,
        [
            "poses",
            "--root",
            str(root),
            "--seq",
            "00",
            "--out",
            str(tmp_path / "out"),
            "--method",
            "kiss-icp",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "SMEARED" in result.stderr
    check = json.loads((tmp_path / "out" / "poses" / "00" / "smear_check.json").read_text())
    assert check["smeared"] is True and check["median"] > check["threshold"] == 1.0


def test_quality_and_verify_show_the_check_a_build_recorded(
    drifting_root, tmp_path, stalled_odometry
):
    """A v3 build accepted on stalled poses: quality and verify print the check the build recorded,
    with the build's own figure, and quality's own alarm over the built frames agrees."""
    root, out = without_poses(tmp_path, drifting_root), tmp_path / "out"
    runner = CliRunner()
    built = runner.invoke(
        main,
        [
            "build",
            "--root",
            str(root),
            "--seq",
            "00",
            "--out",
            str(out),
            "--variant",
            "v3",
            "--frames",
            FRAMES,
            "--accept-smeared-poses",
            "--quiet",
        ],
    )
    assert built.exit_code == 0, built.output
    check = json.loads((out / "poses" / "00" / "smear_check.json").read_text())
    figure = f"median mpv_ratio {check['median']:.3g} (threshold 1)"
    assert figure in built.stderr and "built anyway" in built.stderr
    quality = runner.invoke(main, ["quality", str(out), "--seq", "00", "--root", str(root)])
    assert quality.exit_code == 0, quality.output
    assert (
        "v3: built on estimated poses, smear check" in quality.output and figure in quality.output
    )
    summary = json.loads((out / "quality" / "00" / "quality_summary.json").read_text())
    (v3,) = summary["builds"]
    assert v3["pose_check"]["median"] == check["median"] and v3["smeared"] is True
    verified = runner.invoke(main, ["verify", str(out), "--seq", "00", "--name", "v3"])
    assert verified.exit_code == 0 and figure in verified.output and "SMEARED" in verified.output


def test_real_sample(mini_root, tmp_path):
    """v1 of the six real KITTI scans (no labels, no truth): every frame measured, none smeared."""
    out = tmp_path / "gt"
    build_sequence(mini_root, "00", out, GtConfig(variant="v1"), workers=1, progress=False)
    report = run_quality(out, "00", progress=False)
    v1 = by_name(report.summary)["v1"]
    assert v1["frames"] == 6 and np.isfinite(v1["mme_mean"]) and np.isfinite(v1["mpv_ratio_median"])
    assert not v1["smeared"]


def test_thousand_frames_are_read_one_at_a_time(tmp_path, monkeypatch):
    """A 1,000-frame build (16 shards, no dataset): each frame is read once and let go before the
    next."""
    import weakref

    folder = tmp_path / "gt" / "big" / "00"
    rng = np.random.default_rng(0)
    per_frame = 1000
    for start in range(0, 1000, 64):
        stop = min(1000, start + 64)
        frames = [
            (
                f,
                np.c_[
                    rng.uniform(-3, 3, (per_frame, 2)), rng.normal(0, 0.01 * (1 + f % 7), per_frame)
                ].astype(np.float32),
            )
            for f in range(start, stop)
        ]
        write_shard(folder / shard_name(start, start + 64), frames)
    (folder / "manifest.json").write_text(
        json.dumps({"variant": "v1", "config": GtConfig(variant="v1").to_dict(), "inputs": {}})
    )
    alive: list[weakref.ref] = []
    most = [0]
    original = FrameStore.read

    def read(self, frame):
        points = original(self, frame)
        alive[:] = [ref for ref in alive if ref() is not None]
        most[0] = max(most[0], len(alive))
        alive.append(weakref.ref(points))
        return points

    monkeypatch.setattr(FrameStore, "read", read)
    report = run_quality(tmp_path / "gt", "00", config=QualityConfig(radius=0.4), progress=False)
    big = by_name(report.summary)["big"]
    assert (
        big["frames"] == 1000 and big["smeared_frames"] is None and "no dataset root" in big["note"]
    )
    assert (
        most[0] <= 1
    )  # while a frame is read, only the one before it is still referenced (by the loop variable)
    # Thickness 1..7 cm by frame: the worst frames are those of 7 cm.
    assert all(w["frame"] % 7 == 6 for w in big["worst_frames"])


def test_each_anchor_scan_is_prepared_once_and_not_kept(builds, monkeypatch):
    """The floor needs only the anchor's own scan: prepared once a frame, the cache holding one scan
    at a time (not every scan of the sequence), and not prepared again for a second build."""
    import gtrefine.pipeline.preprocess as preprocess
    from gtrefine.report.quality import measure_build

    prepared, held = [], []
    real = preprocess.prepare_scan
    original_get = preprocess.ScanCache.get

    def counting(sequence, index, config, dynamic=None):
        prepared.append(index)
        return real(sequence, index, config, dynamic)

    def watching(self, index):
        scan = original_get(self, index)
        held.append(len(self._scans))
        return scan

    monkeypatch.setattr(preprocess, "prepare_scan", counting)
    monkeypatch.setattr(preprocess.ScanCache, "get", watching)
    floors: dict = {}
    rows, _ = measure_build(
        builds / "oracle" / "00", QualityConfig(), progress=False, floors=floors
    )
    assert sorted(prepared) == [row["frame"] for row in rows] == [6, 7, 8, 9]
    assert max(held) == 1
    measure_build(
        builds / "still" / "00", QualityConfig(), progress=False, floors=floors
    )  # same preparation
    assert len(prepared) == 4


def test_the_pose_check_and_quality_share_one_alarm():
    """The build's check and gtrefine quality flag at the same settings (radius, threshold)."""
    assert QualityConfig().alarm() == SmearAlarm()
    assert QualityConfig(smear_threshold=2.0, radius=0.4).alarm(samples=3) == SmearAlarm(
        QualityConfig(radius=0.4).params(), "mpv_ratio", 2.0, 3
    )
