"""The partial scan as the teacher reads it: gtrefine's per-scan preparation, full 360 degrees.

The anchor's own scan, in its LiDAR frame and metres, with the ego car's returns (closer than
``min_range``) dropped and, where labels exist and ``drop_moving`` is set, the moving classes
252..259; kept within ``max_range`` of the sensor (a 3D sphere, gtrefine's ``range_mask``: the
volume its targets are cropped to). No camera frustum: the conditioning sees all around the car.
This is gtrefine's own code path (``gtrefine.api.prepare_points``, which ``full_scan_points``
runs for a sequence), so a scan is filtered exactly as a ground-truth build
filters its window scans, frustum aside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import gtrefine.api as gtrefine
from cdmodels.errors import ConfigError

NO_CAMERA = np.zeros((3, 4))  # the frustum filter is off: no projection is used


@dataclass(frozen=True)
class ScanConfig:
    min_range: float = 3.5  # metres: the ego car's own returns (gtrefine's min_range)
    max_range: float = 20.0  # metres, 3D distance from the sensor (gtrefine's anchor crop)
    drop_moving: bool = True  # where labels exist: classes 252..259

    def __post_init__(self) -> None:
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError(
                f"scan.min_range = {self.min_range}, scan.max_range = {self.max_range}: "
                "need 0 <= min_range < max_range"
            )

    def gtrefine_settings(self) -> gtrefine.ScanConfig:
        """gtrefine's per-scan preparation with these ranges, full 360 degrees."""
        return gtrefine.ScanConfig(
            min_range=self.min_range,
            crop_radius=self.max_range,
            drop_moving=self.drop_moving,
            use_frustum=False,
        )


def prepare_partial_scan(
    scan: np.ndarray, labels: np.ndarray | None, config: ScanConfig = ScanConfig()
) -> np.ndarray:
    """(K, 3) float32 of a raw scan (N, >= 3) in its LiDAR frame, with labels (N,) or None."""
    points, _ = gtrefine.prepare_points(
        np.asarray(scan), labels, NO_CAMERA, (0, 0), config.gtrefine_settings()
    )
    return points.astype(np.float32)


def sequence_partial_scan(
    sequence: gtrefine.Sequence, frame: int, config: ScanConfig = ScanConfig()
) -> np.ndarray:
    """(K, 3) float32: scan ``frame`` of a SemanticKITTI sequence, its labels applied where
    present."""
    return gtrefine.full_scan_points(
        sequence, frame, config.gtrefine_settings(), config.max_range
    ).astype(np.float32)
