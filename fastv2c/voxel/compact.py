"""Compact occupancy: per frame the sorted unique linear voxel indices, ragged with offsets.

A frame's grid is ``G**3`` bytes (681 KB at G = 88) but only a few thousand voxels are set,
so the compact form (:func:`fastv2c.voxel.occupied_indices`, 4 bytes a voxel) is what goes
to a GPU or to disk. These helpers expand it back into dense ``(N, 1, G, G, G)`` grids: in
NumPy (:func:`expand_indices`) and on any torch device (:func:`scatter_occupancy`).
"""

from __future__ import annotations

import numpy as np

from fastv2c import checks as check


def _check_compact(indices: np.ndarray, index_offsets: np.ndarray, n: int | None, voxels: int) -> None:
    """Offsets ``(N + 1,)`` from 0 to ``len(indices)``, non-decreasing; indices in ``[0, voxels)``."""
    if index_offsets.ndim != 1 or index_offsets.shape[0] < 1:
        raise ValueError(f"index_offsets must have shape (N + 1,), got {index_offsets.shape}")
    if n is not None and index_offsets.shape[0] != n + 1:
        raise ValueError(f"index_offsets must have shape ({n + 1},) for {n} grids in out, got {index_offsets.shape}")
    if index_offsets[0] != 0:
        raise ValueError(f"index_offsets[0] must be 0, got {int(index_offsets[0])}")
    if index_offsets[-1] != indices.shape[0]:
        raise ValueError(f"index_offsets[-1] must equal len(indices) = {indices.shape[0]}, got {int(index_offsets[-1])}")
    steps = np.diff(index_offsets)
    if np.any(steps < 0):
        i = int(np.flatnonzero(steps < 0)[0])
        raise ValueError(f"index_offsets must be non-decreasing; index_offsets[{i + 1}] < index_offsets[{i}]")
    if indices.size and (indices.min() < 0 or indices.max() >= voxels):
        raise ValueError(f"indices must lie in [0, {voxels}) for a grid of {voxels} voxels, "
                         f"got values in [{int(indices.min())}, {int(indices.max())}]")


def _indices_1d(name: str, value) -> np.ndarray:
    arr = check.as_array(name, value)
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{name} must be an integer array, got dtype {arr.dtype}")
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    return arr.astype(np.int64, copy=False)


def checked_compact(indices, index_offsets, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """``(indices int32, index_offsets int64)`` of compact grids of side ``grid``, checked (see
    :func:`_check_compact`): what native code may read without checking again."""
    idx, off = _indices_1d("indices", indices), _indices_1d("index_offsets", index_offsets)
    _check_compact(idx, off, None, int(grid) ** 3)
    return np.ascontiguousarray(idx, dtype=np.int32), np.ascontiguousarray(off, dtype=np.int64)


def compact_nbytes(indices, index_offsets) -> float:
    """Mean bytes per frame of the compact form (int32 indices plus one int64 offset a frame)."""
    indices, index_offsets = _indices_1d("indices", indices), _indices_1d("index_offsets", index_offsets)
    n = max(1, index_offsets.shape[0] - 1)
    return (4 * indices.shape[0] + 8 * index_offsets.shape[0]) / n


def expand_indices(indices, index_offsets, grid: int, out: np.ndarray | None = None, dtype=np.uint8) -> np.ndarray:
    """Compact ``(K,)`` indices with ``(N + 1,)`` offsets -> dense ``(N, 1, G, G, G)`` NumPy grids.

    ``out`` (``(N, 1, G, G, G)`` or ``(N, G, G, G)``, uint8/float32, C-contiguous) is zeroed and filled.
    """
    from fastv2c.spec import VoxelGrid
    indices, index_offsets = _indices_1d("indices", indices), _indices_1d("index_offsets", index_offsets)
    g = VoxelGrid(grid=grid)
    n = index_offsets.shape[0] - 1 if index_offsets.ndim == 1 else None
    _check_compact(indices, index_offsets, n, g.voxels)
    out = check.check_out(out, n, g, dtype)
    flat = out.reshape(-1)
    flat[...] = 0
    frame = np.repeat(np.arange(n, dtype=np.int64), np.diff(index_offsets))
    flat[frame * g.voxels + indices] = 1
    return out


def scatter_occupancy(indices, index_offsets, out):
    """Expand compact indices into the dense torch tensor ``out`` in place, on ``out``'s device.

    Args:
        indices: ``(K,)`` int32/int64 linear indices ``(iz*G + iy)*G + ix`` (tensor or array).
        index_offsets: ``(N + 1,)`` int64, frame i owns ``indices[index_offsets[i]:index_offsets[i + 1]]``.
        out: ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` contiguous torch tensor (any float/uint8 dtype,
            any device). It is zeroed, then set to 1 at every listed voxel by one ``index_put_``.

    Returns:
        ``out``.
    """
    import torch

    if not isinstance(out, torch.Tensor):
        raise TypeError(f"out must be a torch.Tensor, got {type(out).__name__}")
    if out.dim() not in (4, 5) or (out.dim() == 5 and out.shape[1] != 1) or len(set(out.shape[-3:])) != 1:
        raise ValueError(f"out must have shape (N, 1, G, G, G) or (N, G, G, G), got {tuple(out.shape)}")
    if not out.is_contiguous():
        raise ValueError("out must be contiguous (it is filled in place)")
    n, g = out.shape[0], out.shape[-1]
    voxels = g ** 3
    # Validate on the host (the compact form is small); a bad index must not reach a GPU kernel.
    idx_host = _indices_1d("indices", indices.detach().cpu() if isinstance(indices, torch.Tensor) else indices)
    off_host = _indices_1d("index_offsets",
                           index_offsets.detach().cpu() if isinstance(index_offsets, torch.Tensor) else index_offsets)
    _check_compact(idx_host, off_host, n, voxels)
    device = out.device
    idx = indices.to(device=device, dtype=torch.int64) if isinstance(indices, torch.Tensor) \
        else torch.from_numpy(idx_host).to(device)
    counts = torch.from_numpy(np.diff(off_host)).to(device)
    frame = torch.repeat_interleave(torch.arange(n, device=device, dtype=torch.int64), counts,
                                    output_size=idx_host.shape[0])
    out.zero_()
    flat = out.view(-1)
    flat.index_put_((frame * voxels + idx,), torch.ones((), dtype=out.dtype, device=device))
    return out
