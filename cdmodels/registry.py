"""The models cdmodels knows, by name: how each is trained, loaded and described.

``MODELS`` maps a model name to its ``ModelInfo``: ``spec`` (a ``train.ModelSpec``: config tables,
training task, checkpoint loader; what ``train_model`` and the evaluations run), and for
``cdmodels info`` ``report(config)`` (a preset name or a TOML path to a JSON-able dict: ``model``,
``config``, ``parameters`` by part, ...) and ``text(report)`` (it as a table). A third model is its
package (model, task, loader) plus one entry here and a preset in pipelines/.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cdmodels.config import load_tables
from cdmodels.errors import ConfigError
from cdmodels.teacher import model as teacher
from cdmodels.teacher.train import MAY_DIFFER as TEACHER_MAY_DIFFER
from cdmodels.teacher.train import SCHEMA as TEACHER_SCHEMA
from cdmodels.teacher.train import load_teacher, load_teacher_config, teacher_task
from cdmodels.train import ModelSpec, load_checkpoint
from cdmodels.vae import model as vae
from cdmodels.vae.eval import load_vae
from cdmodels.vae.train import SCHEMA as VAE_SCHEMA
from cdmodels.vae.train import vae_task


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
    spec: ModelSpec
    report: Callable[[str], dict[str, Any]]
    text: Callable[[dict[str, Any]], str]


MODELS: dict[str, ModelInfo] = {
    "vae": ModelInfo(ModelSpec("vae", VAE_SCHEMA, vae_task, load_vae), vae_report, vae_text),
    "teacher": ModelInfo(
        ModelSpec("teacher", TEACHER_SCHEMA, teacher_task, load_teacher, TEACHER_MAY_DIFFER),
        teacher_report,
        teacher.format_parameter_report,
    ),
}


def load_model(ckpt: str | Path) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """Any cdmodels checkpoint: (model in eval mode, its run's tables, the checkpoint), by its
    kind."""
    kind = load_checkpoint(ckpt).get("kind")
    if kind not in MODELS:
        raise ConfigError(
            f"{ckpt}: a checkpoint of kind {kind!r}; cdmodels knows {', '.join(MODELS)}"
        )
    return MODELS[kind].spec.load(ckpt)
