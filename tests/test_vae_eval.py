from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cdmodels.cli import main
from cdmodels.train import load_checkpoint


def test_eval_vae_prints_table_1_and_json(tiny_run):
    out = tiny_run / "table.json"
    result = CliRunner().invoke(main, ["eval-vae", "--ckpt", str(tiny_run / "run" / "checkpoints" / "last.pt"),
                                       "--data", str(tiny_run / "gt"), "--seq", "08", "--num-frames", "5",
                                       "--device", "cpu", "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "| Squared Chamfer Distance (CD) |" in result.output and "| Latent tokens | 4 × 4-d (16-d total) |" in result.output
    table = json.loads(out.read_text())
    assert table["frames"] == [0, 1] and table["decoded_points"] == 128 and table["latent_shape"] == [4, 4]
    assert table["squared_cd_mean_m2"] == pytest.approx(np.mean(table["squared_cd_per_frame_m2"]))
    assert np.isfinite([table["squared_cd_sampled_mean_m2"], table["squared_cd_other_latent_mean_m2"]]).all()
    assert table["parameters"] == sum(v.numel() for v in load_checkpoint(tiny_run / "run" / "checkpoints" / "last.pt")["model"].values())
    assert "CPU" in table["device"]


def test_eval_vae_names_a_missing_sequence(tiny_run):
    result = CliRunner().invoke(main, ["eval-vae", "--ckpt", str(tiny_run / "run" / "checkpoints" / "last.pt"),
                                       "--data", str(tiny_run / "gt"), "--seq", "05", "--device", "cpu"])
    assert result.exit_code != 0 and "05" in result.output and "Traceback" not in result.output
