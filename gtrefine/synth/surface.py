"""Dense random samples of the true static surfaces near the trajectory (written to surface.npz)."""

from __future__ import annotations

import os
import zipfile

import numpy as np
from scipy.spatial import cKDTree

from gtrefine.synth.mesh import Mesh

TRACK_STEP = 0.25  # metres between points of the densified trajectory used for the distance test


def densified_track(positions: np.ndarray) -> np.ndarray:
    """(N, 3) sensor positions -> (M, 2) horizontal points along the polyline, TRACK_STEP apart."""
    points = [positions[:1, :2]]
    for a, b in zip(positions[:-1, :2], positions[1:, :2]):
        count = max(1, int(np.ceil(np.linalg.norm(b - a) / TRACK_STEP)))
        points.append(a + (b - a) * (np.arange(1, count + 1) / count)[:, None])
    return np.concatenate(points)


def sample_surface(
    mesh: Mesh, positions: np.ndarray, radius: float, spacing: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Uniform random points, one per ``spacing``² of area on average, on the triangles of ``mesh``
    within ``radius`` (horizontally) of the trajectory through ``positions``.
    Returns (M, 3) float32 points and (M,) uint32 labels of their triangles."""
    track = cKDTree(densified_track(positions))
    corners = mesh.vertices[mesh.triangles]  # (T, 3, 3)
    extent = np.linalg.norm(corners - corners.mean(axis=1, keepdims=True), axis=2).max(axis=1)
    near, _ = track.query(corners.mean(axis=1)[:, :2])
    candidates = np.nonzero(near <= radius + extent + TRACK_STEP)[0]
    corners = corners[candidates]
    area = 0.5 * np.linalg.norm(
        np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1
    )
    expected = area / spacing**2
    counts = np.floor(expected).astype(np.int64) + (rng.random(len(expected)) < expected % 1)
    owner = np.repeat(np.arange(len(candidates)), counts)
    first, second = rng.random((2, len(owner)))
    root = np.sqrt(first)
    a, b, c = corners[owner, 0], corners[owner, 1], corners[owner, 2]
    points = (
        (1 - root)[:, None] * a + (root * (1 - second))[:, None] * b + (root * second)[:, None] * c
    )
    inside = (near[candidates] + extent[candidates] <= radius)[
        owner
    ]  # whole triangle inside: no query needed
    border = np.nonzero(~inside)[0]
    inside[border] = track.query(points[border, :2])[0] <= radius
    return points[inside].astype(np.float32), mesh.labels[candidates[owner[inside]]]


def write_surface(
    path: str | os.PathLike, mesh: Mesh, points: np.ndarray, labels: np.ndarray
) -> None:
    """surface.npz: the exact mesh (``vertices``, ``triangles``), the samples (``points``,
    ``labels``).
    Points barely compress and are stored; the rest is deflated. Readable with np.load."""
    arrays = {
        "vertices": (np.asarray(mesh.vertices, np.float64), zipfile.ZIP_DEFLATED),
        "triangles": (np.asarray(mesh.triangles, np.int32), zipfile.ZIP_DEFLATED),
        "points": (np.asarray(points, np.float32), zipfile.ZIP_STORED),
        "labels": (np.asarray(labels, np.uint32), zipfile.ZIP_DEFLATED),
    }
    with zipfile.ZipFile(path, "w") as archive:
        for name, (array, compression) in arrays.items():
            entry = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            entry.compress_type = compression
            with archive.open(entry, "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, array, allow_pickle=False)
