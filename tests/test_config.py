from __future__ import annotations

import pytest

from gtrefine.config import ConfigError, GtConfig, load_config, to_toml


def test_defaults_are_the_papers_v2():
    config = GtConfig()
    assert (config.variant, config.half_window, config.reference_scans) == ("v2", 17, 3)
    assert (config.icp_voxel, config.icp_max_iterations, config.icp_max_correspondence) == (0.35, 4, 1.0)
    assert (config.gate_max_translation, config.gate_max_rotation_deg, config.gate_max_displacement) == (0.5, 5.0, 0.15)
    assert (config.scan_crop_radius, config.anchor_crop_radius, config.voxel_size) == (15.0, 20.0, 0.1)
    assert (config.sor_neighbors, config.sor_std_ratio, config.ror_min_points, config.ror_radius) == (10, 2.0, 5, 0.5)
    assert config.anchor_frame == "pose" and config.uses_icp


def test_toml_round_trip(tmp_path):
    config = GtConfig(variant="v1", icp_max_iterations=30, image_width=1226, image_height=370)
    path = tmp_path / "config.toml"
    path.write_text(to_toml(config))
    assert load_config(path) == config


def test_overrides_win_over_the_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('variant = "v1"\nvoxel_size = 0.2\n')
    config = load_config(path, variant="v2")
    assert config.variant == "v2" and config.voxel_size == 0.2


@pytest.mark.parametrize(
    "text, message",
    [
        ("icp_max_iteration = 4\n", "unknown key 'icp_max_iteration' .*did you mean 'icp_max_iterations'"),
        ('voxel_size = "fine"\n', "voxel_size = 'fine' must be a number"),
        ("half_window = true\n", "half_window = True must be an integer"),
        ('variant = "v9"\n', "variant = 'v9': choose one of"),
        ("voxel_size = -0.1\n", "voxel_size = -0.1: must be > 0"),
        ("image_width = 1226\n", "set both"),
        ("voxel_size = \n", "not valid TOML"),
    ],
)
def test_bad_config_files_name_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as error:
        load_config(path)
    assert "bad.toml" in str(error.value)


def test_integers_are_accepted_for_floats(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("anchor_crop_radius = 25\n")
    assert load_config(path).anchor_crop_radius == 25.0


def test_the_shipped_paper_config_is_the_default():
    from pathlib import Path

    assert load_config(Path(__file__).parents[1] / "pipelines" / "gtrefine" / "paper.toml") == GtConfig()


@pytest.mark.parametrize(
    "text, message",
    [
        ('pose_backend = "libpointmatcher"\n', "pose_backend = 'libpointmatcher': choose one of small_gicp, open3d"),
        ("pose_voxel = 0\n", "pose_voxel = 0.0: must be > 0"),
        ("pose_graph_neighbors = 0\n", "pose_graph_neighbors = 0: must be >= 1"),
        ("pose_covariance_neighbors = 2\n", "pose_covariance_neighbors = 2: must be >= 3"),
        ("pose_crop_radius = 3.0\n", r"min_range = 3.5: must be below pose_crop_radius \(3.0\)"),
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
    assert settings["pose_voxel"] == 0.3 and settings["gate_max_displacement"] == 0.15
    assert "voxel_size" not in settings and "half_window" not in settings and "variant" not in settings
    assert config.replace(voxel_size=0.2, half_window=3).pose_settings() == settings
    assert not config.uses_icp  # v3 places its scans pose-only
