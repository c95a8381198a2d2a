"""What other packages (cdmodels) may use of gtrefine: the one surface, so that its inside can change.

Errors and the config loader shared by both packages, the atomic writes and provenance of every
output, the built frames (``FrameStore``), the scan reader and datasets, and scan preparation with
explicit arguments.
"""

from gtrefine.clitools import GuardedGroup, UserFacingError
from gtrefine.config import (
    ScanConfig,
    config_from_dict,
    read_toml,
    tables_from_dict,
    tables_to_dict,
    to_toml,
    unknown_key,
)
from gtrefine.core.filters import range_mask, voxel_downsample
from gtrefine.datasets.semantickitti import Sequence, read_scan
from gtrefine.errors import EXIT_USER_ERROR, ConfigError, DatasetError, OutputError, UserError
from gtrefine.io.atomic import atomic_write_bytes, atomic_write_parquet, atomic_write_text
from gtrefine.io.provenance import code_version, file_sha256
from gtrefine.io.names import plain_name
from gtrefine.io.shards import FrameStore
from gtrefine.pipeline.options import RunOptions, parse_frame_range
from gtrefine.pipeline.preprocess import full_scan_points, prepare_points
from gtrefine.report.render import render_bev

__all__ = [
    "EXIT_USER_ERROR", "ConfigError", "DatasetError", "FrameStore", "GuardedGroup", "OutputError", "ScanConfig", "Sequence",
    "UserError", "atomic_write_bytes", "atomic_write_parquet", "atomic_write_text", "code_version",
    "config_from_dict", "file_sha256", "full_scan_points", "prepare_points", "range_mask",
    "read_scan", "read_toml", "render_bev", "tables_from_dict", "tables_to_dict", "to_toml", "unknown_key",
    "UserFacingError", "RunOptions", "parse_frame_range", "plain_name", "voxel_downsample",
]
