"""The street's centre line and its cross-section, and the street coordinates built on them.

Street coordinates: ``s`` metres along the centre line, ``d`` metres to its left (negative: right),
``h`` metres above the centre line's elevation. Everything in the scene is laid out in them and
mapped to the map frame (x, y horizontal, z up) by :meth:`Road.to_world`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gtrefine.synth.config import BLOCK_CORNERS, SynthConfig

TABLE_STEP = 0.25  # metres between tabulated centre-line points
ROAD, PARKING, SIDEWALK, TERRAIN, LANE_MARKING = 40, 44, 48, 72, 60
DASH_LENGTH = 3.0  # dashed lane lines: 3 m painted, 3 m gap
TERRAIN_STEP = 2.0
TERRAIN_BUMP = 0.04  # metres, the unevenness of the ground beside the street
ROAD_REFLECTIVITY = 0.22
ROAD_CROSS_SLOPE = 0.02  # the road falls by 2 % from the centre line towards the kerbs
SIDEWALK_CROSS_SLOPE = 0.02  # the sidewalk rises by 2 % away from the kerb


def integrate_heading(s: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The centre line's x and y from 0 at ``s[0]``: the trapezoid rule on its heading's cosine
    and sine."""
    steps = np.diff(s)
    x = np.concatenate([[0.0], np.cumsum(steps * (np.cos(heading[1:]) + np.cos(heading[:-1])) / 2)])
    y = np.concatenate([[0.0], np.cumsum(steps * (np.sin(heading[1:]) + np.sin(heading[:-1])) / 2)])
    return x, y


@dataclass(frozen=True)
class Road:
    s: np.ndarray  # (K,) tabulated arc lengths
    x: np.ndarray  # (K,) centre line in the map frame
    y: np.ndarray
    heading_terms: np.ndarray  # (2, 3) rows of amplitude (rad), wavenumber (rad/m), phase
    grade_terms: np.ndarray  # (3,) grade amplitude, wavenumber (rad/m), phase
    period: float = 0.0  # length of a closed centre line (s wraps round it); 0: an open street

    @staticmethod
    def generate_block(config: SynthConfig, rng: np.random.Generator) -> Road:
        """A closed centre line of ``config.block_length`` metres: the heading turns by 2 pi once
        round, its rate swinging by +-BLOCK_CORNERS four times (rounded corners), the grade
        periodic too. One sine of four or more periods closes the loop exactly (its Fourier
        series has no term of one period); the trapezoid sums' last millimetres are spread."""
        length = config.block_length
        phases = rng.uniform(0, 2 * np.pi, size=2)
        corners = 4 * 2 * np.pi / length
        heading_terms = np.array([[BLOCK_CORNERS / 4, corners, phases[0]]])
        waves = max(1, round(length / config.grade_wavelength))
        grade_terms = np.array([config.grade, 2 * np.pi * waves / length, phases[1]])
        s = np.linspace(0.0, length, round(length / TABLE_STEP) + 1)
        road = Road(s, np.zeros_like(s), np.zeros_like(s), heading_terms, grade_terms, length)
        x, y = integrate_heading(s, road.heading(s))
        return Road(s, x - x[-1] * s / length, y - y[-1] * s / length, *road_terms(road))

    @staticmethod
    def generate(config: SynthConfig, s_min: float, s_max: float, rng: np.random.Generator) -> Road:
        amplitude = np.radians(config.heading_amplitude_deg)
        wavenumber = 2 * np.pi / config.heading_wavelength
        phases = rng.uniform(0, 2 * np.pi, size=3)
        heading_terms = np.array(
            [[amplitude, wavenumber, phases[0]], [0.35 * amplitude, 2.7 * wavenumber, phases[1]]]
        )
        grade_terms = np.array([config.grade, 2 * np.pi / config.grade_wavelength, phases[2]])
        s = np.arange(s_min, s_max + TABLE_STEP, TABLE_STEP)
        road = Road(s, np.zeros_like(s), np.zeros_like(s), heading_terms, grade_terms)
        x, y = integrate_heading(s, road.heading(s))
        return Road(s, x, y, heading_terms, grade_terms)

    def heading(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        heading = sum(a * np.sin(k * s + p) for a, k, p in self.heading_terms)
        return heading + 2 * np.pi / self.period * s if self.period else heading

    def wrapped(self, s: np.ndarray) -> np.ndarray:
        """``s`` on the tabulated centre line: modulo the period of a closed street."""
        return np.mod(s, self.period) if self.period else s

    def elevation(self, s: np.ndarray) -> np.ndarray:
        grade, k, phase = self.grade_terms
        return grade / k * np.sin(k * np.asarray(s, dtype=np.float64) + phase)

    def slope(self, s: np.ndarray) -> np.ndarray:
        """dz/ds of the centre line."""
        grade, k, phase = self.grade_terms
        return grade * np.cos(k * np.asarray(s, dtype=np.float64) + phase)

    def to_world(self, s: np.ndarray, d: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Street coordinates (broadcast together, ``s`` within the tabulated range) -> (..., 3)
        map-frame points."""
        s, d, h = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (s, d, h)))
        heading = self.heading(s)
        x = np.interp(self.wrapped(s), self.s, self.x) - d * np.sin(heading)
        y = np.interp(self.wrapped(s), self.s, self.y) + d * np.cos(heading)
        return np.stack([x, y, self.elevation(s) + h], axis=-1)

    def frame(self, s: float) -> np.ndarray:
        """(4, 4) map pose of the street frame at ``s`` on the centre line: x along, y left, z up
        (level)."""
        heading = float(self.heading(s))
        frame = np.eye(4)
        frame[:3, :3] = [
            [np.cos(heading), -np.sin(heading), 0],
            [np.sin(heading), np.cos(heading), 0],
            [0, 0, 1],
        ]
        frame[:3, 3] = self.to_world(s, 0.0, 0.0)
        return frame


def road_terms(road: Road) -> tuple[np.ndarray, np.ndarray, float]:
    return road.heading_terms, road.grade_terms, road.period


@dataclass(frozen=True)
class CrossSection:
    """The ground across the street on one side (d >= 0), mirrored on the other.

    ``d``/``h``: (P,) breakpoints (a kerb is two breakpoints at the same d); segment k between
    breakpoints k and k+1 has ``labels[k]``, ``reflectivity[k]`` and is dashed where ``dashed[k]``.
    """

    d: np.ndarray
    h: np.ndarray
    labels: np.ndarray
    reflectivity: np.ndarray
    dashed: np.ndarray

    @staticmethod
    def of(config: SynthConfig) -> CrossSection:
        road_half, kerb, outer = (
            config.road_half_width,
            config.kerb_offset,
            config.street_half_width,
        )
        points: list[tuple[float, int, float, bool]] = [
            (0.0, LANE_MARKING, 0.7, True),
            (0.06, ROAD, ROAD_REFLECTIVITY, False),
        ]
        for lane in range(1, config.lanes_per_direction):
            points += [
                (lane * config.lane_width - 0.06, LANE_MARKING, 0.7, True),
                (lane * config.lane_width + 0.06, ROAD, ROAD_REFLECTIVITY, False),
            ]
        points += [
            (road_half - 0.3, LANE_MARKING, 0.7, False),
            (road_half - 0.15, ROAD, ROAD_REFLECTIVITY, False),
        ]
        points += [(road_half, PARKING, 0.26, False), (kerb, SIDEWALK, 0.4, False)]
        d = [p[0] for p in points] + [kerb]
        h = [-ROAD_CROSS_SLOPE * v for v in d]
        h[-1] += config.kerb_height
        labels = [p[1] for p in points] + [SIDEWALK]
        reflectivity = [p[2] for p in points] + [0.33]
        dashed = [p[3] for p in points] + [False]
        d.append(outer)
        h.append(h[-1] + SIDEWALK_CROSS_SLOPE * config.sidewalk_width)
        terrain = np.arange(
            outer + TERRAIN_STEP, config.ground_half_width + TERRAIN_STEP / 2, TERRAIN_STEP
        )
        d += list(terrain)
        h += [h[-1]] * len(terrain)
        labels += [TERRAIN] * len(terrain)
        reflectivity += [0.3] * len(terrain)
        dashed += [False] * len(terrain)
        return CrossSection(
            np.array(d),
            np.array(h),
            np.array(labels, np.uint32),
            np.array(reflectivity, np.float32),
            np.array(dashed),
        )

    def height(self, d: np.ndarray) -> np.ndarray:
        """Ground height at lateral offsets ``d``, either side, without the terrain's unevenness."""
        return np.interp(np.abs(np.asarray(d, dtype=np.float64)), self.d, self.h)

    def cross_slope(self, d: float) -> float:
        """dh/dd at ``d``: how much the ground rises towards +d."""
        step = 0.05
        return float((self.height(d + step) - self.height(d - step)) / (2 * step))
