from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdmodels.cli import main
from cdmodels.config import load_tables
from cdmodels.train import load_checkpoint
from cdmodels.vae.model import PRESETS
from cdmodels.vae.train import SCHEMA

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines" / "vae"


def test_train_vae_writes_a_run_folder(tiny_run):
    run = tiny_run / "run"
    saved = (run / "config.toml").read_text()
    assert f'root = "{tiny_run / "gt"}"' in saved and "decoder_points = 128" in saved
    epochs = [
        json.loads(line)
        for line in (run / "metrics.jsonl").read_text().splitlines()
        if json.loads(line)["type"] == "epoch"
    ]
    assert [e["epoch"] for e in epochs] == [0, 1]
    assert all(
        np.isfinite([e["val_chamfer_m2"], e["val_chamfer_sample_m2"], e["val_kl"]]).all()
        for e in epochs
    )
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["kind"] == "vae" and state["step"] == 4


def test_resume_refuses_a_changed_config(tiny_run):
    (tiny_run / "other.toml").write_text(
        (tiny_run / "tiny.toml").read_text().replace("lr = 1e-3", "lr = 2e-3")
    )
    result = CliRunner().invoke(
        main,
        [
            "train-vae",
            "--config",
            str(tiny_run / "other.toml"),
            "--out",
            str(tiny_run / "run"),
            "--resume",
            "--device",
            "cpu",
        ],
    )
    assert result.exit_code != 0 and "different config (train.lr)" in result.output


def test_resume_without_config_reads_the_runs_own(tiny_run):
    result = CliRunner().invoke(
        main, ["train-vae", "--out", str(tiny_run / "run"), "--resume", "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output
    assert "all 2 epochs are done already" in result.output


def test_a_bad_data_folder_leaves_no_run_folder(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(
        main,
        [
            "train-vae",
            "--config",
            str(PIPELINES / "paper.toml"),
            "--data",
            str(tmp_path / "nothing"),
            "--device",
            "cpu",
            "--out",
            str(out),
        ],
    )
    assert (
        result.exit_code != 0 and "the train split needs sequence folder(s) 00, 01" in result.output
    )
    assert not out.exists()


@pytest.mark.parametrize("name", ["paper", "small", "demo"])
def test_pipeline_files_hold_the_presets(name):
    tables = load_tables(SCHEMA, PIPELINES / f"{name}.toml")
    assert tables["model"] == PRESETS[name]


def test_the_cpu_config_validates_on_a_street_it_does_not_train_on():
    data = load_tables(SCHEMA, PIPELINES / "cpu.toml")["data"]
    assert data.train_sequences == ("00", "01", "02") and data.val_sequences == ("03",)
