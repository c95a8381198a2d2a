from __future__ import annotations

from pathlib import Path

import pytest

from gtrefine.config import (
    POSE_BACKENDS,
    SECTIONS,
    ConfigError,
    FilterConfig,
    GtConfig,
    IcpConfig,
    ScanConfig,
    WindowConfig,
    load_config,
    to_toml,
)
from gtrefine.core.gicp import BACKENDS

REPO = Path(__file__).parents[1]


def test_defaults_are_the_papers_v2():
    config = GtConfig()
    assert (config.variant, config.window.half_window, config.icp.reference_scans) == ("v2", 17, 3)
    assert (config.icp.voxel, config.icp.max_iterations, config.icp.max_correspondence) == (
        0.35,
        4,
        1.0,
    )
    assert (
        config.gates.max_translation,
        config.gates.max_rotation_deg,
        config.gates.max_displacement,
    ) == (0.5, 5.0, 0.15)
    assert (config.scan.crop_radius, config.window.crop_radius, config.filters.voxel_size) == (
        15.0,
        20.0,
        0.1,
    )
    f = config.filters
    assert (f.sor_neighbors, f.sor_std_ratio, f.ror_min_points, f.ror_radius) == (10, 2.0, 5, 0.5)
    assert config.window.anchor_frame == "pose" and config.uses_icp


def test_toml_round_trip_is_sectioned(tmp_path):
    config = GtConfig(
        variant="v1",
        icp=IcpConfig(max_iterations=30),
        scan=ScanConfig(image_width=1226, image_height=370),
    )
    path = tmp_path / "config.toml"
    text = to_toml(config, "header")
    assert (
        text.startswith('# header\nvariant = "v1"\n')
        and "\n[icp]\n" in text
        and "max_iterations = 30\n" in text
    )
    path.write_text(text)
    assert load_config(path) == config


def test_variant_from_the_command_line_wins_over_the_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('variant = "v1"\n[filters]\nvoxel_size = 0.2\n')
    config = load_config(path, variant="v2")
    assert config.variant == "v2" and config.filters.voxel_size == 0.2


def test_old_flat_files_load_into_their_sections_with_a_notice(tmp_path, capsys):
    path = tmp_path / "old.toml"
    path.write_text(
        'variant = "v1"\nvoxel_size = 0.2\nicp_min_points = 30\npose_backend = '
        '"open3d"\nanchor_crop_radius = 25\n'
    )
    config = load_config(path)
    assert config.filters.voxel_size == 0.2 and config.gates.min_points == 30
    assert config.poses.backend == "open3d" and config.window.crop_radius == 25.0
    notice = capsys.readouterr().err
    assert "old.toml" in notice and "voxel_size -> [filters] voxel_size" in notice


def test_a_flat_key_and_its_section_key_together_are_refused(tmp_path):
    path = tmp_path / "both.toml"
    path.write_text("voxel_size = 0.2\n[filters]\nvoxel_size = 0.3\n")
    with pytest.raises(ConfigError, match="both.toml: voxel_size and \\[filters\\] voxel_size"):
        load_config(path)


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "[icp]\nmax_iteration = 4\n",
            "unknown key in \\[icp\\] 'max_iteration' .*did you mean 'max_iterations'",
        ),
        ("[filter]\nvoxel_size = 0.1\n", "unknown key or table 'filter' .*did you mean 'filters'"),
        ('[filters]\nvoxel_size = "fine"\n', "filters.voxel_size = 'fine' must be a number"),
        ("[window]\nhalf_window = true\n", "window.half_window = True must be an integer"),
        ('variant = "v9"\n', "variant = 'v9': choose one of"),
        ("[filters]\nvoxel_size = -0.1\n", "voxel_size = -0.1: must be a finite number > 0"),
        ("[filters]\nvoxel_size = inf\n", "voxel_size = inf: must be a finite number > 0"),
        ("[filters]\nror_radius = nan\n", "ror_radius = nan: must be a finite number > 0"),
        (
            "[output]\nframes_per_shard = 1000001\n",
            "frames_per_shard = 1000001: must be <= 1,000,000",
        ),
        ("[scan]\nimage_width = 1226\n", "set both"),
        ("filters = 3\n", "filters must be a table"),
        ("[filters]\nvoxel_size = \n", "not valid TOML"),
        ('[speed]\nmode = "turbo"\n', "mode = 'turbo': choose one of exact, fast, compiled"),
        ("[speed]\nmode = true\n", "speed.mode = True must be a string"),
        ("[speed]\nfast = true\n", "unknown key in \\[speed\\] 'fast'"),
    ],
)
def test_bad_config_files_name_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as error:
        load_config(path)
    assert "bad.toml" in str(error.value)


def test_unreadable_config_files_are_refused_by_name(tmp_path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    with pytest.raises(ConfigError, match="binary.toml: not a text file"):
        load_config(binary)
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 3000 + "]" * 3000 + "\n")
    with pytest.raises(ConfigError, match="deep.toml: .*nested too deeply"):
        load_config(deep)
    with pytest.raises(ConfigError, match="missing.toml: config file not found"):
        load_config(tmp_path / "missing.toml")


def test_integers_are_accepted_for_floats(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[window]\ncrop_radius = 25\n")
    assert load_config(path).window.crop_radius == 25.0


def test_the_shipped_paper_config_is_the_default():
    assert load_config(REPO / "pipelines" / "gtrefine" / "paper.toml") == GtConfig()


@pytest.mark.parametrize(
    "text, message",
    [
        (
            '[poses]\nbackend = "libpointmatcher"\n',
            "backend = 'libpointmatcher': choose one of small_gicp, open3d",
        ),
        ("[poses]\nvoxel = 0\n", "voxel = 0.0: must be a finite number > 0"),
        ("[poses]\ngraph_neighbors = 0\n", "graph_neighbors = 0: must be >= 1"),
        ("[poses]\ncovariance_neighbors = 2\n", "covariance_neighbors = 2: must be >= 3"),
        (
            "[poses]\ncrop_radius = 3.0\n",
            r"scan.min_range = 3.5: must be below the poses range \(3.0\)",
        ),
    ],
)
def test_bad_pose_settings_are_refused(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_pose_settings_are_the_keys_the_refinement_reads():
    config = GtConfig(variant="v3")
    settings = config.pose_settings()
    assert settings["poses"]["voxel"] == 0.3 and settings["gates"]["max_displacement"] == 0.15
    assert settings["scan"] == {"min_range": 3.5, "drop_moving": True}
    assert "filters" not in settings and "window" not in settings and "variant" not in settings
    changed = config.replace(
        filters=FilterConfig(voxel_size=0.2), window={"half_window": 3}, scan={"crop_radius": 12.0}
    )
    assert changed.pose_settings() == settings
    assert config.replace(scan={"min_range": 2.0}).pose_settings() != settings
    assert not config.uses_icp  # v3 places its scans pose-only


def test_every_section_is_in_the_paper_config_and_every_backend_is_registered():
    text = (REPO / "pipelines" / "gtrefine" / "paper.toml").read_text()
    assert all(f"[{name}]" in text for name in SECTIONS)
    assert set(POSE_BACKENDS) == set(BACKENDS)
    assert WindowConfig().replace(half_window=2).half_window == 2


@pytest.mark.parametrize(
    "mode, fast_filters", [("exact", False), ("fast", True), ("compiled", True)]
)
def test_speed_mode_is_compiled_unless_asked_and_is_saved(tmp_path, mode, fast_filters):
    assert GtConfig().speed.mode == "compiled" and GtConfig().speed.fast
    path = tmp_path / "speed.toml"
    path.write_text(f'[speed]\nmode = "{mode}"\n')
    config = load_config(path, variant="v1")
    assert (
        config.speed.mode == mode and config.speed.fast == fast_filters and config.variant == "v1"
    )
    saved = tmp_path / "saved.toml"
    saved.write_text(to_toml(config))
    assert f'[speed]\nmode = "{mode}"' in saved.read_text() and load_config(saved) == config


def test_a_saved_config_without_speed_reads_as_exact_and_a_file_without_it_as_the_default(tmp_path):
    saved = GtConfig().to_dict()
    del saved["speed"]  # a manifest written before [speed] existed
    assert GtConfig.from_saved(saved).speed.mode == "exact"
    assert GtConfig.from_saved({**saved, "speed": {"mode": "fast"}}).speed.mode == "fast"
    assert GtConfig.from_dict(saved).speed.mode == "compiled"
