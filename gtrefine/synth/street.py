"""A procedural street in the map frame: ground, facades, street furniture, parked and moving cars.

The layout is drawn along the street in street coordinates (see :mod:`gtrefine.synth.road`), each
kind of thing from its own random stream so that one kind's draws never shift another's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gtrefine.core.geometry import make_transform, rotation_about_z
from gtrefine.synth import objects
from gtrefine.synth.config import SynthConfig
from gtrefine.synth.mesh import MAX_EDGE, Mesh, concatenate, grid_quads, label_value, quads
from gtrefine.synth.movers import Mover
from gtrefine.synth.road import (
    DASH_LENGTH,
    ROAD,
    ROAD_REFLECTIVITY,
    TERRAIN,
    TERRAIN_BUMP,
    CrossSection,
    Road,
)

BUILDING, FENCE = 50, 51
GROUND_STEP = 1.0  # metres between ground cross-sections along the street
STRIP_STEP = 2.0  # metres between the cross-sections of fences and hedges
WINDOW_REFLECTIVITY = 0.08
DEPTH_GRID = 0.05  # metres: facade reliefs are snapped to it
# Independent random streams, one per kind of draw (np.random.default_rng([seed, stream, ...])).
(
    STREAM_ROAD,
    STREAM_BUILDINGS,
    STREAM_POLES,
    STREAM_TREES,
    STREAM_PARKED,
    STREAM_MOVING,
    STREAM_GROUND,
    STREAM_DRIVE,
    STREAM_SCAN,
    STREAM_DRIFT,
    STREAM_SURFACE,
    STREAM_MOVERS,
) = range(1, 13)


@dataclass(frozen=True)
class Building:
    side: int  # +1 left of the street, -1 right
    s0: float
    s1: float
    face: float  # |d| of the facade
    depth: float


@dataclass(frozen=True)
class MovingCar:
    d: float  # lane centre
    s0: float  # position at frame 0
    velocity: float  # metres a frame along s, negative against it
    mesh: Mesh  # own frame, labelled 252 with its instance id


@dataclass(frozen=True)
class Street:
    road: Road
    section: CrossSection
    s_min: float
    s_max: float
    static: Mesh  # map frame
    moving_cars: list[MovingCar]
    movers: tuple[Mover, ...] = ()  # things moving for part of the sequence (gtrefine.synth.movers)

    def placement(
        self, s: float, d: float, yaw: float = 0.0, follow_slope: bool = False
    ) -> np.ndarray:
        """(4, 4) map pose of an object standing on the ground at (s, d), turned by ``yaw`` from the
        street."""
        return object_pose(self.road, self.section, s, d, yaw, follow_slope)

    def moving_mesh(self, frame: int, centre_s: float, reach: float) -> Mesh:
        """The moving cars at ``frame`` within ``reach`` metres (along the street) of ``centre_s``,
        map frame."""
        placed = []
        for car in self.moving_cars:
            s = self.road.wrapped(car.s0 + car.velocity * frame)
            if self.visible(s, centre_s, reach):
                yaw = 0.0 if car.velocity > 0 else math.pi
                placed.append(
                    car.mesh.transformed(self.placement(s, car.d, yaw, follow_slope=True))
                )
        for mover in self.movers:
            s, d, moving = mover.state(frame)
            if self.visible(s, centre_s, reach):
                pose = self.placement(s, d, mover.yaw(), follow_slope=True)
                placed.append(mover.labelled(moving).transformed(pose))
        return concatenate(placed)

    def visible(self, s: float, centre_s: float, reach: float) -> bool:
        """Whether a car at ``s`` is on the street and within ``reach`` of ``centre_s``; round a
        closed street, both ways round."""
        period = self.road.period
        if period:
            return abs((s - centre_s + period / 2) % period - period / 2) < reach
        return self.s_min + 3 < s < self.s_max - 3 and abs(s - centre_s) < reach


def rng_for(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, *stream])


def object_pose(
    road: Road, section: CrossSection, s: float, d: float, yaw: float, follow_slope: bool
) -> np.ndarray:
    pose = road.frame(s)
    pose[:3, 3] = road.to_world(s, d, section.height(d))
    if follow_slope:
        pitch = -math.atan(float(road.slope(s)))
        tilt = np.array(
            [
                [math.cos(pitch), 0, math.sin(pitch)],
                [0, 1, 0],
                [-math.sin(pitch), 0, math.cos(pitch)],
            ]
        )
        pose[:3, :3] = pose[:3, :3] @ tilt
    return pose @ make_transform(rotation_about_z(yaw))


def _poles(
    config: SynthConfig,
    road: Road,
    section: CrossSection,
    span: tuple[float, float],
    seed: int,
    parts: list[Mesh],
) -> dict[int, list[float]]:
    """Appends to ``parts`` the poles along both kerbs of ``span``; returns their s by side."""
    s_min, s_max = span
    pole_positions: dict[int, list[float]] = {}
    for side in (1, -1):
        rng = rng_for(seed, STREAM_POLES, side + 1)
        pole_positions[side] = []
        s = s_min + rng.uniform(0, config.pole_spacing)
        while s < s_max - 1:
            d = side * (config.kerb_offset + 0.35)
            parts.append(
                objects.pole(rng, -side).transformed(object_pose(road, section, s, d, 0.0, False))
            )
            pole_positions[side].append(s)
            s += config.pole_spacing * rng.uniform(0.6, 1.4)
    return pole_positions


def _parked_cars(
    config: SynthConfig,
    road: Road,
    section: CrossSection,
    span: tuple[float, float],
    seed: int,
    parts: list[Mesh],
) -> int:
    """Appends to ``parts`` the cars parked along both sides of ``span``; returns the next free
    instance number (the first is 1)."""
    s_min, s_max = span
    instance = 1
    for side in (1, -1):
        rng = rng_for(seed, STREAM_PARKED, side + 1)
        s = s_min + 2.0
        while s < s_max - 8:
            slot = rng.uniform(5.5, 7.0)
            if rng.random() < config.parked_car_probability:
                mesh = objects.car(rng, label_value(objects.CAR, instance))
                d = side * (
                    config.road_half_width + config.parking_width / 2 + rng.uniform(-0.15, 0.15)
                )
                yaw = (math.pi if side > 0 else 0.0) + math.radians(rng.uniform(-2, 2))
                parts.append(
                    mesh.transformed(object_pose(road, section, s + slot / 2, d, yaw, True))
                )
                instance += 1
            s += slot
    return instance


def build_street(
    config: SynthConfig,
    road: Road,
    s_min: float,
    s_max: float,
    ego_lane: float,
    ego_s0: float,
    frames: int,
    seed: int,
) -> Street:
    """Everything along ``road`` between s_min and s_max; moving cars for ``frames`` frames."""
    section = CrossSection.of(config)
    buildings: list[Building] = []
    parts: list[Mesh] = []
    for side in (1, -1):
        side_buildings, meshes = buildings_along(
            road, section, config, side, s_min, s_max, rng_for(seed, STREAM_BUILDINGS, side + 1)
        )
        buildings += side_buildings
        parts += meshes
    parts.append(
        ground(road, section, config, s_min, s_max, buildings, rng_for(seed, STREAM_GROUND))
    )
    pole_positions = _poles(config, road, section, (s_min, s_max), seed, parts)
    for side in (1, -1):
        parts += trees_along(
            road,
            section,
            config,
            side,
            (s_min, s_max),
            buildings,
            pole_positions[side],
            rng_for(seed, STREAM_TREES, side + 1),
        )
    instance = _parked_cars(config, road, section, (s_min, s_max), seed, parts)
    moving = moving_cars(
        config, s_min, s_max, ego_lane, ego_s0, frames, instance, rng_for(seed, STREAM_MOVING)
    )
    return Street(road, section, s_min, s_max, concatenate(parts).welded(), moving)


def ground(
    road: Road,
    section: CrossSection,
    config: SynthConfig,
    s_min: float,
    s_max: float,
    buildings: list[Building],
    rng: np.random.Generator,
) -> Mesh:
    """Road, markings, parking lanes, kerbs, sidewalks and terrain; terrain hidden under buildings
    left out."""
    s = np.arange(s_min, s_max + GROUND_STEP / 2, GROUND_STEP)
    phases = rng.uniform(0, 2 * np.pi, size=2)
    meshes = []
    segments = len(section.d) - 1
    dash_on = (np.floor((s[:-1] - s_min) / DASH_LENGTH) % 2 == 0)[:, None]  # (S-1, 1)
    gap = section.dashed[None, :] & ~dash_on  # (S-1, segments): the unpainted part of a dashed line
    labels = np.where(gap, ROAD, section.labels[None, :]).astype(np.uint32)
    reflectivity = np.where(gap, ROAD_REFLECTIVITY, section.reflectivity[None, :]).astype(
        np.float32
    )
    for side in (1, -1):
        d = side * section.d
        bump = (
            TERRAIN_BUMP
            * np.sin(0.7 * s[:, None] + 1.3 * d[None, :] + phases[0])
            * np.sin(0.45 * s[:, None] - 0.9 * d[None, :] + phases[1])
        )
        h = section.h[None, :] + np.where(section.d[None, :] > config.street_half_width, bump, 0.0)
        grid = road.to_world(s[:, None], d[None, :], h)  # (S, P, 3)
        keep = np.ones((len(s) - 1, segments), dtype=bool)
        for building in buildings:
            if building.side != side:
                continue
            inside_s = (s[:-1] >= building.s0) & (s[1:] <= building.s1)
            inside_d = (section.d[:-1] >= building.face) & (
                section.d[1:] <= building.face + building.depth
            )
            inside_d &= section.labels == TERRAIN
            keep &= ~(inside_s[:, None] & inside_d[None, :])
        corners = grid_quads(grid).reshape(len(s) - 1, segments, 4, 3)
        meshes.append(quads(corners[keep], labels[keep], reflectivity[keep]))
    return concatenate(meshes)


def buildings_along(
    road: Road,
    section: CrossSection,
    config: SynthConfig,
    side: int,
    s_min: float,
    s_max: float,
    rng: np.random.Generator,
) -> tuple[list[Building], list[Mesh]]:
    """Buildings and the gaps between them (open, fenced or hedged) along one side of the street."""
    buildings, meshes = [], []
    s = s_min
    while s < s_max - 1:
        if rng.random() < config.gap_probability:
            length = min(rng.uniform(config.gap_length_min, config.gap_length_max), s_max - s)
            kind = rng.random()
            near = config.street_half_width + rng.uniform(0.0, 0.5)
            if kind < 0.4:
                height = rng.uniform(1.0, 1.8)
                shape = StripShape(s, s + length, near, near + 0.05, height)
                meshes.append(strip(road, section, side, shape, label_value(FENCE), 0.35))
            elif kind < 0.7:
                height, thickness = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0)
                shape = StripShape(s, s + length, near, near + thickness, height)
                meshes.append(
                    strip(
                        road,
                        section,
                        side,
                        shape,
                        label_value(objects.VEGETATION),
                        0.5,
                        rng,
                        roughness=0.1,
                    )
                )
            s += length
            continue
        length = min(rng.uniform(config.building_length_min, config.building_length_max), s_max - s)
        building = Building(
            side,
            s,
            s + length,
            config.street_half_width + rng.uniform(0.0, config.setback_max),
            rng.uniform(config.building_depth_min, config.building_depth_max),
        )
        height = rng.uniform(config.building_height_min, config.building_height_max)
        buildings.append(building)
        meshes.append(building_mesh(road, section, building, height, rng))
        s += length
    return buildings, meshes


@dataclass(frozen=True)
class StripShape:
    """Where a strip stands: along the street from s0 to s1, across it from |d| = near to far
    (m)."""

    s0: float
    s1: float
    near: float
    far: float
    height: float


def strip(
    road: Road,
    section: CrossSection,
    side: int,
    shape: StripShape,
    label: int,
    reflectivity: float,
    rng: np.random.Generator | None = None,
    roughness: float = 0.0,
) -> Mesh:
    """A wall-like strip along the street (fence, hedge) of ``shape``."""
    s0, s1, near, far, height = shape.s0, shape.s1, shape.near, shape.far, shape.height
    count = max(1, math.ceil((s1 - s0) / STRIP_STEP))
    s = np.linspace(s0, s1, count + 1)
    offsets = np.array([near, near, far, far])
    base = float(section.height(near + 0.01)) - 0.2
    heights = np.array([0.0, height + 0.2, height + 0.2, 0.0]) + base
    d = np.broadcast_to(side * offsets, (count + 1, 4)).copy()
    h = np.broadcast_to(heights, (count + 1, 4)).copy()
    if roughness > 0 and rng is not None:
        d[:, 1:3] += side * rng.uniform(-roughness, roughness, size=(count + 1, 2))
        h[:, 1:3] += rng.uniform(-roughness, roughness, size=(count + 1, 2))
    grid = road.to_world(s[:, None], d, h)  # (S, 4, 3)
    faces = grid_quads(grid)  # near face, top, far face
    ends = np.stack([grid[0], grid[-1]])  # the two end caps
    return quads(np.concatenate([faces, ends]), label, reflectivity)


def facade_layout(
    length: float, height: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cell edges along (u) and up (v) the facade, each cell's depth behind the facade plane
    (negative: protruding) and reflectivity: windows, doors, shop fronts, balconies, plinth,
    cornice."""
    wall = rng.uniform(0.3, 0.6)
    bays = max(1, round(length / rng.uniform(2.6, 3.6)))
    bay = length / bays
    opening = rng.uniform(0.4, 0.6)
    u = [
        edge
        for k in range(bays)
        for edge in (k * bay, k * bay + bay * (1 - opening) / 2, k * bay + bay * (1 + opening) / 2)
    ]
    u = np.array(u + [length])
    window_columns = np.arange(1, 3 * bays, 3)
    ground_floor = rng.uniform(3.2, 4.2)
    floor = rng.uniform(2.8, 3.3)
    upper = max(0, int((height - ground_floor) // floor))
    window_height = rng.uniform(1.2, min(1.6, floor - 1.3))
    top = ground_floor + upper * floor
    v = [-0.3, 0.0, 0.5, 2.3, ground_floor]
    for k in range(upper):
        base = ground_floor + k * floor
        v += [base + 1.0, base + 1.0 + window_height, base + floor]
    v.append(top + rng.uniform(0.3, 1.0))
    v = np.array(v)
    depth = np.zeros((len(u) - 1, len(v) - 1))
    reflectivity = np.full(depth.shape, wall)
    window_probability = rng.choice([0.95, 0.7, 0.15])
    window_depth = rng.uniform(0.12, 0.3)
    shop = rng.random() < 0.35
    for column in window_columns:
        kind = rng.random()
        if kind < (0.25 if shop else 0.15):  # recessed entrance
            depth[column, 1:3] = rng.uniform(0.5, 1.2)
            reflectivity[column, 1:3] = 0.2
        elif shop or kind < 0.7:
            depth[column, 2] = 0.25 if shop else window_depth
            reflectivity[column, 2] = WINDOW_REFLECTIVITY
    balcony = rng.uniform(0.9, 1.3) if rng.random() < 0.3 else 0.0
    for k in range(upper):
        parapet_row, window_row = 4 + 3 * k, 5 + 3 * k
        for column in window_columns:
            if rng.random() < window_probability:
                depth[column, window_row] = window_depth
                reflectivity[column, window_row] = WINDOW_REFLECTIVITY
            if balcony and rng.random() < 0.6:
                depth[column - 1 : column + 2, parapet_row] = -balcony
    if rng.random() < 0.3:  # plinth
        plinth = depth[:, :2]
        plinth[plinth == 0] = -0.1
    if rng.random() < 0.5:  # cornice
        depth[:, -1] = -rng.uniform(0.2, 0.4)
    # On a 5 cm grid, steps between cells are 0 or >= 5 cm: no sliver triangles (see mesh.MAX_EDGE).
    return u, v, np.round(depth / DEPTH_GRID) * DEPTH_GRID, reflectivity


def _quads(corners: tuple) -> np.ndarray:
    """(Q, 4, 3) quads from four corners, each a tuple of (Q,) coordinate arrays."""
    return np.stack([np.stack(c, axis=-1) for c in corners], axis=1)


def relief_quads(
    u: np.ndarray,
    v: np.ndarray,
    depth: np.ndarray,
    reflectivity: np.ndarray,
    back: float,
    wall: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface of a facade relief in its own coordinates (u along, v up, w = depth into the
    building):
    each cell's face, the steps between cells of different depth and the two end walls back to
    ``back``. Returns (Q, 4, 3) quad corners and (Q,) reflectivity."""
    columns, rows = depth.shape
    i, j = (a.ravel() for a in np.meshgrid(np.arange(columns), np.arange(rows), indexing="ij"))
    w = depth[i, j]
    faces = _quads(
        (
            (u[i], v[j], w),
            (u[i + 1], v[j], w),
            (u[i + 1], v[j + 1], w),
            (u[i], v[j + 1], w),
        )
    )
    face_reflectivity = reflectivity[i, j]
    i, j = np.nonzero(depth[1:] != depth[:-1])
    i = i + 1
    a, b = depth[i - 1, j], depth[i, j]
    along = _quads(((u[i], v[j], a), (u[i], v[j + 1], a), (u[i], v[j + 1], b), (u[i], v[j], b)))
    i, j = np.nonzero(depth[:, 1:] != depth[:, :-1])
    j = j + 1
    a, b = depth[i, j - 1], depth[i, j]
    up = _quads(((u[i], v[j], a), (u[i + 1], v[j], a), (u[i + 1], v[j], b), (u[i], v[j], b)))
    ends = []
    pieces = max(1, math.ceil(back / MAX_EDGE))
    for column, edge in ((0, u[0]), (columns - 1, u[-1])):
        j, k = (a.ravel() for a in np.meshgrid(np.arange(rows), np.arange(pieces), indexing="ij"))
        e = np.full(len(j), edge)
        front = depth[column, j]
        w0 = front + (back - front) * k / pieces
        w1 = front + (back - front) * (k + 1) / pieces
        ends.append(_quads(((e, v[j], w0), (e, v[j + 1], w0), (e, v[j + 1], w1), (e, v[j], w1))))
    corners = np.concatenate([faces, along, up] + ends)
    steps = len(corners) - len(faces)
    return corners, np.concatenate([face_reflectivity, np.full(steps, wall)])


def building_mesh(
    road: Road, section: CrossSection, building: Building, height: float, rng: np.random.Generator
) -> Mesh:
    u, v, depth, reflectivity = facade_layout(building.s1 - building.s0, height, rng)
    wall = float(reflectivity[0, 0])
    corners, corner_reflectivity = relief_quads(u, v, depth, reflectivity, building.depth, wall)
    base = float(section.height(building.face + 0.01))
    world = road.to_world(
        building.s0 + corners[..., 0],
        building.side * (building.face + corners[..., 2]),
        base + corners[..., 1],
    )
    return quads(world, label_value(BUILDING), corner_reflectivity)


def facade_line(buildings: list[Building], side: int, s: float) -> float | None:
    """|d| of the facade at ``s`` on ``side``, or None in a gap."""
    for building in buildings:
        if building.side == side and building.s0 <= s <= building.s1:
            return building.face
    return None


def trees_along(
    road: Road,
    section: CrossSection,
    config: SynthConfig,
    side: int,
    span: tuple[float, float],
    buildings: list[Building],
    poles: list[float],
    rng: np.random.Generator,
) -> list[Mesh]:
    """Trees on the sidewalk near the kerb, or in front gardens where the facade stands far enough
    back, along ``span`` (s_min, s_max)."""
    s_min, s_max = span
    meshes = []
    s = s_min + rng.uniform(0, config.tree_spacing)
    poles_array = np.array(poles) if poles else np.zeros(0)
    while s < s_max - 2:
        if not len(poles_array) or np.abs(poles_array - s).min() > 2.5:
            face = facade_line(buildings, side, s)
            garden = face is not None and face - config.street_half_width > 3.5
            if garden:
                offset = config.street_half_width + rng.uniform(
                    1.5, face - config.street_half_width - 1.5
                )
            else:
                offset = config.kerb_offset + 0.9
            clearance = (face - offset - 0.3) if face is not None else 3.0
            mesh = objects.tree(rng, clearance)
            pose = object_pose(road, section, s, side * offset, rng.uniform(0, 2 * math.pi), False)
            meshes.append(mesh.transformed(pose))
        s += config.tree_spacing * rng.uniform(0.5, 1.5)
    return meshes


def moving_cars(
    config: SynthConfig,
    s_min: float,
    s_max: float,
    ego_lane: float,
    ego_s0: float,
    frames: int,
    first_instance: int,
    rng: np.random.Generator,
) -> list[MovingCar]:
    """Cars driving along every lane over the whole sequence. In the ego car's lane only faster cars
    that start ahead of it, so that nothing drives through the sensor."""
    cars = []
    instance = first_instance
    ego_fastest = config.speed * (1 + config.speed_variation)
    span = config.moving_speed_max * frames
    lanes = [(-(k + 0.5) * config.lane_width, 1.0) for k in range(config.lanes_per_direction)]
    lanes += [((k + 0.5) * config.lane_width, -1.0) for k in range(config.lanes_per_direction)]
    for d, direction in lanes:
        own_lane = abs(d - ego_lane) < config.lane_width / 2
        if config.route != "straight" and (
            own_lane or (config.route == "out_and_back" and abs(d + ego_lane) < 0.01)
        ):
            continue  # a car in a lane the ego car drives in again would meet it
        if config.route == "block":
            low, high = s_min, s_max  # round the block: s wraps (Street.moving_mesh)
        elif own_lane:
            low, high = ego_s0 + 25.0, s_max
        elif direction > 0:
            low, high = s_min - span, s_max
        else:
            low, high = s_min, s_max + span
        s = low + rng.uniform(0, config.moving_car_spacing)
        while s < high:
            if own_lane:
                speed = rng.uniform(1.15, 1.4) * ego_fastest
            else:
                speed = rng.uniform(config.moving_speed_min, config.moving_speed_max)
            mesh = objects.car(rng, label_value(objects.MOVING_CAR, instance))
            cars.append(MovingCar(d, s, direction * speed, mesh))
            instance += 1
            s += config.moving_car_spacing * rng.uniform(0.4, 1.6)
    return cars
