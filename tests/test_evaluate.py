from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cdmodels.cli import main
from cdmodels.evaluation.metrics import METRIC_KEYS
from gtrefine.io.shards import shard_name, write_npz_frame, write_shard

REQUIRED_KEYS = ("squared_cd", "linear_cd", "fscore", "jsd_3d", "jsd_bev", "iou")


def scene(frame: int) -> np.ndarray:
    """A 10 x 10 x 3 lattice of 1 m spacing at whole metres + 0.25 m, shifted by ``frame`` m (300
    points)."""
    i, j, k = np.meshgrid(np.arange(10), np.arange(10), np.arange(3), indexing="ij")
    return (np.c_[i.ravel(), j.ravel(), k.ravel()] + 0.25 + frame).astype(np.float32)


# Each prediction is its scene moved by a known offset, shorter than half the spacing: every point's
# nearest neighbour is its own twin, so every metric follows by hand (below).
OFFSETS = {0: (0.03, 0.0, 0.0), 1: (0.0, 0.3, 0.0), 2: (0.12, 0.0, 0.0)}


def prediction(frame: int) -> np.ndarray:
    return (scene(frame) + np.array(OFFSETS[frame], np.float32)).astype(np.float32)


# By hand, frame by frame (0, 1, 2), with |d| the offset's length:
# - Chamfer: squared |d|^2 and linear |d| in each direction and on average;
# - LiDiff precision, recall, F-score (areas over 0.05..0.10 m): 1 where |d| < 0.05, 0 where |d| >
# 0.10;
# - IoU: the 0.25 m lattice offset moved by 0.03 m stays in its 0.5, 0.2 and 0.1 m cells; 0.3 m in y
#   leaves all of them (0.25 -> 0.55); 0.12 m in x (0.25 -> 0.37) stays in its 0.5 and 0.2 m cells
# only;
# - JSD: identical 0.5 m histograms give 0; disjoint ones the maximum, sqrt(ln 2) (natural log).
MAX_JSD = float(np.sqrt(np.log(2)))
EXPECTED = {
    "squared_cd": [0.0009, 0.09, 0.0144],
    "linear_cd": [0.03, 0.3, 0.12],
    "squared_cd_ref_to_pred": [0.0009, 0.09, 0.0144],
    "squared_cd_pred_to_ref": [0.0009, 0.09, 0.0144],
    "linear_cd_ref_to_pred": [0.03, 0.3, 0.12],
    "linear_cd_pred_to_ref": [0.03, 0.3, 0.12],
    "precision": [1, 0, 0],
    "recall": [1, 0, 0],
    "fscore": [1, 0, 0],
    "jsd_3d": [0, MAX_JSD, 0],
    "jsd_bev": [0, MAX_JSD, 0],
    "iou_0.5": [1, 0, 1],
    "iou_0.2": [1, 0, 1],
    "iou_0.1": [1, 0, 0],
}


@pytest.fixture
def folders(tmp_path):
    ref = tmp_path / "gt" / "v2" / "08"
    ref.mkdir(parents=True)
    write_shard(ref / shard_name(0, 3), [(frame, scene(frame)) for frame in range(3)])
    for frame in range(3):
        write_npz_frame(tmp_path / "pred", frame, prediction(frame))
    return tmp_path / "pred", ref


def run(*args: str):
    return CliRunner().invoke(main, ["evaluate", *args], catch_exceptions=False)


def test_json_summary_and_per_frame_table(folders, tmp_path):
    pred, ref = folders
    out = tmp_path / "frames.parquet"
    result = run("--pred", str(pred), "--ref", str(ref), "--json", "--out", str(out))
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["frames"] == 3
    for key in REQUIRED_KEYS[:-1] + ("precision", "recall"):
        values = EXPECTED[key]
        assert summary[key]["mean"] == pytest.approx(np.mean(values), abs=1e-6), key
        assert summary[key]["std"] == pytest.approx(np.std(values), abs=1e-6), key
    for size in ("0.5", "0.2", "0.1"):
        values = EXPECTED[f"iou_{size}"]
        assert summary["iou"]["mean"][size] == pytest.approx(np.mean(values), abs=1e-12)
        assert summary["iou"]["std"][size] == pytest.approx(np.std(values), abs=1e-12)

    table = pq.read_table(out)
    assert table.column_names == ["frame", "pred_points", "ref_points", *METRIC_KEYS]
    assert table.column("frame").to_pylist() == [0, 1, 2]
    assert table.column("ref_points").to_pylist() == [300, 300, 300]
    for key in METRIC_KEYS:
        np.testing.assert_allclose(
            table.column(key).to_numpy(), EXPECTED[key], atol=1e-6, err_msg=key
        )
    provenance = json.loads(table.schema.metadata[b"cdmodels.evaluation.evaluate"])
    assert provenance["ref"] == str(ref.resolve())
    assert provenance["protocol"]["iou_voxel_sizes_m"] == [0.5, 0.2, 0.1]


def test_table_shows_mean_and_std_of_every_metric(folders):
    pred, ref = folders
    result = run("--pred", str(pred), "--ref", str(ref))
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    for key in METRIC_KEYS:
        assert any(line.startswith(key + " ") and "±" in line for line in lines), key
    assert lines[-1] == "frames: 3"


def test_single_files(tmp_path):
    np.savez(tmp_path / "pred.npz", points=prediction(0))
    scan = np.hstack([scene(0), np.zeros((300, 1), np.float32)])
    scan.tofile(tmp_path / "000000.bin")
    result = run(
        "--pred", str(tmp_path / "pred.npz"), "--ref", str(tmp_path / "000000.bin"), "--json"
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["frames"] == 1
    assert summary["squared_cd"]["mean"] == pytest.approx(
        0.03**2, abs=1e-8
    )  # the known 3 cm offset
    assert summary["linear_cd"]["mean"] == pytest.approx(0.03, abs=1e-6)
    assert summary["squared_cd"]["std"] == 0.0


def test_errors_are_reported_without_a_traceback(folders, tmp_path):
    pred, ref = folders
    write_npz_frame(pred, 7, prediction(0))
    result = run("--pred", str(pred), "--ref", str(ref))
    assert result.exit_code == 2  # a user error, as in every command (issue #13)
    assert "error: frames do not match: pred frames 7 have no ref" in result.output

    write_npz_frame(pred, 7, np.zeros((0, 3), np.float32))
    write_shard(ref / shard_name(7, 8), [(7, scene(7))])
    result = run("--pred", str(pred), "--ref", str(ref))
    assert result.exit_code == 2
    assert f"pred {pred} frame 7 vs ref {ref} frame 7: pred: the cloud is empty" in result.output

    result = run("--pred", str(pred), "--ref", str(ref), "--out", str(tmp_path / "frames.csv"))
    assert result.exit_code == 2 and "name it *.parquet" in result.output
    result = run("--pred", str(tmp_path / "nothing"), "--ref", str(ref))
    assert result.exit_code == 2 and "does not exist" in result.output
