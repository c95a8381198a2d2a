"""Point-to-point ICP in one compiled call (numba): the algorithm of ``icp_point_to_point``.

The same steps as Open3D's ``registration_icp`` with ``TransformationEstimationPointToPoint``
and as ``gtrefine.core.icp.icp_point_to_point``: from the identity, each source point's nearest
target point closer than ``max_correspondence`` (strictly), the least-squares rigid fit of the
pairs (Kabsch/Umeyama without scale), at most ``max_iterations`` fits, stopping early when the
fitness and the inlier RMSE both change by less than 1e-6. Only the rounding differs: the fit
sums in another order and the search is this module's own KD-tree, so the transform differs from
the exact path's in the last bits, and a point within a few units in the last place of
``max_correspondence``, or at equal distance from two target points (a tie, settled here for the
lower index), may be paired otherwise.

The nearest point is exact, not approximate: a sliding-midpoint KD-tree of the target (leaves of
at most ``LEAF`` points), searched depth first, nearer child first, a far child skipped only when
its splitting plane is farther than the best point so far. From the second search on, each
source point starts from the distance to the target point it was paired with before (the clouds
move little between iterations), which prunes most of the tree and changes no answer.

Single-threaded, no fast-math: the same inputs give the same bits run after run. Compiled on the
first call of a process (numba's on-disk cache keeps it for the next processes), not at import.
"""

from __future__ import annotations

import numba
import numpy as np

CONVERGENCE = 1e-6  # Open3D's default relative_fitness and relative_rmse (absolute changes)
LEAF = 16  # points at most in a leaf of the KD-tree


@numba.njit(cache=True)
def _bounds(points, order, start, stop, low, high):
    low[:] = np.inf
    high[:] = -np.inf
    for p in range(start, stop):
        for axis in range(3):
            value = points[order[p], axis]
            low[axis] = min(low[axis], value)
            high[axis] = max(high[axis], value)


@numba.njit(cache=True)
def _partition(points, order, start, stop, axis, split):
    """Reorders ``order[start:stop]`` so that points below ``split`` on ``axis`` come first: the
    index of the first point at or above it."""
    i, j = start, stop - 1
    while i <= j:
        if points[order[i], axis] < split:
            i += 1
        else:
            order[i], order[j] = order[j], order[i]
            j -= 1
    return i


@numba.njit(cache=True)
def _build_tree(points):
    """(order, axis, split, child, start, stop, depth, ordered): per node (node 0 the root) a leaf
    holding ``order[start:stop]`` where ``axis < 0``, else children ``child`` (below ``split`` on
    ``axis``) and ``child + 1``; the tree's depth; the points in tree order. Split at the middle of
    the node's box, on its
    longest side (both sides hold points, so at most 2n - 1 nodes)."""
    n = len(points)
    order = np.arange(n).astype(np.int32)
    capacity = 2 * n + 1
    level = np.zeros(capacity, np.int32)
    axis_of = np.full(capacity, -1, np.int32)
    split_of = np.zeros(capacity)
    child = np.zeros(capacity, np.int32)
    start = np.zeros(capacity, np.int32)
    stop = np.zeros(capacity, np.int32)
    low, high = np.empty(3), np.empty(3)
    pending = np.empty(capacity, np.int32)
    stop[0], count, top = n, 1, 1
    pending[0] = 0
    while top:
        top -= 1
        node = pending[top]
        if stop[node] - start[node] <= LEAF:
            continue
        _bounds(points, order, start[node], stop[node], low, high)
        axis = 0
        for other in (1, 2):
            if high[other] - low[other] > high[axis] - low[axis]:
                axis = other
        if high[axis] == low[axis]:
            continue  # one point, repeated: a leaf
        split = 0.5 * (low[axis] + high[axis])
        middle = _partition(points, order, start[node], stop[node], axis, split)
        axis_of[node], split_of[node], child[node] = axis, split, count
        start[count], stop[count] = start[node], middle
        start[count + 1], stop[count + 1] = middle, stop[node]
        level[count] = level[count + 1] = level[node] + 1
        pending[top], pending[top + 1] = count, count + 1
        top += 2
        count += 2
    ordered = np.empty((n, 3))
    for p in range(n):
        ordered[p] = points[order[p]]
    return (
        order,
        axis_of[:count],
        split_of[:count],
        child[:count],
        start[:count],
        stop[:count],
        level.max(),
        ordered,
    )


@numba.njit(cache=True)
def _nearest(query, tree, best, best_index, nodes, gaps):
    """The target point nearest ``query`` if nearer than ``best`` (squared), or at ``best`` with
    a lower index than ``best_index``: (index, squared distance); the inputs where none is.
    ``nodes`` and ``gaps``: scratch for the search stack."""
    order, axis_of, split_of, child, start, stop, _, ordered = tree
    nodes[0], gaps[0], top = 0, 0.0, 1
    while top:
        top -= 1
        if gaps[top] > best:
            continue
        node = nodes[top]
        while axis_of[node] >= 0:
            difference = query[axis_of[node]] - split_of[node]
            near = child[node] if difference < 0 else child[node] + 1
            if difference * difference <= best:
                nodes[top], gaps[top] = 2 * child[node] + 1 - near, difference * difference
                top += 1
            node = near
        for p in range(start[node], stop[node]):
            dx = query[0] - ordered[p, 0]
            dy = query[1] - ordered[p, 1]
            dz = query[2] - ordered[p, 2]
            squared = dx * dx + dy * dy + dz * dz
            if squared < best or (squared == best and order[p] < best_index):
                best, best_index = squared, order[p]
    return best_index, best


@numba.njit(cache=True)
def _correspondences(moved, target, tree, bound, pairs):
    """Sets ``pairs`` to each moved point's nearest target point within reach, -1 where none is,
    starting from the pair it held: (fitness, inlier RMSE, count), as Open3D defines them."""
    nodes, gaps = np.empty(tree[6] + 1, np.int32), np.empty(tree[6] + 1)  # one far child a level
    count, total = 0, 0.0
    query = np.empty(3)
    for i in range(len(moved)):
        query[:] = moved[i]
        best, best_index = bound, len(target)
        if pairs[i] >= 0:
            j = pairs[i]
            dx, dy, dz = query[0] - target[j, 0], query[1] - target[j, 1], query[2] - target[j, 2]
            squared = dx * dx + dy * dy + dz * dz
            if squared < bound:
                best, best_index = squared, j
        index, squared = _nearest(query, tree, best, best_index, nodes, gaps)
        pairs[i] = index if index < len(target) else -1
        if pairs[i] >= 0:
            count += 1
            total += squared
    rmse = np.sqrt(total / count) if count else 0.0
    return count / len(moved), rmse, count


@numba.njit(cache=True)
def _rigid_fit(moved, target, pairs, count):
    """Least-squares rigid transform mapping the paired moved points onto their target points."""
    source_mean, target_mean = np.zeros(3), np.zeros(3)
    for i in range(len(moved)):
        j = pairs[i]
        if j >= 0:
            for a in range(3):
                source_mean[a] += moved[i, a]
                target_mean[a] += target[j, a]
    source_mean /= count
    target_mean /= count
    covariance = np.zeros((3, 3))
    for i in range(len(moved)):
        j = pairs[i]
        if j >= 0:
            for a in range(3):
                centred = moved[i, a] - source_mean[a]
                for b in range(3):
                    covariance[a, b] += centred * (target[j, b] - target_mean[b])
    u, _, vt = np.linalg.svd(covariance)
    reflection = np.eye(3)
    reflection[2, 2] = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ reflection @ u.T
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = target_mean - rotation @ source_mean
    return transform


@numba.njit(cache=True)
def _apply(source, transform, out):
    for i in range(len(source)):
        for a in range(3):
            out[i, a] = (
                transform[a, 0] * source[i, 0]
                + transform[a, 1] * source[i, 1]
                + transform[a, 2] * source[i, 2]
                + transform[a, 3]
            )


@numba.njit(cache=True)
def _icp(source, target, max_correspondence, max_iterations):
    transform = np.eye(4)
    if len(source) == 0 or len(target) == 0:
        return transform, 0.0, 0.0, 0
    tree = _build_tree(target)
    bound = max_correspondence * max_correspondence
    pairs = np.full(len(source), -1, dtype=np.int64)
    moved = source.copy()
    fitness, rmse, count = _correspondences(moved, target, tree, bound, pairs)
    iterations = 0
    for _ in range(max_iterations):
        if count == 0:
            break
        transform = _rigid_fit(moved, target, pairs, count) @ transform
        iterations += 1
        _apply(source, transform, moved)
        previous_fitness, previous_rmse = fitness, rmse
        fitness, rmse, count = _correspondences(moved, target, tree, bound, pairs)
        if (
            abs(previous_fitness - fitness) < CONVERGENCE
            and abs(previous_rmse - rmse) < CONVERGENCE
        ):
            break
    return transform, fitness, rmse, iterations


def icp_point_to_point_compiled(
    source: np.ndarray, target: np.ndarray, max_correspondence: float, max_iterations: int
) -> tuple[np.ndarray, float, float, int]:
    """Point-to-point ICP of ``source`` (N, 3) onto ``target`` (M, 3) from the identity, in one
    compiled call: (transform, fitness, inlier RMSE, fits made)."""
    source = np.ascontiguousarray(source, dtype=np.float64)
    target = np.ascontiguousarray(target, dtype=np.float64)
    transform, fitness, rmse, iterations = _icp(
        source, target, float(max_correspondence), int(max_iterations)
    )
    return transform, float(fitness), float(rmse), int(iterations)


@numba.njit(cache=True)
def _mean_displacement(points, transform):
    total = 0.0
    for i in range(len(points)):
        squared = 0.0
        for a in range(3):
            moved = (
                transform[a, 0] * points[i, 0]
                + transform[a, 1] * points[i, 1]
                + transform[a, 2] * points[i, 2]
                + transform[a, 3]
            ) - points[i, a]
            squared += moved * moved
        total += np.sqrt(squared)
    return total / len(points) if len(points) else 0.0


def mean_displacement_compiled(points: np.ndarray, transform: np.ndarray) -> float:
    """``gtrefine.core.geometry.mean_displacement`` (mean ||T x - x||) in one compiled loop, with no
    temporary arrays; summed in order, so it differs from numpy's pairwise mean in the last bits."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    return float(_mean_displacement(points, np.ascontiguousarray(transform, dtype=np.float64)))
