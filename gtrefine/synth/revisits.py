"""The truth of which scans of a synthetic sequence see the same place: ``revisits.parquet``.

Written beside the sequence by the routes that revisit (``route = "out_and_back"`` or
``"block"``): one row per pair of scans whose true sensor positions lie within REVISIT_RADIUS of
each other while REVISIT_MIN_GAP or more frames apart (neighbours along the drive are not
revisits). Columns: ``later`` and ``earlier`` (scan indices, later > earlier), ``distance_m``
(between the true sensor positions) and ``yaw_deg`` (between the true headings: about 180 where
the street is driven back the other way, about 0 round a block).
"""

from __future__ import annotations

import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial import cKDTree

from gtrefine.io.atomic import atomic_write_parquet

REVISITS_NAME = "revisits.parquet"
REVISIT_RADIUS = 5.0  # metres between the true sensor positions (the other lane is 3.3 m away)
REVISIT_MIN_GAP = 50  # frames between the two scans of a revisit
COLUMNS = ("later", "earlier", "distance_m", "yaw_deg")


def revisit_pairs(
    true_poses: np.ndarray, radius: float = REVISIT_RADIUS, min_gap: int = REVISIT_MIN_GAP
) -> dict[str, np.ndarray]:
    """Every pair of scans within ``radius`` metres and at least ``min_gap`` frames apart, sorted
    by (later, earlier), as the columns of revisits.parquet."""
    positions = true_poses[:, :3, 3]
    pairs = np.array(sorted(cKDTree(positions).query_pairs(radius)), dtype=np.int64).reshape(-1, 2)
    pairs = pairs[pairs[:, 1] - pairs[:, 0] >= min_gap]
    order = np.lexsort((pairs[:, 0], pairs[:, 1]))
    earlier, later = pairs[order, 0], pairs[order, 1]
    forward = true_poses[:, :2, 0]
    heading = np.arctan2(forward[:, 1], forward[:, 0])
    turn = np.abs(np.angle(np.exp(1j * (heading[later] - heading[earlier]))))
    return {
        "later": later,
        "earlier": earlier,
        "distance_m": np.linalg.norm(positions[later] - positions[earlier], axis=1),
        "yaw_deg": np.degrees(turn),
    }


def write_revisits(path: str | os.PathLike, pairs: dict[str, np.ndarray]) -> None:
    atomic_write_parquet(path, pa.table({name: pairs[name] for name in COLUMNS}))


def read_revisits(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The columns of a revisits.parquet as arrays."""
    table = pq.read_table(path, columns=list(COLUMNS))
    return {name: table.column(name).to_numpy() for name in COLUMNS}
