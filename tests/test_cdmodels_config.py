from __future__ import annotations

import pytest

from cdmodels.config import load_tables, to_toml
from cdmodels.data import DataConfig
from cdmodels.errors import ConfigError
from cdmodels.train import TrainConfig
from cdmodels.vae.model import VAEConfig

SCHEMA = {"model": VAEConfig, "data": DataConfig, "train": TrainConfig}


def test_tables_fill_their_dataclasses_and_round_trip(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text(
        "[model]\nencoder_widths = [16, 32]\nbeta = 0\n[data]\nval_sequences = []\n[train]\nepochs "
        "= 30\n"
    )
    tables = load_tables(SCHEMA, path)
    assert tables["model"].encoder_widths == (16, 32) and tables["model"].beta == 0.0
    assert isinstance(tables["model"].beta, float)
    assert (
        tables["data"].val_sequences == ()
        and tables["data"].train_sequences == DataConfig().train_sequences
    )
    assert tables["train"] == TrainConfig(epochs=30)
    (tmp_path / "again.toml").write_text(to_toml(tables, "saved"))
    assert load_tables(SCHEMA, tmp_path / "again.toml") == tables


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "[model]\nbetta = 1.0\n",
            r"run\.toml: unknown key in \[model\] 'betta' \(did you mean 'beta'\?\)",
        ),
        ("[modle]\n", r"run\.toml: unknown table '\[modle\]'"),
        ("[train]\nepochs = 2.5\n", r"run\.toml: train\.epochs = 2\.5 must be an integer"),
        ("[train]\nepochs = true\n", r"train\.epochs = True must be an integer"),
        (
            '[model]\nencoder_widths = [16, "a"]\n',
            r"model\.encoder_widths\[1\] = 'a' must be an integer",
        ),
        ('[train]\nprecision = "fp8"\n', r"run\.toml: train\.precision = 'fp8'"),
        ("[train\n", r"run\.toml: not valid TOML"),
    ],
)
def test_errors_name_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_tables(SCHEMA, path)


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml: config file not found"):
        load_tables(SCHEMA, tmp_path / "nope.toml")
