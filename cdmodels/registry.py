"""``cdmodels info``: parameter counts by part and the shapes of a model configuration, without building it.

``MODELS`` maps a model name to how it is described: ``report(config)`` takes a preset name or a TOML
path and returns a JSON-able dict (``model``, ``config``, ``parameters`` by part ending in ``total``
for the VAE, ...), ``text(report)`` renders it as a table.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cdmodels.teacher import model as teacher
from cdmodels.vae import model as vae
from cdmodels.config import load_tables
from cdmodels.teacher.train import load_teacher_config
from cdmodels.vae.train import SCHEMA as VAE_SCHEMA


def vae_report(config: str) -> dict[str, Any]:
    if config in vae.PRESETS or not config.endswith(".toml"):
        model_config = vae.preset(config)
    else:
        model_config = load_tables(VAE_SCHEMA, Path(config))["model"]
    tokens, dims = model_config.latent_shape
    return {
        "model": "vae",
        "config": config,
        "parameters": vae.parameter_counts(model_config),
        "details": {
            "latent_shape": [tokens, dims],
            "latent_numbers": tokens * dims,
            "decoded_points": model_config.decoder_points,
            "width": model_config.width,
        },
    }


def vae_text(report: dict[str, Any]) -> str:
    lines = [f"vae ({report['config']})", "", "| Part | Parameters |", "|---|---:|"]
    lines += [f"| {part} | {count:,} |" for part, count in report["parameters"].items()]
    lines += [""] + [f"- {key}: {value}" for key, value in report["details"].items()]
    return "\n".join(lines) + "\n"


def teacher_report(config: str) -> dict[str, Any]:
    return teacher.parameter_report(load_teacher_config(config), config)


@dataclass(frozen=True)
class ModelInfo:
    report: Callable[[str], dict[str, Any]]
    text: Callable[[dict[str, Any]], str]


MODELS: dict[str, ModelInfo] = {
    "vae": ModelInfo(vae_report, vae_text),
    "teacher": ModelInfo(teacher_report, teacher.format_parameter_report),
}
