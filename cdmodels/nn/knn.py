"""k nearest neighbours between point sets, without gradients and without dense N x M matrices.

On CPU tensors: a KD-tree (scipy). On other devices: brute force in query chunks, so that no
more than ``chunk_elements`` distances exist at once (20,000 x 20,000 never does).
Neighbours come sorted, nearest first.

The brute force is exact whatever the caller's autocast: autocast is switched off inside, the
points are cast to float32 (float64 stays) and distances come from coordinate differences
(``torch.cdist`` without
the ``|a|^2 + |b|^2 - 2ab`` matrix-product form, which cancels catastrophically far from the
origin and, under bf16 / fp16 autocast or TF32, picks wrong neighbours). On a real KITTI scan of
20,000 points it returns the KD-tree's neighbour sets (tests/test_gpu_emulation.py).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

DEFAULT_CHUNK_ELEMENTS = 1 << 25  # 32 M distances: 128 MiB of float32 per chunk
PARALLEL_QUERIES = 8192


def _check(query: torch.Tensor, reference: torch.Tensor, k: int) -> None:
    if query.dim() != 2 or reference.dim() != 2 or query.shape[1] != reference.shape[1]:
        raise ValueError(
            f"knn: query {tuple(query.shape)} and reference {tuple(reference.shape)} must be (Q, "
            "D) and (R, D)"
        )
    if not 1 <= k <= reference.shape[0]:
        raise ValueError(f"knn: k = {k} neighbours asked of {reference.shape[0]} reference points")


@torch.no_grad()
def knn_kdtree(query: torch.Tensor, reference: torch.Tensor, k: int) -> torch.Tensor:
    """(Q, k) int64 indices into ``reference`` by a KD-tree on the CPU."""
    _check(query, reference, k)
    tree = cKDTree(reference.detach().cpu().double().numpy())
    workers = (
        -1 if len(query) >= PARALLEL_QUERIES else 1
    )  # threads cost more than they give on small sets
    _, index = tree.query(query.detach().cpu().double().numpy(), k=k, workers=workers)
    return torch.from_numpy(np.asarray(index, dtype=np.int64).reshape(len(query), k)).to(
        query.device
    )


@torch.no_grad()
def knn_brute_force(
    query: torch.Tensor,
    reference: torch.Tensor,
    k: int,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> torch.Tensor:
    """(Q, k) int64 indices into ``reference``, exact squared distances chunk by chunk."""
    _check(query, reference, k)
    with torch.autocast(device_type=query.device.type, enabled=False):
        dtype = (
            query.dtype if query.dtype == torch.float64 else torch.float32
        )  # half inputs: differences in fp32
        query, reference = query.to(dtype), reference.to(dtype)
        centre = reference.mean(dim=0)  # smaller coordinates: their differences lose fewer bits
        query, reference = query - centre, reference - centre
        rows = max(1, chunk_elements // max(1, reference.shape[0]))
        parts = []
        for start in range(0, query.shape[0], rows):
            chunk = query[start : start + rows]
            distance = torch.cdist(chunk, reference, compute_mode="donot_use_mm_for_euclid_dist")
            parts.append(distance.topk(k, dim=1, largest=False, sorted=True).indices)
    return torch.cat(parts) if parts else torch.empty(0, k, dtype=torch.long, device=query.device)


def knn(
    query: torch.Tensor, reference: torch.Tensor, k: int, brute_force: bool = False
) -> torch.Tensor:
    """(Q, k) int64 indices of the k nearest ``reference`` points of each ``query`` point.

    CPU tensors go to the KD-tree, others to the brute force; ``brute_force`` sends CPU tensors
    down the brute force too (the path every GPU takes, to emulate a GPU run on the CPU)."""
    if query.device.type == "cpu" and not brute_force:
        return knn_kdtree(query, reference, k)
    return knn_brute_force(query, reference, k)
