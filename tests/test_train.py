from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn as nn
from torch.utils.data import Dataset

from cdmodels.data import DataConfig, collate_frames
from cdmodels.errors import TrainingDiverged
from cdmodels.train import Task, TrainConfig, WarmupCosine, fit, load_checkpoint, training_run


class NoisyPoints(Dataset):
    """24 items whose inputs are redrawn each epoch from (epoch, index), like the point datasets."""

    def __init__(self, size: int = 24):
        self.size = size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng([self.epoch, i])
        x = torch.from_numpy(rng.normal(size=(5, 3)).astype(np.float32))
        return {"x": x, "y": x @ torch.tensor([1.0, -2.0, 0.5]) + 0.3, "frame": i}


class NoisyLinear(nn.Module):
    """Draws from the global torch RNG in every forward pass, as the VAE's reparameterisation does."""

    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(3, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x + 0.05 * torch.randn_like(x)).squeeze(-1)


def squared_error(model, batch):
    error = (model(batch["x"]) - batch["y"]).square().mean()
    return error, {"mse": error.detach()}


def per_frame_error(model, batch):
    return {"mse": (model.linear(batch["x"]).squeeze(-1) - batch["y"]).square().mean(dim=1)}


def toy_task(loss=squared_error, **train) -> Task:
    torch.manual_seed(0)
    config = TrainConfig(**{"epochs": 4, "batch_size": 4, "lr": 0.05, "warmup_epochs": 1, "min_lr": 1e-3, **train})
    return Task(kind="toy", model=NoisyLinear(), train_set=NoisyPoints(), val_set=NoisyPoints(8),
                collate=collate_frames, loss=loss, validate=per_frame_error,
                tables={"data": DataConfig(num_workers=0), "train": config}, monitor="val_mse")


def run(task: Task, out, resume: bool = False) -> None:
    with training_run(task.kind, str(out), resume, "cpu") as (processes, folder):
        fit(task, folder, processes, resume)


def records(out, kind: str) -> list[dict]:
    lines = (out / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["type"] == kind]


class Interrupt(Exception):
    pass


def interrupted_at(step: int):
    calls = {"n": 0}

    def loss(model, batch):
        calls["n"] += 1
        if calls["n"] == step:
            raise Interrupt
        return squared_error(model, batch)

    return loss


def test_resume_continues_the_same_loss_curve(tmp_path):
    run(toy_task(checkpoint_every=4), tmp_path / "whole")
    # 6 steps an epoch; checkpoints at steps 4, 6 (epoch end), 8; killed during step 11.
    with pytest.raises(Interrupt):
        run(toy_task(loss=interrupted_at(11), checkpoint_every=4), tmp_path / "cut")
    assert load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["step"] == 8
    run(toy_task(checkpoint_every=4), tmp_path / "cut", resume=True)

    whole, cut = records(tmp_path / "whole", "step"), records(tmp_path / "cut", "step")
    assert [r["step"] for r in cut] == list(range(1, 25))
    assert [(r["loss"], r["lr"]) for r in cut] == [(r["loss"], r["lr"]) for r in whole]
    assert [r["val_mse"] for r in records(tmp_path / "cut", "epoch")] == [r["val_mse"] for r in records(tmp_path / "whole", "epoch")]
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert records(tmp_path / "whole", "step")[-1]["loss"] < records(tmp_path / "whole", "step")[0]["loss"]


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    def nan_at_step_9(model, batch, calls={"n": 0}):
        calls["n"] += 1
        loss, terms = squared_error(model, batch)
        return (loss * math.nan if calls["n"] == 9 else loss), terms

    with pytest.raises(TrainingDiverged, match=r"step 9 .*not finite.*last\.pt \(step 6\)"):
        run(toy_task(loss=nan_at_step_9), tmp_path / "run")
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)
    assert state["step"] == 6 and state["epoch"] == 1
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    assert max(r["step"] for r in records(tmp_path / "run", "step")) == 8


def test_checkpoint_loads_with_weights_only_and_holds_the_run(tmp_path):
    run(toy_task(epochs=2), tmp_path / "run")
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)
    assert {"config", "model", "optimizer", "scheduler", "scaler", "epoch", "step", "rng"} <= set(state)
    assert state["config"]["train"]["epochs"] == 2 and state["step"] == 12
    assert isinstance(state["rng"][0]["torch"], torch.Tensor)
    assert (tmp_path / "run" / "checkpoints" / "best.pt").is_file()
    assert "[train]" in (tmp_path / "run" / "config.toml").read_text()


def test_a_new_run_refuses_a_folder_that_holds_one(tmp_path):
    run(toy_task(epochs=1), tmp_path / "run")
    with pytest.raises(FileExistsError, match="--resume"):
        run(toy_task(epochs=1), tmp_path / "run")


def test_warmup_cosine_schedule():
    schedule = WarmupCosine(warmup_steps=10, total_steps=110, floor=0.01)
    assert schedule(0) == pytest.approx(0.1) and schedule(9) == pytest.approx(1.0)
    assert schedule(60) == pytest.approx(0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * 50 / 99)))
    assert schedule(109) == pytest.approx(0.01)
