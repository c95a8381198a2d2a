from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from cdmodels.cli import main
from cdmodels.teacher.table2 import assemble, markdown, paired_gain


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
