from __future__ import annotations

import numpy as np
import pytest
import torch

from cdmodels.nn.knn import knn, knn_brute_force, knn_kdtree


def _reference_distances(query: np.ndarray, reference: np.ndarray, k: int) -> np.ndarray:
    distance = np.linalg.norm(query[:, None] - reference[None], axis=-1)
    return np.sort(distance, axis=1)[:, :k]


@pytest.mark.parametrize("method", [knn_kdtree, knn_brute_force, knn])
def test_knn_matches_brute_force_distances(method) -> None:
    generator = torch.Generator().manual_seed(0)
    query = (
        torch.randn(300, 3, generator=generator) * 10 + 15
    )  # far from the origin: precision matters
    reference = torch.randn(500, 3, generator=generator) * 10 + 15
    index = method(query, reference, 8)
    assert index.shape == (300, 8) and index.dtype == torch.int64
    found = (reference[index] - query[:, None]).norm(dim=-1).double().numpy()
    np.testing.assert_allclose(
        found,
        _reference_distances(query.double().numpy(), reference.double().numpy(), 8),
        atol=1e-4,
    )


def test_brute_force_chunks_give_the_same_neighbours() -> None:
    generator = torch.Generator().manual_seed(1)
    points = torch.randn(257, 3, generator=generator)
    whole = knn_brute_force(points, points, 5, chunk_elements=1 << 30)
    chunked = knn_brute_force(points, points, 5, chunk_elements=1000)  # 3 query rows a chunk
    torch.testing.assert_close(whole, chunked)
    assert (whole[:, 0] == torch.arange(257)).all()  # each point is its own nearest


def test_knn_rejects_too_many_neighbours() -> None:
    with pytest.raises(ValueError, match="k = 4"):
        knn(torch.zeros(2, 3), torch.zeros(3, 3), 4)
