"""The network's first convolution as a scatter from the occupied voxels (pure torch, with autograd).

FastV2CNet's first layer is a 3x3x3 conv from ONE input channel, the occupancy grid, to 16. cuDNN
has no good kernel for one input channel (3.8 TFLOP/s on an H100, 155 us a frame at 88^3, more
than the 16 -> 16 conv after it), yet only ~0.6% of the input is nonzero. :class:`OccupancyConv3d`
computes the same function as ``nn.Conv3d(1, C, 3, padding=1)`` by starting every output voxel at
the bias and adding ``w[:, k] * x[u]`` to the output voxel that reads input voxel ``u`` through tap
``k``: 27 index-adds per occupied voxel. Autograd gives the backward for free: the weight gradient
is a gather of the output gradient at those same positions (no pass over the empty grid).

It is a drop-in subclass of ``nn.Conv3d`` (same parameters, same state_dict keys), so checkpoints
move freely between it and the dense layer. Values agree with ``F.conv3d`` up to float32 rounding
(the order of the 27 additions differs; on CUDA ``index_add_`` is also not bitwise deterministic).
"""

from __future__ import annotations

import torch
from torch import nn


def _taps(device) -> torch.Tensor:
    """``(27, 3)`` offsets ``(dz, dy, dx)`` in the order of a Conv3d kernel's ``(kD, kH, kW)`` flattening."""
    r = torch.arange(-1, 2, device=device)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(27, 3)


def occupancy_conv3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.conv3d(x, weight, bias, padding=1)`` for ``x`` ``(N, 1, D, H, W)``, ``weight`` ``(C, 1, 3, 3, 3)``.

    Returns ``(N, C, D, H, W)`` in the weight's dtype and ``channels_last_3d`` memory order; the sums
    are formed in float32 whatever that dtype (bf16 weights are rounded once, at the end, like cuDNN's).
    Not capturable in a CUDA graph: finding the occupied voxels (``torch.nonzero``) syncs the host.
    """
    if x.dim() != 5 or x.shape[1] != 1:
        raise ValueError(f"x must have shape (N, 1, D, H, W), got {tuple(x.shape)}")
    if weight.shape[1:] != (1, 3, 3, 3):
        raise ValueError(f"weight must have shape (C, 1, 3, 3, 3), got {tuple(weight.shape)}")
    n, _, d, h, w = x.shape
    c = weight.shape[0]
    out_dtype = weight.dtype
    dtype = torch.float64 if weight.dtype == torch.float64 else torch.float32
    occ = x[:, 0]
    where = torch.nonzero(occ)                                     # (M, 4): n, z, y, x of occupied voxels
    values = occ[where[:, 0], where[:, 1], where[:, 2], where[:, 3]].to(dtype)
    taps = _taps(x.device)                                         # (27, 3)
    # Output voxel p reads input u through tap k when p + offset_k = u, so p = u - offset_k.
    p = where[None, :, 1:] - taps[:, None, :]                      # (27, M, 3)
    inside = ((p >= 0) & (p < torch.tensor([d, h, w], device=x.device))).all(dim=-1)
    rows = ((where[None, :, 0] * d + p[..., 0]) * h + p[..., 1]) * w + p[..., 2]
    cells = n * d * h * w
    rows = torch.where(inside, rows, torch.full_like(rows, cells))  # taps leaving the grid go to a spare row
    src = weight.reshape(c, 27).t().to(dtype)[:, None, :] * values[None, :, None]   # (27, M, C)
    base = (bias.to(dtype) if bias is not None else torch.zeros(c, dtype=dtype, device=x.device))
    base = base.reshape(1, c).expand(cells + 1, c)
    out = torch.index_add(base, 0, rows.reshape(-1), src.reshape(-1, c))[:cells]
    return out.to(out_dtype).reshape(n, d, h, w, c).permute(0, 4, 1, 2, 3)


class OccupancyConv3d(nn.Conv3d):
    """``nn.Conv3d(1, out_channels, 3, padding=1)`` computed from the occupied voxels only.

    Use it for inputs that are mostly zero (occupancy grids). Same parameters and state_dict keys as
    the dense layer; :meth:`from_conv` converts an existing one without copying its weights.
    """

    def __init__(self, out_channels: int, bias: bool = True):
        super().__init__(1, out_channels, 3, padding=1, bias=bias)

    @classmethod
    def from_conv(cls, conv: nn.Conv3d) -> "OccupancyConv3d":
        if conv.in_channels != 1 or conv.kernel_size != (3, 3, 3) or conv.padding != (1, 1, 1) or \
                conv.stride != (1, 1, 1) or conv.dilation != (1, 1, 1) or conv.groups != 1:
            raise ValueError("OccupancyConv3d replaces a 1-channel 3x3x3 conv with padding 1 and stride 1")
        new = cls.__new__(cls)
        new.__dict__.update(conv.__dict__)  # shares the Parameters: nothing is copied
        return new

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return occupancy_conv3d(x, self.weight, self.bias)
