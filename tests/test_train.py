from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch
import torch.nn as nn
from torch.utils.data import Dataset

from cdmodels.data import DataConfig, collate_frames
from cdmodels.errors import TrainingDiverged
from cdmodels.train import (
    Task,
    TrainConfig,
    WarmupCosine,
    fit,
    load_checkpoint,
    restore_scaler,
    training_run,
)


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
    """Draws from the global torch RNG in every forward pass, as the VAE's reparameterisation
    does."""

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
    config = TrainConfig(
        **{"epochs": 4, "batch_size": 4, "lr": 0.05, "warmup_epochs": 1, "min_lr": 1e-3, **train}
    )
    return Task(
        kind="toy",
        model=NoisyLinear(),
        train_set=NoisyPoints(),
        val_set=NoisyPoints(8),
        collate=collate_frames,
        loss=loss,
        validate=per_frame_error,
        tables={"data": DataConfig(num_workers=0), "train": config},
        monitor="val_mse",
    )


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
    assert [r["val_mse"] for r in records(tmp_path / "cut", "epoch")] == [
        r["val_mse"] for r in records(tmp_path / "whole", "epoch")
    ]
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (
        records(tmp_path / "whole", "step")[-1]["loss"]
        < records(tmp_path / "whole", "step")[0]["loss"]
    )


def read_curve(out) -> list[dict]:
    with open(out / "curves.csv", newline="") as file:
        return list(csv.DictReader(file))


def test_learning_curve_table_holds_the_logged_losses_and_continues_on_resume(tmp_path):
    run(toy_task(checkpoint_every=4), tmp_path / "whole")
    with pytest.raises(Interrupt):
        run(toy_task(loss=interrupted_at(11), checkpoint_every=4), tmp_path / "cut")
    first = read_curve(tmp_path / "cut")  # written at the end of epoch 1, before the cut in epoch 2
    assert [int(row["step"]) for row in first] == list(range(1, 7))
    run(toy_task(checkpoint_every=4), tmp_path / "cut", resume=True)

    for out in ("whole", "cut"):
        lines = (tmp_path / out / "metrics.jsonl").read_text().splitlines()
        logged = [json.loads(line) for line in lines]
        steps = [r for r in logged if r["type"] == "step"]
        epochs = {r["step"]: r for r in logged if r["type"] == "epoch"}
        curve = read_curve(tmp_path / out)
        assert (
            [int(row["step"]) for row in curve] == [r["step"] for r in steps] == list(range(1, 25))
        )
        for row, record in zip(curve, steps):
            assert (
                float(row["train_loss"]) == record["loss"]
                and float(row["train_mse"]) == record["mse"]
            )
            if record["step"] in epochs:
                assert float(row["val_mse"]) == epochs[record["step"]]["val_mse"]
            else:
                assert row["val_mse"] == ""
        assert sorted(epochs) == [6, 12, 18, 24]
    # the resumed run's curve is the uninterrupted one, step for step
    assert read_curve(tmp_path / "cut") == read_curve(tmp_path / "whole")


def test_learning_curve_png_is_drawn(tmp_path):
    from matplotlib.image import imread

    run(toy_task(epochs=2), tmp_path / "run")
    image = imread(tmp_path / "run" / "curves.png")
    assert image.shape[:2] == (400, 1000)
    rgb = image[..., :3]
    # The train loss in matplotlib's first colour (#1f77b4) on the left panel, the validation MSE in
    # the first colour of the right panel: each is drawn where it belongs, on a white background.
    first = np.array([0x1F, 0x77, 0xB4]) / 255
    near = np.abs(rgb - first).max(axis=2) < 0.05
    assert near[:, :500].sum() > 50 and near[:, 500:].sum() > 5
    assert (rgb.min(axis=2) > 0.98).mean() > 0.5  # mostly white: not a filled or black image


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
    assert {"config", "model", "optimizer", "scheduler", "scaler", "epoch", "step", "rng"} <= set(
        state
    )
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


# ----------------------------------------------------------------------------- non-finite gradients


class NanGradient(torch.autograd.Function):
    """Identity forward (the loss stays finite); NaN gradient backward."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return grad * math.nan


def nan_gradient_at(steps: set[int], seen: list | None = None):
    calls = {"n": 0}

    def loss(model, batch):
        calls["n"] += 1
        if seen is not None:
            seen.append({k: v.detach().clone() for k, v in model.state_dict().items()})
        prediction = model(batch["x"])
        if calls["n"] in steps:
            prediction = NanGradient.apply(prediction)
        error = (prediction - batch["y"]).square().mean()
        return error, {"mse": error.detach()}

    return loss


def test_a_nan_gradient_with_a_finite_loss_is_skipped_and_counted(tmp_path):
    seen: list = []
    run(toy_task(loss=nan_gradient_at({3}, seen), epochs=2), tmp_path / "nan")
    run(toy_task(epochs=2), tmp_path / "clean")
    steps, clean = records(tmp_path / "nan", "step"), records(tmp_path / "clean", "step")
    assert all(math.isfinite(r["loss"]) for r in steps)  # only the gradient was bad
    assert [r["skipped"] for r in steps[:4]] == [False, False, True, False]
    assert [r["skipped_steps"] for r in steps[:4]] == [0, 0, 1, 1]
    # The weights before step 3 are the weights after it: no optimiser step (nor weight decay) was
    # taken.
    assert all(torch.equal(seen[2][k], seen[3][k]) for k in seen[2])
    assert not all(
        torch.equal(seen[1][k], seen[2][k]) for k in seen[1]
    )  # control: other steps do move them
    # The scheduler did not step either: the nan run's lr lags the clean run's by one step from
    # there on.
    assert [r["lr"] for r in steps[:3]] == [r["lr"] for r in clean[:3]]
    assert [r["lr"] for r in steps[3:]] == [r["lr"] for r in clean[2:-1]]
    assert records(tmp_path / "nan", "epoch")[-1]["skipped_steps"] == 1
    state = load_checkpoint(tmp_path / "nan" / "checkpoints" / "last.pt")
    assert state["skipped_steps"] == 1 and all(
        torch.isfinite(v).all() for v in state["model"].values()
    )


def test_non_finite_gradients_in_a_row_stop_the_run_with_a_clear_message(tmp_path):
    with pytest.raises(
        TrainingDiverged,
        match=r"not finite in 3 steps in a row \(train.max_skipped_steps = 3\).*"
        r"last\.pt \(step 6\)",
    ):
        run(
            toy_task(loss=nan_gradient_at(set(range(8, 100))), max_skipped_steps=3),
            tmp_path / "run",
        )
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert state["step"] == 6 and all(torch.isfinite(v).all() for v in state["model"].values())


def test_no_checkpoint_is_written_with_non_finite_weights(tmp_path):
    calls = {"n": 0}

    def corrupting(
        model, batch
    ):  # a finite loss, then a weight turns NaN (as an overflowing update would)
        calls["n"] += 1
        loss, terms = squared_error(model, batch)
        if calls["n"] == 6:
            with torch.no_grad():
                model.linear.bias.fill_(math.nan)
        return loss, terms

    with pytest.raises(TrainingDiverged, match=r"linear.bias are not finite.*last\.pt \(step 4\)"):
        run(toy_task(loss=corrupting, checkpoint_every=4), tmp_path / "run")
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert state["step"] == 4 and all(torch.isfinite(v).all() for v in state["model"].values())
    assert not (tmp_path / "run" / "checkpoints" / "best.pt").exists()


# ----------------------------------------------------------------------------- devices and
# precisions


def test_a_cpu_checkpoint_resumes_under_an_fp16_grad_scaler(tmp_path):
    run(toy_task(epochs=1), tmp_path / "run")
    saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["scaler"]
    assert saved == {}  # a CPU run has no loss scale to save
    enabled = torch.amp.GradScaler(
        "cpu", enabled=True
    )  # what fp16 on CUDA builds; CPU torch allows it
    with pytest.raises(RuntimeError):
        enabled.load_state_dict(saved)  # what resuming did before
    assert "starts afresh" in restore_scaler(enabled, saved)
    assert enabled.get_scale() == 65536.0
    # A CUDA fp16 state: loaded by an fp16 scaler, ignored by a CPU / bf16 / fp32 one.
    fp16 = {
        "scale": 512.0,
        "growth_factor": 2.0,
        "backoff_factor": 0.5,
        "growth_interval": 2000,
        "_growth_tracker": 7,
    }
    assert restore_scaler(enabled, fp16) is None and enabled.get_scale() == 512.0
    assert restore_scaler(torch.amp.GradScaler("cpu", enabled=False), fp16) is None


def test_resume_may_change_the_precision(tmp_path):
    run(toy_task(epochs=2, precision="fp16"), tmp_path / "run")  # on the CPU fp16 trains in fp32
    from cdmodels.train import resume_tables

    schema = {"data": DataConfig, "train": TrainConfig}
    tables = resume_tables(
        tmp_path / "run",
        schema,
        {
            "data": DataConfig(num_workers=0),
            "train": TrainConfig(
                **{**vars(toy_task().tables["train"]), "epochs": 2, "precision": "bf16"}
            ),
        },
    )
    assert tables["train"].precision == "bf16"


def test_deterministic_runs_repeat_exactly_and_leave_torch_as_it_was(tmp_path):
    assert not torch.are_deterministic_algorithms_enabled()
    run(toy_task(epochs=2, deterministic=True), tmp_path / "a")
    assert not torch.are_deterministic_algorithms_enabled()
    run(toy_task(epochs=2, deterministic=True), tmp_path / "b")
    a = load_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert records(tmp_path / "a", "start")[0]["deterministic"] is True


CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def run_on(task: Task, out, device: str, resume: bool = False) -> None:
    with training_run(task.kind, str(out), resume, device) as (processes, folder):
        fit(task, folder, processes, resume)


@CUDA
@pytest.mark.parametrize("precision", ["fp16", "bf16", "fp32"])
def test_cuda_resumes_cpu_runs_and_cpu_resumes_cuda_runs(tmp_path, precision):
    run_on(toy_task(epochs=2, precision=precision), tmp_path / "a", "cpu")
    run_on(toy_task(epochs=3, precision=precision), tmp_path / "a", "cuda", resume=True)
    assert load_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt")["step"] == 18
    run_on(toy_task(epochs=2, precision=precision), tmp_path / "b", "cuda")
    run_on(toy_task(epochs=3, precision=precision), tmp_path / "b", "cpu", resume=True)
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["step"] == 18


def test_the_deterministic_flag_reaches_the_run(tiny_run, tmp_path):
    from click.testing import CliRunner

    from cdmodels.cli import main

    result = CliRunner().invoke(
        main,
        [
            "train-vae",
            "--config",
            str(tiny_run / "tiny.toml"),
            "--data",
            str(tiny_run / "gt"),
            "--device",
            "cpu",
            "--out",
            str(tmp_path / "run"),
            "--deterministic",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "deterministic: torch.use_deterministic_algorithms(True)" in result.output
    assert records(tmp_path / "run", "start")[0]["deterministic"] is True
    assert (
        load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["config"]["train"][
            "deterministic"
        ]
        is True
    )
    assert not torch.are_deterministic_algorithms_enabled()
