"""The typed configuration of the synthetic sequence generator, validated once, loadable from
TOML."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from typing import Any

from gtrefine.config import ConfigError, Section, read_toml

DRIFT_MODES = ("walk", "odometry")
# "straight": one way along an open street; "out_and_back": out along it, a U-turn, back in the
# other lane; "block": round and round a closed street (a rounded block of block_length metres).
ROUTES = ("straight", "out_and_back", "block")
BLOCK_CORNERS = 0.8  # the block's curvature swings by +-80 % about its mean: four rounded corners
MAX_SPEED = 50.0  # metres a frame


# The settings that must be > 0, and those that must be >= 0.
_POSITIVE = (
    "beams",
    "azimuth_steps",
    "sensor_height",
    "max_range",
    "speed",
    "frame_period",
    "heading_wavelength",
    "grade_wavelength",
    "lanes_per_direction",
    "lane_width",
    "sidewalk_width",
    "margin",
    "ground_half_width",
    "building_length_min",
    "building_height_min",
    "building_depth_min",
    "gap_length_min",
    "pole_spacing",
    "tree_spacing",
    "moving_car_spacing",
    "moving_speed_min",
    "surface_spacing",
    "surface_radius",
    "block_length",
)
_NON_NEGATIVE = (
    "min_range",
    "range_noise",
    "grazing_cutoff_deg",
    "remission_noise",
    "speed_variation",
    "lateral_wander",
    "attitude_jitter_deg",
    "heading_amplitude_deg",
    "grade",
    "parking_width",
    "kerb_height",
    "setback_max",
    "drift",
    "bias_translation",
    "bias_rotation_deg",
    "bias_walk_translation",
    "bias_walk_rotation_deg",
    "noise_translation",
    "noise_rotation_deg",
)


@dataclass(frozen=True)
class SynthConfig(Section):
    # Sensor: a spinning 64-beam LiDAR like KITTI's Velodyne HDL-64E, rays in a beams x azimuth
    # grid.
    beams: int = 64
    upper_beams: int = (
        32  # the upper block, from fov_up_deg down to upper_block_bottom_deg (denser)
    )
    azimuth_steps: int = 1875
    fov_up_deg: float = 2.0
    upper_block_bottom_deg: float = -8.33
    lower_block_top_deg: float = -8.83
    fov_down_deg: float = -24.8
    sensor_height: float = 1.73  # above the road surface
    min_range: float = 0.9
    max_range: float = 120.0
    range_noise: float = 0.02  # standard deviation along the ray, metres
    dropout: float = 0.01  # share of returns lost at random
    grazing_cutoff_deg: float = 1.5  # returns at incidence flatter than this are lost
    remission_noise: float = 0.03
    # Trajectory of the ego car, time in frames.
    speed: float = 1.0  # metres a frame
    speed_variation: float = 0.15  # relative amplitude of slow speed changes
    lateral_wander: float = 0.25  # metres, within the lane
    attitude_jitter_deg: float = 0.15  # pitch and roll of the body on its suspension
    frame_period: float = 0.1  # seconds a frame, for times.txt
    # Route of the drive (ROUTES); the routes that revisit write revisits.parquet, the truth of
    # which scans see the same place (gtrefine.synth.revisits).
    route: str = "straight"
    block_length: float = 800.0  # metres once round the block (route = "block")
    # Road: a gently curving, gently sloping street.
    heading_amplitude_deg: float = 15.0
    heading_wavelength: float = 500.0
    grade: float = 0.02  # the steepest slope along the street
    grade_wavelength: float = 300.0
    lanes_per_direction: int = 1
    lane_width: float = 3.3
    parking_width: float = 2.2
    sidewalk_width: float = 2.5
    kerb_height: float = 0.13
    margin: float = 80.0  # street modelled beyond the first and last pose
    ground_half_width: float = 50.0
    # Buildings along both sides.
    building_length_min: float = 8.0
    building_length_max: float = 28.0
    building_height_min: float = 6.0
    building_height_max: float = 20.0
    building_depth_min: float = 8.0
    building_depth_max: float = 14.0
    setback_max: float = (
        5.0  # facade distance behind the sidewalk, drawn per building from 0..setback_max
    )
    gap_probability: float = 0.3
    gap_length_min: float = 3.0
    gap_length_max: float = 12.0
    # Street furniture and vegetation.
    parked_car_probability: float = 0.55  # per parking slot of 5.5..7 m
    pole_spacing: float = 22.0  # mean, per side
    tree_spacing: float = 14.0  # mean, per side
    # Moving cars (labelled 252 moving-car), mean spacing per lane and speed range in metres a
    # frame.
    moving_car_spacing: float = 45.0
    moving_speed_min: float = 0.6
    moving_speed_max: float = 1.4
    # Things that move for part of the sequence, with per-point truth (gtrefine.synth.movers):
    # parked cars that drive off half-way, pedestrians (the last one crossing beyond the drive's
    # end),
    # cyclists on the sidewalks, trucks in the oncoming lane.
    departing_cars: int = 0
    pedestrians: int = 0
    cyclists: int = 0
    trucks: int = 0
    # Drift of the written poses: a random walk with bias on the frame-to-frame motion (LiDAR
    # frame).
    drift: float = 1.0  # scales all drift terms: 0 writes the true poses, 2 doubles the drift
    bias_translation: float = (
        0.012  # metres a frame: size of the initial bias, in a random direction
    )
    bias_rotation_deg: float = 0.035  # degrees a frame: the same for rotation (random axis)
    bias_walk_translation: float = 0.0005  # metres a frame, the bias' own random walk step
    bias_walk_rotation_deg: float = 0.002
    noise_translation: float = 0.004  # metres, white noise on each frame's motion
    noise_rotation_deg: float = 0.01
    # "walk": the bias walks (drift over a window grows with the sequence's length); "odometry": the
    # bias stays as drawn, so every written increment is the true one times a small error of the
    # same
    # statistics all along the sequence, as with real odometry (bias_walk_* are then unused).
    drift_mode: str = "walk"
    # Dense samples of the true static surfaces written to surface.npz.
    surface_spacing: float = 0.05
    surface_radius: float = (
        22.0  # only surfaces within this horizontal distance of the true trajectory
    )
    # Frames "START:STOP" whose stretch of trajectory surface.npz samples ("": all). Long sequences
    # (thousands of frames) are scored on a window of anchors; sampling the whole street would take
    # gigabytes.
    surface_frames: str = ""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        self._check_each_value()
        self._check_choices_and_relations()
        self._check_route()

    def _check_each_value(self) -> None:
        """Each value on its own: finite, of the right sign, within its bounds."""
        for item in fields(self):
            value = getattr(self, item.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{item.name} = {value}: must be a finite number")
        if self.speed > MAX_SPEED:
            raise ConfigError(
                f"speed = {self.speed}: must be at most {MAX_SPEED} m a frame "
                f"({MAX_SPEED * 10:g} m/s at 10 Hz)"
            )
        for name in _POSITIVE:
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be > 0")
        for name in _NON_NEGATIVE:
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 0")
        for name in ("departing_cars", "pedestrians", "cyclists", "trucks"):
            if not 0 <= getattr(self, name) <= 1000:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be between 0 and 1000")
        for name in ("dropout", "parked_car_probability", "gap_probability"):
            if not 0 <= getattr(self, name) < 1:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be in [0, 1)")

    def _check_choices_and_relations(self) -> None:
        """The named choices, and the values that must agree with one another."""
        if self.drift_mode not in DRIFT_MODES:
            raise ConfigError(
                f"drift_mode = {self.drift_mode!r}: choose one of {', '.join(DRIFT_MODES)}"
            )
        if self.surface_frames:
            self.surface_range(1)
        if not 0 < self.upper_beams < self.beams:
            raise ConfigError(
                f"upper_beams = {self.upper_beams}: must be between 1 and beams - 1 = "
                f"{self.beams - 1}"
            )
        if (
            not self.fov_up_deg
            > self.upper_block_bottom_deg
            >= self.lower_block_top_deg
            > self.fov_down_deg
            > -90
        ):
            raise ConfigError(
                "beam angles: need fov_up_deg > upper_block_bottom_deg >= lower_block_top_deg > "
                "fov_down_deg > -90, "
                f"got {self.fov_up_deg}, {self.upper_block_bottom_deg}, "
                f"{self.lower_block_top_deg}, {self.fov_down_deg}"
            )
        if self.min_range >= self.max_range:
            raise ConfigError(
                f"min_range = {self.min_range}: must be below max_range = {self.max_range}"
            )
        if self.speed_variation >= 1:
            raise ConfigError(
                f"speed_variation = {self.speed_variation}: must be below 1 (the car never "
                "reverses)"
            )
        if self.moving_speed_max < self.moving_speed_min:
            raise ConfigError("moving_speed_max: must be >= moving_speed_min")
        for low, high in (
            ("building_length_min", "building_length_max"),
            ("building_height_min", "building_height_max"),
            ("building_depth_min", "building_depth_max"),
            ("gap_length_min", "gap_length_max"),
        ):
            if getattr(self, high) < getattr(self, low):
                raise ConfigError(
                    f"{high} = {getattr(self, high)}: must be >= {low} = {getattr(self, low)}"
                )
        if self.lateral_wander >= self.lane_width / 2:
            raise ConfigError(
                f"lateral_wander = {self.lateral_wander}: must stay inside half a lane "
                f"({self.lane_width / 2})"
            )
        if (
            self.ground_half_width
            <= self.street_half_width + self.setback_max + self.building_depth_max
        ):
            raise ConfigError(
                f"ground_half_width = {self.ground_half_width}: must reach behind the buildings "
                f"(> {self.street_half_width + self.setback_max + self.building_depth_max:g} m)"
            )

    def _check_route(self) -> None:
        if self.route not in ROUTES:
            raise ConfigError(f"route = {self.route!r}: choose one of {', '.join(ROUTES)}")
        if self.route == "straight":
            return
        movers = [
            n for n in ("departing_cars", "pedestrians", "cyclists", "trucks") if getattr(self, n)
        ]
        if movers:
            raise ConfigError(
                f'{movers[0]} = {getattr(self, movers[0])}: movers need route = "straight" '
                f"(route = {self.route!r} has moving cars only in the lanes the ego car never uses)"
            )
        if self.route == "block":
            tightest = self.block_length / (2 * math.pi * (1 + BLOCK_CORNERS))
            if tightest < self.ground_half_width + 10:
                shortest = 2 * math.pi * (1 + BLOCK_CORNERS) * (self.ground_half_width + 10)
                raise ConfigError(
                    f"block_length = {self.block_length}: its corners (radius {tightest:.0f} m) "
                    f"must be wider than ground_half_width + 10 m; use at least "
                    f"{math.ceil(shortest)}"
                )

    @property
    def road_half_width(self) -> float:
        return self.lanes_per_direction * self.lane_width

    @property
    def kerb_offset(self) -> float:
        """Lateral distance of the kerb from the road centre line."""
        return self.road_half_width + self.parking_width

    @property
    def street_half_width(self) -> float:
        """Lateral distance of the sidewalk's outer edge (the building line at zero setback)."""
        return self.kerb_offset + self.sidewalk_width

    def surface_range(self, frames: int) -> range:
        """The frames of a sequence of ``frames`` whose trajectory surface.npz samples."""
        if not self.surface_frames:
            return range(frames)
        try:
            start, stop = (int(v) for v in self.surface_frames.split(":"))
        except ValueError:
            raise ConfigError(
                f'surface_frames = {self.surface_frames!r}: expected START:STOP, e.g. "2000:2060"'
            ) from None
        if not 0 <= start < stop:
            raise ConfigError(f"surface_frames = {self.surface_frames!r}: need 0 <= START < STOP")
        return range(min(start, frames - 1), min(stop, frames))

    @property
    def rays_per_scan(self) -> int:
        return self.beams * self.azimuth_steps


def load_synth_config(path: str | os.PathLike | None = None, **overrides: Any) -> SynthConfig:
    """Defaults, then the TOML file's keys, then ``overrides`` that are not None (CLI options)."""
    values = read_toml(path) if path is not None else {}
    values.update({k: v for k, v in overrides.items() if v is not None})
    return SynthConfig.from_dict(values, source=str(path) if path else "synth config")
