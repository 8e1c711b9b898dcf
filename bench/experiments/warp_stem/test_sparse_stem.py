"""The Warp sparse stem (sparse_stem, beside this file) computes the same function as FastV2CNet's
dense first block (its ``stem``).

Run on Warp's CPU device here (small grids); the CUDA variants run on the GPU machine. Not part of
the package's suite: ``pytest bench/experiments/warp_stem`` (pytest puts this folder on ``sys.path``).
"""

import numpy as np
import pytest
import torch

pytest.importorskip("warp")

from fastv2c.nn.model import FastV2CNet  # noqa: E402
from sparse_stem import SparseStem, SparseStemNet  # noqa: E402
from fastv2c.testing import random_folded_net  # noqa: E402

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


_net = random_folded_net


def _grids(n, grid, seed=0, density=0.01):
    """Sparse random occupancy, with voxels on faces, edges and corners, an empty and a dense frame."""
    rng = np.random.default_rng(seed)
    x = (rng.random((n, 1, grid, grid, grid)) < density).astype(np.uint8)
    x[0] = 0                                                  # empty frame: all tabulated
    x[1, 0, 0, 0, 0] = x[1, 0, -1, -1, -1] = x[1, 0, 0, grid // 2, -1] = 1   # corners and a face
    if n > 2:
        x[2] = (rng.random((1, grid, grid, grid)) < 0.5)       # dense frame: all computed
    return torch.from_numpy(x)


def _dense_stem(net, x):
    return net.stem(x.float())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("grid", [8, 16])
@pytest.mark.parametrize("mode", SparseStem.MODES)
def test_stem_matches_the_dense_block(device, grid, mode):
    net = _net(grid)
    x = _grids(4, grid, seed=grid)
    want = _dense_stem(net, x)
    stem = SparseStem(net.stem.conv1, net.stem.conv2, grid, mode=mode)
    got = stem(x.to(device)).cpu()
    assert got.shape == want.shape == (4, 16, grid // 2, grid // 2, grid // 2)
    assert got.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    # float32 input with non-binary values: the same function as the dense conv.
    xf = x.float() * torch.rand(x.shape)
    torch.testing.assert_close(stem(xf.to(device)).cpu(), _dense_stem(net, xf), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("head", ["dense", "integral"])
def test_network_with_sparse_stem_matches_the_folded_network(head):
    grid = 16
    net = _net(grid, head=head, seed=3)
    x = _grids(3, grid, seed=5)
    with torch.no_grad():
        want = net(x.float())
        got = SparseStemNet(net)(x)
    # float32 rounding of the stem (different summation order), amplified by the random deep layers.
    scale = float(want.abs().max())
    torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-4 * scale)


def test_msra_like_frames_agree_at_full_size():
    """At 88^3 on real voxelized hands: the tabulated and computed regions together give the dense result."""
    from fastv2c import spec
    from fastv2c.testing import msra_like_batch
    from fastv2c.voxel import voxelize_depth
    frames = msra_like_batch(2, seed=1)
    aug = spec.augmentation_params(0, 0, np.arange(frames.n))
    grids = voxelize_depth(frames.depth, frames.boxes, frames.offsets, frames.refs, aug, dtype=np.uint8,
                           backend="numpy")
    x = torch.from_numpy(grids)
    net = _net(88, seed=7)
    with torch.no_grad():
        torch.testing.assert_close(SparseStem.from_block(net.stem, 88)(x), _dense_stem(net, x), rtol=1e-5, atol=1e-5)


def test_bad_input():
    net = _net(8)
    stem = SparseStem(net.stem.conv1, net.stem.conv2, 8)
    with pytest.raises(TypeError, match="uint8 or float32"):
        stem(torch.zeros(1, 1, 8, 8, 8, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"\(N, 1, 8, 8, 8\)"):
        stem(torch.zeros(1, 1, 8, 8, 4))
    with pytest.raises(ValueError, match="mode"):
        SparseStem(net.stem.conv1, net.stem.conv2, 8, mode="fast")
    with pytest.raises(ValueError, match="fold_batchnorm"):
        SparseStemNet(FastV2CNet(grid=8).eval())  # BatchNorm not folded
    with pytest.raises(ValueError, match="fold_batchnorm"):
        SparseStemNet(FastV2CNet(grid=8, gather_block=True).eval())  # the training-time gather block, unfolded
    assert stem(torch.zeros(0, 1, 8, 8, 8)).shape == (0, 16, 4, 4, 4)
