"""Global pose-graph optimisation of a sequence's poses from pairwise registrations (Open3D).

Nodes are the LiDAR poses (scan frame -> world). An edge says where scan ``source`` lies in the
frame of scan ``target``: ``transform`` ~ inv(pose[target]) @ pose[source], weighted by its 6x6
information matrix. Edges between consecutive scans are odometry edges; longer ones are loop
edges, which Open3D's line process may down-weight or prune where they disagree with the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Edge:
    source: int
    target: int
    transform: np.ndarray  # (4, 4): source scan frame -> target scan frame
    information: np.ndarray  # (6, 6)

    @property
    def is_odometry(self) -> bool:
        return self.target == self.source + 1


def uncovered_gaps(count: int, edges: list[Edge]) -> list[int]:
    """The scans i for which no edge links a scan <= i with a scan > i: where the graph falls apart."""
    reach = np.zeros(count + 1, dtype=np.int64)
    for edge in edges:
        low, high = sorted((edge.source, edge.target))
        reach[low] += 1
        reach[high] -= 1
    spanning = np.cumsum(reach)[: count - 1]
    return [int(i) for i in np.flatnonzero(spanning == 0)]


def optimize(initial: np.ndarray, edges: list[Edge], max_correspondence: float, anchor: int = 0) -> np.ndarray:
    """(N, 4, 4) optimised poses, ``anchor`` kept at its initial pose. The graph must be connected
    (see :func:`uncovered_gaps`)."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    graph = registration.PoseGraph()
    for pose in initial:
        graph.nodes.append(registration.PoseGraphNode(np.asarray(pose, dtype=np.float64)))
    for edge in edges:
        graph.edges.append(registration.PoseGraphEdge(
            edge.source, edge.target, np.asarray(edge.transform, dtype=np.float64),
            np.asarray(edge.information, dtype=np.float64), uncertain=not edge.is_odometry,
        ))
    option = registration.GlobalOptimizationOption(
        max_correspondence_distance=max_correspondence, edge_prune_threshold=0.25,
        preference_loop_closure=1.0, reference_node=anchor,
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        registration.global_optimization(
            graph, registration.GlobalOptimizationLevenbergMarquardt(),
            registration.GlobalOptimizationConvergenceCriteria(), option,
        )
    return np.array([np.asarray(node.pose) for node in graph.nodes])
