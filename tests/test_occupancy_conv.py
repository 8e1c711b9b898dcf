"""OccupancyConv3d computes nn.Conv3d(1, C, 3, padding=1), forward and gradients, from the occupied voxels."""

import numpy as np
import pytest
import torch
from torch import nn

from fastv2c.model import FastV2CNet
from fastv2c.occupancy_conv import OccupancyConv3d, occupancy_conv3d


def _grids(n, g, seed, density=0.02):
    rng = np.random.default_rng(seed)
    x = (rng.random((n, 1, g, g, g)) < density).astype(np.float32) * rng.uniform(0.5, 1.5, (n, 1, g, g, g))
    x[0] = 0.0                                               # an empty frame
    x[-1, 0, 0, 0, 0] = x[-1, 0, -1, -1, -1] = x[-1, 0, 0, g // 2, -1] = 1.0   # corners, a face
    return torch.from_numpy(x.astype(np.float32))


@pytest.mark.parametrize("g,channels", [(5, 3), (12, 16)])
def test_forward_and_gradients_match_the_dense_conv(g, channels):
    torch.manual_seed(g)
    dense = nn.Conv3d(1, channels, 3, padding=1)
    sparse = OccupancyConv3d(channels)
    sparse.load_state_dict(dense.state_dict())
    x = _grids(3, g, seed=g)
    want, got = dense(x), sparse(x)
    assert got.shape == want.shape and got.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    grad = torch.randn_like(want)
    want.backward(grad)
    got.backward(grad)
    torch.testing.assert_close(sparse.weight.grad, dense.weight.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(sparse.bias.grad, dense.bias.grad, rtol=1e-4, atol=1e-5)


def test_from_conv_shares_parameters_and_keys():
    dense = nn.Conv3d(1, 16, 3, padding=1)
    sparse = OccupancyConv3d.from_conv(dense)
    assert sparse.weight is dense.weight and set(sparse.state_dict()) == {"weight", "bias"}
    with pytest.raises(ValueError, match="1-channel"):
        OccupancyConv3d.from_conv(nn.Conv3d(2, 16, 3, padding=1))
    with pytest.raises(ValueError, match=r"\(N, 1, D, H, W\)"):
        occupancy_conv3d(torch.zeros(1, 2, 4, 4, 4), dense.weight, dense.bias)


def test_network_with_the_occupancy_conv_trains_like_the_dense_one():
    """FastV2CNet(sparse_input=True): same state_dict keys, same outputs and gradients."""
    torch.manual_seed(0)
    dense = FastV2CNet(grid=16, dropout=0.0)
    sparse = FastV2CNet(grid=16, dropout=0.0, sparse_input=True)
    sparse.load_state_dict(dense.state_dict())
    assert isinstance(sparse.features[0], OccupancyConv3d) and set(sparse.state_dict()) == set(dense.state_dict())
    x = (_grids(2, 16, seed=4) > 0).float()
    y_d, y_s = dense(x), sparse(x)
    torch.testing.assert_close(y_s, y_d, rtol=1e-4, atol=1e-6)
    y_d.square().sum().backward()
    y_s.square().sum().backward()
    for (name, a), (_, b) in zip(dense.named_parameters(), sparse.named_parameters()):
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-3, atol=1e-6, msg=name)
