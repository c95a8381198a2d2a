"""Rigid transforms on numpy arrays: applying them and measuring how far they move things."""

from __future__ import annotations

import numpy as np


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Applies a (4, 4) rigid transform to (N, 3) points (float64 arithmetic, float64 result)."""
    points = np.asarray(points, dtype=np.float64)
    return points @ transform[:3, :3].T + transform[:3, 3]


def translation_norm(transform: np.ndarray) -> float:
    return float(np.linalg.norm(transform[:3, 3]))


def rotation_angle_deg(transform: np.ndarray) -> float:
    """Angle of the rotation part in degrees (axis-angle magnitude), accurate for tiny angles
    too."""
    rotation = transform[:3, :3]
    skew = np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    return float(
        np.degrees(np.arctan2(0.5 * np.linalg.norm(skew), 0.5 * (np.trace(rotation) - 1.0)))
    )


def mean_displacement(points: np.ndarray, transform: np.ndarray) -> float:
    """Mean of ||T x - x|| over the points: how far the transform moves the cloud on average."""
    if len(points) == 0:
        return 0.0
    moved = transform_points(points, transform) - points
    return float(np.linalg.norm(moved, axis=1).mean())


def rotation_about_z(angle_rad: float) -> np.ndarray:
    cosine, sine = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[cosine, -sine, 0.0], [sine, cosine, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation matrix of an axis-angle vector (radians)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec)
    if angle < 1e-15:
        return np.eye(3)
    axis = rotvec / angle
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


def make_transform(
    rotation: np.ndarray | None = None, translation: np.ndarray | None = None
) -> np.ndarray:
    transform = np.eye(4)
    if rotation is not None:
        transform[:3, :3] = rotation
    if translation is not None:
        transform[:3, 3] = translation
    return transform
