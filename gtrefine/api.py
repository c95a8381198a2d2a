"""What other packages (cdmodels) may use of gtrefine: the one surface, so that its inside can
change.

Errors and the config loader shared by both packages, the atomic writes and provenance of every
output, the built frames (``FrameStore``), the scan reader and datasets, and scan preparation with
explicit arguments.
"""

from gtrefine.clitools import (
    COUNT,
    INDEX,
    NON_NEGATIVE,
    POSITIVE,
    FiniteFloat,
    GuardedGroup,
    UserFacingError,
    output_file,
    output_folder,
)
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
from gtrefine.core.static_map import lidiff_pose
from gtrefine.datasets.semantickitti import Sequence, read_calib, read_camera_poses, read_scan
from gtrefine.errors import EXIT_USER_ERROR, ConfigError, DatasetError, OutputError, UserError
from gtrefine.io.atomic import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_parquet,
    atomic_write_text,
    json_text,
)
from gtrefine.io.names import plain_name
from gtrefine.io.provenance import code_version, file_sha256
from gtrefine.io.recording import (
    DEFAULT_POINT_BUDGET,
    Recording,
    RerunMissing,
    cloud,
    require_rerun,
)
from gtrefine.io.safe import (
    DiskFullError,
    check_writable,
    open_no_follow,
    real_dir,
    refuse_link,
    refuse_links_inside,
    write_error,
)
from gtrefine.io.shards import FrameStore
from gtrefine.io.static_map_files import read_static_map
from gtrefine.pipeline.options import RunOptions, parse_frame_range
from gtrefine.pipeline.preprocess import full_scan_points, prepare_points
from gtrefine.report.render import render_bev

__all__ = [
    "EXIT_USER_ERROR",
    "ConfigError",
    "DatasetError",
    "FrameStore",
    "GuardedGroup",
    "OutputError",
    "ScanConfig",
    "Sequence",
    "UserError",
    "atomic_write_bytes",
    "atomic_write_parquet",
    "atomic_write_text",
    "code_version",
    "config_from_dict",
    "file_sha256",
    "full_scan_points",
    "prepare_points",
    "range_mask",
    "read_scan",
    "read_toml",
    "render_bev",
    "tables_from_dict",
    "tables_to_dict",
    "to_toml",
    "unknown_key",
    "UserFacingError",
    "RunOptions",
    "parse_frame_range",
    "plain_name",
    "voxel_downsample",
    "COUNT",
    "INDEX",
    "NON_NEGATIVE",
    "POSITIVE",
    "FiniteFloat",
    "output_file",
    "output_folder",
    "DiskFullError",
    "atomic_write_json",
    "check_writable",
    "json_text",
    "open_no_follow",
    "real_dir",
    "refuse_link",
    "refuse_links_inside",
    "write_error",
    "lidiff_pose",
    "read_calib",
    "read_camera_poses",
    "read_static_map",
    "DEFAULT_POINT_BUDGET",
    "Recording",
    "RerunMissing",
    "cloud",
    "require_rerun",
]
