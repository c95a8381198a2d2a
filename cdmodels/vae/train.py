"""Training the VAE: its config schema, loss and validation as a ``train.Task`` for the shared
loop."""

from __future__ import annotations

from functools import partial

import torch
import torch.nn as nn

from cdmodels.data import DataConfig, collate_frames, split_datasets
from cdmodels.nn.chamfer import chamfer_loss
from cdmodels.train import Batch, Task, TrainConfig
from cdmodels.vae.model import VAE, VAEConfig, kl_divergence, vae_loss

SCHEMA = {"model": VAEConfig, "data": DataConfig, "train": TrainConfig}


def _bare(model: nn.Module) -> VAE:
    """The VAE inside a DistributedDataParallel wrapper (for its normalisation, which has no
    weights)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def training_loss(
    config: VAEConfig, model: nn.Module, batch: Batch
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss of a batch of (B, N, 3) frames in metres, on their normalised coordinates."""
    normalized, _ = _bare(model).normalize(batch["points"])
    pred, mu, logvar = model(normalized)
    return vae_loss(config, pred, normalized, mu, logvar)


def validation_values(config: VAEConfig, model: VAE, batch: Batch) -> dict[str, torch.Tensor]:
    """Per frame: squared Chamfer in m^2 of the reconstruction through the posterior mean and
    through
    a sampled latent (the path the loss trains; the two differ where latent numbers collapsed to the
    prior), and the KL."""
    points = batch["points"]
    target = points.float()
    mu, logvar = model.encode(model.normalize(points)[0])
    return {
        "chamfer_m2": chamfer_loss(model.reconstruct(points), target, reduction="none"),
        "chamfer_sample_m2": chamfer_loss(
            model.reconstruct(points, sample=True), target, reduction="none"
        ),
        "kl": kl_divergence(mu.float(), logvar.float(), config.kl_reduction),
    }


def vae_task(tables: dict, new_run: bool = True, allow_partial: bool = False) -> Task:
    torch.manual_seed(tables["train"].seed)  # the initial weights follow the seed
    model_config: VAEConfig = tables["model"]
    train_set, val_set = split_datasets(tables["data"], allow_partial)
    return Task(
        kind="vae",
        model=VAE(model_config),
        train_set=train_set,
        val_set=val_set,
        collate=collate_frames,
        loss=partial(training_loss, model_config),
        validate=partial(validation_values, model_config),
        tables=tables,
        monitor="val_chamfer_m2",
        num_workers=tables["data"].num_workers,
    )
