"""Odometry-like drift for the written poses, and how large it is over a ground-truth window.

Each frame-to-frame motion of the true LiDAR poses is perturbed by a small rigid error in the
LiDAR frame of the later scan: ``W_j = W_{j-1} @ inv(G_{j-1}) @ G_j @ exp(e_j)`` with
``e_j = drift * (b_j + n_j)``: a bias ``b`` (of a set size in a random direction, translation and
rotation apart, drawn once per sequence, then walking slowly) plus white noise ``n``; with
``drift_mode = "odometry"`` the bias keeps its first value, so the
error over a window does not grow with the sequence's length. Pose error is zero at frame 0 and
grows roughly linearly (bias) with a random walk on top.
"""

from __future__ import annotations

import numpy as np

from gtrefine.core.geometry import make_transform, rotation_angle_deg, rotation_from_rotvec
from gtrefine.synth.config import SynthConfig


def drifted_poses(
    true_poses: np.ndarray, config: SynthConfig, rng: np.random.Generator
) -> np.ndarray:
    """(N, 4, 4) written LiDAR poses drifting away from ``true_poses`` (N, 4, 4); exact where drift
    = 0."""
    if config.drift == 0:
        return true_poses.copy()
    rotation = np.radians
    walk_sigma = np.array(
        [config.bias_walk_translation] * 3 + [rotation(config.bias_walk_rotation_deg)] * 3
    )
    noise_sigma = np.array(
        [config.noise_translation] * 3 + [rotation(config.noise_rotation_deg)] * 3
    )
    directions = rng.normal(size=(2, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    bias = np.concatenate(
        [
            config.bias_translation * directions[0],
            rotation(config.bias_rotation_deg) * directions[1],
        ]
    )
    written = np.empty_like(true_poses)
    written[0] = true_poses[0]
    for j in range(1, len(true_poses)):
        error = config.drift * (bias + rng.normal(0.0, noise_sigma))
        step = make_transform(rotation_from_rotvec(error[3:]), error[:3])
        written[j] = written[j - 1] @ (np.linalg.inv(true_poses[j - 1]) @ true_poses[j]) @ step
        if config.drift_mode == "walk":
            bias = bias + rng.normal(0.0, walk_sigma)
    return written


def relative_errors(
    true_poses: np.ndarray, written_poses: np.ndarray, offset: int
) -> tuple[np.ndarray, np.ndarray]:
    """Error of the written placement of scan i + offset relative to scan i, for every i:
    (M,) translation in metres (how far the later scan's origin lands from where it should) and
    (M,) rotation in degrees."""
    count = len(true_poses) - offset
    translation, rotation = np.zeros(max(count, 0)), np.zeros(max(count, 0))
    for i in range(count):
        true_relative = np.linalg.inv(true_poses[i]) @ true_poses[i + offset]
        written_relative = np.linalg.inv(written_poses[i]) @ written_poses[i + offset]
        error = np.linalg.inv(written_relative) @ true_relative
        translation[i] = np.linalg.norm(error[:3, 3])
        rotation[i] = rotation_angle_deg(error)
    return translation, rotation


def drift_summary(
    true_poses: np.ndarray, written_poses: np.ndarray, half_window: int = 17
) -> dict[str, dict[str, float]]:
    """Median and max relative pose error between neighbours ("frame_to_frame"), at the ends of
    ±half_window windows about each anchor ("window_end") and over all pairs of a window ("window"),
    plus the absolute error of the last pose ("sequence_end"). An error of scan j relative to
    anchor i has the same size as that of i relative to j, so offsets 1..half_window cover the
    window."""
    half_window = max(1, min(half_window, len(true_poses) - 1))
    summary = {}

    def describe(translation: np.ndarray, rotation: np.ndarray) -> dict[str, float]:
        if not len(translation):
            return {"pairs": 0}
        return {
            "pairs": int(len(translation)),
            "translation_median_m": float(np.median(translation)),
            "translation_max_m": float(translation.max()),
            "rotation_median_deg": float(np.median(rotation)),
            "rotation_max_deg": float(rotation.max()),
        }

    summary["frame_to_frame"] = describe(*relative_errors(true_poses, written_poses, 1))
    summary["window_end"] = describe(*relative_errors(true_poses, written_poses, half_window))
    pairs = [relative_errors(true_poses, written_poses, k) for k in range(1, half_window + 1)]
    summary["window"] = describe(
        np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
    )
    summary["sequence_end"] = describe(
        *relative_errors(true_poses, written_poses, len(true_poses) - 1)
    )
    summary["window_end"]["offset"] = half_window
    return summary


def format_summary(summary: dict[str, dict[str, float]]) -> str:
    lines = [
        f"{'written vs true pose error':<28}{'pairs':>6}{'median m':>10}{'max m':>9}{'median deg':>12}{'max deg':>9}"
    ]
    names = {
        "frame_to_frame": "frame to frame",
        "window_end": f"window end (±{summary['window_end'].get('offset', '')})",
        "window": "whole window",
        "sequence_end": "first to last frame",
    }
    for key, name in names.items():
        row = summary[key]
        if not row.get("pairs"):
            continue
        lines.append(
            f"{name:<28}{row['pairs']:>6}{row['translation_median_m']:>10.3f}{row['translation_max_m']:>9.3f}"
            f"{row['rotation_median_deg']:>12.3f}{row['rotation_max_deg']:>9.3f}"
        )
    return "\n".join(lines)
