"""Global pose-graph optimisation of a sequence's poses from pairwise registrations (GTSAM, sparse).

Nodes are the LiDAR poses (scan frame -> world). An edge says where scan ``source`` lies in the
frame of scan ``target``: ``transform`` ~ inv(pose[target]) @ pose[source], weighted by its 6x6
information matrix. Edges between consecutive scans are odometry edges; longer ones are loop
edges, which a robust kernel (Open3D's line process, as Geman-McClure) down-weights, and prunes
where they disagree with the rest. Two more kinds of edge: loop closures (``kind = "closure"``,
between local maps of places the drive revisits), each with its own Cauchy kernel and never
pruned here (the caller judges them by their residuals), and weak long-range factors from the
dataset's poses (``kind = "dataset"``), plain Gaussian.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

PRUNE_THRESHOLD = 0.25  # Open3D's edge_prune_threshold: loop edges weighted less are dropped
EDGE_KINDS = ("registration", "closure", "dataset")


@dataclass(frozen=True)
class Edge:
    source: int
    target: int
    transform: np.ndarray  # (4, 4): source scan frame -> target scan frame
    information: np.ndarray  # (6, 6)
    kind: str = "registration"  # EDGE_KINDS
    kernel_m: float = 0.0  # closures: the Cauchy kernel's scale, metres of translation residual

    @property
    def is_odometry(self) -> bool:
        return self.kind == "registration" and self.target == self.source + 1

    @property
    def is_loop(self) -> bool:
        """A registration between scans further apart, under the line-process kernel."""
        return self.kind == "registration" and not self.is_odometry


def uncovered_gaps(count: int, edges: list[Edge]) -> list[int]:
    """The scans i for which no edge links a scan <= i with a scan > i: where the graph falls
    apart."""
    reach = np.zeros(count + 1, dtype=np.int64)
    for edge in edges:
        low, high = sorted((edge.source, edge.target))
        reach[low] += 1
        reach[high] -= 1
    spanning = np.cumsum(reach)[: count - 1]
    return [int(i) for i in np.flatnonzero(spanning == 0)]


def _robust_scale(edges: list[Edge], max_correspondence: float) -> float:
    """Scale c of the Geman-McClure kernel on loop edges, in whitened units: Open3D's line process
    weight mu = preference (1) * max_correspondence**2 * the mean correspondence count of the loop
    edges (their information[5, 5]), c = sqrt(mu). Its line process l = (mu / (mu + e' I e))**2 is
    the Geman-McClure weight (Black and Rangarajan's duality), so the kernel is Open3D's."""
    counts = [e.information[5, 5] for e in edges if e.is_loop]
    return math.sqrt(max_correspondence**2 * float(np.mean(counts))) if counts else 1.0


def _pose3(matrix: np.ndarray) -> Any:
    import gtsam

    matrix = np.asarray(matrix, dtype=np.float64)
    return gtsam.Pose3(gtsam.Rot3.ClosestTo(matrix[:3, :3]), matrix[:3, 3].copy())


def _solve(
    initial: np.ndarray,
    edges: list[Edge],
    robust_scale: float,
    anchor: int,
    on_iteration: Callable[[int, float], None] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """One Levenberg-Marquardt solve: (poses (N, 4, 4), squared whitened residual of each edge)."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, pose in enumerate(initial):
        values.insert(i, _pose3(pose))
    graph.add(
        gtsam.PriorFactorPose3(
            anchor, _pose3(initial[anchor]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
        )
    )
    kernel = gtsam.noiseModel.mEstimator.GemanMcClure.Create(robust_scale)
    factors = []
    for edge in edges:
        measured = _pose3(edge.transform)
        # Open3D's global_optimization weights its residual, inv(T) inv(X_t) X_s as a 6-vector
        # (rotation first), with the information as given; so does GTSAM's between error
        # Log(inv(T) inv(X_t) X_s). Tested equal to Open3D's solution (tests/test_posegraph.py).
        information = np.asarray(edge.information, dtype=np.float64)
        information = 0.5 * (information + information.T)
        noise = gtsam.noiseModel.Gaussian.Information(information)
        if edge.is_loop:
            noise = gtsam.noiseModel.Robust.Create(kernel, noise)
        elif edge.kind == "closure":  # whitened: kernel_m times the root of the inlier count
            scale = edge.kernel_m * math.sqrt(max(information[5, 5], 1.0))
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(scale), noise
            )
        factor = gtsam.BetweenFactorPose3(edge.target, edge.source, measured, noise)
        graph.add(factor)
        factors.append((factor, information))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-15)
    params.setErrorTol(0.0)
    if on_iteration is not None:
        params.iterationHook = lambda iteration, before, after: on_iteration(
            int(iteration), float(after)
        )
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    poses = np.array([result.atPose3(i).matrix() for i in range(len(initial))])
    squared = np.empty(len(edges))
    for k, (edge, (factor, information)) in enumerate(zip(edges, factors)):
        relative = result.atPose3(edge.target).between(result.atPose3(edge.source))
        error = gtsam.Pose3.Logmap(factor.measured().between(relative))
        squared[k] = float(error @ information @ error)
    return poses, squared


def optimize(
    initial: np.ndarray,
    edges: list[Edge],
    max_correspondence: float,
    anchor: int = 0,
    on_iteration: Callable[[int, float], None] | None = None,
) -> np.ndarray:
    """(N, 4, 4) optimised poses, ``anchor`` kept at its initial pose. The graph must be connected
    (see :func:`uncovered_gaps`). Sparse (GTSAM): time and memory linear in the edges.

    Each edge is a between factor weighted by its information matrix; loop edges (not between
    consecutive scans) get Open3D's line process as a Geman-McClure kernel (:func:`_robust_scale`).
    As Open3D's ``global_optimization`` with ``edge_prune_threshold`` 0.25 does, loop edges whose
    weight ends below 0.25 are pruned and the graph is solved again from the initial poses.
    ``on_iteration(iteration, error)`` is called after each Levenberg-Marquardt step.
    """
    initial = np.asarray(initial, dtype=np.float64)
    if len(initial) < 2 or not edges:
        return initial.copy()
    scale = _robust_scale(edges, max_correspondence)
    poses, squared = _solve(initial, edges, scale, anchor, on_iteration)
    weight = (scale**2 / (scale**2 + squared)) ** 2
    kept = [e for e, w in zip(edges, weight) if not e.is_loop or w >= PRUNE_THRESHOLD]
    if len(kept) < len(edges):
        poses, _ = _solve(initial, kept, scale, anchor, on_iteration)
    # The prior holds the anchor to a micrometre; place the solution so that it holds exactly.
    poses = (initial[anchor] @ np.linalg.inv(poses[anchor])) @ poses
    poses[anchor] = initial[anchor]
    return poses


def optimize_dense(
    initial: np.ndarray, edges: list[Edge], max_correspondence: float, anchor: int = 0
) -> np.ndarray:
    """The former solver, Open3D's dense ``global_optimization`` (6N x 6N matrices: memory quadratic
    in N), kept as the reference that :func:`optimize` is tested against."""

    import open3d as o3d

    registration = o3d.pipelines.registration
    graph = registration.PoseGraph()
    for pose in initial:
        graph.nodes.append(registration.PoseGraphNode(np.asarray(pose, dtype=np.float64)))
    for edge in edges:
        graph.edges.append(
            registration.PoseGraphEdge(
                edge.source,
                edge.target,
                np.asarray(edge.transform, dtype=np.float64),
                np.asarray(edge.information, dtype=np.float64),
                uncertain=not edge.is_odometry,
            )
        )
    option = registration.GlobalOptimizationOption(
        max_correspondence_distance=max_correspondence,
        edge_prune_threshold=0.25,
        preference_loop_closure=1.0,
        reference_node=anchor,
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        registration.global_optimization(
            graph,
            registration.GlobalOptimizationLevenbergMarquardt(),
            registration.GlobalOptimizationConvergenceCriteria(),
            option,
        )
    return np.array([np.asarray(node.pose) for node in graph.nodes])
