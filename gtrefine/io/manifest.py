"""Manifests: the JSON record beside every output of what made it, and the check that a folder
about to be resumed or reused was made with the same settings and inputs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gtrefine.errors import UserError


def _flatten(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def setting_differences(
    saved: dict[str, Any], current: dict[str, Any], what: str = "config"
) -> list[str]:
    """``"config filters.voxel_size: 0.1 -> 0.2"`` for every setting (nested tables flattened) that
    changed."""
    old, new = _flatten(saved), _flatten(current)
    return [
        f"{what} {key}: {old.get(key)!r} -> {value!r}"
        for key, value in new.items()
        if old.get(key) != value
    ]


def input_differences(
    saved: dict[str, Any], current: dict[str, Any], keys: tuple[str, ...]
) -> list[str]:
    return [
        f"input {key}: {saved.get(key)!r} -> {current[key]!r}"
        for key in keys
        if saved.get(key) != current[key]
    ]


def read_manifest(path: Path, error: type[UserError], fix: str) -> dict[str, Any] | None:
    """The manifest at ``path`` (None if there is none); unreadable JSON is ``error`` saying
    ``fix``."""
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise error(f"{path}: not a valid manifest (not JSON); {fix}") from None
    if not isinstance(manifest, dict):
        raise error(f"{path}: not a valid manifest (not a JSON object); {fix}")
    return manifest
