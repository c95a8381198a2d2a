"""The ego car's drive along the street: where it is at each frame and the LiDAR's true pose
there."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gtrefine.core.geometry import rotation_from_rotvec
from gtrefine.synth.config import SynthConfig
from gtrefine.synth.road import CrossSection, Road

SPEED_PERIOD = 90.0  # frames of one slow speed-up / slow-down cycle
WANDER_PERIOD = 70.0  # frames of one swing across the lane
BOUNCE = 0.01  # metres of vertical body motion


@dataclass(frozen=True)
class Drive:
    """Smooth ego motion in street coordinates, time in frames (analytic, so any frame can be asked
    for)."""

    speed: float
    speed_variation: float
    lane: float  # d of the lane centre
    wander: float
    jitter: float  # radians
    phases: np.ndarray  # (8,)

    @staticmethod
    def generate(config: SynthConfig, rng: np.random.Generator) -> Drive:
        lane = -(config.lanes_per_direction - 0.5) * config.lane_width
        return Drive(
            config.speed,
            config.speed_variation,
            lane,
            config.lateral_wander,
            np.radians(config.attitude_jitter_deg),
            rng.uniform(0, 2 * np.pi, size=8),
        )

    def along(self, t: np.ndarray) -> np.ndarray:
        """s(t), with ds/dt = speed * (1 + variation * cos(...)), s(0) = 0."""
        k, p = 2 * np.pi / SPEED_PERIOD, self.phases[0]
        return self.speed * (t + self.speed_variation / k * (np.sin(k * t + p) - np.sin(p)))

    def velocity(self, t: np.ndarray) -> np.ndarray:
        k, p = 2 * np.pi / SPEED_PERIOD, self.phases[0]
        return self.speed * (1 + self.speed_variation * np.cos(k * t + p))

    def lateral(self, t: np.ndarray) -> np.ndarray:
        k = 2 * np.pi / WANDER_PERIOD
        return self.lane + self.wander * np.sin(k * t + self.phases[1])

    def lateral_velocity(self, t: np.ndarray) -> np.ndarray:
        k = 2 * np.pi / WANDER_PERIOD
        return self.wander * k * np.cos(k * t + self.phases[1])

    def attitude(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Body pitch and roll jitter (radians) and vertical bounce (metres)."""
        p = self.phases
        pitch = self.jitter * (
            0.6 * np.sin(2 * np.pi * t / 17.3 + p[2]) + 0.4 * np.sin(2 * np.pi * t / 6.1 + p[3])
        )
        roll = self.jitter * (
            0.6 * np.sin(2 * np.pi * t / 23.7 + p[4]) + 0.4 * np.sin(2 * np.pi * t / 7.9 + p[5])
        )
        bounce = BOUNCE * np.sin(2 * np.pi * t / 5.3 + p[6])
        return pitch, roll, bounce


def lidar_poses(
    road: Road, section: CrossSection, drive: Drive, sensor_height: float, frames: int
) -> np.ndarray:
    """(N, 4, 4) true LiDAR poses in the map frame: x forward, y left, z up, ``sensor_height`` above
    the road."""
    t = np.arange(frames, dtype=np.float64)
    s, d = drive.along(t), drive.lateral(t)
    yaw = np.arctan2(drive.lateral_velocity(t), drive.velocity(t))
    pitch, roll, bounce = drive.attitude(t)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for j in range(frames):
        heading = float(road.heading(s[j]))
        grade = float(road.slope(s[j]))
        forward = np.array([np.cos(heading), np.sin(heading), grade])
        forward /= np.linalg.norm(forward)
        left = np.array([-np.sin(heading), np.cos(heading), 0.0])
        up = np.cross(forward, left)
        street_frame = np.stack([forward, left, up], axis=1)
        crown = np.arctan(section.cross_slope(d[j]))
        body = rotation_from_rotvec(np.array([0.0, 0.0, yaw[j]]))
        body = (
            body
            @ rotation_from_rotvec(np.array([0.0, pitch[j], 0.0]))
            @ rotation_from_rotvec(np.array([roll[j] + crown, 0.0, 0.0]))
        )
        rotation = street_frame @ body
        ground = road.to_world(s[j], d[j], section.height(d[j]))
        poses[j, :3, :3] = rotation
        poses[j, :3, 3] = ground + rotation[:, 2] * (sensor_height + bounce[j])
    return poses
