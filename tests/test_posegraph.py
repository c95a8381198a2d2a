from __future__ import annotations

import numpy as np

from gtrefine.core.geometry import make_transform, rotation_from_rotvec
from gtrefine.core.posegraph import Edge, optimize, optimize_dense, uncovered_gaps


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
        for i in range(10)
        for j in range(i + 1, min(10, i + 3))
    ]
    optimized = optimize(initial, edges, max_correspondence=0.6, anchor=0)
    np.testing.assert_allclose(optimized, truth, atol=1e-6)


def _noisy_edges(
    truth: np.ndarray, neighbours: int, rng: np.random.Generator, information: np.ndarray
) -> list[Edge]:
    edges = []
    for i in range(len(truth)):
        for j in range(i + 1, min(len(truth), i + neighbours + 1)):
            noise = make_transform(
                rotation_from_rotvec(rng.normal(0, 2e-4, 3)), rng.normal(0, 3e-3, 3)
            )
            edges.append(Edge(i, j, np.linalg.inv(truth[j]) @ truth[i] @ noise, information))
    return edges


def _information(translation: float, rotation: float, seed: int) -> np.ndarray:
    """A full, positive definite 6x6 information in Open3D's (rotation, translation) order."""
    rng = np.random.default_rng(seed)
    mixing = np.eye(6) + 0.2 * rng.normal(size=(6, 6))
    return mixing @ np.diag([rotation] * 3 + [translation] * 3) @ mixing.T


def test_sparse_solver_matches_the_dense_reference_on_noisy_edges():
    rng = np.random.default_rng(3)
    truth = _trajectory(30)
    initial = np.array(
        [
            p
            @ make_transform(rotation_from_rotvec(rng.normal(0, 0.003, 3)), rng.normal(0, 0.05, 3))
            for p in truth
        ]
    )
    initial[0] = truth[0]
    edges = _noisy_edges(truth, 5, rng, _information(5e3, 5e4, 1))
    sparse = optimize(initial, edges, max_correspondence=0.6)
    dense = optimize_dense(initial, edges, max_correspondence=0.6)
    np.testing.assert_array_equal(sparse[0], initial[0])
    assert (
        np.abs(sparse[:, :3, 3] - dense[:, :3, 3]).max() < 1e-4
    )  # metres, on 3 mm edge noise and a 5 cm start
    assert np.abs(sparse[:, :3, :3] - dense[:, :3, :3]).max() < 2e-5
    # both recover the truth to well within the 5 cm start
    assert np.abs(sparse[:, :3, 3] - truth[:, :3, 3]).max() < 0.01


def test_a_wrong_loop_edge_is_down_weighted():
    truth = _trajectory(12)
    information = np.diag([1e4, 1e4, 1e4, 1e3, 1e3, 1e3])
    edges = [
        Edge(i, j, np.linalg.inv(truth[j]) @ truth[i], information)
        for i in range(12)
        for j in range(i + 1, min(12, i + 3))
    ]
    wrong = (
        np.linalg.inv(truth[6]) @ truth[4] @ make_transform(translation=[0.8, -0.5, 0.0])
    )  # 0.94 m off
    edges.append(Edge(4, 6, wrong, information))
    initial = truth.copy()
    initial[5] = truth[5] @ make_transform(translation=[0.1, 0.05, 0.0])
    optimized = optimize(initial, edges, max_correspondence=0.6)
    np.testing.assert_allclose(optimized[:, :3, 3], truth[:, :3, 3], atol=1e-6)
    # the wrong edge is pruned: the result is the one without it (the truth)
