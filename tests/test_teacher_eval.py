from __future__ import annotations

import json

import pyarrow.parquet as pq
import torch
from click.testing import CliRunner

from cdmodels.cli import main
from cdmodels.evaluation.metrics import METRIC_KEYS
from cdmodels.teacher.eval import CLOUDS, METADATA_KEY


def test_eval_teacher_reports_every_metric_and_names_the_scaffold(teacher_runs, tmp_path):
    ckpt = teacher_runs / "runs" / "v2" / "checkpoints" / "best.pt"
    results = {}
    for scaffold in ("target", "scan"):
        json_path, parquet_path = tmp_path / f"{scaffold}.json", tmp_path / f"{scaffold}.parquet"
        output = (
            CliRunner()
            .invoke(
                main,
                [
                    "eval-teacher",
                    "--ckpt",
                    str(ckpt),
                    "--data",
                    str(teacher_runs / "gt"),
                    "--root",
                    str(teacher_runs / "kitti"),
                    "--name",
                    "v1",
                    "--seq",
                    "08",
                    "--scaffold",
                    scaffold,
                    "--num-frames",
                    "2",
                    "--device",
                    "cpu",
                    "--json",
                    str(json_path),
                    "--out",
                    str(parquet_path),
                ],
            )
            .output
        )
        title = next(line for line in output.splitlines() if "Teacher trained on v2" in line)
        assert f"scaffold: {scaffold};" in title and "| squared_cd (m²) |" in output
        result = results[scaffold] = json.loads(json_path.read_text())
        assert (
            result["scaffold"] == scaffold
            and result["trained_on"] == "v2"
            and result["reference"] == "v1"
        )
        assert result["frames"] == [0, 1] and result["val_loss"]["mean"] > 0
        for cloud in CLOUDS:
            summary = result["metrics"][cloud]
            assert {key for key in METRIC_KEYS if not key.startswith("iou_")} | {
                "iou",
                "frames",
            } == set(summary)
            assert set(summary["iou"]["mean"]) == {"0.5", "0.2", "0.1"} and summary["frames"] == 2
        table = pq.read_table(parquet_path)
        assert json.loads(table.schema.metadata[METADATA_KEY.encode()])["scaffold"] == scaffold
        assert table.num_rows == 2 * len(CLOUDS) and set(METRIC_KEYS) <= set(table.column_names)
    target, scan = results["target"]["metrics"], results["scan"]["metrics"]
    # The noised target scaffold: each of its 600 points moved by (sigma / signal) * eps (0.34 m a
    # coordinate). Its own clean twin is in the reference, so neither direction of the Chamfer
    # exceeds the mean squared move, 3 (sigma / signal)^2 in expectation (2 x 1800 draws: 2%
    # spread);
    # other reference points can only be nearer, so it scores below that (up to the few points the
    # noise carries across the border of the 20 m evaluation sphere), yet not near 0.
    from cdmodels.teacher.train import load_teacher

    model = load_teacher(ckpt)[0]
    signal, sigma = model.schedule.signal_noise(
        model.config.diffusion.inference_t, torch.zeros(1, 3)
    )
    moved = 3 * float(sigma.item() / signal.item() * model.config.diffusion.data_scale) ** 2
    assert 0.05 < target["noised_scaffold"]["squared_cd"]["mean"] < 1.1 * moved
    assert scan["scaffold"]["squared_cd"]["mean"] > 0.0  # the scan alone does not cover the target
    # the same frames, reference and seeds: both scaffolds score against the same reference points
    assert (
        results["target"]["reference_points_mean"]
        == results["scan"]["reference_points_mean"]
        == 600
    )
