"""The one typed configuration of the ground-truth build, with the paper's defaults (variant v2),
and of the once-per-sequence pose refinement that variant v3 builds on (``pose_*`` keys).

Loaded from a flat TOML file (``key = value`` lines; unknown keys are errors), validated once,
and saved beside every output as ``config.toml``.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import tomllib
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

VARIANTS = ("v1", "v2", "v3")
POSE_BACKENDS = ("small_gicp", "open3d")
ANCHOR_FRAMES = ("pose", "refined")


class ConfigError(ValueError):
    """A configuration value or file is wrong; the message names the key and the file."""


class FlatConfig:
    """What every flat config dataclass shares: copies with changes, plain dicts both ways."""

    def replace(self, **changes: Any) -> Any:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "config") -> Any:
        return config_from_dict(cls, values, source)


@dataclass(frozen=True)
class GtConfig(FlatConfig):
    # Variant: v1 places every scan by its dataset pose; v2 refines them by window ICP (the paper);
    # v3 places them pose-only by the poses refined once per sequence (gtrefine poses, the pose_* keys).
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
    # Pose refinement once per sequence (v3, gtrefine poses): GICP of full 360-degree scans
    # (min_range, drop_moving, icp_min_points and the three gates above apply too).
    pose_crop_radius: float = 30.0  # each scan cropped to this radius about its sensor, no frustum
    pose_voxel: float = 0.3  # then voxel-downsampled for registration
    pose_covariance_neighbors: int = 10  # nearest points of each point's GICP covariance (use 20 with open3d)
    pose_max_iterations: int = 30
    pose_max_correspondence: float = 0.6
    pose_backend: str = "small_gicp"  # GICP implementation: small_gicp or open3d (docs/v3.md compares them)
    pose_graph_neighbors: int = 5  # graph method: each scan is registered with its next K scans
    pose_reference_scans: int = 3  # sequential method: the union of this many last refined scans
    # KISS-ICP odometry (method kiss-icp, for sequences without poses): its own settings.
    kiss_max_range: float = 100.0
    kiss_voxel_size: float = 1.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant = {self.variant!r}: choose one of {', '.join(VARIANTS)}")
        if self.pose_backend not in POSE_BACKENDS:
            raise ConfigError(f"pose_backend = {self.pose_backend!r}: choose one of {', '.join(POSE_BACKENDS)}")
        if self.anchor_frame not in ANCHOR_FRAMES:
            raise ConfigError(f"anchor_frame = {self.anchor_frame!r}: choose one of {', '.join(ANCHOR_FRAMES)}")
        for name in ("half_window", "image_width", "image_height"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 0")
        for name in (
            "reference_scans", "icp_max_iterations", "sor_neighbors", "ror_min_points", "frames_per_shard",
            "pose_max_iterations", "pose_graph_neighbors", "pose_reference_scans",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 1")
        for name in (
            "scan_crop_radius", "icp_voxel", "icp_max_correspondence", "anchor_crop_radius",
            "voxel_size", "sor_std_ratio", "ror_radius", "gate_max_translation",
            "gate_max_rotation_deg", "gate_max_displacement", "pose_crop_radius", "pose_voxel",
            "pose_max_correspondence", "kiss_max_range", "kiss_voxel_size",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be > 0")
        if self.min_range < 0 or self.min_range >= self.scan_crop_radius:
            raise ConfigError(f"min_range = {self.min_range}: must be >= 0 and below scan_crop_radius")
        if self.pose_covariance_neighbors < 3:
            raise ConfigError(f"pose_covariance_neighbors = {self.pose_covariance_neighbors}: must be >= 3 (a covariance needs 3 points)")
        for name in ("pose_crop_radius", "kiss_max_range"):
            if self.min_range >= getattr(self, name):
                raise ConfigError(f"min_range = {self.min_range}: must be below {name} ({getattr(self, name)})")
        if (self.image_width == 0) != (self.image_height == 0):
            raise ConfigError("image_width and image_height: set both (pixels) or neither (KITTI's size)")

    @property
    def uses_icp(self) -> bool:
        return self.variant == "v2"

    def pose_settings(self) -> dict[str, Any]:
        """The keys the pose refinement depends on: refined poses are reused while these stay the same."""
        return {key: value for key, value in self.to_dict().items() if key in POSE_KEYS}

    def image_size(self, default: tuple[int, int]) -> tuple[int, int]:
        return (self.image_width, self.image_height) if self.image_width else default



POSE_KEYS = frozenset(
    ["min_range", "drop_moving", "icp_min_points", "gate_max_translation", "gate_max_rotation_deg",
     "gate_max_displacement"]
    + [f.name for f in fields(GtConfig) if f.name.startswith(("pose_", "kiss_"))]
)


SCALARS = (bool, int, float, str)
TYPE_NAMES = {bool: "a boolean (true or false)", int: "an integer", float: "a number", str: "a string"}


def unknown_key(kind: str, key: str, known: list[str], source: str) -> ConfigError:
    close = difflib.get_close_matches(key, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(known)})"
    return ConfigError(f"{source}: unknown {kind} {key!r}{hint}")


def _check_scalar(value: Any, expected: type, where: str) -> Any:
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, expected) or (expected is not bool and isinstance(value, bool)):
        raise ConfigError(f"{where} = {value!r} must be {TYPE_NAMES[expected]}")
    return value


def _check(value: Any, annotation: Any, where: str) -> Any:
    if annotation in SCALARS:
        return _check_scalar(value, annotation, where)
    if typing.get_origin(annotation) is tuple:
        item_type = typing.get_args(annotation)[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r} must be an array (each item {TYPE_NAMES[item_type]})")
        return tuple(_check_scalar(v, item_type, f"{where}[{i}]") for i, v in enumerate(value))
    raise TypeError(f"{where}: config fields must be bool, int, float, str or tuple[...]; got {annotation}")


def config_from_dict(cls: type, values: dict[str, Any], source: str = "config", table: str | None = None) -> Any:
    """The config dataclass ``cls`` from plain values (a flat file, or one ``[table]`` of a file).

    Unknown keys and wrong types are errors naming ``source`` (the file) and the key; ints are
    accepted for floats, TOML arrays for tuple fields. The dataclass validates itself.
    """
    hints = typing.get_type_hints(cls)
    known = [f.name for f in fields(cls)]
    prefix = f"{table}." if table else ""
    clean: dict[str, Any] = {}
    for key, value in values.items():
        if key not in known:
            raise unknown_key(f"key in [{table}]" if table else "key", key, known, source)
        clean[key] = _check(value, hints[key], f"{source}: {prefix}{key}")
    try:
        return cls(**clean)
    except ConfigError as error:
        message = str(error)
        where = f"[{table}] " if table and not message.startswith(prefix) else ""  # a class that names its own table
        raise ConfigError(f"{source}: {where}{message}") from None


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
