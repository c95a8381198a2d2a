"""Training the diffusion teacher through the project's one loop (``cdmodels.train``).

A run's TOML holds the model's tables (``TeacherConfig``) plus ``[data]`` (``TeacherDataConfig``),
``[train]`` (``TrainConfig``) and ``[init]`` (weights to start from: the mixed-scaffold fine-tune).
The loss is the model's ``forward`` (eps-MSE, per frame averaged over the batch); validation, on
the fixed t and eps of each validation frame, logs ``val_loss`` (target scaffold) and, when the
training mixes scaffolds, ``val_loss_scan``, plus the squared Chamfer distance (m^2) of the one-step
x0 at t = 200 against the target, ``val_chamfer_m2`` (``val_chamfer_scan_m2``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from cdmodels.config import load_tables, tables_from_dict, tables_to_dict
from cdmodels.errors import CheckpointError, ConfigError
from cdmodels.nn.chamfer import chamfer_loss
from cdmodels.options import RunOptions
from cdmodels.teacher.data import TeacherDataConfig, collate_pairs, pair_splits
from cdmodels.teacher.model import MODEL_SCHEMA, PRESETS, Teacher, TeacherConfig
from cdmodels.train import (
    RESUME_MAY_DIFFER,
    Batch,
    Task,
    TrainConfig,
    build_from_checkpoint,
    load_checkpoint,
)


@dataclass(frozen=True)
class InitConfig:
    checkpoint: str = (
        ""  # a train-teacher checkpoint whose weights start this run (--init); "": random
    )


SCHEMA: dict[str, type] = {
    **MODEL_SCHEMA,
    "data": TeacherDataConfig,
    "train": TrainConfig,
    "init": InitConfig,
}
# What a resumed run may change: where the files are, how many readers, where the first weights came
# from.
MAY_DIFFER = (
    "data.root",
    "data.kitti_root",
    "data.num_workers",
    "init.checkpoint",
    *RESUME_MAY_DIFFER,
)
VIEW_NAMES = {"target": "", "scan": "_scan"}


def load_teacher_config(name_or_path: str | Path) -> TeacherConfig:
    """A preset by name (``paper``, ``demo``, ``small``) or the model tables of a TOML file."""
    if str(name_or_path) in PRESETS:
        return PRESETS[str(name_or_path)]
    path = Path(name_or_path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file, and not a preset ({', '.join(PRESETS)})")
    return TeacherConfig.from_tables(load_tables(SCHEMA, path))


def batch_views(batch: Batch, kind: str | None = None) -> dict[str, list[Any]]:
    """The model's arguments for one view of every frame (the only view when ``kind`` is None)."""
    views = [frame[kind] if kind else next(iter(frame.values())) for frame in batch["views"]]
    return {
        "scans": batch["scan"],
        **{key: [view[key] for view in views] for key in ("scaffold", "x0", "noise", "t")},
        "losses": [view.get("loss", "eps") for view in views],
    }


def _call(model: nn.Module, arguments: dict[str, list[Any]]) -> dict[str, Any]:
    return model(
        arguments["scans"],
        arguments["scaffold"],
        arguments["x0"],
        arguments["noise"],
        arguments["t"],
        arguments["losses"],
    )


def training_loss(model: nn.Module, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """eps-MSE of the batch through the (DDP-wrapped) model's forward; logs the share of scan
    scaffolds."""
    out = _call(model, batch_views(batch))
    scan_share = sum("scan" in frame for frame in batch["views"]) / len(batch["views"])
    return out["loss"], {"scan_scaffold_share": torch.tensor(scan_share, device=out["loss"].device)}


def validation_values(model: Teacher, batch: Batch) -> dict[str, torch.Tensor]:
    """Per frame and view: the loss at the frame's fixed t and eps, and the squared Chamfer distance
    (m^2) against the target of x0 predicted in one step at t = inference_t from the same eps."""
    values = {}
    for kind in batch["views"][0]:
        arguments = batch_views(batch, kind)
        values[f"loss{VIEW_NAMES[kind]}"] = _call(model, arguments)["frame_loss"]
        chamfers = []
        for scan, scaffold, noise, target in zip(
            arguments["scans"], arguments["scaffold"], arguments["noise"], batch["target"]
        ):
            x0 = model.predict(scan, scaffold, steps=1, noise=noise)
            chamfers.append(
                chamfer_loss(x0.float()[None], target.float()[None], reduction="none")[0]
            )
        values[f"chamfer{VIEW_NAMES[kind]}_m2"] = torch.stack(chamfers)
    return values


def initialise(model: Teacher, tables: dict[str, Any], path: str | Path) -> None:
    """Loads the weights of a train-teacher checkpoint into ``model``; its architecture must be this
    run's."""
    state = load_checkpoint(path)
    if state.get("kind") != "teacher":
        raise CheckpointError(
            f"{path}: a {state.get('kind')!r} checkpoint, not a teacher (train-teacher) checkpoint"
        )
    saved = state["config"]
    mine = tables_to_dict(tables)
    changed = [
        f"{table}.{key}"
        for table in ("encoder", "denoiser", "diffusion")
        for key in mine[table]
        if saved.get(table, {}).get(key) != mine[table][key]
    ]
    if changed:
        raise ConfigError(
            f"--init {path}: its model differs from this config's ({', '.join(changed)}); "
            "a fine-tune keeps the [encoder], [denoiser] and [diffusion] tables of the run it "
            "starts from"
        )
    model.load_state_dict(state["model"])


def teacher_task(
    tables: dict[str, Any], load_init: bool = True, allow_partial: bool = False
) -> Task:
    torch.manual_seed(tables["train"].seed)  # the initial weights follow the seed
    config = TeacherConfig.from_tables(tables)
    data: TeacherDataConfig = tables["data"]
    train_set, val_set = pair_splits(
        data, config, allow_partial
    )  # checks the data before anything is built
    model = Teacher(config)
    if load_init and tables["init"].checkpoint:
        initialise(model, tables, tables["init"].checkpoint)
    return Task(
        kind="teacher",
        model=model,
        train_set=train_set,
        val_set=val_set,
        collate=collate_pairs,
        loss=training_loss,
        validate=validation_values,
        tables=tables,
        monitor="val_loss_scan" if data.scaffold_mix > 0 else "val_loss",
        num_workers=data.num_workers,
    )


def load_teacher(
    ckpt: str | Path, options: RunOptions = RunOptions()
) -> tuple[Teacher, dict[str, Any], dict[str, Any]]:
    """The model of a train-teacher checkpoint (weights only, eval mode), its run's tables and the
    checkpoint.

    A checkpoint's config names no file that is loaded: where it selects the ``sonata`` encoder,
    its ``sonata_checkpoint`` is replaced by ``options.sonata_checkpoint`` (the one given on the
    command line), and refused without one."""
    state = load_checkpoint(ckpt)
    if state.get("kind") != "teacher":
        raise CheckpointError(
            f"{ckpt}: a {state.get('kind')!r} checkpoint, not a teacher (train-teacher) checkpoint"
        )
    config = state.get("config")
    encoder = config.get("encoder", {}) if isinstance(config, dict) else {}
    if isinstance(encoder, dict) and encoder.get("name") == "sonata":
        trusted = options.sonata_checkpoint
        if trusted is None:
            raise CheckpointError(
                f"{ckpt}: selects the sonata encoder with sonata_checkpoint = "
                f"{encoder.get('sonata_checkpoint')!r}; "
                "a file named by a checkpoint is never loaded: pass --sonata-checkpoint PATH (your "
                "own sonata.pth)"
            )
        config = {**config, "encoder": {**encoder, "sonata_checkpoint": trusted}}
    tables = tables_from_dict(SCHEMA, config, f"{ckpt} (config)")

    def make() -> Teacher:
        model = Teacher(TeacherConfig.from_tables(tables))
        model.load_state_dict(state["model"])
        return model

    return build_from_checkpoint(ckpt, state, make).eval(), tables, state
