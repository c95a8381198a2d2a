"""One plain training loop for every model of the project (the VAE, the diffusion teacher).

A model plugs in through a ``Task``: the module, its datasets and collate function, a loss
function ``loss(model, batch) -> (loss, {name: value})`` and a validation function
``validate(model, batch) -> {name: per-frame values (B,)}``. ``TrainingRun(...).run()`` then runs
AdamW with a linear warm-up and a cosine decay to a floor, gradient clipping, autocast on CUDA
(bf16, or fp16 with a GradScaler), a tqdm bar, a JSONL metrics log and learning curves (and
TensorBoard when it is installed), validation each epoch and checkpoints that resume exactly, on
the same device or another (CPU and CUDA, any precision). Steps whose gradients are not finite are
skipped (no optimiser or scheduler step) and counted; ``max_skipped_steps`` of them in a row, a
non-finite loss, or non-finite weights at a checkpoint stop the run (``TrainingDiverged``) without
writing. ``deterministic`` runs under torch's deterministic algorithms. Launched by ``torchrun`` it
runs DistributedDataParallel with the same command (NCCL on CUDA, gloo on CPU); ``batch_size`` is
per process. Use::

    with training_run("vae", out, resume, device) as (processes, folder):
        TrainingRun(Task(...), folder, processes, resume).run()   # fit(...) says the same

Exact resume: the data order of an epoch comes from (seed, epoch) alone (the sampler's permutation,
the DataLoader's worker seeds, and the datasets' per-frame sampling), and the checkpoint holds the
torch, CUDA, numpy and Python RNG states of every rank, so a resumed run draws the same noise and
the same batches as an uninterrupted one.

Run folder: ``config.toml`` (the resolved config), ``metrics.jsonl`` (one JSON object a line:
``"type"`` is ``start``, ``step`` or ``epoch``), ``checkpoints/last.pt`` and ``checkpoints/best.pt``
(lowest validation value of ``task.monitor``), the learning curves ``curves.csv`` (train loss
per step and validation values per epoch, rewritten from the log at each epoch's end) and
``curves.png`` (drawn when the run finishes; ``cdmodels.curves``), and ``tensorboard/`` when
TensorBoard is installed.
"""

from __future__ import annotations

import io
import itertools
import json
import math
import os
import pickle
import random
import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler
from tqdm import tqdm

import cdmodels
from cdmodels.config import load_tables, save_toml, tables_from_dict, tables_to_dict
from cdmodels.curves import write_curves
from cdmodels.errors import CheckpointError, ConfigError, TrainingDiverged
from gtrefine.api import (
    OutputError,
    atomic_write_bytes,
    atomic_write_text,
    check_writable,
    json_text,
    open_no_follow,
    real_dir,
    refuse_link,
    refuse_links_inside,
)
from gtrefine.api import code_version as provenance_version

PRECISIONS = ("bf16", "fp16", "fp32")
# [train] keys a resumed run may change (another device or precision, determinism, the skip limit).
RESUME_MAY_DIFFER = ("train.precision", "train.deterministic", "train.max_skipped_steps")
CHECKPOINT_FORMAT = 1
RETRY_HINT = (
    'Lower train.lr, try precision = "bf16" or "fp32", or check the data, '
    "then continue with --resume."
)


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 100
    batch_size: int = (
        4  # per process; torchrun with P processes trains on P * batch_size frames a step
    )
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_epochs: int = 10  # linear warm-up from lr / warm-up steps to lr, then cosine to min_lr
    min_lr: float = 1e-6
    grad_clip: float = 1.0  # max global gradient norm; 0 turns clipping off
    precision: str = (
        "bf16"  # autocast on CUDA: bf16, fp16 (with a GradScaler) or fp32; CPU runs fp32
    )
    seed: int = 0
    checkpoint_every: int = (
        0  # steps between extra checkpoints inside an epoch; 0: at each epoch's end only
    )
    # Steps whose gradients are not finite are skipped (no optimiser or scheduler step) and counted;
    # this many in a row stop the run. fp16 skips a few at its start while the GradScaler finds its
    # scale.
    max_skipped_steps: int = 25
    deterministic: bool = (
        False  # torch's deterministic algorithms (slower on CUDA); --deterministic sets it
    )

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "max_skipped_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.{name} = {getattr(self, name)}: must be >= 1")
        for name in ("warmup_epochs", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ConfigError(f"train.{name} = {getattr(self, name)}: must be >= 0")
        if self.warmup_epochs > self.epochs:
            raise ConfigError(
                f"train.warmup_epochs = {self.warmup_epochs}: must not exceed train.epochs = "
                f"{self.epochs}"
            )
        if not self.lr > 0 or not 0 <= self.min_lr <= self.lr:
            raise ConfigError(
                f"train.lr = {self.lr}, train.min_lr = {self.min_lr}: need lr > 0 and 0 <= min_lr "
                "<= lr"
            )
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ConfigError("train.weight_decay and train.grad_clip must be >= 0")
        if self.precision not in PRECISIONS:
            raise ConfigError(
                f"train.precision = {self.precision!r}: choose one of {', '.join(PRECISIONS)}"
            )


Batch = dict[str, Any]


@dataclass
class Task:
    """What ``fit`` needs to know about a model. ``loss`` receives the model as ``fit`` wraps it
    (DistributedDataParallel under torchrun): call it, ``model(...)``, rather than its methods, so
    gradients are synchronised. ``validate`` receives the bare module and returns per-frame values;
    ``fit`` logs their means over the validation split as ``val_<name>``."""

    kind: str  # names the run folder: runs/<kind>-<timestamp>
    model: nn.Module
    train_set: Dataset
    val_set: Dataset | None
    collate: Callable[[list[Any]], Batch]
    loss: Callable[[nn.Module, Batch], tuple[torch.Tensor, dict[str, torch.Tensor]]]
    validate: Callable[[nn.Module, Batch], dict[str, torch.Tensor]] | None
    tables: dict[str, Any]  # the resolved config dataclasses; tables["train"] is the TrainConfig
    monitor: str | None = None  # a val_<name> key; lowest value is kept as checkpoints/best.pt
    num_workers: int = 0  # DataLoader worker processes


# ---------------------------------------------------------------------------------------------
# Learning-rate schedule


class WarmupCosine:
    """Factor of the base lr at a step: linear warm-up to 1, then a cosine to ``floor`` at the last
    step.

    A callable object (not a lambda) so that LambdaLR saves its fields in the scheduler state."""

    def __init__(self, warmup_steps: int, total_steps: int, floor: float):
        self.warmup_steps = warmup_steps
        self.total_steps = total_steps
        self.floor = floor

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        decay_steps = max(1, self.total_steps - 1 - self.warmup_steps)
        progress = min(1.0, (step - self.warmup_steps) / decay_steps)
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


# ---------------------------------------------------------------------------------------------
# Processes, devices and RNG states


@dataclass(frozen=True)
class Processes:
    rank: int
    world: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def resolve_device(name: str) -> torch.device:
    """``auto``, ``cpu`` or ``cuda``; under torchrun ``cuda`` means this process's local GPU."""
    if name not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"device {name!r}: choose auto, cpu or cuda")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                "device cuda: this torch build or machine has no CUDA GPU; use --device cpu"
            )
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return torch.device("cpu")


def start_processes(device_name: str) -> Processes:
    """One process, or the process group that torchrun started (its RANK / WORLD_SIZE variables)."""
    device = resolve_device(device_name)
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    return Processes(rank, world, device)


def rng_state(device: torch.device) -> dict[str, Any]:
    """Every RNG this process draws from, as tensors and plain values (loadable with
    weights_only=True)."""
    version, mt_state, gauss = random.getstate()
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": name,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {
            "version": version,
            "state": torch.tensor(mt_state, dtype=torch.int64),
            "gauss": gauss,
        },
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    numpy = state["numpy"]
    np.random.set_state(
        (
            numpy["name"],
            numpy["keys"].numpy().astype(np.uint32),
            numpy["pos"],
            numpy["has_gauss"],
            numpy["cached_gaussian"],
        )
    )
    python = state["python"]
    random.setstate(
        (python["version"], tuple(int(v) for v in python["state"].tolist()), python["gauss"])
    )
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def code_version() -> str:
    """cdmodels' version, plus the git commit when running from a checkout."""
    return provenance_version(cdmodels.__version__)


# ---------------------------------------------------------------------------------------------
# Data order


class EpochSampler(DistributedSampler):
    """DistributedSampler (permutation from seed + epoch, one share per rank, equal shares) that can
    start part-way into an epoch, for resuming from a checkpoint taken inside it."""

    def __init__(self, dataset: Dataset, processes: Processes, seed: int):
        super().__init__(
            dataset,
            num_replicas=processes.world,
            rank=processes.rank,
            shuffle=True,
            seed=seed,
            drop_last=True,
        )
        self.skip = 0

    def __iter__(self) -> Iterator[int]:
        return itertools.islice(super().__iter__(), self.skip, None)

    def __len__(self) -> int:
        return super().__len__() - self.skip


class ShardSampler(Sampler[int]):
    """Items rank, rank + world, ...: every validation item exactly once over all ranks."""

    def __init__(self, size: int, processes: Processes):
        self.indices = range(processes.rank, size, processes.world)

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def _loader(
    task: Task,
    dataset: Dataset,
    sampler: Sampler,
    batch_size: int,
    num_workers: int,
    epoch_seed: int,
    device: torch.device,
    drop_last: bool,
) -> DataLoader:
    # An own generator for the workers' base seed: the loader then draws nothing from the global
    # torch RNG.
    generator = torch.Generator().manual_seed(epoch_seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=task.collate,
        drop_last=drop_last,
        pin_memory=device.type == "cuda",
        generator=generator,
    )


def _set_epoch(dataset: Dataset | None, epoch: int) -> None:
    if dataset is not None and hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)


def to_device(value: Any, device: torch.device) -> Any:
    if isinstance(value, torch.Tensor):
        return value.to(device, non_blocking=True)
    if isinstance(value, dict):
        return {k: to_device(v, device) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_device(v, device) for v in value)
    return value


# ---------------------------------------------------------------------------------------------
# Run folder, log and checkpoints


def new_run_dir(kind: str, runs_root: str | Path = "runs") -> Path:
    """``runs/<kind>-<timestamp>``, with ``runs/latest`` pointing at it. ``runs/latest`` must be
    that
    link (or absent): anything else there is refused before the run folder is made."""
    root = real_dir(runs_root)
    latest = root / "latest"
    if os.path.lexists(latest) and not latest.is_symlink():
        raise OutputError(
            f"{latest}: not the link to the latest run that cdmodels keeps (a real file or "
            "folder is there); move it away, or pass --out RUN"
        )
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run = root / f"{kind}-{stamp}"
    for n in itertools.count(2):
        if not os.path.lexists(run):
            break
        run = root / f"{kind}-{stamp}-{n}"
    run = real_dir(root, run.name)
    tmp = root / f".latest.tmp{os.getpid()}"
    try:
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(run.name)
        os.replace(tmp, latest)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        run.rmdir()
        raise OutputError(
            f"{latest}: cannot point it at the new run ({error.strerror}); "
            "choose a writable runs folder or pass --out RUN"
        ) from None
    return run


def resolve_run_dir(
    out: str | None, kind: str, resume: bool, runs_root: str | Path = "runs"
) -> Path:
    """The run folder: ``out``, a fresh ``runs/<kind>-<timestamp>``, or when resuming
    ``runs/latest``."""
    if resume:
        run = Path(out) if out else Path(runs_root) / "latest"
        if not (run / "checkpoints" / "last.pt").is_file():
            raise FileNotFoundError(
                f"{run}: no checkpoints/last.pt to resume from; pass --out RUN of an earlier run"
            )
        return checked_run_dir(run.resolve())
    if out is None:
        return checked_run_dir(new_run_dir(kind, runs_root))
    run = Path(out)
    if (run / "checkpoints" / "last.pt").exists():
        raise FileExistsError(
            f"{run}: holds a run already; add --resume to continue it or choose another --out"
        )
    return checked_run_dir(real_dir(run))


RUN_FILES = ("metrics.jsonl", "config.toml", "checkpoints/last.pt", "checkpoints/best.pt")


def checked_run_dir(run: Path) -> Path:
    """``run`` once it is writable, its ``checkpoints/`` and ``tensorboard/`` are real folders where
    they
    exist, and none of the files a run writes is a link or a folder: found before any training, not
    after an epoch."""
    check_writable(run, "run folder")
    real_dir(run, "checkpoints", create=False)
    real_dir(run, "tensorboard", create=False)
    refuse_links_inside(run, "checkpoints", "tensorboard")
    for name in RUN_FILES:
        refuse_link(run / name)
    return run


def resume_tables(
    run: Path,
    schema: dict[str, type],
    given: dict[str, Any] | None,
    may_differ: tuple[str, ...] = ("data.root", "data.num_workers", *RESUME_MAY_DIFFER),
) -> dict[str, Any]:
    """The config a run was started with (its config.toml), with the ``may_differ`` keys taken from
    ``given``; any other difference between ``given`` and the saved config is an error."""
    saved = load_tables(schema, run / "config.toml")
    if given is None:
        return saved
    saved_dict, given_dict = tables_to_dict(saved), tables_to_dict(given)
    changed = [
        f"{t}.{k}"
        for t in saved_dict
        for k in saved_dict[t]
        if saved_dict[t][k] != given_dict[t][k]
    ]
    fixed = [key for key in changed if key not in may_differ]
    if fixed:
        raise ConfigError(
            f"{run / 'config.toml'}: --resume with a different config ({', '.join(fixed)}); "
            "resume without --config, or start a new run"
        )
    for key in may_differ:
        table, name = key.split(".")
        if table in saved_dict:
            saved_dict[table][name] = given_dict[table][name]
    return tables_from_dict(schema, saved_dict, str(run / "config.toml"))


class MetricsLog:
    """Appends JSON lines to metrics.jsonl (and scalars to TensorBoard when it is installed)."""

    def __init__(self, run: Path, resume_step: int | None):
        self.path = run / "metrics.jsonl"
        if resume_step is not None and self.path.exists():
            # Records past the checkpoint were made by the interrupted run; the resumed run redoes
            # them.
            kept = [
                line
                for line in self.path.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= resume_step
            ]
            atomic_write_text(self.path, "".join(line + "\n" for line in kept))
        self.file = os.fdopen(
            open_no_follow(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT), "a", buffering=1
        )
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            self.tensorboard = None
        else:
            self.tensorboard = SummaryWriter(str(run / "tensorboard"), purge_step=resume_step)

    def write(self, record: dict[str, Any]) -> None:
        self.file.write(json_text(record, None) + "\n")
        if self.tensorboard is not None and record["type"] in ("step", "epoch"):
            for key, value in record.items():
                if key not in ("type", "step", "epoch") and isinstance(value, (int, float)):
                    self.tensorboard.add_scalar(f"{record['type']}/{key}", value, record["step"])

    def close(self) -> None:
        self.file.close()
        if self.tensorboard is not None:
            self.tensorboard.close()


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Serialized in memory, then written atomically (``atomic_write_bytes``): an interrupted save
    leaves the previous checkpoint intact, and a full disk is one line naming the file, with no
    temporary file left behind."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def copy_checkpoint(source: Path, target: Path) -> None:
    atomic_write_bytes(target, source.read_bytes())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint of ``fit``, loaded as data only (``weights_only=True``: no code from the file
    runs).

    A file holding anything but tensors and plain values is refused, naming what it tried to load;
    the refusal never suggests loading it another way."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:  # weights-only loading met something that is not data
        found = re.search(r"(?:GLOBAL|global)[: ]+([\w.]+)", str(error))
        what = f" ({found.group(1)})" if found else ""
        raise CheckpointError(
            f"{path}: refused: the checkpoint holds Python objects{what} that are not "
            "tensors or plain values, which could run code; it is not a cdmodels checkpoint"
        ) from None
    except Exception as error:  # torch raises several types for truncated or foreign files
        first = str(error).strip().split(".")[0][:160]
        raise CheckpointError(
            f"{path}: not a readable cdmodels checkpoint, truncated or not a torch file "
            f"({type(error).__name__}: {first})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: not a cdmodels checkpoint (format {CHECKPOINT_FORMAT} expected)"
        )
    return state


def build_from_checkpoint(ckpt: str | Path, state: dict[str, Any], make: Any) -> Any:
    """``make()`` (the model of a checkpoint's config, with its weights loaded), where a config that
    does not fit its weights, or cannot be built, is a ``CheckpointError`` naming the file."""
    try:
        return make()
    except (RuntimeError, ValueError, TypeError, KeyError, OverflowError, MemoryError) as error:
        if isinstance(error, CheckpointError):
            raise
        first = (
            str(error).strip().splitlines()[0][:200] if str(error).strip() else type(error).__name__
        )
        raise CheckpointError(
            f"{ckpt}: its config does not match its weights or cannot be built ({first}); "
            "the checkpoint is damaged or was edited"
        ) from None


def _gather_rng(processes: Processes) -> list[dict[str, Any]]:
    state = rng_state(processes.device)
    if not processes.distributed:
        return [state]
    states: list[Any] = [None] * processes.world
    dist.all_gather_object(states, state)  # every state tensor lives on the CPU
    return states


# ---------------------------------------------------------------------------------------------
# Precision, determinism and the GradScaler across devices


DETERMINISTIC_NOTE = (
    "deterministic: torch.use_deterministic_algorithms(True), cuDNN autotuning off, "
    "CUBLAS_WORKSPACE_CONFIG=:4096:8. "
    "On CUDA, index_add, scatter_add_ and the backward of indexing then run as sorted, serialised "
    "kernels "
    "(slower; an op with no deterministic kernel stops the run at its first use). On the CPU with "
    "2 or more threads, the backward of indexing (the teacher's kNN gathers) then accumulates in "
    "a fixed order too."
)


@contextmanager
def deterministic_algorithms(enabled: bool) -> Iterator[None]:
    """Inside, torch uses deterministic algorithms only (when ``enabled``); the previous setting
    returns after."""
    if not enabled:
        yield
        return
    previous = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
        torch.backends.cudnn.deterministic,
        torch.backends.cudnn.benchmark,
    )
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # read when cuBLAS makes its handle
    torch.use_deterministic_algorithms(True)
    torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = (
            previous[2],
            previous[3],
        )


def restore_scaler(scaler: torch.amp.GradScaler, state: dict[str, Any]) -> str | None:
    """Loads a saved GradScaler state where it applies; returns a note when it cannot.

    A run without fp16 on CUDA (a CPU run, bf16, fp32) saves an empty state; resumed under fp16
    the scaler starts from its initial scale. A saved scale resumed without fp16 is not needed."""
    if not scaler.is_enabled():
        return None
    if not state:
        return (
            "the checkpoint holds no GradScaler state (saved without fp16 on CUDA): the loss "
            "scale starts afresh"
        )
    scaler.load_state_dict(state)
    return None


def gradient_norm(params: list[torch.nn.Parameter], clip: float) -> float:
    """The global gradient norm (inf or NaN when a gradient is not finite); clipped to ``clip`` when
    > 0."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return 0.0
    if clip > 0:
        return float(torch.nn.utils.clip_grad_norm_(params, clip))
    return float(
        torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.float()) for g in grads]))
    )


def non_finite_tensors(state: dict[str, torch.Tensor]) -> list[str]:
    return [
        name
        for name, value in state.items()
        if isinstance(value, torch.Tensor)
        and value.is_floating_point()
        and not torch.isfinite(value).all()
    ]


# ---------------------------------------------------------------------------------------------
# The loop


def _autocast(device: torch.device, precision: str):
    if device.type != "cuda" or precision == "fp32":
        return nullcontext()
    return torch.autocast("cuda", dtype=torch.bfloat16 if precision == "bf16" else torch.float16)


def _mean_over_ranks(values: torch.Tensor, processes: Processes) -> torch.Tensor:
    if processes.distributed:
        dist.all_reduce(values)
        values /= processes.world
    return values


@torch.no_grad()
def validate(
    task: Task, model: nn.Module, loader: DataLoader, processes: Processes, precision: str
) -> dict[str, float]:
    """Means of the task's per-frame validation values over the whole split (all ranks together)."""
    model.eval()
    sums: dict[str, torch.Tensor] = {}
    count = torch.zeros((), dtype=torch.float64, device=processes.device)
    for batch in loader:
        batch = to_device(batch, processes.device)
        with _autocast(processes.device, precision):
            values = task.validate(model, batch)
        for name, value in values.items():
            sums[name] = sums.get(name, 0) + value.detach().double().sum()
        count += len(next(iter(values.values())))
    model.train()
    names = sorted(sums)
    totals = torch.stack([sums[n] for n in names] + [count]) if names else count.reshape(1)
    if processes.distributed:
        dist.all_reduce(totals)
    return {f"val_{name}": float(totals[i] / totals[-1]) for i, name in enumerate(names)}


@contextmanager
def training_run(
    kind: str, out: str | None, resume: bool, device: str = "auto", runs_root: str | Path = "runs"
) -> Iterator[tuple[Processes, Path]]:
    """Starts the process(es) and agrees on one run folder (chosen by rank 0); ends the process
    group after."""
    processes = start_processes(device)
    try:
        yield processes, _agreed_run_dir(processes, out, kind, resume, runs_root)
    finally:
        if processes.distributed:
            dist.destroy_process_group()


def _agreed_run_dir(
    processes: Processes, out: str | None, kind: str, resume: bool, runs_root: str | Path
) -> Path:
    if not processes.distributed:
        return resolve_run_dir(out, kind, resume, runs_root)
    choice: list[Any] = [None]
    if processes.is_main:
        try:
            choice = [resolve_run_dir(out, kind, resume, runs_root)]
        except (OSError, ValueError) as error:
            dist.broadcast_object_list([f"{type(error).__name__}: {error}"], src=0)
            raise
    dist.broadcast_object_list(choice, src=0)
    if isinstance(choice[0], str):
        raise RuntimeError(f"rank 0 could not open the run folder: {choice[0]}")
    return choice[0]


def fit(task: Task, run: Path, processes: Processes, resume: bool = False) -> None:
    """Trains ``task.model`` into the folder ``run``; with ``resume`` continues exactly from its
    last checkpoint."""
    TrainingRun(task, run, processes, resume).run()


class TrainingRun:
    """One training of a ``Task`` in a run folder by ``processes``, new or resumed; ``run()`` lists
    its steps.

    The run's state (weights, optimiser, position, best value, skip counts) lives on the object, so
    that each step is a method of a few lines and a checkpoint is the object's fields written
    out."""

    def __init__(self, task: Task, folder: Path, processes: Processes, resume: bool = False):
        self.task, self.folder, self.processes, self.resume = task, folder, processes, resume
        self.config: TrainConfig = task.tables["train"]
        self.device = processes.device
        self.precision = self.config.precision if self.device.type == "cuda" else "fp32"
        self.last_path = folder / "checkpoints" / "last.pt"
        # best.pt: a copy of last.pt at the best validation value
        self.best_path = folder / "checkpoints" / "best.pt"
        self.epoch, self.step_in_epoch, self.step, self.best = 0, 0, 0, math.inf
        self.epoch_loss = [0.0, 0]
        self.skipped, self.skipped_in_a_row = 0, 0
        self.saved_step: int | None = None
        self.log: MetricsLog | None = None

    def run(self) -> None:
        with deterministic_algorithms(self.config.deterministic):
            seed_everything(self.config.seed + self.processes.rank)
            self.build_model()
            self.plan_epochs()
            notes = self.restore() if self.resume else []
            self.start_log(notes)
            try:
                while self.epoch < self.config.epochs:
                    self.train_epoch()
                    self.end_epoch()
            finally:
                if self.log is not None:
                    self.log.close()
            self.finish()

    # ----------------------------------------------------------------------------- set-up

    def build_model(self) -> None:
        """The model on its device (wrapped in DDP under torchrun), its optimiser and GradScaler."""
        device = self.device
        self.model = self.task.model.to(device)
        self.trained = self.model
        if self.processes.distributed:
            ids = [device.index] if device.type == "cuda" else None
            self.trained = DistributedDataParallel(self.model, device_ids=ids)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=self.config.lr, weight_decay=self.config.weight_decay
        )
        fp16 = device.type == "cuda" and self.config.precision == "fp16"
        self.scaler = torch.amp.GradScaler("cuda", enabled=fp16)
        self.params = list(self.model.parameters())

    def plan_epochs(self) -> None:
        """The sampler, the number of steps an epoch and the learning-rate schedule over the run."""
        config = self.config
        self.sampler = EpochSampler(self.task.train_set, self.processes, config.seed)
        self.steps_per_epoch = len(self.sampler) // config.batch_size
        if self.steps_per_epoch == 0:
            raise ValueError(
                f"the train split has {len(self.task.train_set)} frames: too few for one batch "
                f"of {config.batch_size} on each of {self.processes.world} process(es); "
                "lower train.batch_size"
            )
        total_steps = config.epochs * self.steps_per_epoch
        schedule = WarmupCosine(
            config.warmup_epochs * self.steps_per_epoch, total_steps, config.min_lr / config.lr
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, schedule)

    def restore(self) -> list[str]:
        """Weights, optimiser, schedule, position and RNG states of ``last.pt``; returns notes."""
        state = load_checkpoint(self.last_path)
        if state["kind"] != self.task.kind:
            raise ValueError(
                f"{self.last_path}: a {state['kind']} checkpoint, not {self.task.kind}"
            )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        note = restore_scaler(self.scaler, state["scaler"])
        self.epoch, self.step_in_epoch = state["epoch"], state["step_in_epoch"]
        self.step, self.best = state["step"], state["best"]
        self.epoch_loss = list(state["epoch_loss"])
        self.skipped = int(state.get("skipped_steps", 0))
        self.saved_step = self.step
        self.restore_rng(state["rng"])
        return [f"{self.last_path}: {note}"] if note else []

    def restore_rng(self, states: list[dict[str, Any]]) -> None:
        rank, seed = self.processes.rank, self.config.seed
        if len(states) != self.processes.world:
            # another number of processes: the data order still holds, the noise stream cannot
            seed_everything(seed + rank + self.step)
            return
        set_rng_state(states[rank], self.device)
        if self.device.type == "cuda" and "cuda" not in states[rank]:  # saved on the CPU
            torch.cuda.manual_seed(seed + rank + self.step)

    def start_log(self, notes: list[str]) -> None:
        """Rank 0 saves the config and opens the metrics log with a ``start`` record."""
        if not self.processes.is_main:
            return
        task, config = self.task, self.config
        notes = ([DETERMINISTIC_NOTE] if config.deterministic else []) + notes
        self.log = MetricsLog(self.folder, self.step if self.resume else None)
        save_toml(
            self.folder / "config.toml",
            task.tables,
            f"cdmodels {task.kind} run; resume: --out {self.folder} --resume",
        )
        self.log.write(
            {
                "type": "start",
                "step": self.step,
                "epoch": self.epoch,
                "resumed": self.resume,
                "time": time.time(),
                "device": str(self.device),
                "precision": self.precision,
                "world_size": self.processes.world,
                "torch": torch.__version__,
                "deterministic": config.deterministic,
                "code_version": code_version(),
                "parameters": sum(p.numel() for p in self.model.parameters()),
                "train_frames": len(task.train_set),
                "val_frames": len(task.val_set) if task.val_set is not None else 0,
            }
        )
        for note in notes:
            tqdm.write(note)
        if self.epoch >= config.epochs:
            tqdm.write(
                f"{self.folder}: all {config.epochs} epochs are done already; nothing to resume"
            )
        self.started = time.time()

    # ----------------------------------------------------------------------------- the loop

    def train_epoch(self) -> None:
        """The rest of the current epoch, one batch a step, from where the run stands in it."""
        config, epoch = self.config, self.epoch
        self.sampler.set_epoch(epoch)
        self.sampler.skip = self.step_in_epoch * config.batch_size
        _set_epoch(self.task.train_set, epoch)
        loader = _loader(
            self.task,
            self.task.train_set,
            self.sampler,
            config.batch_size,
            self.task.num_workers,
            config.seed * 100003 + epoch,
            self.device,
            drop_last=True,
        )
        self.bar = tqdm(
            total=self.steps_per_epoch,
            initial=self.step_in_epoch,
            desc=f"{self.task.kind} epoch {epoch + 1}/{config.epochs}",
            unit="step",
            disable=not self.processes.is_main,
            dynamic_ncols=True,
        )
        for batch in loader:
            self.train_step(to_device(batch, self.device))
            every = config.checkpoint_every
            if every and self.step % every == 0 and self.step_in_epoch < self.steps_per_epoch:
                self.checkpoint()
        self.bar.close()

    def train_step(self, batch: Batch) -> None:
        """Loss, backward, clipping and an optimiser step (skipped on non-finite gradients)."""
        with _autocast(self.device, self.precision):
            loss, terms = self.task.loss(self.trained, batch)
        values = torch.stack([loss.detach().float()] + [t.float() for t in terms.values()])
        logged = _mean_over_ranks(values, self.processes).tolist()
        if not all(math.isfinite(v) for v in logged):
            raise TrainingDiverged(
                f"step {self.step + 1} (epoch {self.epoch + 1}): the loss is {logged[0]} "
                "and its terms "
                f"{dict(zip(terms, logged[1:]))}: not finite, so the run stopped without saving. "
                f"Last good checkpoint: {self.last_good()}. {RETRY_HINT}"
            )
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)  # a no-op without fp16; records the scaler's inf check
        # Gradients are averaged over ranks by now: every rank takes the same branch.
        grad_norm = gradient_norm(self.params, self.config.grad_clip)
        lr = self.optimizer.param_groups[0]["lr"]
        finite = self.optimizer_step(grad_norm)
        self.step += 1
        self.step_in_epoch += 1
        self.epoch_loss[0] += logged[0]
        self.epoch_loss[1] += 1
        self.log_step(lr, logged, list(terms), grad_norm if finite else None)
        self.bar.update(1)

    def optimizer_step(self, grad_norm: float) -> bool:
        """Steps the optimiser and schedule where ``grad_norm`` is finite; else counts a skip."""
        finite = math.isfinite(grad_norm)
        if finite:
            self.scaler.step(self.optimizer)
            self.scheduler.step()
            self.skipped_in_a_row = 0
        else:  # no optimiser step, no scheduler step; the GradScaler lowers its scale
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped, self.skipped_in_a_row = self.skipped + 1, self.skipped_in_a_row + 1
        self.scaler.update()
        limit = self.config.max_skipped_steps
        if self.skipped_in_a_row >= limit:
            raise TrainingDiverged(
                f"step {self.step + 1} (epoch {self.epoch + 1}): the gradients were not finite in "
                f"{self.skipped_in_a_row} steps in a row (train.max_skipped_steps = {limit}), "
                "so the run "
                f"stopped without saving. Last good checkpoint: {self.last_good()}. {RETRY_HINT}"
            )
        return finite

    def log_step(
        self, lr: float, logged: list[float], names: list[str], grad_norm: float | None
    ) -> None:
        """A ``step`` record (``grad_norm`` None: the step was skipped) and the bar's postfix."""
        if not self.processes.is_main:
            return
        record = {
            "type": "step",
            "step": self.step,
            "epoch": self.epoch,
            "lr": lr,
            "loss": logged[0],
            **dict(zip(names, logged[1:])),
            "skipped": grad_norm is None,
            "skipped_steps": self.skipped,
            "seconds": round(time.time() - self.started, 3),
        }
        if self.config.grad_clip > 0 or grad_norm is None:
            record["grad_norm"] = grad_norm  # JSON has no NaN: None for a skipped step
        self.log.write(record)
        self.bar.set_postfix(loss=f"{logged[0]:.4g}", lr=f"{lr:.2e}", refresh=False)

    def end_epoch(self) -> None:
        """Validation, the ``epoch`` record, the checkpoint and, when it improved, best.pt."""
        record = {
            "type": "epoch",
            "step": self.step,
            "epoch": self.epoch,
            "train_loss": self.epoch_loss[0] / max(1, self.epoch_loss[1]),
            "skipped_steps": self.skipped,
        }
        record.update(self.validate())
        monitor = self.task.monitor
        improved = monitor is not None and monitor in record and record[monitor] < self.best
        if improved:
            self.best = record[monitor]
        if (
            self.processes.is_main
        ):  # logged before the checkpoint: a crash in between redoes the epoch
            self.log.write({**record, "seconds": round(time.time() - self.started, 3)})
            tqdm.write(
                " ".join(
                    f"{k}={v:.5g}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in record.items()
                    if k != "type"
                )
            )
        self.epoch, self.step_in_epoch, self.epoch_loss = self.epoch + 1, 0, [0.0, 0]
        self.checkpoint()
        if improved and self.processes.is_main:
            copy_checkpoint(self.last_path, self.best_path)
        if self.processes.is_main:
            write_curves(self.folder)

    def validate(self) -> dict[str, float]:
        task = self.task
        if task.val_set is None or task.validate is None:
            return {}
        sampler = ShardSampler(len(task.val_set), self.processes)
        loader = _loader(
            task,
            task.val_set,
            sampler,
            self.config.batch_size,
            task.num_workers,
            self.config.seed,
            self.device,
            drop_last=False,
        )
        return validate(task, self.model, loader, self.processes, self.precision)

    # ----------------------------------------------------------------------------- checkpoints

    def checkpoint(self) -> None:
        """last.pt from the run's fields: every rank takes part (RNG states), rank 0 writes."""
        self.guard_weights(str(self.last_path))  # the same weights on every rank: all stop or none
        rngs = _gather_rng(self.processes)
        if self.processes.is_main:
            save_checkpoint(
                self.last_path,
                {
                    "format": CHECKPOINT_FORMAT,
                    "kind": self.task.kind,
                    "config": tables_to_dict(self.task.tables),
                    "model": self.model.state_dict(),
                    "optimizer": self.optimizer.state_dict(),
                    "scheduler": self.scheduler.state_dict(),
                    "scaler": self.scaler.state_dict(),
                    "epoch": self.epoch,
                    "step_in_epoch": self.step_in_epoch,
                    "step": self.step,
                    "best": self.best,
                    "epoch_loss": self.epoch_loss,
                    "rng": rngs,
                    "world_size": self.processes.world,
                    "skipped_steps": self.skipped,
                },
            )
        self.saved_step = self.step

    def guard_weights(self, what: str) -> None:
        """Nothing non-finite is ever written: the run stops instead, its last good checkpoint
        kept."""
        bad = non_finite_tensors(self.model.state_dict())
        if bad:
            more = " ..." if len(bad) > 5 else ""
            raise TrainingDiverged(
                f"step {self.step} (epoch {self.epoch + 1}): the weights "
                f"{', '.join(bad[:5])}{more} are "
                f"not finite, so {what} was not written. Last good checkpoint: {self.last_good()}. "
                "Lower train.lr or check the data, then --resume."
            )

    def last_good(self) -> str:
        return (
            f"{self.last_path} (step {self.saved_step})"
            if self.saved_step is not None
            else "none yet"
        )

    def finish(self) -> None:
        """The learning curves (table and plot) and the run folder's name."""
        if self.processes.is_main:
            write_curves(self.folder, f"cdmodels {self.task.kind}: {self.folder.name}")
            tqdm.write(f"run folder: {self.folder}")


@dataclass(frozen=True)
class ModelSpec:
    """What the generic machinery needs of a model: its config tables, how to build its training
    task
    (``task(tables, new_run)``), which settings may change on ``--resume``, and how to load its
    checkpoints (``load(ckpt) -> (model in eval mode, tables, checkpoint)``). ``cdmodels.registry``
    lists the models; a new one is one module with its spec and a preset TOML."""

    kind: str
    schema: dict[str, type]
    task: Callable[[dict[str, Any], bool], Task]
    load: Callable[[str | Path], tuple[nn.Module, dict[str, Any], dict[str, Any]]]
    may_differ: tuple[str, ...] = ("data.root", "data.num_workers", *RESUME_MAY_DIFFER)


def with_overrides(
    schema: dict[str, type], tables: dict[str, Any], overrides: dict[str, Any], source: str
) -> dict[str, Any]:
    """``tables`` with ``{"table.key": value}`` changes (None: left as is), validated again."""
    values = tables_to_dict(tables)
    for key, value in overrides.items():
        if value is not None:
            table, name = key.split(".")
            values[table][name] = value
    return tables_from_dict(schema, values, source)


def train_model(
    spec: ModelSpec,
    config_path: str | Path | None,
    overrides: dict[str, Any] | None = None,
    device: str = "auto",
    out: str | None = None,
    resume: bool = False,
    allow_partial: bool = False,
) -> Path:
    """A new run of ``spec``'s model from a config file (with command-line ``overrides``), or
    ``resume`` the run in ``out`` (or runs/latest); returns the run folder. ``allow_partial`` reads
    gtrefine builds whose manifest is not complete."""
    overrides = overrides or {}
    given = (
        with_overrides(
            spec.schema, load_tables(spec.schema, config_path), overrides, "the command line"
        )
        if config_path
        else None
    )
    if given is None and not resume:
        raise ConfigError(
            f"train-{spec.kind}: give --config FILE (for example "
            f"pipelines/{spec.kind}/paper.toml), or --resume"
        )
    task = (
        None if resume else spec.task(given, True, allow_partial)
    )  # a new run checks its data first
    with training_run(spec.kind, out, resume, device) as (processes, run):
        if resume:
            if given is None:
                given = with_overrides(
                    spec.schema,
                    resume_tables(run, spec.schema, None),
                    overrides,
                    "the command line",
                )
            task = spec.task(
                resume_tables(run, spec.schema, given, spec.may_differ), False, allow_partial
            )
        fit(task, run, processes, resume)
    return run
