from __future__ import annotations

import numpy as np

from gtrefine.core.geometry import (
    make_transform,
    mean_displacement,
    rotation_about_z,
    rotation_angle_deg,
    rotation_from_rotvec,
    transform_points,
    translation_norm,
)


def test_rotation_angle_and_translation_of_a_known_transform():
    transform = make_transform(
        rotation_from_rotvec(np.radians(3.0) * np.array([0.6, 0.0, 0.8])), [0.3, 0.4, 0.0]
    )
    assert abs(rotation_angle_deg(transform) - 3.0) < 1e-9
    assert abs(translation_norm(transform) - 0.5) < 1e-12


def test_rodrigues_agrees_with_rotation_about_z():
    np.testing.assert_allclose(rotation_from_rotvec([0, 0, 0.7]), rotation_about_z(0.7), atol=1e-15)


def test_mean_displacement_of_a_translation_and_a_rotation():
    points = np.array([[1.0, 0, 0], [0, 2.0, 0], [-3.0, 0, 0]])
    assert abs(mean_displacement(points, make_transform(translation=[0, 0, 0.2])) - 0.2) < 1e-12
    quarter = make_transform(rotation_about_z(np.pi / 2))
    expected = np.mean([np.sqrt(2) * 1, np.sqrt(2) * 2, np.sqrt(2) * 3])
    assert abs(mean_displacement(points, quarter) - expected) < 1e-12
    np.testing.assert_allclose(
        transform_points(points, quarter), [[0, 1, 0], [-2, 0, 0], [0, -3, 0]], atol=1e-12
    )


def test_rotation_angle_is_accurate_for_tiny_angles():
    for degrees in (1e-6, 1e-3, 0.5, 179.0):
        transform = make_transform(
            rotation_from_rotvec(np.radians(degrees) * np.array([0.0, 0.6, 0.8]))
        )
        assert abs(rotation_angle_deg(transform) - degrees) < 1e-9 * max(1.0, degrees)
