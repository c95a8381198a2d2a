"""The log of the pose refinement: one row per registration, its schema, and what inspect shows of
it."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from gtrefine.core.geometry import rotation_angle_deg, translation_norm
from gtrefine.core.icp import REASONS as GATE_REASONS
from gtrefine.errors import MissingOutput, OutputError
from gtrefine.io.manifest import read_manifest
from gtrefine.io.safe import read_parquet_of, recorded_path

# A registration that could not be made: a scan of the pair could not be read or prepared
# (``scan_error``), or the registration itself raised (``registration_error``); ``error`` says why.
FAILURE_REASONS = ("scan_error", "registration_error")
REASONS = GATE_REASONS + FAILURE_REASONS
NOT_REGISTERED = ("no_reference", "too_few_points") + FAILURE_REASONS
REGISTRATION_LOG_NAME = "registration_log.parquet"
REGISTRATION_LOG_SCHEMA = pa.schema(
    [
        ("sequence", pa.string()),
        ("method", pa.string()),
        ("source", pa.int32()),  # the registered scan
        (
            "target",
            pa.int32(),
        ),  # the scan whose frame it was registered in (sequential: the newest reference scan)
        (
            "target_scans",
            pa.int32(),
        ),  # scans in the target cloud (graph 1; sequential up to pose_reference_scans; kiss-icp: its map)
        ("source_points", pa.int32()),
        ("target_points", pa.int32()),
        ("fitness", pa.float64()),  # NaN where the method reports none (kiss-icp)
        ("inlier_rmse", pa.float64()),
        ("translation", pa.float64()),  # of the correction the gates judged (m), see `correction`
        ("rotation_deg", pa.float64()),
        (
            "displacement",
            pa.float64(),
        ),  # mean displacement of the source cloud's points by the correction (m)
        ("accepted", pa.bool_()),
        ("reason", pa.string()),
        (
            "error",
            pa.string(),
        ),  # why a registration could not be made (scan_error, registration_error); "" otherwise
        # After refinement: how far the refined relative pose of source and target lies from this
        # registration's result (NaN for kiss-icp and where nothing was registered).
        ("residual_translation", pa.float64()),
        ("residual_rotation_deg", pa.float64()),
        # Row-major 4x4: the registration result (source frame -> target frame), and the correction
        # it makes to the initial guess, inv(initial) @ transform, in the source scan's frame.
        ("transform", pa.list_(pa.float64(), 16)),
        ("correction", pa.list_(pa.float64(), 16)),
    ]
)
MATRIX_COLUMNS = ("transform", "correction")


@dataclass(frozen=True)
class Registration:
    """One registration of the pose refinement and what the gates made of it."""

    source: int
    target: int
    target_scans: int
    source_points: int
    target_points: int
    initial: np.ndarray  # (4, 4) initial guess, source frame -> target frame
    transform: np.ndarray  # (4, 4) result (the initial guess where nothing was registered)
    fitness: float
    inlier_rmse: float
    information: np.ndarray  # (6, 6), zero where nothing was registered
    translation: float
    rotation_deg: float
    displacement: float
    accepted: bool
    reason: str
    error: str = ""

    @property
    def correction(self) -> np.ndarray:
        return np.linalg.inv(self.initial) @ self.transform

    @property
    def registered(self) -> bool:
        return self.reason not in NOT_REGISTERED


def residual(registration: Registration, poses: np.ndarray) -> tuple[float, float]:
    """(m, degrees) between the refined relative pose of the pair and the registration's result."""
    if not registration.registered:
        return float("nan"), float("nan")
    relative = np.linalg.inv(poses[registration.target]) @ poses[registration.source]
    difference = np.linalg.inv(registration.transform) @ relative
    return translation_norm(difference), rotation_angle_deg(difference)


def log_table(
    sequence: str, method: str, registrations: list[Registration], poses: np.ndarray | None
) -> pa.Table:
    """The log of one refinement, rows sorted by (source, target). Residuals need the refined
    ``poses``; pass None where the method has no independent registration to compare (kiss-icp)."""
    rows = sorted(registrations, key=lambda r: (r.source, r.target))
    residuals = [
        residual(r, poses) if poses is not None else (float("nan"), float("nan")) for r in rows
    ]
    columns: dict[str, Any] = {
        "sequence": [sequence] * len(rows),
        "method": [method] * len(rows),
        "source": [r.source for r in rows],
        "target": [r.target for r in rows],
        "target_scans": [r.target_scans for r in rows],
        "source_points": [r.source_points for r in rows],
        "target_points": [r.target_points for r in rows],
        "fitness": [r.fitness for r in rows],
        "inlier_rmse": [r.inlier_rmse for r in rows],
        "translation": [r.translation for r in rows],
        "rotation_deg": [r.rotation_deg for r in rows],
        "displacement": [r.displacement for r in rows],
        "accepted": [r.accepted for r in rows],
        "reason": [r.reason for r in rows],
        "error": [r.error for r in rows],
        "residual_translation": [t for t, _ in residuals],
        "residual_rotation_deg": [d for _, d in residuals],
    }
    arrays = [
        pa.array(columns[f.name], f.type)
        for f in REGISTRATION_LOG_SCHEMA
        if f.name not in MATRIX_COLUMNS
    ]
    for name, matrices in (
        ("transform", [r.transform for r in rows]),
        ("correction", [r.correction for r in rows]),
    ):
        flat = np.ascontiguousarray(np.array(matrices, dtype=np.float64).reshape(-1))
        arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float64()), 16))
    return pa.Table.from_arrays(arrays, schema=REGISTRATION_LOG_SCHEMA)


def read_registration_log(path: str | Path) -> pa.Table:
    path = Path(path)
    if not path.is_file():
        raise MissingOutput(
            f"{path}: no registration log here; refine the poses first (gtrefine poses)"
        )
    table = read_parquet_of(
        path,
        REGISTRATION_LOG_SCHEMA.names,
        "registration log",
        "refine the poses again (delete the folder, then gtrefine poses)",
    )
    try:
        return table.cast(REGISTRATION_LOG_SCHEMA)
    except (pa.ArrowInvalid, pa.ArrowTypeError, ValueError) as error:
        raise OutputError(
            f"{path}: not a registration log of this version (columns of other types: "
            f"{str(error).splitlines()[0][:120]}); refine the poses again"
        ) from None


def pointer_of_build(folder: str | Path) -> Path | None:
    """The registration log a built folder points to (variant v3), or None."""
    manifest = read_manifest(
        Path(folder) / "manifest.json",
        OutputError,
        "rebuild the folder with gtrefine build, or delete it",
    )
    if manifest is None:
        return None
    inputs = manifest.get("inputs", {})
    value = inputs.get("registration_log") if isinstance(inputs, dict) else None
    if not value:
        return None
    if not isinstance(value, str):
        raise OutputError(
            f"{Path(folder) / 'manifest.json'}: inputs.registration_log is not a path"
        )
    root = Path(folder).parent.parent
    path = recorded_path(value, root)  # recorded relative to OUT; older manifests: absolute
    if Path(value).is_absolute():  # a moved or copied root reads its own log, where it has one
        own = root.joinpath(*Path(value).parts[-3:])
        if own.is_file():
            return own
    return path


def _percentiles(values: np.ndarray) -> dict[str, float]:
    values = values[np.isfinite(values)]
    if not len(values):
        return {}
    return {
        "p50": float(np.percentile(values, 50)),
        "p95": float(np.percentile(values, 95)),
        "max": float(values.max()),
    }


def summarize_registrations(log: pa.Table, top: int = 10) -> dict[str, Any]:
    """What the refinement did: registrations by reason, correction and residual sizes, the
    rejections."""
    data = log.drop_columns(list(MATRIX_COLUMNS)).to_pydict()
    reasons = data["reason"]
    accepted = np.array(data["accepted"], dtype=bool)
    registered = np.array([r not in NOT_REGISTERED for r in reasons], dtype=bool)
    counts = Counter(reasons)

    def column(name: str, mask: np.ndarray) -> np.ndarray:
        return np.array(data[name], dtype=np.float64)[mask]

    rejected_rows = [
        {
            key: data[key][i]
            for key in (
                "source",
                "target",
                "reason",
                "translation",
                "rotation_deg",
                "displacement",
                "fitness",
            )
        }
        for i in np.flatnonzero(registered & ~accepted)
    ]
    rejected_rows.sort(key=lambda row: -row["displacement"])
    return {
        "method": data["method"][0] if data["method"] else "",
        "scans": len(set(data["source"]) | set(data["target"])),
        "registrations": len(reasons),
        "registered": int(registered.sum()),
        "accepted": int(accepted.sum()),
        "rejected": int((registered & ~accepted).sum()),
        "acceptance_rate": float(accepted.sum() / registered.sum()) if registered.any() else 0.0,
        "by_reason": {
            reason: int(counts.get(reason, 0))
            for reason in REASONS
            if reason in GATE_REASONS or counts.get(reason)
        },
        "correction_translation_m": _percentiles(column("translation", registered)),
        "correction_rotation_deg": _percentiles(column("rotation_deg", registered)),
        "displacement_m": _percentiles(column("displacement", registered)),
        "fitness": _percentiles(column("fitness", registered)),
        "residual_translation_m": _percentiles(column("residual_translation", accepted)),
        "residual_rotation_deg": _percentiles(column("residual_rotation_deg", accepted)),
        "rejections": rejected_rows[:top],
    }


def scan_rows(log: pa.Table, scan: int) -> list[dict[str, Any]]:
    """The registrations that involve ``scan``, as source or as target."""
    mask = pc.or_(pc.equal(log.column("source"), scan), pc.equal(log.column("target"), scan))
    return log.filter(mask).drop_columns(list(MATRIX_COLUMNS)).to_pylist()
