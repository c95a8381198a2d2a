"""Shared fixtures: a tiny VAE trained for two epochs on synthetic shards, through the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from cdmodels.cli import main
from gtrefine.shards import shard_name, write_shard

TINY = """
[model]
encoder_widths = [16, 32]
num_tokens = 4
latent_dim = 4
ffn_hidden = 64
decoder_points = 128
decoder_blocks = 1
[data]
train_sequences = ["00"]
val_sequences = ["08"]
num_points = 256
num_workers = 0
[train]
epochs = 2
batch_size = 2
lr = 1e-3
warmup_epochs = 1
"""


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A folder with synthetic shards (gt/v2/00, gt/v2/08), tiny.toml and run/, a 2-epoch train-vae run of it."""
    tmp_path = tmp_path_factory.mktemp("vae")
    for seq, count in (("00", 4), ("08", 2)):
        rng = np.random.default_rng(int(seq))
        write_shard(tmp_path / "gt" / "v2" / seq / shard_name(0, count),
                    [(f, (rng.normal(size=(400, 3)) * [15, 8, 2]).astype(np.float32)) for f in range(count)])
    (tmp_path / "tiny.toml").write_text(TINY)
    result = CliRunner().invoke(main, ["train-vae", "--config", str(tmp_path / "tiny.toml"), "--data",
                                       str(tmp_path / "gt"), "--device", "cpu", "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    return tmp_path


