from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from test_lidiff_protocol import lidiff_get_ground_truth, lidiff_scan

from cdmodels.cli import main
from cdmodels.teacher.partial_scan import sequence_partial_scan
from cdmodels.teacher.scaffolds import build_scaffold, densify
from cdmodels.teacher.table2 import assemble, markdown, paired_gain
from cdmodels.teacher.train import load_teacher
from gtrefine.api import Sequence


def evaluation(
    trained_on: str,
    reference: str,
    per_frame: list[float],
    val_loss: float,
    noised: float = 0.5,
    scaffold: str = "target",
    frames=(0, 10),
) -> dict:
    """The parts of an eval-teacher result that Table 2 reads."""
    mean = sum(per_frame) / len(per_frame)
    std = (sum((v - mean) ** 2 for v in per_frame) / len(per_frame)) ** 0.5
    return {
        "scaffold": scaffold,
        "trained_on": trained_on,
        "reference": reference,
        "sequence": "08",
        "frames": list(frames),
        "checkpoint": f"{trained_on}.pt",
        "val_loss": {"mean": val_loss, "std": 0.0},
        "metrics": {
            "completion": {"squared_cd": {"mean": mean, "std": std}},
            "noised_scaffold": {"squared_cd": {"mean": noised, "std": 0.1}},
            "scaffold": {"squared_cd": {"mean": 0.0, "std": 0.0}},
        },
        "squared_cd_per_frame_m2": {"completion": per_frame},
    }


def test_table2_is_the_cross_evaluation_of_two_checkpoints():
    results = [
        evaluation("v1", "v1", [0.3, 0.5], 0.02),
        evaluation("v1", "v2", [0.04, 0.02], 0.03),
        evaluation("v2", "v1", [0.4, 0.6], 0.025),
        evaluation("v2", "v2", [0.02, 0.02], 0.01),
    ]
    grids = assemble(results)
    grid = grids["target"]
    assert (
        grid["rows"] == ["v1", "v2"]
        and grid["columns"] == ["v1", "v2"]
        and grid["frames"] == [0, 10]
    )
    assert grid["cells"]["v1"]["v1"]["squared_cd_m2"] == {"mean": 0.4, "std": pytest.approx(0.1)}
    assert grid["cells"]["v2"]["v2"]["squared_cd_m2"]["mean"] == pytest.approx(0.02)
    assert grid["cells"]["v2"]["v1"]["val_loss"]["mean"] == 0.025
    # paired gains: against v1, (0.4 - 0.3) / 0.4 and (0.6 - 0.5) / 0.6; against v2, (0.04 - 0.02) /
    # 0.04 and 0
    assert grid["paired_gain"]["v1"]["v2"] == pytest.approx((0.25 + 1 / 6) / 2)
    assert grid["paired_gain"]["v2"]["v1"] == pytest.approx(0.25)
    text = markdown(grids)
    assert "### Table 2, scaffold `target`" in text and "2 frames of sequence 08" in text
    assert "| v1 | 0.4 ± 0.1 [0.02] | 0.03 ± 0.01 [0.03] |" in text
    assert "| v2 | 0.5 ± 0.1 [0.025] | 0.02 ± 0 [0.01] |" in text
    assert "| no model: noised scaffold (eps_hat = 0) | 0.5 ± 0.1 | 0.5 ± 0.1 |" in text
    assert (
        "against v1: v1-trained vs v2-trained +20.8 %; against v2: v2-trained vs v1-trained +25.0 %"
        in text
    )
    assert paired_gain([1.0], [2.0]) == 0.5


def test_table2_refuses_cells_that_do_not_compare():
    with pytest.raises(ValueError, match="scored on other frames"):
        assemble(
            [
                evaluation("v1", "v1", [0.1, 0.2], 0.1),
                evaluation("v2", "v1", [0.1, 0.2], 0.1, frames=(0, 11)),
            ]
        )
    with pytest.raises(ValueError, match="two evaluations of a v1-trained checkpoint against v1"):
        assemble([evaluation("v1", "v1", [0.1, 0.2], 0.1), evaluation("v1", "v1", [0.1, 0.2], 0.1)])
    with pytest.raises(ValueError, match="the grid lacks v2 against v2"):
        assemble(
            [
                evaluation("v1", "v1", [0.1, 0.2], 0.1),
                evaluation("v1", "v2", [0.1, 0.2], 0.1),
                evaluation("v2", "v1", [0.1, 0.2], 0.1),
            ]
        )


def test_table2_cli_runs_the_evaluations_for_both_scaffolds(teacher_runs, tmp_path):
    runs = teacher_runs / "runs"
    result = CliRunner().invoke(
        main,
        [
            "table2",
            "--ckpt",
            str(runs / "v1" / "checkpoints" / "best.pt"),
            "--ckpt",
            str(runs / "v2" / "checkpoints" / "best.pt"),
            "--data",
            str(teacher_runs / "gt"),
            "--root",
            str(teacher_runs / "kitti"),
            "--seq",
            "08",
            "--num-frames",
            "1",
            "--device",
            "cpu",
            "--out",
            str(tmp_path),
        ],
    )
    assert result.exit_code == 0, result.output
    saved = json.loads((tmp_path / "table2.json").read_text())
    assert (
        set(saved["tables"]) == {"target", "scan"}
        and saved["paper_target_scaffold_m2"]["v2"]["v2"] == 0.024
    )
    for scaffold in ("target", "scan"):
        grid = saved["tables"][scaffold]
        assert grid["rows"] == grid["columns"] == ["v1", "v2"]
        for row in ("v1", "v2"):
            for column in ("v1", "v2"):
                evaluation_file = json.loads(
                    (tmp_path / f"eval_{scaffold}_{row}-trained_vs_{column}.json").read_text()
                )
                assert evaluation_file["scaffold"] == scaffold
                assert (
                    grid["cells"][row][column]["squared_cd_m2"]
                    == evaluation_file["metrics"]["completion"]["squared_cd"]
                )
    assert "### Table 2, scaffold `scan`" in (tmp_path / "table2.md").read_text()
    same = CliRunner().invoke(
        main,
        [
            "table2",
            "--ckpt",
            str(runs / "v2" / "checkpoints" / "best.pt"),
            "--ckpt",
            str(runs / "v2" / "checkpoints" / "last.pt"),
            "--data",
            str(teacher_runs / "gt"),
            "--root",
            str(teacher_runs / "kitti"),
            "--out",
            str(tmp_path / "no"),
        ],
    )
    assert same.exit_code != 0 and "trained on v2, v2" in same.output


def _standing_map(kitti: Path, folder: Path) -> None:
    """LiDiff's layout for a sequence that stands still: its map is its scans, identity poses."""
    scans = [
        np.fromfile(p, dtype=np.float32).reshape(-1, 4)[:, :3]
        for p in sorted((kitti / "velodyne").iterdir())
    ]
    folder.mkdir(parents=True)
    np.save(folder / "map_clean.npy", np.concatenate(scans))
    (folder / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * len(scans))
    (folder / "calib.txt").write_bytes((kitti / "calib.txt").read_bytes())


def test_table2_on_lidiffs_protocol_scores_the_scan_scaffold_as_lidiff_would(
    teacher_runs, tmp_path
):
    kitti = teacher_runs / "kitti" / "sequences" / "08"
    for reference in ("v1", "v2"):
        _standing_map(kitti, tmp_path / "maps" / reference / "sequences" / "08")
    runs = teacher_runs / "runs"
    arguments = [
        "table2",
        "--data",
        str(teacher_runs / "gt"),
        "--root",
        str(teacher_runs / "kitti"),
    ]
    arguments += ["--ckpt", str(runs / "v1" / "checkpoints" / "best.pt")]
    arguments += ["--ckpt", str(runs / "v2" / "checkpoints" / "best.pt")]
    arguments += ["--scaffold", "scan", "--seq", "08", "--num-frames", "2", "--device", "cpu"]
    arguments += ["--protocol", "lidiff", "--maps", str(tmp_path / "maps")]
    result = CliRunner().invoke(main, [*arguments, "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    text = (tmp_path / "out" / "table2_lidiff.md").read_text()
    assert "Protocol: LiDiff" in text and "| LiDiff | 0.434 |" in text and "quoted, seq 08" in text
    assert "scaffold `scan`, map of v2" in text and "held out" in text
    saved = json.loads((tmp_path / "out" / "table2_lidiff.json").read_text())
    assert len(saved["evaluations"]) == 4  # two checkpoints, two maps
    # The clean scan scaffold's linear CD, by hand: LiDiff's reference (transcribed, open3d's
    # voxel grid) against the scaffold that `complete` builds, densified, within 50 m.
    model, _, _ = load_teacher(runs / "v2" / "checkpoints" / "best.pt")
    config = model.config
    sequence = Sequence(teacher_runs / "kitti", "08", require_poses=False)
    seq_map = np.load(tmp_path / "maps" / "v2" / "sequences" / "08" / "map_clean.npy")
    by_hand = []
    for frame in (0, 1):
        scan = sequence_partial_scan(sequence, frame, config.scan)
        scaffold = torch.from_numpy(build_scaffold("scan", scan, None, config.scaffold))
        dense = densify(scaffold, config.model.output_points, config.model.densify_neighbours, 0)
        pred = dense.numpy().astype(np.float64)
        pred = pred[np.sqrt((pred**2).sum(axis=1)) < 50.0]
        ref = lidiff_get_ground_truth(
            np.eye(4), lidiff_scan(kitti / f"velodyne/{frame:06d}.bin"), seq_map
        )
        distances = np.sqrt(((pred[:, None] - ref[None]) ** 2).sum(axis=-1))
        by_hand.append(0.5 * (distances.min(axis=0).mean() + distances.min(axis=1).mean()))
    (v2_on_v2,) = [
        e for e in saved["evaluations"] if e["variant"] == "v2" and e["reference"] == "v2"
    ]
    measured = v2_on_v2["metrics"]["scaffold"]["linear_cd"]["mean"]
    assert measured == pytest.approx(np.mean(by_hand), rel=1e-5)


def test_table2_on_lidiffs_protocol_needs_the_maps(teacher_runs, tmp_path):
    runs = teacher_runs / "runs"
    arguments = [
        "table2",
        "--data",
        str(teacher_runs / "gt"),
        "--root",
        str(teacher_runs / "kitti"),
    ]
    arguments += ["--ckpt", str(runs / "v2" / "checkpoints" / "best.pt"), "--seq", "08"]
    result = CliRunner().invoke(main, [*arguments, "--protocol", "lidiff", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "--maps" in result.output
    (tmp_path / "maps").mkdir()
    result = CliRunner().invoke(
        main,
        [
            *arguments,
            "--protocol",
            "lidiff",
            "--maps",
            str(tmp_path / "maps"),
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert result.exit_code == 2 and "gtrefine map --variant v1" in result.output
