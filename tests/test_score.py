from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from gtrefine.cli import main
from gtrefine.config import GtConfig, WindowConfig
from gtrefine.datasets.semantickitti import DatasetError, Sequence
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.preprocess import ScanCache
from gtrefine.report.score import load_truth, score_builds

SMALL = GtConfig(window=WindowConfig(half_window=4))


@pytest.fixture(scope="module")
def scored(tmp_path_factory, drifting_root):
    out = tmp_path_factory.mktemp("scored")
    true_poses = drifting_root / "sequences" / "00" / "poses_true.txt"
    build_sequence(drifting_root, "00", out, SMALL.replace(variant="v1"), progress=False)
    build_sequence(drifting_root, "00", out, SMALL, progress=False)
    build_sequence(
        drifting_root,
        "00",
        out,
        SMALL.replace(variant="v1"),
        poses_file=true_poses,
        name="oracle",
        progress=False,
    )
    return out, {row["name"]: row for row in score_builds(out, drifting_root, "00")}


def test_truth_places_the_scans_on_the_true_surfaces(drifting_root):
    sequence = Sequence(drifting_root, "00")
    truth = load_truth(sequence)
    scan = sequence.scan(5)[:, :3].astype(np.float64)
    labels = sequence.labels(5, len(scan)) & 0xFFFF
    static = scan[labels < 252]
    world = static @ truth.poses[5][:3, :3].T + truth.poses[5][:3, 3]
    assert np.median(truth.distance(world)) < 0.03  # the generator's range noise is 2 cm


def _hand_placement_error(drifting_root, poses_file, corrections=None):
    """The mean placement error of every (anchor, scan) of the windows, from its definition: the
    mean distance between a scan's registration points placed by the used poses (and the accepted
    world-frame correction) and by the true poses, both relative to the anchor."""
    sequence = Sequence(drifting_root, "00")
    used = Sequence(drifting_root, "00", poses_file).poses
    true_rows = np.loadtxt(drifting_root / "sequences" / "00" / "poses_true.txt").reshape(-1, 3, 4)
    true_camera = np.concatenate(
        [true_rows, np.tile([[[0, 0, 0, 1.0]]], (len(true_rows), 1, 1))], axis=1
    )
    tr = sequence.calib.Tr
    truth = np.linalg.inv(tr) @ true_camera @ tr
    cache = ScanCache(sequence, SMALL)
    errors = []
    for anchor in range(len(sequence)):
        for scan in range(max(0, anchor - 4), min(len(sequence), anchor + 5)):
            points = np.c_[cache.get(scan).icp_points, np.ones(len(cache.get(scan).icp_points))]
            placed = (
                (corrections or {}).get((anchor, scan), np.eye(4))
                @ np.linalg.inv(used[anchor])
                @ used[scan]
            )
            true_place = np.linalg.inv(truth[anchor]) @ truth[scan]
            errors.append(
                np.linalg.norm((points @ placed.T - points @ true_place.T)[:, :3], axis=1).mean()
            )
    return float(np.mean(errors))


def test_scores_follow_their_definitions_against_the_truth(scored, drifting_root):
    out, rows = scored
    assert list(rows) == ["v1", "v2", "oracle"]
    assert all(row["frames"] == 16 for row in rows.values())
    # placement error, by hand from the two pose files: the written poses drift
    written = drifting_root / "sequences" / "00" / "poses.txt"
    v1 = rows["v1"]
    assert v1["placement_error_before_m"] == pytest.approx(
        _hand_placement_error(drifting_root, written), rel=1e-9
    )
    assert v1["placement_error_before_m"] > 0.02
    # v2: the accepted corrections of its ICP log, applied by hand
    log = pq.read_table(out / "v2" / "00" / "icp_log.parquet").to_pydict()
    corrections = {
        (a, s): np.reshape(c, (4, 4))
        for a, s, ok, c in zip(log["anchor"], log["scan"], log["accepted"], log["correction"])
        if ok
    }
    assert corrections
    assert rows["v2"]["placement_error_after_m"] == pytest.approx(
        _hand_placement_error(drifting_root, written, corrections), rel=1e-9
    )
    # accuracy against the true surfaces: the generator's range noise is 2 cm along the ray, and
    # voxel centroids average it, so GT placed exactly (the oracle) lies within 0.02 m rms of them;
    # the drifting poses of v1 put it farther
    oracle = rows["oracle"]
    assert oracle["accuracy_m2"] < 0.02**2 < v1["accuracy_m2"]
    assert oracle["ghost_share"] == 0.0


def test_score_cli_prints_the_table_and_json(scored, drifting_root):
    out, rows = scored
    runner = CliRunner()
    result = runner.invoke(main, ["score", str(out), "--root", str(drifting_root), "--seq", "00"])
    assert result.exit_code == 0 and "oracle" in result.output and "accuracy" in result.output
    result = runner.invoke(
        main, ["score", str(out), "--root", str(drifting_root), "--seq", "00", "--json"]
    )
    import json

    assert [row["name"] for row in json.loads(result.output)] == ["v1", "v2", "oracle"]


def test_sequences_without_truth_cannot_be_scored(tmp_path, mini_root):
    build_sequence(
        mini_root,
        "00",
        tmp_path,
        GtConfig(variant="v1", window=WindowConfig(half_window=1)),
        progress=False,
    )
    with pytest.raises(DatasetError, match="poses_true.txt: missing"):
        score_builds(tmp_path, mini_root, "00")


def test_render_writes_a_png(scored, tmp_path):
    out, _ = scored
    result = CliRunner().invoke(
        main,
        [
            "render",
            str(out),
            "--seq",
            "00",
            "--frame",
            "8",
            "--name",
            "v1,v2,oracle",
            "--png",
            str(tmp_path / "bev.png"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "bev.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    image = matplotlib.image.imread(tmp_path / "bev.png")[..., :3]  # (H, W, 3) in 0..1
    height, width = image.shape[:2]
    assert abs(width / height - 3 * 5.2 / 10.4) < 0.02  # one column of two panels per build
    coloured = (
        image.max(axis=2) - image.min(axis=2) > 0.2
    )  # viridis points, not white, grey or black text
    for column in range(3):  # every build drawn, whole frame above and zoom below
        for row in range(2):
            panel = coloured[
                row * height // 2 : (row + 1) * height // 2,
                column * width // 3 : (column + 1) * width // 3,
            ]
            assert panel.mean() > 0.002, (column, row, panel.mean())  # an empty panel has none
