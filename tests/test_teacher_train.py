from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from conftest import ground_wall_box

from cdmodels.cli import main
from cdmodels.config import load_tables
from cdmodels.errors import ConfigError
from cdmodels.teacher.model import Teacher, TeacherConfig
from cdmodels.teacher.train import SCHEMA, teacher_task
from cdmodels.train import (
    deterministic_algorithms,
    fit,
    load_checkpoint,
    training_run,
    with_overrides,
)

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


def tables_of(teacher_data, **changes):
    overrides = {
        "data.root": str(teacher_data / "gt"),
        "data.kitti_root": str(teacher_data / "kitti"),
        **changes,
    }
    return with_overrides(
        SCHEMA, load_tables(SCHEMA, teacher_data / "tiny.toml"), overrides, "test"
    )


class Interrupt(Exception):
    pass


def run(tables, out, resume=False, interrupt_at=None):
    task = teacher_task(tables, load_init=not resume)
    if interrupt_at is not None:
        calls, loss = {"n": 0}, task.loss

        def interrupted(model, batch):
            calls["n"] += 1
            if calls["n"] == interrupt_at:
                raise Interrupt
            return loss(model, batch)

        task.loss = interrupted
    with training_run("teacher", str(out), resume, "cpu") as (processes, folder):
        fit(task, folder, processes, resume)


def records(out, kind):
    lines = (out / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["type"] == kind]


def test_resume_continues_the_same_loss_curve(teacher_data, tmp_path):
    # 4 frames, batch 2: 2 steps an epoch, 3 epochs; a checkpoint after every step; killed during
    # step 4.
    # Half the frames use scan scaffolds, so both views and the mix draw are on the resumed path.
    tables = tables_of(
        teacher_data, **{"train.epochs": 3, "train.checkpoint_every": 1, "data.scaffold_mix": 0.5}
    )
    run(tables, tmp_path / "whole")
    with pytest.raises(Interrupt):
        run(tables, tmp_path / "cut", interrupt_at=4)
    assert load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["step"] == 3
    run(
        tables_of(
            teacher_data,
            **{
                "train.epochs": 3,
                "train.checkpoint_every": 1,
                "data.scaffold_mix": 0.5,
                "data.num_workers": 1,
            },
        ),
        tmp_path / "cut",
        resume=True,
    )
    whole, cut = records(tmp_path / "whole", "step"), records(tmp_path / "cut", "step")
    assert [r["step"] for r in cut] == list(range(1, 7))
    assert [(r["loss"], r["lr"], r["scan_scaffold_share"]) for r in cut] == [
        (r["loss"], r["lr"], r["scan_scaffold_share"]) for r in whole
    ]
    assert 0 < sum(r["scan_scaffold_share"] for r in whole) < 6
    epochs = records(tmp_path / "whole", "epoch")
    assert [
        (r["val_loss"], r["val_loss_scan"], r["val_chamfer_m2"])
        for r in records(tmp_path / "cut", "epoch")
    ] == [(r["val_loss"], r["val_loss_scan"], r["val_chamfer_m2"]) for r in epochs]
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_train_teacher_cli_writes_a_run_and_resumes_only_the_same_run(teacher_runs):
    run = teacher_runs / "runs" / "v2"
    saved = (run / "config.toml").read_text()
    assert (
        'variant = "v2"' in saved
        and f'kitti_root = "{teacher_runs / "kitti"}"' in saved
        and "[init]" in saved
    )
    epochs = records(run, "epoch")
    assert [e["epoch"] for e in epochs] == [0, 1] and all(
        e["val_loss"] > 0 and e["val_chamfer_m2"] > 0 for e in epochs
    )
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert (
        state["kind"] == "teacher"
        and state["step"] == 4
        and state["config"]["data"]["variant"] == "v2"
    )
    result = CliRunner().invoke(
        main, ["train-teacher", "--out", str(run), "--resume", "--device", "cpu"]
    )
    assert result.exit_code == 0 and "all 2 epochs are done already" in result.output
    resume = ["train-teacher", "--out", str(run), "--resume", "--device", "cpu"]
    result = CliRunner().invoke(main, [*resume, "--name", "v1"])
    assert result.exit_code != 0 and "different config (data.variant)" in result.output
    # the previous release's spelling sets the same key, with a notice
    result = CliRunner().invoke(main, [*resume, "--gt", "v1"])
    assert result.exit_code != 0 and "different config (data.variant)" in result.output
    assert "note: --gt is now --name" in result.output


def test_init_starts_from_a_checkpoints_weights_and_refuses_another_architecture(teacher_runs):
    ckpt = teacher_runs / "runs" / "v1" / "checkpoints" / "last.pt"
    task = teacher_task(
        tables_of(teacher_runs, **{"init.checkpoint": str(ckpt), "data.scaffold_mix": 0.5})
    )
    saved = load_checkpoint(ckpt)["model"]
    assert all(torch.equal(value, saved[key]) for key, value in task.model.state_dict().items())
    assert task.monitor == "val_loss_scan" and task.val_set.kinds == ("target", "scan")
    with pytest.raises(
        ConfigError, match=r"--init .*its model differs from this config's \(denoiser\.bottleneck\)"
    ):
        teacher_task(
            tables_of(teacher_runs, **{"init.checkpoint": str(ckpt), "denoiser.bottleneck": 64})
        )


def test_a_missing_root_leaves_no_run_folder(teacher_data, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(
        main,
        [
            "train-teacher",
            "--config",
            str(teacher_data / "tiny.toml"),
            "--name",
            "v2",
            "--data",
            str(teacher_data / "gt"),
            "--device",
            "cpu",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code != 0 and "no SemanticKITTI root: pass --root" in result.output
    assert not out.exists()


def test_a_sonata_run_without_the_package_says_what_to_install(teacher_data, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "sonata", None)  # import sonata now raises ImportError
    config = tmp_path / "sonata.toml"
    config.write_text(
        (teacher_data / "tiny.toml")
        .read_text()
        .replace(
            "[encoder]\n",
            f'[encoder]\nname = "sonata"\nsonata_checkpoint = "{tmp_path / "sonata.pth"}"\n',
        )
    )
    result = CliRunner().invoke(
        main,
        [
            "train-teacher",
            "--config",
            str(config),
            "--name",
            "v2",
            "--data",
            str(teacher_data / "gt"),
            "--root",
            str(teacher_data / "kitti"),
            "--device",
            "cpu",
            "--out",
            str(tmp_path / "run"),
        ],
    )
    assert result.exit_code != 0 and "needs your own install of Sonata" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "run").exists()


def cpu_teacher_gradients(tables) -> list[torch.Tensor]:
    """The gradients of one backward pass of the cpu.toml teacher on two synthetic frames of the
    run's point counts, under the run's deterministic setting."""
    torch.manual_seed(0)
    teacher = Teacher(TeacherConfig.from_tables(tables))
    scans = [torch.from_numpy(ground_wall_box(3000, seed=k)) for k in range(2)]
    targets = [torch.from_numpy(ground_wall_box(2000, seed=5 + k)) for k in range(2)]
    noise = [
        torch.randn(target.shape, generator=torch.Generator().manual_seed(k))
        for k, target in enumerate(targets)
    ]
    with deterministic_algorithms(tables["train"].deterministic):
        teacher(scans, targets, targets, noise, [100, 500])["loss"].backward()
    return [p.grad.clone() for p in teacher.parameters() if p.grad is not None]


def test_the_cpu_teacher_repeats_its_gradients_bit_for_bit_on_two_threads():
    # Without torch's deterministic algorithms the backward of the kNN gathers accumulates in
    # thread order on the CPU: two-thread runs of make cpu-teacher parted from their second step.
    for name in ("cpu", "cpu-mixed", "demo"):
        assert load_tables(SCHEMA, PIPELINES / "teacher" / f"{name}.toml")["train"].deterministic
    tables = load_tables(SCHEMA, PIPELINES / "teacher" / "cpu.toml")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        first, second = cpu_teacher_gradients(tables), cpu_teacher_gradients(tables)
    finally:
        torch.set_num_threads(threads)
    assert len(first) == len(second) > 0
    assert all(torch.equal(a, b) for a, b in zip(first, second))
