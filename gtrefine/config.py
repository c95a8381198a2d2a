"""The typed configuration of the ground-truth build, in sections, with the paper's defaults (v2).

``GtConfig`` holds the variant and one frozen dataclass a section: ``[scan]`` (preparing each
scan), ``[window]`` (which scans an anchor gathers and the output frame), ``[icp]`` (v2's window
ICP), ``[gates]`` (which corrections are accepted), ``[filters]`` (the accumulated map),
``[output]``, ``[poses]`` (v3's once-per-sequence refinement), ``[kiss]`` (KISS-ICP odometry) and
``[speed]`` (how much of the output's last bits may change for speed; docs/scaling.md) and
``[dynamics]`` (what removes moving objects: labels, free space, both or nothing).
Each part of the code is handed the section it reads; the math never sees the whole config.

Files are TOML, parsed with ``tomllib`` and never evaluated; unknown tables or keys and wrong types
are errors naming the file and the key ("did you mean ..."). A file of the old flat keys
(``voxel_size = 0.1`` at the top level) still loads, with a notice naming each key's new place.
The resolved config is saved beside every output as ``config.toml``.

This module also holds the loader that ``cdmodels`` uses for its own tables (``config_from_dict``,
``tables_from_dict``, ``to_toml``).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import sys
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import tomllib

from gtrefine.errors import ConfigError

__all__ = [
    "ConfigError",
    "GtConfig",
    "ScanConfig",
    "WindowConfig",
    "IcpConfig",
    "GateConfig",
    "FilterConfig",
    "OutputConfig",
    "PoseConfig",
    "KissConfig",
    "SpeedConfig",
    "DynamicsConfig",
    "load_config",
    "config_from_dict",
    "tables_from_dict",
    "tables_to_dict",
    "read_toml",
    "to_toml",
    "unknown_key",
]

VARIANTS = ("v1", "v2", "v3")
POSE_BACKENDS = ("small_gicp", "open3d")
POSE_ESTIMATORS = ("gicp", "kiss-icp")  # odometry for recordings without poses (docs/v3.md)
ANCHOR_FRAMES = ("pose", "refined")
SPEED_MODES = ("exact", "fast", "compiled")
DYNAMICS_METHODS = ("auto", "labels", "free-space", "both", "none")
# What a build saved before a section existed ran with (its manifest has no such section): exact
# speed, and labels for dynamics (which removes nothing where the sequence has no labels).
SECTIONS_BEFORE_THEY_EXISTED = {"speed": {"mode": "exact"}, "dynamics": {"method": "labels"}}
CONFIG_HEADER = "gtrefine configuration (load with --config FILE)"
MAX_TOML_DEPTH = 8  # tables of tables; deeper files are refused before they reach the loader
MAX_FRAMES_PER_SHARD = 1_000_000  # shard names carry six-digit frame numbers


class Section:
    """What every config section shares: copies with changes, plain dicts, checks of its fields."""

    def replace(self, **changes: Any) -> Any:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "config") -> Any:
        return config_from_dict(cls, values, source)

    def _at_least(self, minimum: int, *names: str) -> None:
        for name in names:
            if getattr(self, name) < minimum:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= {minimum}")

    def _positive(self, *names: str) -> None:
        for name in names:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} = {value}: must be a finite number > 0")

    def _choice(self, name: str, choices: tuple[str, ...]) -> None:
        if getattr(self, name) not in choices:
            raise ConfigError(
                f"{name} = {getattr(self, name)!r}: choose one of {', '.join(choices)}"
            )


@dataclass(frozen=True)
class ScanConfig(Section):
    """Per-scan preparation, in the scan's own LiDAR frame (v1, v2 and v3 alike)."""

    min_range: float = 3.5  # drops the ego car's own returns
    crop_radius: float = 15.0
    use_frustum: bool = True  # keep points seen by the left colour camera
    image_width: int = (
        0  # 0: the dataset's size for the sequence (KITTI: 1241x376 on 00-02, 1226x370 after)
    )
    image_height: int = 0
    drop_moving: bool = True  # where labels exist: drops the moving classes 252..259

    def __post_init__(self) -> None:
        self._positive("crop_radius")
        self._at_least(0, "image_width", "image_height")
        if not (math.isfinite(self.min_range) and 0 <= self.min_range < self.crop_radius):
            raise ConfigError(
                f"min_range = {self.min_range}: must be >= 0 and below crop_radius "
                f"({self.crop_radius})"
            )
        if (self.image_width == 0) != (self.image_height == 0):
            raise ConfigError(
                "image_width and image_height: set both (pixels) or neither (the dataset's size)"
            )

    def image_size(self, default: tuple[int, int]) -> tuple[int, int]:
        return (self.image_width, self.image_height) if self.image_width else default


@dataclass(frozen=True)
class WindowConfig(Section):
    """Anchor i gathers scans i - half_window .. i + half_window (clipped at the sequence ends)."""

    half_window: int = 17
    crop_radius: float = 20.0  # the accumulated map, about the anchor
    anchor_frame: str = (
        "pose"  # output frame: the anchor's dataset pose (the paper) or its ICP-refined placement
    )

    def __post_init__(self) -> None:
        self._at_least(0, "half_window")
        self._positive("crop_radius")
        self._choice("anchor_frame", ANCHOR_FRAMES)


@dataclass(frozen=True)
class IcpConfig(Section):
    """v2: point-to-point ICP of each placed scan against the rolling reference."""

    reference_scans: int = (
        3  # the rolling reference: the union of this many most recently processed scans
    )
    voxel: float = 0.35  # source and reference are downsampled to this voxel size
    max_iterations: int = 4
    max_correspondence: float = 1.0

    def __post_init__(self) -> None:
        self._at_least(1, "reference_scans", "max_iterations")
        self._positive("voxel", "max_correspondence")


@dataclass(frozen=True)
class GateConfig(Section):
    """Which registrations are accepted (v2's window ICP and v3's pose refinement alike)."""

    min_points: int = 20  # fewer points in source or reference: not registered (too_few_points)
    max_translation: float = 0.5  # metres, the correction judged in the scan's own frame
    max_rotation_deg: float = 5.0
    max_displacement: float = 0.15  # metres, the mean displacement of the scan's points

    def __post_init__(self) -> None:
        self._at_least(1, "min_points")
        self._positive("max_translation", "max_rotation_deg", "max_displacement")


@dataclass(frozen=True)
class FilterConfig(Section):
    """The accumulated map: voxel grid, then statistical and radius outlier removal."""

    voxel_size: float = 0.1
    sor_neighbors: int = 10
    sor_std_ratio: float = 2.0
    ror_min_points: int = 5
    ror_radius: float = 0.5

    def __post_init__(self) -> None:
        self._at_least(1, "sor_neighbors", "ror_min_points")
        self._positive("voxel_size", "sor_std_ratio", "ror_radius")


@dataclass(frozen=True)
class OutputConfig(Section):
    frames_per_shard: int = 64  # anchor frames per Parquet shard file

    def __post_init__(self) -> None:
        self._at_least(1, "frames_per_shard")
        if self.frames_per_shard > MAX_FRAMES_PER_SHARD:
            raise ConfigError(
                f"frames_per_shard = {self.frames_per_shard}: must be <= {MAX_FRAMES_PER_SHARD:,} "
                "(shard names hold six-digit frame numbers)"
            )


@dataclass(frozen=True)
class PoseConfig(Section):
    """v3: GICP of full 360-degree scans once per sequence, and the pose graph."""

    crop_radius: float = 30.0  # each scan cropped to this radius about its sensor, no frustum
    voxel: float = 0.3  # then voxel-downsampled for registration
    covariance_neighbors: int = (
        10  # nearest points of each point's GICP covariance (use 20 with open3d)
    )
    max_iterations: int = 30
    max_correspondence: float = 0.6
    backend: str = (
        "small_gicp"  # GICP implementation: small_gicp or open3d (docs/v3.md compares them)
    )
    graph_neighbors: int = 5  # graph method: each scan is registered with its next K scans
    reference_scans: int = 3  # sequential method: the union of this many last refined scans
    # Recordings without poses: the odometry whose poses the graph (or sequential) method refines,
    # gicp (scan to local map, small_gicp) or kiss-icp; gicp's local map and first, wide match.
    estimator: str = "gicp"
    odometry_map_scans: int = 10
    odometry_coarse_correspondence: float = 2.0
    # Loop closures (graph method, gtrefine.pipeline.loops): places the drive revisits, found by
    # MapClosures among local maps of loop_map_length metres of drive, verified by GICP.
    loop_closures: bool = True
    loop_map_length: float = 40.0
    loop_min_fitness: float = 0.3  # share of the earlier map's structure matched within voxel
    loop_max_residual: float = (
        0.3  # metres: a closure the optimised graph disagrees with is dropped
    )
    # Weak factors from the dataset's poses between scans this many apart (0: none).
    dataset_factor_span: int = 0
    dataset_factor_sigma: float = 1.0  # metres (and 1 degree per metre) of error over a span

    def __post_init__(self) -> None:
        self._choice("backend", POSE_BACKENDS)
        self._choice("estimator", POSE_ESTIMATORS)
        self._at_least(1, "max_iterations", "graph_neighbors", "reference_scans")
        self._positive(
            "crop_radius",
            "voxel",
            "max_correspondence",
            "loop_map_length",
            "loop_max_residual",
            "dataset_factor_sigma",
        )
        self._at_least(0, "dataset_factor_span")
        if not 0 < self.loop_min_fitness <= 1:
            raise ConfigError(f"loop_min_fitness = {self.loop_min_fitness}: must be in (0, 1]")
        self._at_least(1, "odometry_map_scans")
        if self.odometry_coarse_correspondence < self.max_correspondence:
            raise ConfigError(
                f"odometry_coarse_correspondence = {self.odometry_coarse_correspondence}: must be "
                f">= max_correspondence ({self.max_correspondence}), the fine match that follows"
            )
        if self.covariance_neighbors < 3:
            raise ConfigError(
                f"covariance_neighbors = {self.covariance_neighbors}: must be >= 3 (a covariance "
                "needs 3 points)"
            )


@dataclass(frozen=True)
class KissConfig(Section):
    """KISS-ICP odometry (pose method kiss-icp, for recordings without poses): its own settings."""

    max_range: float = 100.0
    voxel_size: float = 1.0

    def __post_init__(self) -> None:
        self._positive("max_range", "voxel_size")


@dataclass(frozen=True)
class SpeedConfig(Section):
    """Each mode gives the same bytes run after run on one machine; they differ from each other in
    the last bits (docs/scaling.md, "Speed modes": what each gains and how much the output differs).

    compiled (the default): "fast", and v2's ICP as one compiled call per scan (numba) with the
    displacement gate's mean in one compiled loop: the same algorithm, rounded otherwise.
    fast: the outlier filters' neighbours and v2's ICP correspondences come from small_gicp's
    KD-tree alone, whose distances are rounded differently and whose ties are settled otherwise, so
    a few points on a threshold may be decided the other way; ICP is the exact path's loop.
    exact: issue 14's bits: every build gives the same bytes, on any machine."""

    mode: str = "compiled"

    def __post_init__(self) -> None:
        self._choice("mode", SPEED_MODES)

    @property
    def fast(self) -> bool:
        """The outlier filters' neighbours from small_gicp's KD-tree ("fast" and "compiled")."""
        return self.mode != "exact"


@dataclass(frozen=True)
class DynamicsConfig(Section):
    """What removes moving objects from the scans a build accumulates (docs/gtrefine.md, "Moving
    objects"). ``labels``: the moving classes 252..259 where labels exist; ``free-space``: points in
    space that another scan's rays passed through (DUFOMap); ``both``; ``none``. ``auto`` (the
    default) is ``labels`` where the sequence has labels and ``free-space`` where it has none; a
    build saves the method it resolved to."""

    method: str = "auto"
    resolution: float = 0.1  # metres, DUFOMap's voxel size
    inflate_hits: float = 0.2  # metres, d_s: free space this close to a hit is not trusted
    inflate_unknown: int = 1  # voxels, d_p: free voxels this close to unknown ones are not trusted
    max_range: float = 50.0  # metres: each scan casts its rays to the points within this range
    context_scans: int = 17  # a scan is judged by the free space of scans up to this far from it
    block_scans: int = 64  # scans judged together by one map (the map holds them and their context)

    def __post_init__(self) -> None:
        self._choice("method", DYNAMICS_METHODS)
        self._positive("resolution", "max_range")
        if not (math.isfinite(self.inflate_hits) and self.inflate_hits >= 0):
            raise ConfigError(f"inflate_hits = {self.inflate_hits}: must be a finite number >= 0")
        self._at_least(0, "inflate_unknown", "context_scans")
        self._at_least(1, "block_scans")

    def resolved(self, has_labels: bool) -> DynamicsConfig:
        """``auto`` made concrete for a sequence with or without labels."""
        if self.method != "auto":
            return self
        return self.replace(method="labels" if has_labels else "free-space")

    @property
    def uses_labels(self) -> bool:
        return self.method in ("labels", "both", "auto")

    @property
    def uses_free_space(self) -> bool:
        return self.method in ("free-space", "both")

    def map_settings(self) -> dict[str, Any]:
        """What a free-space mask depends on (besides the scans and their poses)."""
        return {k: v for k, v in self.to_dict().items() if k != "method"}


SECTIONS: dict[str, type] = {
    "scan": ScanConfig,
    "window": WindowConfig,
    "icp": IcpConfig,
    "gates": GateConfig,
    "filters": FilterConfig,
    "output": OutputConfig,
    "poses": PoseConfig,
    "kiss": KissConfig,
    "speed": SpeedConfig,
    "dynamics": DynamicsConfig,
}

# The flat keys of files written before the sections, and where each lives now.
FLAT_KEYS: dict[str, tuple[str, str]] = {
    "half_window": ("window", "half_window"),
    "anchor_crop_radius": ("window", "crop_radius"),
    "anchor_frame": ("window", "anchor_frame"),
    "reference_scans": ("icp", "reference_scans"),
    "min_range": ("scan", "min_range"),
    "scan_crop_radius": ("scan", "crop_radius"),
    "use_frustum": ("scan", "use_frustum"),
    "image_width": ("scan", "image_width"),
    "image_height": ("scan", "image_height"),
    "drop_moving": ("scan", "drop_moving"),
    "icp_voxel": ("icp", "voxel"),
    "icp_max_iterations": ("icp", "max_iterations"),
    "icp_max_correspondence": ("icp", "max_correspondence"),
    "icp_min_points": ("gates", "min_points"),
    "gate_max_translation": ("gates", "max_translation"),
    "gate_max_rotation_deg": ("gates", "max_rotation_deg"),
    "gate_max_displacement": ("gates", "max_displacement"),
    "voxel_size": ("filters", "voxel_size"),
    "sor_neighbors": ("filters", "sor_neighbors"),
    "sor_std_ratio": ("filters", "sor_std_ratio"),
    "ror_min_points": ("filters", "ror_min_points"),
    "ror_radius": ("filters", "ror_radius"),
    "frames_per_shard": ("output", "frames_per_shard"),
    "pose_crop_radius": ("poses", "crop_radius"),
    "pose_voxel": ("poses", "voxel"),
    "pose_covariance_neighbors": ("poses", "covariance_neighbors"),
    "pose_max_iterations": ("poses", "max_iterations"),
    "pose_max_correspondence": ("poses", "max_correspondence"),
    "pose_backend": ("poses", "backend"),
    "pose_graph_neighbors": ("poses", "graph_neighbors"),
    "pose_reference_scans": ("poses", "reference_scans"),
    "kiss_max_range": ("kiss", "max_range"),
    "kiss_voxel_size": ("kiss", "voxel_size"),
}


@dataclass(frozen=True)
class GtConfig:
    """The variant and the sections. v1 places every scan by its dataset pose; v2 refines the
    placements by window ICP (the paper); v3 places them by the poses refined once per sequence."""

    variant: str = "v2"
    scan: ScanConfig = ScanConfig()
    window: WindowConfig = WindowConfig()
    icp: IcpConfig = IcpConfig()
    gates: GateConfig = GateConfig()
    filters: FilterConfig = FilterConfig()
    output: OutputConfig = OutputConfig()
    poses: PoseConfig = PoseConfig()
    kiss: KissConfig = KissConfig()
    speed: SpeedConfig = SpeedConfig()
    dynamics: DynamicsConfig = DynamicsConfig()

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant = {self.variant!r}: choose one of {', '.join(VARIANTS)}")
        for name, cls in SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"[{name}] must be a {cls.__name__}")
        for name in ("poses", "kiss"):
            limit = self.poses.crop_radius if name == "poses" else self.kiss.max_range
            if self.scan.min_range >= limit:
                raise ConfigError(
                    f"scan.min_range = {self.scan.min_range}: must be below the {name} range "
                    f"({limit})"
                )

    @property
    def uses_icp(self) -> bool:
        return self.variant == "v2"

    def for_sequence(self, has_labels: bool) -> GtConfig:
        """The config a build of a sequence with or without labels runs: ``[dynamics] method`` made
        concrete, and ``[scan] drop_moving`` off where the method does not use labels."""
        dynamics = self.dynamics.resolved(has_labels)
        scan = self.scan if dynamics.uses_labels else self.scan.replace(drop_moving=False)
        return dataclasses.replace(self, dynamics=dynamics, scan=scan)

    def replace(self, **changes: Any) -> GtConfig:
        """A copy with ``variant`` or whole sections replaced, or ``section={"key": value}``
        changes."""
        resolved = {
            key: getattr(self, key).replace(**value) if isinstance(value, dict) else value
            for key, value in changes.items()
        }
        return dataclasses.replace(self, **resolved)

    def to_dict(self) -> dict[str, Any]:
        """``{"variant": ..., "scan": {...}, ...}``: what manifests and config.toml hold."""
        return {
            "variant": self.variant,
            **{name: getattr(self, name).to_dict() for name in SECTIONS},
        }

    def pose_settings(self) -> dict[str, Any]:
        """What the pose refinement depends on: refined poses are reused while these stay the
        same."""
        return {
            "scan": {"min_range": self.scan.min_range, "drop_moving": self.scan.drop_moving},
            "gates": self.gates.to_dict(),
            "poses": self.poses.to_dict(),
            "kiss": self.kiss.to_dict(),
            **({"dynamics": self.dynamics.to_dict()} if self.dynamics.uses_free_space else {}),
        }

    @classmethod
    def from_saved(cls, values: dict[str, Any], source: str = "config") -> GtConfig:
        """The config a build saved (its manifest's): a section it lacks is read as what ran before
        the section existed (``SECTIONS_BEFORE_THEY_EXISTED``), not as today's default."""
        return cls.from_dict({**SECTIONS_BEFORE_THEY_EXISTED, **values}, source)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "config") -> GtConfig:
        """From ``{"variant": ..., "<section>": {...}}``; flat keys of old files are moved to their
        sections."""
        values = migrate_flat_keys(values, source)
        known = ["variant", *SECTIONS]
        tables: dict[str, Any] = {}
        for key, value in values.items():
            if key == "variant":
                continue
            if key not in SECTIONS:
                raise unknown_key("key or table", key, known, source)
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: {key} must be a table ([{key}]), not a value")
            tables[key] = config_from_dict(SECTIONS[key], value, source, key)
        variant = _check_scalar(values.get("variant", "v2"), str, f"{source}: variant")
        try:
            return cls(variant=variant, **tables)
        except ConfigError as error:
            raise ConfigError(f"{source}: {error}") from None


def migrate_flat_keys(values: dict[str, Any], source: str) -> dict[str, Any]:
    """Old flat keys moved into their tables, with one notice naming the new places."""
    flat = [key for key in values if key in FLAT_KEYS and not isinstance(values[key], dict)]
    if not flat:
        return values
    moved: dict[str, Any] = {
        k: (dict(v) if isinstance(v, dict) else v) for k, v in values.items() if k not in flat
    }
    for key in flat:
        section, name = FLAT_KEYS[key]
        table = moved.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {section} must be a table ([{section}]), not a value")
        if name in table:
            raise ConfigError(
                f"{source}: {key} and [{section}] {name} are the same setting; keep one"
            )
        table[name] = values[key]
    if source != "config":  # a file: tell its owner once how to write it now
        places = ", ".join(f"{key} -> [{FLAT_KEYS[key][0]}] {FLAT_KEYS[key][1]}" for key in flat)
        print(f"notice: {source} uses the old flat keys; loaded as: {places}", file=sys.stderr)
    return moved


SCALARS = (bool, int, float, str)
TYPE_NAMES = {
    bool: "a boolean (true or false)",
    int: "an integer",
    float: "a number",
    str: "a string",
}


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
            raise ConfigError(
                f"{where} = {value!r} must be an array (each item {TYPE_NAMES[item_type]})"
            )
        return tuple(_check_scalar(v, item_type, f"{where}[{i}]") for i, v in enumerate(value))
    raise TypeError(
        f"{where}: config fields must be bool, int, float, str or tuple[...]; got {annotation}"
    )


def config_from_dict(
    cls: type, values: dict[str, Any], source: str = "config", table: str | None = None
) -> Any:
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
        where = (
            f"[{table}] " if table and not message.startswith(prefix) else ""
        )  # a class that names its own table
        raise ConfigError(f"{source}: {where}{message}") from None


def tables_from_dict(
    schema: dict[str, type], values: dict[str, Any], source: str
) -> dict[str, Any]:
    """One dataclass a table of ``schema``; a table left out takes the defaults."""
    for name, table in values.items():
        if name not in schema:
            raise unknown_key("table", f"[{name}]", [f"[{n}]" for n in schema], source)
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {name} must be a table ([{name}]), not a value")
    return {
        name: config_from_dict(cls, values.get(name, {}), source, name)
        for name, cls in schema.items()
    }


def tables_to_dict(tables: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Plain dicts (lists for tuples): what goes into a checkpoint or a manifest."""
    return {
        name: {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(obj).items()
        }
        for name, obj in tables.items()
    }


def _depth(value: Any) -> int:
    if isinstance(value, dict):
        return 1 + max((_depth(v) for v in value.values()), default=0)
    if isinstance(value, list):
        return 1 + max((_depth(v) for v in value), default=0)
    return 0


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    """A TOML file's values; every way it can be unreadable is a ``ConfigError`` naming the file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a config file") from None
    except OSError as error:
        raise ConfigError(f"{path}: cannot be read ({error.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(
            f"{path}: not a text file (not UTF-8); a config is a TOML text file"
        ) from None
    try:
        values = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
    except RecursionError:
        raise ConfigError(
            f"{path}: nested too deeply (more than {MAX_TOML_DEPTH} levels)"
        ) from None
    if _depth(values) > MAX_TOML_DEPTH:
        raise ConfigError(f"{path}: nested too deeply (more than {MAX_TOML_DEPTH} levels)")
    return values


def load_config(path: str | os.PathLike | None = None, variant: str | None = None) -> GtConfig:
    """Defaults, then the TOML file's values, then ``variant`` (the CLI's), validated once."""
    values = read_toml(path) if path is not None else {}
    if variant is not None:
        values["variant"] = variant
    return GtConfig.from_dict(values, source=str(path) if path else "config")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        escaped = (
            value.replace("\\", "\\\\")
            .replace('"', '\\"')
            .replace("\n", "\\n")
            .replace("\t", "\\t")
        )
        return f'"{escaped}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(
            value
        )  # always has a '.' or an exponent (or is inf/nan), so it reads back as a float
    return str(value)


def to_toml(values: dict[str, Any] | Any, header: str = "") -> str:
    """TOML text of plain values (top-level keys, then one ``[table]`` a nested dict) or of a
    config object (anything with ``to_dict``), headed by ``header`` as comment lines."""
    if not isinstance(values, dict):
        values = values.to_dict()
    lines = [f"# {line}" for line in header.splitlines()]
    scalars = {k: v for k, v in values.items() if not isinstance(v, dict)}
    lines += [f"{key} = {_toml_value(value)}" for key, value in scalars.items()]
    for name, table in values.items():
        if isinstance(table, dict):
            lines += ["", f"[{name}]"] + [
                f"{key} = {_toml_value(value)}" for key, value in table.items()
            ]
    return "\n".join(lines).lstrip("\n") + "\n"
