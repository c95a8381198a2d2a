from __future__ import annotations

import itertools

import pytest
import torch

from cdmodels.nn.serialization import (
    adaptive_grid,
    curve_key,
    hilbert_key,
    morton_key,
    serial_order,
)


def _cube(bits: int) -> torch.Tensor:
    return torch.tensor(list(itertools.product(range(1 << bits), repeat=3)), dtype=torch.int64)


def _morton_by_hand(x: int, y: int, z: int, bits: int) -> int:
    key = 0
    for bit in reversed(range(bits)):
        key = key * 8 + ((x >> bit) & 1) * 4 + ((y >> bit) & 1) * 2 + ((z >> bit) & 1)
    return key


@pytest.mark.parametrize("bits", [1, 2, 3, 4])
def test_hilbert_is_a_bijection_with_unit_steps(bits: int) -> None:
    cells = _cube(bits)
    keys = hilbert_key(cells, bits)
    assert sorted(keys.tolist()) == list(range(8**bits))
    walk = cells[torch.argsort(keys)]
    steps = (walk[1:] - walk[:-1]).abs().sum(dim=1)
    assert (steps == 1).all()  # consecutive cells share a face: the curve never jumps
    assert walk[0].tolist() == [0, 0, 0]


def test_hilbert_is_local_where_z_order_jumps() -> None:
    cells = _cube(3)
    z_walk = cells[torch.argsort(morton_key(cells, 3))]
    assert (z_walk[1:] - z_walk[:-1]).abs().sum(dim=1).max() > 1


@pytest.mark.parametrize("bits", [2, 3])
def test_morton_matches_bit_interleaving_by_hand(bits: int) -> None:
    cells = _cube(bits)
    expected = [_morton_by_hand(*cell, bits) for cell in cells.tolist()]
    assert morton_key(cells, bits).tolist() == expected


def test_keys_use_high_bits_and_reject_out_of_range() -> None:
    cells = torch.tensor([[65535, 65535, 65535], [0, 0, 0]])
    assert morton_key(cells).tolist() == [(1 << 48) - 1, 0]
    assert hilbert_key(cells)[1].item() == 0
    with pytest.raises(ValueError, match="outside"):
        morton_key(torch.tensor([[1 << 16, 0, 0]]))
    with pytest.raises(ValueError, match="curve"):
        curve_key(cells, "peano")


def test_serial_order_breaks_ties_by_coordinates_not_input_position() -> None:
    coords = torch.tensor([[0.3, 0.0, 0.0], [0.1, 0.5, 0.0], [0.1, 0.2, 0.0], [2.0, 0.0, 0.0]])
    keys = torch.tensor([5, 5, 5, 1])
    order = serial_order(keys, coords)
    assert order.tolist() == [3, 2, 1, 0]
    permutation = torch.tensor([2, 0, 3, 1])
    permuted = serial_order(keys[permutation], coords[permutation])
    assert permutation[permuted].tolist() == order.tolist()


def test_adaptive_grid_spans_the_bits() -> None:
    points = torch.tensor([[-5.0, 0.0, 1.0], [5.0, 2.0, 1.0]])
    grid = adaptive_grid(points, bits=4)
    assert grid.min().item() == 0 and grid.max().item() == 15
