from __future__ import annotations

import json

from click.testing import CliRunner

from cdmodels.cli import main


def test_info_teacher_paper_reports_the_denoiser_and_encoder() -> None:
    result = CliRunner().invoke(main, ["info", "--model", "teacher", "--config", "paper", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["model"] == "teacher" and report["encoder"] == "builtin"
    assert abs(report["parameters"]["denoiser"] - 8.9e6) <= 0.05 * 8.9e6
    assert report["parameters"]["encoder"] > 0
    table = CliRunner().invoke(main, ["info", "--model", "teacher", "--config", "paper"])
    assert table.exit_code == 0 and "denoiser" in table.output and "9,003,139" in table.output


def test_info_names_a_bad_config() -> None:
    result = CliRunner().invoke(main, ["info", "--model", "teacher", "--config", "no/such.toml"])
    assert result.exit_code != 0
    assert "no/such.toml: no such config file, and not a preset" in result.output


def test_a_bug_keeps_its_traceback_and_a_user_error_is_one_line(tmp_path, monkeypatch) -> None:
    """The error policy of both packages: a ValueError from inside a command is a bug (exit 1, its
    traceback and a line saying so); a UserError raised where its cause is known is one line (exit 2)."""
    import numpy as np

    import cdmodels.evaluation.evaluate as evaluation
    from cdmodels.errors import CloudError

    cloud = tmp_path / "cloud.npz"
    np.savez(cloud, points=np.zeros((4, 3), np.float32))

    def internal_check(*args, **kwargs):
        raise ValueError("an internal check failed")

    monkeypatch.setattr(evaluation, "evaluate", internal_check)
    bug = CliRunner().invoke(main, ["evaluate", "--pred", str(cloud), "--ref", str(cloud)])
    assert bug.exit_code == 1
    assert "Traceback" in bug.output and "ValueError: an internal check failed" in bug.output
    assert "this is a bug" in bug.output

    def user_error(*args, **kwargs):
        raise CloudError(f"{cloud}: not a cloud")

    monkeypatch.setattr(evaluation, "evaluate", user_error)
    wrong = CliRunner().invoke(main, ["evaluate", "--pred", str(cloud), "--ref", str(cloud)])
    assert wrong.exit_code == 2 and wrong.output.strip() == f"error: {cloud}: not a cloud"
