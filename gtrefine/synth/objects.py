"""Street objects in their own frame (x forward, y left, z up, origin on the ground): cars, poles,
trees."""

from __future__ import annotations

import numpy as np

from gtrefine.synth.mesh import (
    Mesh,
    blob,
    box,
    concatenate,
    extrusion,
    label_value,
    regular_polygon,
    vertical_cylinder,
)

CAR, MOVING_CAR, TRUNK, VEGETATION, POLE, TRAFFIC_SIGN = 10, 252, 71, 70, 80, 81


def car(rng: np.random.Generator, label: int) -> Mesh:
    """A passenger car about 4.3 x 1.8 x 1.5 m: body, narrower cabin, four wheels, space beneath."""
    length = rng.uniform(3.9, 4.8)
    width = rng.uniform(1.70, 1.90)
    height = rng.uniform(1.40, 1.60) if rng.random() > 0.15 else rng.uniform(1.65, 1.80)
    paint = rng.uniform(0.1, 0.7)
    body_outline = np.array(
        [[-0.50, 0.30], [0.50, 0.30], [0.50, 0.66], [0.40, 0.86], [-0.48, 0.93], [-0.50, 0.80]]
    ) * [length, 1.0]
    cabin_outline = np.array([[0.24, 0.86], [-0.03, height], [-0.33, height], [-0.46, 0.93]]) * [
        length,
        1.0,
    ]
    half = width / 2
    parts = [
        extrusion(body_outline, 1, -half, half, label, paint),
        extrusion(cabin_outline, 1, -half + 0.12, half - 0.12, label, 0.12),
    ]
    wheel = regular_polygon(0.32, 10) + [0.0, 0.32]
    for x in (-0.33 * length, 0.33 * length):
        for y0, y1 in ((-half + 0.02, -half + 0.24), (half - 0.24, half - 0.02)):
            parts.append(extrusion(wheel + [x, 0.0], 1, y0, y1, label, 0.05))
    return concatenate(parts)


def pole(rng: np.random.Generator, towards_road: float) -> Mesh:
    """A street-light or sign pole; ``towards_road`` is +1 or -1, the local y direction of the
    road."""
    height = rng.uniform(4.5, 8.0)
    radius = rng.uniform(0.06, 0.11)
    pole_label = label_value(POLE)
    parts = [vertical_cylinder(radius, -0.2, height, pole_label, 0.45)]
    if rng.random() < 0.5:
        reach = rng.uniform(1.0, 2.0)
        y0, y1 = sorted((0.0, towards_road * reach))
        parts.append(
            box(
                np.array([-0.05, y0, height - 0.12]), np.array([0.05, y1, height]), pole_label, 0.45
            )
        )
        tip = towards_road * reach
        parts.append(
            box(
                np.array([-0.25, tip - 0.15, height - 0.25]),
                np.array([0.25, tip + 0.15, height - 0.05]),
                pole_label,
                0.6,
            )
        )
    if rng.random() < 0.4:
        bottom = rng.uniform(1.9, 2.4)
        size = rng.uniform(0.5, 0.8)
        offset = towards_road * (radius + size / 2)
        parts.append(
            box(
                np.array([-0.02, offset - size / 2, bottom]),
                np.array([0.02, offset + size / 2, bottom + size]),
                label_value(TRAFFIC_SIGN),
                0.9,
            )
        )
    return concatenate(parts)


def tree(rng: np.random.Generator, max_crown_radius: float) -> Mesh:
    """A trunk and an irregular crown no wider than ``max_crown_radius``."""
    trunk_height = rng.uniform(2.0, 3.2)
    trunk_radius = rng.uniform(0.12, 0.25)
    radius = min(rng.uniform(1.4, 2.8), max(max_crown_radius, 0.8))
    vertical = radius * rng.uniform(0.9, 1.4)
    centre = np.array([0.0, 0.0, trunk_height + 0.8 * vertical])
    trunk = vertical_cylinder(
        trunk_radius, -0.3, trunk_height + 0.5 * vertical, label_value(TRUNK), 0.3
    )
    crown = blob(
        centre, np.array([radius, radius, vertical]), 0.15, rng, label_value(VEGETATION), 0.5
    )
    return concatenate([trunk, crown])
