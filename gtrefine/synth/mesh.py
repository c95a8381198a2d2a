"""Labelled triangle meshes and the primitives the street is built from (quads, boxes, prisms,
blobs)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Open3D's RaycastingScene.compute_distance loses precision on long thin triangles (a 13.7 m x 6 cm
# triangle: errors up to 2 cm; cut into 1 m pieces: 6 microns). The scorer measures point-to-mesh
# distances with it, so long thin parts are cut into pieces no longer than these.
MAX_EDGE = 2.0
SLENDER_STEP = 1.0


def label_value(semantic: int, instance: int = 0) -> int:
    """SemanticKITTI label word: semantic class in the low 16 bits, instance id in the high 16."""
    return int(semantic) | (int(instance) << 16)


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int64
    labels: np.ndarray  # (T,) uint32, semantic | instance << 16
    reflectivity: np.ndarray  # (T,) float32, 0..1, the surface's share of returned laser energy

    @staticmethod
    def empty() -> Mesh:
        return Mesh(
            np.zeros((0, 3)),
            np.zeros((0, 3), np.int64),
            np.zeros(0, np.uint32),
            np.zeros(0, np.float32),
        )

    def __len__(self) -> int:
        return len(self.triangles)

    def transformed(self, transform: np.ndarray) -> Mesh:
        vertices = self.vertices @ transform[:3, :3].T + transform[:3, 3]
        return Mesh(vertices, self.triangles, self.labels, self.reflectivity)

    def welded(self) -> Mesh:
        """The same surface with exactly coincident vertices merged (quads are built unshared)."""
        vertices, inverse = np.unique(self.vertices, axis=0, return_inverse=True)
        return Mesh(vertices, inverse.reshape(-1)[self.triangles], self.labels, self.reflectivity)


def concatenate(meshes: list[Mesh]) -> Mesh:
    meshes = [m for m in meshes if len(m)]
    if not meshes:
        return Mesh.empty()
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]),
        np.concatenate([m.labels for m in meshes]),
        np.concatenate([m.reflectivity for m in meshes]),
    )


def quads(corners: np.ndarray, labels: np.ndarray | int, reflectivity: np.ndarray | float) -> Mesh:
    """(Q, 4, 3) quad corners in order around each quad -> two triangles a quad."""
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 3)
    count = len(corners)
    base = 4 * np.arange(count)[:, None]
    triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
    labels = np.broadcast_to(np.asarray(labels, np.uint32), (count,))
    reflectivity = np.broadcast_to(np.asarray(reflectivity, np.float32), (count,))
    return Mesh(corners.reshape(-1, 3), triangles, np.repeat(labels, 2), np.repeat(reflectivity, 2))


def grid_quads(grid: np.ndarray) -> np.ndarray:
    """(R, C, 3) grid of vertices -> ((R-1)(C-1), 4, 3) corners of its cells, row-major."""
    return np.stack([grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]], axis=2).reshape(
        -1, 4, 3
    )


def fan(ring: np.ndarray, label: int, reflectivity: float) -> Mesh:
    """(P, 3) closed outline of a star-shaped polygon -> triangles fanned from its centroid."""
    centre = ring.mean(axis=0)
    count = len(ring)
    vertices = np.concatenate([ring, centre[None]])
    index = np.arange(count)
    triangles = np.stack([np.full(count, count), index, (index + 1) % count], axis=1)
    return Mesh(
        vertices,
        triangles,
        np.full(count, label, np.uint32),
        np.full(count, reflectivity, np.float32),
    )


def extrusion(
    outline: np.ndarray,
    axis: int,
    low: float,
    high: float,
    label: int,
    reflectivity: float,
    max_step: float = np.inf,
) -> Mesh:
    """A prism: the (P, 2) star-shaped outline in the two other coordinates, extruded along
    ``axis``,
    its sides cut every ``max_step`` at most (see MAX_EDGE)."""
    outline = np.asarray(outline, dtype=np.float64)
    others = [a for a in range(3) if a != axis]
    levels = np.linspace(low, high, max(1, int(np.ceil((high - low) / max_step))) + 1)
    rings = []
    for value in levels:
        ring = np.zeros((len(outline), 3))
        ring[:, others] = outline
        ring[:, axis] = value
        rings.append(ring)
    nxt = np.roll(np.arange(len(outline)), -1)
    sides = [np.stack([a, a[nxt], b[nxt], b], axis=1) for a, b in zip(rings[:-1], rings[1:])]
    caps = [fan(rings[0], label, reflectivity), fan(rings[-1], label, reflectivity)]
    return concatenate([quads(np.concatenate(sides), label, reflectivity)] + caps)


def box(low: np.ndarray, high: np.ndarray, label: int, reflectivity: float) -> Mesh:
    """Axis-aligned box between corners ``low`` and ``high``."""
    (x0, y0, z0), (x1, y1, z1) = low, high
    return extrusion(
        np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), 2, z0, z1, label, reflectivity
    )


def regular_polygon(radius: float, sides: int) -> np.ndarray:
    angles = 2 * np.pi * np.arange(sides) / sides
    return radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def vertical_cylinder(
    radius: float, z0: float, z1: float, label: int, reflectivity: float, sides: int = 8
) -> Mesh:
    return extrusion(
        regular_polygon(radius, sides), 2, z0, z1, label, reflectivity, max_step=SLENDER_STEP
    )


# The icosahedron icosphere subdivides: 12 vertices (not yet on the unit sphere), 20 triangles.
_GOLDEN = (1 + 5**0.5) / 2
_ICOSAHEDRON_VERTICES = np.array(
    [
        [-1, _GOLDEN, 0],
        [1, _GOLDEN, 0],
        [-1, -_GOLDEN, 0],
        [1, -_GOLDEN, 0],
        [0, -1, _GOLDEN],
        [0, 1, _GOLDEN],
        [0, -1, -_GOLDEN],
        [0, 1, -_GOLDEN],
        [_GOLDEN, 0, -1],
        [_GOLDEN, 0, 1],
        [-_GOLDEN, 0, -1],
        [-_GOLDEN, 0, 1],
    ],
    dtype=np.float64,
)
_ICOSAHEDRON_TRIANGLES = np.array(
    [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ],
    dtype=np.int64,
)


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere: (V, 3) vertices and (T, 3) triangles of a subdivided icosahedron."""
    vertices = _ICOSAHEDRON_VERTICES / np.linalg.norm(_ICOSAHEDRON_VERTICES, axis=1, keepdims=True)
    triangles = _ICOSAHEDRON_TRIANGLES.copy()
    for _ in range(subdivisions):
        edges = np.sort(
            np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]),
            axis=1,
        )
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        middle = len(vertices) + inverse.reshape(3, -1).T  # (T, 3): midpoints of edges 01, 12, 20
        midpoints = vertices[unique[:, 0]] + vertices[unique[:, 1]]
        vertices = np.concatenate(
            [vertices, midpoints / np.linalg.norm(midpoints, axis=1, keepdims=True)]
        )
        a, b, c = triangles.T
        ab, bc, ca = middle.T
        triangles = np.concatenate(
            [np.stack(t, axis=1) for t in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))]
        )
    return vertices, triangles


def blob(
    centre: np.ndarray,
    radii: np.ndarray,
    roughness: float,
    rng: np.random.Generator,
    label: int,
    reflectivity: float,
) -> Mesh:
    """An irregular closed ellipsoid (tree crown, bush): each vertex pushed in or out by up to
    ``roughness``."""
    vertices, triangles = icosphere(2)
    scale = 1 + roughness * rng.uniform(-1, 1, size=(len(vertices), 1))
    vertices = centre + vertices * radii * scale
    count = len(triangles)
    return Mesh(
        vertices,
        triangles,
        np.full(count, label, np.uint32),
        np.full(count, reflectivity, np.float32),
    )
