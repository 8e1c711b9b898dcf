"""Compact occupied-index output: equal to the reference, and expands back to the dense grids."""

import numpy as np
import pytest
import torch

from conftest import assert_grids_equal
from fastv2c.voxel import cpp as _cpp
from fastv2c.voxel import reference
from fastv2c.voxel.compact import compact_nbytes, expand_indices, scatter_occupancy
from fastv2c.spec import VoxelGrid, augmentation_params
from fastv2c.testing import msra_like_batch


@pytest.fixture(scope="module")
def batch():
    b = msra_like_batch(5, seed=31)
    aug = augmentation_params(7, 2, np.arange(5))
    depth = b.depth.copy()
    depth[b.offsets[1]:b.offsets[2]] = 0  # one empty frame: zero indices, still an offset entry
    return depth, b.boxes, b.offsets, b.refs, aug


def test_indices_sorted_unique_and_equal_reference(batch):
    idx, off = _cpp.occupied_indices(*batch)
    ref_idx, ref_off = reference.occupied_indices(*batch)
    assert np.array_equal(idx, ref_idx) and np.array_equal(off, ref_off)
    assert off[2] == off[1]
    for i in range(5):
        part = idx[off[i]:off[i + 1]]
        assert np.all(np.diff(part) > 0)


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_expand_equals_dense(batch, dtype):
    idx, off = _cpp.occupied_indices(*batch)
    dense = _cpp.voxelize_depth(*batch, dtype=dtype)
    out = np.full((5, 88, 88, 88), 9, dtype)
    assert expand_indices(idx, off, 88, out=out) is out
    assert_grids_equal(out.reshape(dense.shape), dense)


@pytest.mark.parametrize("shape5", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.uint8, torch.float16])
def test_torch_scatter_equals_dense(batch, shape5, dtype):
    idx, off = _cpp.occupied_indices(*batch)
    dense = _cpp.voxelize_depth(*batch)
    out = torch.full((5, 1, 88, 88, 88) if shape5 else (5, 88, 88, 88), 3, dtype=dtype)
    assert scatter_occupancy(torch.from_numpy(idx), off, out) is out
    assert_grids_equal(out.to(torch.uint8).numpy().reshape(dense.shape), dense)
    # numpy inputs work too
    out2 = scatter_occupancy(idx, torch.from_numpy(off), torch.empty_like(out))
    assert torch.equal(out, out2)


@pytest.mark.cuda
def test_torch_scatter_on_cuda(batch):
    idx, off = _cpp.occupied_indices(*batch)
    dense = _cpp.voxelize_depth(*batch)
    out = torch.ones((5, 1, 88, 88, 88), device="cuda")
    scatter_occupancy(torch.from_numpy(idx).cuda(), off, out)
    assert_grids_equal(out.cpu().to(torch.uint8).numpy(), dense)


def test_small_grid_and_zero_frames():
    b = msra_like_batch(3, seed=2)
    grid = VoxelGrid(grid=8)
    idx, off = _cpp.occupied_indices(b.depth, b.boxes, b.offsets, b.refs, grid=grid)
    out = torch.zeros((3, 1, 8, 8, 8))
    scatter_occupancy(idx, off, out)
    assert_grids_equal(out.numpy().astype(np.uint8), _cpp.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, grid=grid))
    empty = scatter_occupancy(np.zeros(0, np.int32), [0], torch.ones((0, 1, 8, 8, 8)))
    assert empty.shape == (0, 1, 8, 8, 8)


def test_bytes_per_frame(batch):
    idx, off = _cpp.occupied_indices(*batch)
    assert compact_nbytes(idx, off) == pytest.approx((4 * idx.size + 8 * off.size) / 5)
    assert compact_nbytes(idx, off) < 88 ** 3 / 20  # the point of the compact form


@pytest.mark.parametrize("indices,offsets,match", [
    (np.array([1, 2, 3]), np.array([0, 2]), "index_offsets\\[-1\\]"),
    (np.array([1, 2, 3]), np.array([1, 3]), "index_offsets\\[0\\]"),
    (np.array([1, 2, 3]), np.array([0, 3, 2, 3]), "non-decreasing"),
    (np.array([1, 2, 512]), np.array([0, 3]), "must lie in \\[0, 512\\)"),
    (np.array([-1]), np.array([0, 1]), "must lie in"),
    (np.array([[1, 2]]), np.array([0, 2]), "1-D"),
    (np.array([1, 2]), np.array([0, 1, 2]), "for 1 grids"),
])
def test_bad_compact_inputs(indices, offsets, match):
    n = 1 if "grids" in match else max(1, len(offsets) - 1)
    with pytest.raises(ValueError, match=match):
        scatter_occupancy(indices, offsets, torch.zeros((n, 1, 8, 8, 8)))
    if "grids" not in match:
        with pytest.raises(ValueError, match=match):
            expand_indices(indices, offsets, 8)


def test_bad_compact_types():
    with pytest.raises(TypeError, match="indices must be an integer"):
        scatter_occupancy(np.array([1.5]), [0, 1], torch.zeros((1, 8, 8, 8)))
    with pytest.raises(TypeError, match="out must be a torch.Tensor"):
        scatter_occupancy(np.array([1]), [0, 1], np.zeros((1, 8, 8, 8)))
    with pytest.raises(ValueError, match="out must have shape"):
        scatter_occupancy(np.array([1]), [0, 1], torch.zeros((1, 2, 8, 8, 8)))
    with pytest.raises(ValueError, match="contiguous"):
        scatter_occupancy(np.array([1]), [0, 1], torch.zeros((1, 8, 8, 16))[..., ::2])
