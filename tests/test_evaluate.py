from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cdmodels.cli import main
from cdmodels.evaluation.metrics import METRIC_KEYS, frame_metrics
from gtrefine.io.shards import shard_name, write_npz_frame, write_shard

REQUIRED_KEYS = ("squared_cd", "linear_cd", "fscore", "jsd_3d", "jsd_bev", "iou")


def scene(frame: int) -> np.ndarray:
    return np.random.default_rng(frame).uniform(-15, 15, size=(300, 3)).astype(np.float32)


def prediction(frame: int) -> np.ndarray:
    noise = np.random.default_rng(100 + frame).normal(scale=0.03 * (frame + 1), size=(300, 3))
    return (scene(frame) + noise).astype(np.float32)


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
    expected = [frame_metrics(prediction(frame), scene(frame)) for frame in range(3)]
    assert summary["frames"] == 3
    for key in REQUIRED_KEYS[:-1] + ("precision", "recall"):
        values = [scores[key] for scores in expected]
        assert summary[key] == pytest.approx({"mean": np.mean(values), "std": np.std(values)}, rel=1e-12), key
    for size in ("0.5", "0.2", "0.1"):
        values = [scores[f"iou_{size}"] for scores in expected]
        assert summary["iou"]["mean"][size] == pytest.approx(np.mean(values), rel=1e-12)
        assert summary["iou"]["std"][size] == pytest.approx(np.std(values), rel=1e-12)
    assert summary["squared_cd"]["std"] > 0  # the frames differ, so the std is a real spread

    table = pq.read_table(out)
    assert table.column_names == ["frame", "pred_points", "ref_points", *METRIC_KEYS]
    assert table.column("frame").to_pylist() == [0, 1, 2]
    assert table.column("ref_points").to_pylist() == [300, 300, 300]
    np.testing.assert_allclose(table.column("linear_cd").to_numpy(), [scores["linear_cd"] for scores in expected], rtol=1e-12)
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
    result = run("--pred", str(tmp_path / "pred.npz"), "--ref", str(tmp_path / "000000.bin"), "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["frames"] == 1
    assert summary["squared_cd"]["mean"] == pytest.approx(frame_metrics(prediction(0), scene(0))["squared_cd"], rel=1e-12)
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
