"""Space-filling-curve keys (z-order and Hilbert) of integer grid cells, and serial orders of
points.

Keys are int64 with ``bits`` bits an axis (3 * bits <= 63). A serial order sorts points by key and
breaks ties by the points' coordinates (x, then y, then z), never by their input index: permuting
the input permutes the order with it, so whatever is computed along the order (patches, strided
subsampling) follows the points. Only exactly duplicated points stay in input order among
themselves.
"""

from __future__ import annotations

import torch

CURVES = ("z", "hilbert")
DEFAULT_BITS = 16


def _check_grid(grid: torch.Tensor, bits: int) -> None:
    if grid.dim() != 2 or grid.shape[1] != 3 or grid.dtype != torch.int64:
        raise ValueError(
            f"grid of shape {tuple(grid.shape)} and dtype {grid.dtype}: expected (N, 3) int64"
        )
    if not 1 <= bits <= 21:
        raise ValueError(f"bits = {bits}: must be in 1 .. 21 (three axes in an int64 key)")
    if grid.numel() and (grid.min() < 0 or grid.max() >= 1 << bits):
        raise ValueError(
            f"grid cells span {grid.min().item()} .. {grid.max().item()}: outside 0 .. "
            f"{(1 << bits) - 1}; "
            "use a coarser cell or more bits"
        )


def morton_key(grid: torch.Tensor, bits: int = DEFAULT_BITS) -> torch.Tensor:
    """(N,) z-order key: bits interleaved x, y, z from the most significant down."""
    _check_grid(grid, bits)
    key = torch.zeros(grid.shape[0], dtype=torch.int64, device=grid.device)
    for bit in range(bits - 1, -1, -1):
        for axis in range(3):
            key = (key << 1) | ((grid[:, axis] >> bit) & 1)
    return key


def hilbert_key(grid: torch.Tensor, bits: int = DEFAULT_BITS) -> torch.Tensor:
    """(N,) Hilbert key of each cell (Skilling, "Programming the Hilbert curve", 2004), vectorised.

    Consecutive keys are face-adjacent cells: the curve never jumps.
    """
    _check_grid(grid, bits)
    x = [grid[:, axis].clone() for axis in range(3)]
    top = 1 << (bits - 1)
    # Inverse undo: walk the bits from the top, inverting or exchanging the low bits.
    q = top
    while q > 1:
        low = q - 1
        for axis in range(3):
            set_here = (x[axis] & q) != 0
            if axis == 0:
                x[0] = torch.where(set_here, x[0] ^ low, x[0])
            else:
                swap = torch.where(set_here, torch.zeros_like(x[0]), (x[0] ^ x[axis]) & low)
                x[0] = torch.where(set_here, x[0] ^ low, x[0] ^ swap)
                x[axis] = x[axis] ^ swap
        q >>= 1
    # Gray encode.
    x[1] = x[1] ^ x[0]
    x[2] = x[2] ^ x[1]
    flips = torch.zeros_like(x[0])
    q = top
    while q > 1:
        flips = torch.where((x[2] & q) != 0, flips ^ (q - 1), flips)
        q >>= 1
    x = [value ^ flips for value in x]
    # The transposed index interleaved into one key, most significant bit first.
    key = torch.zeros_like(x[0])
    for bit in range(bits - 1, -1, -1):
        for axis in range(3):
            key = (key << 1) | ((x[axis] >> bit) & 1)
    return key


def curve_key(grid: torch.Tensor, curve: str, bits: int = DEFAULT_BITS) -> torch.Tensor:
    if curve == "z":
        return morton_key(grid, bits)
    if curve == "hilbert":
        return hilbert_key(grid, bits)
    raise ValueError(f"curve {curve!r}: choose one of {', '.join(CURVES)}")


def serial_order(keys: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """(N,) permutation sorting by key, ties broken by coordinates x, y, z (stable sorts, last key
    first)."""
    order = torch.argsort(coords[:, 2], stable=True)
    for axis in (1, 0):
        order = order[torch.argsort(coords[order, axis], stable=True)]
    return order[torch.argsort(keys[order], stable=True)]


def adaptive_grid(points: torch.Tensor, bits: int = DEFAULT_BITS) -> torch.Tensor:
    """(N, 3) int64 cells of a cubic grid of 2**bits cells an axis spanning the cloud's bounding
    box."""
    low = points.min(dim=0).values
    extent = (points.max(dim=0).values - low).max().clamp_min(torch.finfo(points.dtype).tiny)
    cell = extent / ((1 << bits) - 1)
    return torch.floor((points - low) / cell).long().clamp(0, (1 << bits) - 1)
