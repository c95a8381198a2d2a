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


@dataclass(frozen=True)
class Path:
    """Where the ego car is at each frame, in street coordinates: ``s`` along, ``d`` across,
    ``yaw`` of the car from the street's direction, and ``direction`` the way the car faces the
    street (0 along it, pi against it, in between in a U-turn), which orients the road's crown."""

    s: np.ndarray
    d: np.ndarray
    yaw: np.ndarray
    direction: np.ndarray


U_TURN_TAPER = 20.0  # metres either side of a U-turn over which the lane wander fades out
U_TURN_SPEED = 0.25  # metres a frame in the U-turn (a turn of 3.3 m across in about 21 frames)
TANGENT_STEP = 1e-3  # frames: the half step of the U-turn route's tangent


def straight_path(drive: Drive, frames: int) -> Path:
    t = np.arange(frames, dtype=np.float64)
    yaw = np.arctan2(drive.lateral_velocity(t), drive.velocity(t))
    return Path(drive.along(t), drive.lateral(t), yaw, np.zeros(frames))


def block_path(drive: Drive, frames: int, period: float) -> Path:
    """Round and round a closed street of ``period`` metres, in the same lane."""
    path = straight_path(drive, frames)
    return Path(np.mod(path.s, period), path.d, path.yaw, path.direction)


def out_and_back_path(drive: Drive, frames: int) -> Path:
    """Out along the street, a U-turn (a half circle about the centre line, from the lane to its
    mirror, at U_TURN_SPEED), and back against the street in the other lane; the turn half-way
    through the frames."""
    radius = abs(drive.lane)
    pause = np.pi * radius / U_TURN_SPEED  # frames in the turn
    fine = np.linspace(0.0, frames, 64 * frames + 1)
    turn = float(drive.along(max(0.0, (frames - 1 - pause) / 2)))
    turn_start = float(np.interp(turn, drive.along(fine), fine))
    shape = (turn, turn_start, pause, radius)
    t = np.arange(frames, dtype=np.float64)
    s, d, direction = _out_and_back(drive, t, shape)
    ahead = _out_and_back(drive, t + TANGENT_STEP, shape)
    behind = _out_and_back(drive, t - TANGENT_STEP, shape)
    yaw = np.arctan2(ahead[1] - behind[1], ahead[0] - behind[0])
    return Path(s, d, yaw, direction)


def _out_and_back(
    drive: Drive, t: np.ndarray, shape: tuple[float, float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, d, direction) at times ``t``; ``shape``: the distance and time the turn starts, the
    frames it lasts, its radius. The drive's own clock (speed changes, wander) stops in the
    turn."""
    turn, turn_start, pause, radius = shape
    before, during = t < turn_start, t < turn_start + pause
    clock = np.where(before, t, np.where(during, turn_start, t - pause))
    u = np.where(  # distance driven
        before,
        drive.along(t),
        np.where(
            during, turn + U_TURN_SPEED * (t - turn_start), drive.along(clock) + np.pi * radius
        ),
    )
    back = u - turn - np.pi * radius  # distance driven since the turn
    from_turn = np.where(before, turn - u, np.maximum(back, 0.0))
    fade = np.clip(from_turn / U_TURN_TAPER, 0.0, 1.0)
    wander = (drive.lateral(clock) - drive.lane) * fade * fade * (3 - 2 * fade)
    angle = np.clip((u - turn) / radius, 0.0, np.pi)
    s = np.where(before, u, np.where(back > 0, turn - back, turn + radius * np.sin(angle)))
    d = np.where(before, drive.lane + wander, np.where(back > 0, -drive.lane - wander, 0.0))
    d = np.where(~before & (back <= 0), drive.lane * np.cos(angle), d)
    return s, d, angle


def lidar_poses(
    road: Road, section: CrossSection, drive: Drive, sensor_height: float, frames: int
) -> np.ndarray:
    """(N, 4, 4) true LiDAR poses in the map frame along the straight route."""
    return poses_along(road, section, straight_path(drive, frames), drive, sensor_height)


def poses_along(
    road: Road, section: CrossSection, path: Path, drive: Drive, sensor_height: float
) -> np.ndarray:
    """(N, 4, 4) true LiDAR poses in the map frame: x forward, y left, z up, ``sensor_height`` above
    the road, the body on its suspension (``drive.attitude``) over the road's crown."""
    frames = len(path.s)
    t = np.arange(frames, dtype=np.float64)
    s, d, yaw = path.s, path.d, path.yaw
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
        facing = path.direction[j]  # the crown rolls the car facing along, pitches it across
        crown_pitch = -np.arctan(section.cross_slope(d[j]) * np.sin(facing))
        body = rotation_from_rotvec(np.array([0.0, 0.0, yaw[j]]))
        body = (
            body
            @ rotation_from_rotvec(np.array([0.0, pitch[j] + crown_pitch, 0.0]))
            @ rotation_from_rotvec(np.array([roll[j] + crown * np.cos(facing), 0.0, 0.0]))
        )
        rotation = street_frame @ body
        ground = road.to_world(s[j], d[j], section.height(d[j]))
        poses[j, :3, :3] = rotation
        poses[j, :3, 3] = ground + rotation[:, 2] * (sensor_height + bounce[j])
    return poses
