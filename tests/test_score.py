from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from gtrefine.pipeline.build import build_sequence
from gtrefine.cli import main
from gtrefine.config import GtConfig, WindowConfig
from gtrefine.datasets.semantickitti import DatasetError, Sequence
from gtrefine.report.score import load_truth, score_builds

SMALL = GtConfig(window=WindowConfig(half_window=4))


@pytest.fixture(scope="module")
def scored(tmp_path_factory, drifting_root):
    out = tmp_path_factory.mktemp("scored")
    true_poses = drifting_root / "sequences" / "00" / "poses_true.txt"
    build_sequence(drifting_root, "00", out, SMALL.replace(variant="v1"), progress=False)
    build_sequence(drifting_root, "00", out, SMALL, progress=False)
    build_sequence(drifting_root, "00", out, SMALL.replace(variant="v1"), poses_file=true_poses, name="oracle", progress=False)
    return out, {row["name"]: row for row in score_builds(out, drifting_root, "00")}


def test_truth_places_the_scans_on_the_true_surfaces(drifting_root):
    sequence = Sequence(drifting_root, "00")
    truth = load_truth(sequence)
    scan = sequence.scan(5)[:, :3].astype(np.float64)
    labels = sequence.labels(5, len(scan)) & 0xFFFF
    static = scan[labels < 252]
    world = static @ truth.poses[5][:3, :3].T + truth.poses[5][:3, 3]
    assert np.median(truth.distance(world)) < 0.03  # the generator's range noise is 2 cm


def test_oracle_is_exact_and_rows_come_in_order(scored):
    _, rows = scored
    assert list(rows) == ["v1", "v2", "oracle"]
    oracle = rows["oracle"]
    assert oracle["placement_error_before_m"] == 0 and oracle["placement_error_after_m"] == 0
    v1 = rows["v1"]
    assert v1["placement_error_before_m"] > 0.02  # the written poses drift
    assert v1["placement_error_after_m"] == v1["placement_error_before_m"]  # pose-only
    assert oracle["accuracy_m2"] < v1["accuracy_m2"] and oracle["ghost_share"] <= v1["ghost_share"]
    assert rows["v2"]["placement_error_before_m"] == pytest.approx(v1["placement_error_before_m"])
    assert all(row["frames"] == 16 for row in rows.values())


def test_score_cli_prints_the_table_and_json(scored, drifting_root):
    out, rows = scored
    runner = CliRunner()
    result = runner.invoke(main, ["score", str(out), "--root", str(drifting_root), "--seq", "00"])
    assert result.exit_code == 0 and "oracle" in result.output and "accuracy" in result.output
    result = runner.invoke(main, ["score", str(out), "--root", str(drifting_root), "--seq", "00", "--json"])
    import json

    assert [row["name"] for row in json.loads(result.output)] == ["v1", "v2", "oracle"]


def test_sequences_without_truth_cannot_be_scored(tmp_path, mini_root):
    build_sequence(mini_root, "00", tmp_path, GtConfig(variant="v1", window=WindowConfig(half_window=1)), progress=False)
    with pytest.raises(DatasetError, match="poses_true.txt: missing"):
        score_builds(tmp_path, mini_root, "00")


def test_render_writes_a_png(scored, tmp_path):
    out, _ = scored
    result = CliRunner().invoke(main, ["render", str(out), "--seq", "00", "--frame", "8", "--names", "v1,v2,oracle",
                                       "--png", str(tmp_path / "bev.png")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "bev.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
