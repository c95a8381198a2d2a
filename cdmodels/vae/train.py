"""Training the VAE: its config schema, loss and validation as a ``train.Task`` for the shared loop."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import torch
import torch.nn as nn

from cdmodels.nn.chamfer import chamfer_loss
from cdmodels.config import load_tables, tables_from_dict, tables_to_dict
from cdmodels.data import DataConfig, collate_frames, split_datasets
from cdmodels.train import Batch, Task, TrainConfig, fit, resume_tables, training_run
from cdmodels.vae.model import VAE, VAEConfig, kl_divergence, normalize, vae_loss

SCHEMA = {"model": VAEConfig, "data": DataConfig, "train": TrainConfig}


def training_loss(config: VAEConfig, model: nn.Module, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss of a batch of (B, N, 3) frames in metres, on their normalised coordinates."""
    normalized, _ = normalize(batch["points"])
    pred, mu, logvar = model(normalized)
    return vae_loss(config, pred, normalized, mu, logvar)


def validation_values(config: VAEConfig, model: VAE, batch: Batch) -> dict[str, torch.Tensor]:
    """Per frame: squared Chamfer in m^2 of the reconstruction through the posterior mean and through
    a sampled latent (the path the loss trains; the two differ where latent numbers collapsed to the
    prior), and the KL."""
    points = batch["points"]
    target = points.float()
    mu, logvar = model.encode(normalize(points)[0])
    return {
        "chamfer_m2": chamfer_loss(model.reconstruct(points), target, reduction="none"),
        "chamfer_sample_m2": chamfer_loss(model.reconstruct(points, sample=True), target, reduction="none"),
        "kl": kl_divergence(mu.float(), logvar.float(), config.kl_reduction),
    }


def vae_task(tables: dict) -> Task:
    torch.manual_seed(tables["train"].seed)  # the initial weights follow the seed
    model_config: VAEConfig = tables["model"]
    train_set, val_set = split_datasets(tables["data"])
    return Task(kind="vae", model=VAE(model_config), train_set=train_set, val_set=val_set, collate=collate_frames,
                loss=partial(training_loss, model_config), validate=partial(validation_values, model_config),
                tables=tables, monitor="val_chamfer_m2", num_workers=tables["data"].num_workers)


def with_data_root(tables: dict, data: str | None, deterministic: bool = False) -> dict:
    """``tables`` with the command line's --data (data.root) and --deterministic (train.deterministic)."""
    if data is None and not deterministic:
        return tables
    values = tables_to_dict(tables)
    if data is not None:
        values["data"]["root"] = str(data)
    if deterministic:
        values["train"]["deterministic"] = True
    return tables_from_dict(SCHEMA, values, "the command line")


def train_vae(config_path: str | Path | None, data: str | None = None, device: str = "auto",
              out: str | None = None, resume: bool = False, deterministic: bool = False) -> Path:
    """``cdmodels train-vae``: a new run from a config file, or ``resume`` the run in ``out`` (or runs/latest)."""
    given = with_data_root(load_tables(SCHEMA, config_path), data, deterministic) if config_path is not None else None
    if given is None and not resume:
        raise ValueError("train-vae: give --config FILE (for example pipelines/vae/paper.toml), or --resume")
    task = None if resume else vae_task(given)  # a new run checks its data before making its folder
    with training_run("vae", out, resume, device) as (processes, run):
        if resume:
            tables = resume_tables(run, SCHEMA, given) if given is not None else with_data_root(
                resume_tables(run, SCHEMA, None), data, deterministic)
            task = vae_task(tables)
        fit(task, run, processes, resume)
    return run
