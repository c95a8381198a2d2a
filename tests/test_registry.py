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
    result = CliRunner().invoke(
        main, ["info", "--model", "vae", "--config", str(tmp_path / "tiny.toml")]
    )
    assert result.exit_code == 0, result.output
    assert "| decoder_queries | 160 |" in result.output and "| total |" in result.output
    result = CliRunner().invoke(main, ["info", "--model", "vae", "--config", "huge"])
    assert result.exit_code != 0 and "choose one of paper, small, demo" in result.output


def test_load_model_dispatches_on_the_checkpoint_kind(tiny_run, teacher_runs):
    import pytest
    import torch

    from cdmodels.errors import ConfigError
    from cdmodels.registry import MODELS, load_model
    from cdmodels.teacher.model import Teacher
    from cdmodels.vae.model import VAE

    vae, tables, state = load_model(tiny_run / "run" / "checkpoints" / "last.pt")
    assert isinstance(vae, VAE) and state["kind"] == "vae" and not vae.training
    teacher, _, _ = load_model(teacher_runs / "runs" / "v1" / "checkpoints" / "last.pt")
    assert isinstance(teacher, Teacher)
    # each spec loads only its own kind: the teacher's loader refuses the VAE checkpoint by name
    with pytest.raises(ValueError, match="last.pt: a 'vae' checkpoint, not a teacher"):
        MODELS["teacher"].spec.load(tiny_run / "run" / "checkpoints" / "last.pt")
    odd = tiny_run / "odd.pt"
    torch.save({**state, "kind": "gan"}, odd)
    with pytest.raises(ConfigError, match="odd.pt: a checkpoint of kind 'gan'"):
        load_model(odd)
