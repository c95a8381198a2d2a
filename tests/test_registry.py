from __future__ import annotations

import json

from click.testing import CliRunner

from cdmodels.cli import main


def test_info_reports_the_paper_count():
    result = CliRunner().invoke(main, ["info", "--model", "vae", "--config", "paper", "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["parameters"]["total"] == 7_107_523 and info["details"]["latent_shape"] == [32, 32]


def test_info_reads_a_toml_and_rejects_unknown_presets(tmp_path):
    (tmp_path / "tiny.toml").write_text("[model]\nencoder_widths = [8, 16]\ndecoder_points = 10\n")
    result = CliRunner().invoke(main, ["info", "--model", "vae", "--config", str(tmp_path / "tiny.toml")])
    assert result.exit_code == 0, result.output
    assert "| decoder_queries | 160 |" in result.output and "| total |" in result.output
    result = CliRunner().invoke(main, ["info", "--model", "vae", "--config", "huge"])
    assert result.exit_code != 0 and "choose one of paper, small, demo" in result.output
