from __future__ import annotations

import numpy as np

from gtrefine.core.geometry import make_transform, rotation_from_rotvec
from gtrefine.core.posegraph import Edge, optimize, uncovered_gaps


def test_gaps_are_where_no_edge_spans_two_neighbours():
    def edge(a, b):
        return Edge(a, b, np.eye(4), np.eye(6))

    assert uncovered_gaps(5, [edge(0, 1), edge(1, 2), edge(2, 3), edge(3, 4)]) == []
    assert uncovered_gaps(5, [edge(0, 1), edge(2, 3), edge(3, 4)]) == [1]
    assert uncovered_gaps(5, [edge(0, 1), edge(0, 2), edge(2, 3)]) == [3]
    assert uncovered_gaps(5, [edge(0, 2), edge(1, 4)]) == []  # long edges bridge
    assert uncovered_gaps(3, []) == [0, 1]


def _trajectory(count: int) -> np.ndarray:
    poses = []
    for i in range(count):
        rotation = rotation_from_rotvec([0.001 * i, -0.002 * i, 0.03 * i])
        poses.append(make_transform(rotation, [1.0 * i, 0.1 * i * i / count, 0.02 * i]))
    return np.array(poses)


def test_exact_edges_pull_perturbed_poses_back_with_the_anchor_fixed():
    truth = _trajectory(10)
    initial = truth.copy()
    initial[3] = truth[3] @ make_transform(translation=[0.2, -0.1, 0.05])
    initial[7] = truth[7] @ make_transform(rotation_from_rotvec([0.0, 0.01, 0.02]))
    information = np.diag([1e4, 1e4, 1e4, 1e3, 1e3, 1e3])
    edges = [
        Edge(i, j, np.linalg.inv(truth[j]) @ truth[i], information)
        for i in range(10) for j in range(i + 1, min(10, i + 3))
    ]
    optimized = optimize(initial, edges, max_correspondence=0.6, anchor=0)
    np.testing.assert_allclose(optimized, truth, atol=1e-6)
