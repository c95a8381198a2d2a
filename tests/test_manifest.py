from __future__ import annotations

import pytest

from gtrefine.errors import BuildError
from gtrefine.io.manifest import input_differences, read_manifest, setting_differences


def test_setting_differences_name_each_changed_key_of_nested_tables():
    saved = {
        "variant": "v2",
        "window": {"half_window": 17, "crop_radius": 20.0},
        "filters": {"voxel_size": 0.1},
    }
    current = {
        "variant": "v2",
        "window": {"half_window": 8, "crop_radius": 20.0},
        "filters": {"voxel_size": 0.2},
    }
    assert setting_differences(saved, current) == [
        "config window.half_window: 17 -> 8",
        "config filters.voxel_size: 0.1 -> 0.2",
    ]
    assert setting_differences(saved, saved) == []
    assert setting_differences({}, {"poses": {"voxel": 0.3}}) == ["config poses.voxel: None -> 0.3"]


def test_input_differences_only_look_at_the_named_keys():
    assert input_differences(
        {"scans": 6, "root": "/a"}, {"scans": 7, "root": "/b"}, ("scans",)
    ) == ["input scans: 6 -> 7"]


def test_a_damaged_manifest_is_refused_by_name_with_the_fix(tmp_path):
    assert read_manifest(tmp_path / "manifest.json", BuildError, "delete it") is None
    path = tmp_path / "manifest.json"
    for text in (
        "{not json",
        "[1, 2]",
        "\udcff".encode("utf-8", "surrogateescape").decode("latin-1"),
    ):
        path.write_text(text, encoding="latin-1")
        with pytest.raises(BuildError, match="manifest.json: not a valid manifest .*delete it"):
            read_manifest(path, BuildError, "delete it")
