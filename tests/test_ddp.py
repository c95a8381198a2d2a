"""DistributedDataParallel on the CPU (gloo, 2 processes): the same training as one process with
twice the batch.

Two ranks with ``batch_size`` B/2 each take, step by step, the frames one rank takes with B (the
sampler deals a step's B frames out by rank), and DDP averages their gradients: the mean of two
half-batch means is the batch mean. So the weights must agree to float tolerance, with the same
number of steps and the same learning rate at each.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn as nn
from torch.utils.data import Dataset

from cdmodels.data import DataConfig, collate_frames
from cdmodels.train import Task, TrainConfig, fit, load_checkpoint, training_run

FRAMES, BATCH, EPOCHS = 16, 4, 2  # 4 steps an epoch either way


class Frames(Dataset):
    def __init__(self, size: int):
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


class Interrupt(Exception):
    pass


def task(batch_size: int, seen: list | None = None, stop_at: int | None = None) -> Task:
    torch.manual_seed(0)
    calls = {"n": 0}

    def loss(model, batch):
        calls["n"] += 1
        if calls["n"] == stop_at:
            raise Interrupt
        if seen is not None:
            seen.append(list(batch["frame"]))
        error = (model(batch["x"]).squeeze(-1) - batch["y"]).square().mean()
        return error, {"mse": error.detach()}

    def validate(model, batch):
        return {"mse": (model(batch["x"]).squeeze(-1) - batch["y"]).square().mean(dim=1)}

    config = TrainConfig(
        epochs=EPOCHS,
        batch_size=batch_size,
        lr=0.05,
        warmup_epochs=1,
        min_lr=1e-3,
        checkpoint_every=2,
    )
    return Task(
        kind="toy",
        model=nn.Linear(3, 1),
        train_set=Frames(FRAMES),
        val_set=Frames(6),
        collate=collate_frames,
        loss=loss,
        validate=validate,
        tables={"data": DataConfig(num_workers=0), "train": config},
        monitor="val_mse",
    )


def run(t: Task, out, resume: bool = False) -> None:
    with training_run(t.kind, str(out), resume, "cpu") as (processes, folder):
        fit(t, folder, processes, resume)


def rank_main(rank: int, folder: str, ports: list[int], phase: str) -> None:
    """One of the two ranks, one process group a pair of processes, as torchrun starts them: phase
    "whole" (a whole run), "cut" (a run killed in step 6) or "resume" (the killed run resumed).
    (Two process groups one after the other in the same processes hung in about one run in four.)"""
    torch.set_num_threads(1)
    os.environ.update(
        {
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "WORLD_SIZE": "2",
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(ports[0]),
        }
    )
    if phase == "whole":
        seen: list = []
        run(task(BATCH // 2, seen), f"{folder}/whole")
        with open(f"{folder}/frames_rank{rank}.json", "w") as file:
            json.dump(seen, file)
    elif phase == "cut":
        try:
            run(
                task(BATCH // 2, stop_at=6), f"{folder}/cut"
            )  # both ranks stop in step 6; last checkpoint: step 4
        except Interrupt:
            assert not dist.is_initialized()
    else:
        run(task(BATCH // 2), f"{folder}/cut", resume=True)


def free_ports(count: int) -> list[int]:
    """Ports for the three process groups' stores, taken below the kernel's ephemeral range: gloo's
    own
    connections get ephemeral ports, and one of them holding a store port (or its TIME_WAIT) left a
    rendezvous waiting for good in about one run in three when the ports came from bind(0)."""
    low = (
        int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
        if Path("/proc/sys/net/ipv4/ip_local_port_range").is_file()
        else 32768
    )
    rng = np.random.default_rng()
    ports: list[int] = []
    while len(ports) < count:
        port = int(rng.integers(max(1024, low - 12000), low))
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
        if port not in ports:
            ports.append(port)
    return ports


def run_two_ranks(folder, deadline_s: float = 90.0, tries: int = 3) -> None:
    """The three phases of the two ranks, each started again (on a fresh port) if it is not done by
    the deadline or a rank dies of a signal: gloo waits 30 minutes for a peer's rendezvous, and a
    gloo thread aborted a process at exit once in about twenty phases here; neither may hang or
    fail the suite. A rank that raises an error of its own fails the test."""
    import time

    for phase, dirs in (("whole", ("whole",)), ("cut", ("cut",)), ("resume", ())):
        for attempt in range(tries):
            context = mp.start_processes(
                rank_main,
                args=(str(folder), free_ports(1), phase),
                nprocs=2,
                join=False,
                start_method="spawn",
            )
            started = time.monotonic()
            try:
                while time.monotonic() - started < deadline_s:
                    if context.join(timeout=2):
                        break
                else:
                    raise TimeoutError(phase)
            except (TimeoutError, mp.ProcessExitedException):
                for process in context.processes:
                    process.kill()
                for name in dirs:
                    shutil.rmtree(Path(folder) / name, ignore_errors=True)
                continue
            break
        else:
            pytest.fail(
                f"the two gloo ranks ({phase}) did not finish within {deadline_s:.0f} s, {tries} "
                "times"
            )


def steps(out) -> list[dict]:
    return [
        r
        for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
        if r["type"] == "step"
    ]


@pytest.mark.skipif(not dist.is_gloo_available(), reason="torch without gloo")
def test_two_ranks_with_half_the_batch_train_as_one_rank_with_the_whole_batch(tmp_path):
    assert "WORLD_SIZE" not in os.environ
    seen_one: list = []
    run(task(BATCH, seen_one), tmp_path / "one")
    run_two_ranks(tmp_path)

    one = load_checkpoint(tmp_path / "one" / "checkpoints" / "last.pt")
    two = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.pt")
    assert one["step"] == two["step"] == EPOCHS * FRAMES // BATCH and two["world_size"] == 2
    for name in one["model"]:
        torch.testing.assert_close(two["model"][name], one["model"][name], rtol=1e-5, atol=1e-6)
    assert [r["lr"] for r in steps(tmp_path / "whole")] == pytest.approx(
        [r["lr"] for r in steps(tmp_path / "one")]
    )
    assert [r["loss"] for r in steps(tmp_path / "whole")] == pytest.approx(
        [r["loss"] for r in steps(tmp_path / "one")], rel=1e-5
    )
    # Each step, the two ranks took disjoint halves of the one-rank batch; each epoch covers every
    # frame.
    ranks = [json.loads((tmp_path / f"frames_rank{r}.json").read_text()) for r in range(2)]
    for step, (a, b) in enumerate(zip(*ranks)):
        assert not set(a) & set(b) and sorted(a + b) == sorted(seen_one[step])
    per_epoch = FRAMES // BATCH
    for epoch in range(EPOCHS):
        frames = [
            f
            for r in ranks
            for batch in r[epoch * per_epoch : (epoch + 1) * per_epoch]
            for f in batch
        ]
        assert sorted(frames) == list(range(FRAMES))
    # The 2-rank run killed in step 6 and resumed from its step-4 checkpoint ends where the whole
    # one did.
    cut = load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")
    assert cut["step"] == two["step"]
    for name in two["model"]:
        torch.testing.assert_close(cut["model"][name], two["model"][name], rtol=0, atol=0)
    assert [r["loss"] for r in steps(tmp_path / "cut")] == [
        r["loss"] for r in steps(tmp_path / "whole")
    ]
