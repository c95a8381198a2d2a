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
