"""A simulated spinning 64-beam LiDAR (HDL-64E-like) cast with Open3D's RaycastingScene.

The static street is one scene, built once; the moving cars of a frame are a second, small scene;
each ray takes the nearer of the two hits. Returns carry Gaussian range noise, random dropout,
loss at grazing incidence, and a remission from the surface's reflectivity and incidence angle.
Points are written ring by ring (top beam first), each ring sweeping clockwise from behind.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from gtrefine.synth.config import SynthConfig
from gtrefine.synth.mesh import Mesh


def beam_elevations_deg(config: SynthConfig) -> np.ndarray:
    """(beams,) elevation of each laser, top first: a dense upper block and a sparser lower
    block."""
    upper = np.linspace(config.fov_up_deg, config.upper_block_bottom_deg, config.upper_beams)
    lower = np.linspace(
        config.lower_block_top_deg, config.fov_down_deg, config.beams - config.upper_beams
    )
    return np.concatenate([upper, lower])


def ray_directions(config: SynthConfig) -> np.ndarray:
    """(beams * azimuth_steps, 3) unit directions in the LiDAR frame (x forward, y left, z up),
    ring-major."""
    elevation = np.radians(beam_elevations_deg(config))[:, None]
    azimuth = np.pi - 2 * np.pi * np.arange(config.azimuth_steps) / config.azimuth_steps
    directions = np.stack(
        np.broadcast_arrays(
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ),
        axis=-1,
    )
    return directions.reshape(-1, 3)


def raycasting_scene(mesh: Mesh, threads: int) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene(nthreads=threads)
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
    )
    return scene


class Scanner:
    def __init__(self, static: Mesh, config: SynthConfig, threads: int = 0):
        self.config = config
        self.static = static
        self.threads = threads
        self.scene = raycasting_scene(static, threads)
        self.directions = ray_directions(config)

    def _cast(
        self, scene: o3d.t.geometry.RaycastingScene, rays: o3d.core.Tensor
    ) -> tuple[np.ndarray, ...]:
        hits = scene.cast_rays(rays, nthreads=self.threads)
        return (
            hits["t_hit"].numpy(),
            hits["primitive_ids"].numpy(),
            hits["primitive_normals"].numpy(),
        )

    def scan(
        self, pose: np.ndarray, moving: Mesh, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """One sweep from LiDAR ``pose`` (world frame): (N, 4) float32 x y z remission in the LiDAR
        frame and (N,) uint32 labels. ``rng`` draws the same numbers whatever the rays hit."""
        config = self.config
        count = len(self.directions)
        range_noise = rng.normal(0.0, config.range_noise, count)
        kept = rng.random(count) >= config.dropout
        remission_noise = rng.normal(0.0, config.remission_noise, count)

        # einsum, not BLAS: right after a cast, Open3D's worker threads still spin and a threaded
        # matrix product on 2 cores takes 15x longer.
        world_directions = np.einsum("ij,kj->ik", self.directions, pose[:3, :3])
        rays = np.empty((count, 6), dtype=np.float32)
        rays[:, :3] = pose[:3, 3]
        rays[:, 3:] = world_directions
        rays = o3d.core.Tensor(rays)
        distance, primitive, normal = self._cast(self.scene, rays)
        labels = np.zeros(count, np.uint32)
        reflectivity = np.zeros(count, np.float32)
        hit = np.isfinite(distance)
        labels[hit] = self.static.labels[primitive[hit]]
        reflectivity[hit] = self.static.reflectivity[primitive[hit]]
        if len(moving):
            moving_distance, moving_primitive, moving_normal = self._cast(
                raycasting_scene(moving, self.threads), rays
            )
            nearer = moving_distance < distance
            distance = np.where(nearer, moving_distance, distance)
            normal = np.where(nearer[:, None], moving_normal, normal)
            labels[nearer] = moving.labels[moving_primitive[nearer]]
            reflectivity[nearer] = moving.reflectivity[moving_primitive[nearer]]

        with np.errstate(invalid="ignore"):
            incidence = np.abs(np.einsum("ij,ij->i", normal.astype(np.float64), world_directions))
            valid = (
                np.isfinite(distance)
                & (distance >= config.min_range)
                & (distance <= config.max_range)
                & (incidence >= np.sin(np.radians(config.grazing_cutoff_deg)))
                & kept
            )
        measured = distance[valid].astype(np.float64) + range_noise[valid]
        points = np.empty((int(valid.sum()), 4), dtype=np.float32)
        points[:, :3] = self.directions[valid] * measured[:, None]
        remission = reflectivity[valid] * (0.4 + 0.6 * incidence[valid]) + remission_noise[valid]
        points[:, 3] = np.clip(remission, 0.0, 0.99)
        return points, labels[valid]
