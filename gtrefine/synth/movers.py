"""Things that move for part of a sequence, for measuring moving-object removal against truth.

Beside the cars that drive in every lane all sequence long (:mod:`gtrefine.synth.street`), a
sequence can hold (counts in :class:`SynthConfig`, all 0 by default):

- ``departing_cars``: cars parked in a parking lane that drive off half-way through the sequence,
  labelled ``car`` (10) while parked and ``moving-car`` (252) once they drive, as SemanticKITTI's
  annotators label them; labels that only say "car" keep them, free space does not;
- ``pedestrians``: people walking along the sidewalks (about 1.0-1.6 m/s), some standing first,
  one crossing the street beyond the end of the drive; ``person`` (30) standing, ``moving-person``
  (254) walking;
- ``cyclists`` on the sidewalks' outer half (``moving-bicyclist`` 253) and ``trucks`` in the
  oncoming lane (7-9 m long, 3 m high, ``moving-truck`` 258): other sizes and speeds.

Each mover has instance id ``MOVER_INSTANCE_BASE + k``. ``motion_truth`` gives each scan point's
truth: 0 static (on the surfaces of surface.npz), 1 on an object moving at that frame, 2 on an
object at rest at that frame that moves at another frame of the sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gtrefine.synth import objects
from gtrefine.synth.config import SynthConfig
from gtrefine.synth.mesh import Mesh, box, concatenate, extrusion, label_value, regular_polygon

PERSON, BICYCLIST, MOVING_BICYCLIST, MOVING_PERSON, TRUCK, MOVING_TRUCK = 30, 31, 253, 254, 18, 258
MOVER_INSTANCE_BASE = 60000
MOVING_CLASSES = (252, 253, 254, 255, 256, 257, 258, 259)


@dataclass(frozen=True)
class Mover:
    """An object at (s0, d0) until frame ``start``, then moving by (vs, vd) a frame until ``stop``;
    ``d_limit`` bounds its lateral travel (a car merging into a lane, a person crossing)."""

    instance: int
    mesh: Mesh  # own frame (x forward along its motion)
    rest_class: int
    moving_class: int
    s0: float
    d0: float
    vs: float
    vd: float
    start: int
    stop: int
    d_limit: float

    def state(self, frame: int) -> tuple[float, float, bool]:
        """(s, d, moving) at ``frame``."""
        t = min(max(frame, self.start), self.stop) - self.start
        d = self.d0 + self.vd * t
        d = min(d, self.d_limit) if self.vd > 0 else max(d, self.d_limit) if self.vd < 0 else d
        return self.s0 + self.vs * t, d, self.start <= frame < self.stop

    def yaw(self) -> float:
        return 0.0 if self.vs >= 0 else math.pi

    def labelled(self, moving: bool) -> Mesh:
        label = label_value(self.moving_class if moving else self.rest_class, self.instance)
        return Mesh(
            self.mesh.vertices,
            self.mesh.triangles,
            np.full(len(self.mesh.triangles), label, np.uint32),
            self.mesh.reflectivity,
        )


def person(rng: np.random.Generator) -> Mesh:
    """About 0.5 x 0.4 x 1.6-1.9 m: legs, torso, head."""
    height = rng.uniform(1.6, 1.9)
    shade = rng.uniform(0.1, 0.5)
    leg = 0.47 * height
    parts = [
        box(np.array([-0.08, y - 0.07, 0.0]), np.array([0.08, y + 0.07, leg]), 0, shade)
        for y in (-0.1, 0.1)
    ]
    parts.append(
        box(np.array([-0.12, -0.22, leg]), np.array([0.12, 0.22, 0.86 * height]), 0, shade)
    )
    parts.append(box(np.array([-0.1, -0.09, 0.87 * height]), np.array([0.1, 0.09, height]), 0, 0.3))
    return concatenate(parts)


def cyclist(rng: np.random.Generator) -> Mesh:
    """About 1.8 x 0.6 x 1.7 m: two wheels, frame and rider."""
    wheel = regular_polygon(0.34, 10) + [0.0, 0.34]
    parts = [extrusion(wheel + [x, 0.0], 1, -0.03, 0.03, 0, 0.1) for x in (-0.55, 0.55)]
    parts.append(box(np.array([-0.55, -0.04, 0.5]), np.array([0.55, 0.04, 0.75]), 0, 0.4))
    parts.append(
        box(np.array([-0.25, -0.22, 0.75]), np.array([0.1, 0.22, rng.uniform(1.6, 1.8)]), 0, 0.3)
    )
    return concatenate(parts)


def truck(rng: np.random.Generator) -> Mesh:
    """A box truck 7-9 m long, 2.4 m wide, 3-3.4 m high, with a lower cabin in front."""
    length, height = rng.uniform(7.0, 9.0), rng.uniform(3.0, 3.4)
    cargo = box(
        np.array([-length / 2, -1.2, 0.6]), np.array([length / 2 - 2.0, 1.2, height]), 0, 0.6
    )
    cabin = box(np.array([length / 2 - 1.9, -1.15, 0.5]), np.array([length / 2, 1.15, 2.6]), 0, 0.3)
    return concatenate([cargo, cabin])


def movers_along(
    config: SynthConfig, ego_s: np.ndarray, ego_lane: float, rng: np.random.Generator
) -> list[Mover]:
    """The sequence's movers (none with the default counts), placed about the drive ``ego_s``."""
    frames = len(ego_s)
    instance = iter(range(MOVER_INSTANCE_BASE, MOVER_INSTANCE_BASE + 10_000))
    movers = [
        _departing(config, ego_s, ego_lane, k, next(instance), rng)
        for k in range(config.departing_cars)
    ]
    sidewalk = config.kerb_offset + 0.5
    for k in range(config.pedestrians):
        crossing = k == config.pedestrians - 1 and config.pedestrians > 1
        if crossing:  # beyond the end of the drive: never in the ego car's way
            movers.append(
                Mover(
                    next(instance),
                    person(rng),
                    PERSON,
                    MOVING_PERSON,
                    float(ego_s[-1]) + 12.0,
                    -sidewalk,
                    0.0,
                    0.13,
                    0,
                    frames + 1_000,
                    sidewalk,
                )
            )
            continue
        side = 1 if k % 2 else -1
        speed = rng.uniform(0.10, 0.16) * rng.choice([-1.0, 1.0])
        start = int(rng.integers(0, max(1, frames // 2))) if rng.random() < 0.5 else 0
        s0 = rng.uniform(float(ego_s[0]), float(ego_s[-1]) + 15.0)
        d0 = side * (sidewalk + rng.uniform(0.0, config.sidewalk_width - 1.0))
        movers.append(
            Mover(
                next(instance),
                person(rng),
                PERSON,
                MOVING_PERSON,
                s0,
                d0,
                speed,
                0.0,
                start,
                frames + 1_000,
                d0,
            )
        )
    for k in range(config.cyclists):
        side = 1 if k % 2 else -1
        d0 = side * (config.street_half_width - 0.5)
        s0 = rng.uniform(float(ego_s[0]) - 20.0, float(ego_s[-1]) + 20.0)
        speed = rng.uniform(0.35, 0.55) * side * -1
        movers.append(
            Mover(
                next(instance),
                cyclist(rng),
                BICYCLIST,
                MOVING_BICYCLIST,
                s0,
                d0,
                speed,
                0.0,
                0,
                frames + 1_000,
                d0,
            )
        )
    for _ in range(config.trucks):
        s0 = float(ego_s[-1]) + rng.uniform(10.0, 40.0)
        movers.append(
            Mover(
                next(instance),
                truck(rng),
                TRUCK,
                MOVING_TRUCK,
                s0,
                -ego_lane,
                -rng.uniform(0.6, 1.2),
                0.0,
                0,
                frames + 1_000,
                -ego_lane,
            )
        )
    return movers


def _departing(
    config: SynthConfig,
    ego_s: np.ndarray,
    ego_lane: float,
    k: int,
    instance: int,
    rng: np.random.Generator,
) -> Mover:
    """Car k: parked until half-way (or later), a few metres ahead of the ego car when it leaves.
    On the right it merges into the ego car's lane ahead of it, faster than it; on the left it
    pulls out into the oncoming lane towards the ego car and past it."""
    frames = len(ego_s)
    start = min(frames - 2, frames // 2 + 5 * k)
    parking = config.road_half_width + config.parking_width / 2
    mesh = objects.car(rng, 0)
    if k % 2 == 0:
        s0 = float(ego_s[start]) + rng.uniform(6.0, 9.0)
        speed = 1.4 * config.speed * (1 + config.speed_variation)
        return Mover(
            instance,
            mesh,
            objects.CAR,
            objects.MOVING_CAR,
            s0,
            -parking,
            speed,
            0.25,
            start,
            frames + 1_000,
            ego_lane,
        )
    s0 = float(ego_s[start]) + rng.uniform(12.0, 18.0)
    return Mover(
        instance,
        mesh,
        objects.CAR,
        objects.MOVING_CAR,
        s0,
        parking,
        -0.8,
        -0.2,
        start,
        frames + 1_000,
        -ego_lane,
    )


def motion_truth(labels: np.ndarray, movers: list[Mover], frame: int, frames: int) -> np.ndarray:
    """(N,) uint8 truth of a scan's points: 0 static, 1 moving now, 2 at rest now, moving at
    another frame of the sequence (0..frames-1)."""
    semantic, instance = labels & 0xFFFF, labels >> 16
    truth = np.isin(semantic, MOVING_CLASSES).astype(np.uint8)
    for mover in movers:
        if not mover.state(frame)[2] and mover.start < frames - 1:
            truth[instance == mover.instance] = 2
    return truth
