"""The one typed configuration of the ground-truth build, with the paper's defaults (variant v2).

Loaded from a flat TOML file (``key = value`` lines; unknown keys are errors), validated once,
and saved beside every output as ``config.toml``.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

VARIANTS = ("v1", "v2")
ANCHOR_FRAMES = ("pose", "refined")


class ConfigError(ValueError):
    """A configuration value or file is wrong; the message names the key and the file."""


@dataclass(frozen=True)
class GtConfig:
    # Variant: v1 places every scan by its dataset pose; v2 refines them by window ICP (the paper).
    variant: str = "v2"
    # Window: anchor i gathers scans i - half_window .. i + half_window, clipped at the sequence ends.
    half_window: int = 17
    # Rolling reference: the union of this many most recently processed scans of the window.
    reference_scans: int = 3
    # Per-scan preparation, in the scan's own LiDAR frame.
    min_range: float = 3.5  # drops the ego car's own returns
    scan_crop_radius: float = 15.0
    use_frustum: bool = True
    image_width: int = 0  # 0: KITTI's size for the sequence (1241x376 on 00-02, 1226x370 after)
    image_height: int = 0
    drop_moving: bool = True  # where labels exist: drops classes 252..259
    # Point-to-point ICP of each placed scan against the rolling reference.
    icp_voxel: float = 0.35
    icp_max_iterations: int = 4
    icp_max_correspondence: float = 1.0
    icp_min_points: int = 20  # fewer points in source or reference: not registered (too_few_points)
    # Gates on the ICP correction.
    gate_max_translation: float = 0.5
    gate_max_rotation_deg: float = 5.0
    gate_max_displacement: float = 0.15
    # Accumulated map, in the anchor's frame.
    anchor_crop_radius: float = 20.0
    voxel_size: float = 0.1
    sor_neighbors: int = 10
    sor_std_ratio: float = 2.0
    ror_min_points: int = 5
    ror_radius: float = 0.5
    # Output frame: the anchor's dataset pose (the paper) or its ICP-refined placement.
    anchor_frame: str = "pose"
    # Output layout: anchor frames per Parquet shard file.
    frames_per_shard: int = 64

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant = {self.variant!r}: choose one of {', '.join(VARIANTS)}")
        if self.anchor_frame not in ANCHOR_FRAMES:
            raise ConfigError(f"anchor_frame = {self.anchor_frame!r}: choose one of {', '.join(ANCHOR_FRAMES)}")
        for name in ("half_window", "image_width", "image_height"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 0")
        for name in ("reference_scans", "icp_max_iterations", "sor_neighbors", "ror_min_points", "frames_per_shard"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 1")
        for name in (
            "scan_crop_radius", "icp_voxel", "icp_max_correspondence", "anchor_crop_radius",
            "voxel_size", "sor_std_ratio", "ror_radius", "gate_max_translation",
            "gate_max_rotation_deg", "gate_max_displacement",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be > 0")
        if self.min_range < 0 or self.min_range >= self.scan_crop_radius:
            raise ConfigError(f"min_range = {self.min_range}: must be >= 0 and below scan_crop_radius")
        if (self.image_width == 0) != (self.image_height == 0):
            raise ConfigError("image_width and image_height: set both (pixels) or neither (KITTI's size)")

    @property
    def uses_icp(self) -> bool:
        return self.variant == "v2"

    def image_size(self, default: tuple[int, int]) -> tuple[int, int]:
        return (self.image_width, self.image_height) if self.image_width else default

    def replace(self, **changes: Any) -> GtConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "config") -> GtConfig:
        return config_from_dict(cls, values, source)


def config_from_dict(cls: type, values: dict[str, Any], source: str = "config") -> Any:
    """Builds the config dataclass ``cls`` from plain values: unknown keys and wrong types are errors."""
    known = {f.name: type(f.default) for f in fields(cls)}
    clean: dict[str, Any] = {}
    for key, value in values.items():
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{source}: unknown key {key!r}{hint}")
        expected = known[key]
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, expected) or (expected is not bool and isinstance(value, bool)):
            raise ConfigError(f"{source}: {key} = {value!r} must be a {expected.__name__}")
        clean[key] = value
    try:
        return cls(**clean)
    except ConfigError as error:
        raise ConfigError(f"{source}: {error}") from None


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None


def load_config(path: str | os.PathLike | None = None, **overrides: Any) -> GtConfig:
    """Defaults, then the TOML file's keys, then ``overrides`` (for CLI options), validated once."""
    values = read_toml(path) if path is not None else {}
    values.update({k: v for k, v in overrides.items() if v is not None})
    return GtConfig.from_dict(values, source=str(path) if path else "config")


def to_toml(config: Any, title: str = "gtrefine configuration (load with --config FILE)") -> str:
    """Flat TOML of a config dataclass (anything with ``to_dict``), headed by a comment line."""
    lines = [f"# {title}"]
    for key, value in config.to_dict().items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, str):
            text = f'"{value}"'
        else:
            text = repr(value)
        lines.append(f"{key} = {text}")
    return "\n".join(lines) + "\n"
