"""``cdmodels info``: parameter counts by part and the shapes of a model configuration, without building it.

Each model registers a function ``config name or TOML path -> info dict`` in ``MODELS``; the dict has
``model``, ``config``, ``parameters`` (part -> count, ending with ``total``) and a few ``details``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from cdmodels import vae
from cdmodels.config import load_tables
from cdmodels.vae_train import SCHEMA as VAE_SCHEMA


def vae_info(config: str) -> dict[str, Any]:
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


MODELS: dict[str, Callable[[str], dict[str, Any]]] = {"vae": vae_info}


def model_info(model: str, config: str) -> dict[str, Any]:
    if model not in MODELS:
        raise ValueError(f"model {model!r}: choose one of {', '.join(MODELS)}")
    return MODELS[model](config)


def info_markdown(info: dict[str, Any]) -> str:
    lines = [f"{info['model']} ({info['config']})", "", "| Part | Parameters |", "|---|---:|"]
    lines += [f"| {part} | {count:,} |" for part, count in info["parameters"].items()]
    lines += [""] + [f"- {key}: {value}" for key, value in info["details"].items()]
    return "\n".join(lines) + "\n"
