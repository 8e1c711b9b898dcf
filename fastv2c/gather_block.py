"""FastV2CNet's first block with BatchNorm in training mode, computed only on the tiles near the hand.

The inference stems (:mod:`fastv2c.gather_stem`) fold BatchNorm into fixed constants. In training,
BatchNorm normalises with the batch's own statistics over all ``N * G^3`` positions, most of them
empty. Away from the hand every value is still a constant of the layers (conv1's output is its
bias; conv2's depends only on which grid faces a voxel touches), so :func:`gather_first_block`

1. gathers the input patches of the tiles near the hand and runs conv1 on them without padding;
2. takes BatchNorm 1's mean and variance from the tiles' own positions plus the empty positions'
   known value (the bias), counted, shifted by that value so the sums do not cancel;
3. runs conv2 on the normalised patches (zero outside the grid, where the dense conv pads), and
   the empty positions' conv2 output for each of the 27 face classes from a 3^3 grid;
4. takes BatchNorm 2's statistics the same way (tile positions plus class values times the
   number of empty positions of each class), normalises, ReLU, max-pools;
5. writes the tiles over the pooled background of each face class.

Every step is a torch op, so autograd gives the weight and BatchNorm gradients of the dense
layers; the running statistics are updated as ``nn.BatchNorm3d`` does. In eval mode the running
statistics are used instead. The result equals the dense block up to rounding (tests check the
output, the running statistics and every gradient in float64).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .gather_stem import _edge_mask, _gather, _near_mask, _tiles_of


def _face_counts(idx: torch.Tensor, tile: int, tiles: int) -> torch.Tensor:
    """``(3, 3, 3)`` float: how many core positions of the tiles ``idx`` fall in each face class
    (per axis: the low face, inside, the high face)."""
    per_axis = []
    for a in (1, 2, 3):
        low = (idx[:, a] == 0).double()
        high = (idx[:, a] == tiles - 1).double()
        per_axis.append(torch.stack([low, 2 * tile - low - high, high], dim=1))  # (B, 3)
    cz, cy, cx = per_axis
    return (cz[:, :, None, None] * cy[:, None, :, None] * cx[:, None, None, :]).sum(0)


def _class_counts(grid: int) -> torch.Tensor:
    """``(3, 3, 3)``: positions of one ``grid^3`` frame in each face class."""
    axis = torch.tensor([1.0, grid - 2.0, 1.0], dtype=torch.float64)
    return axis[:, None, None] * axis[None, :, None] * axis[None, None, :]


def _batch_norm(z: torch.Tensor, bn: nn.BatchNorm3d, mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """``bn`` applied to ``z`` (channels on dim 1) with the given statistics."""
    shape = (1, -1) + (1,) * (z.dim() - 2)
    scale = bn.weight / torch.sqrt(var + bn.eps)
    return (z - mean.view(shape)) * scale.view(shape) + bn.bias.view(shape)


def _statistics(core_shift_sum, core_shift_sq, count, shift, bn: nn.BatchNorm3d, training: bool):
    """Mean and biased variance from sums of ``value - shift`` over all ``count`` positions, and the
    running statistics' update (unbiased variance, ``bn.momentum``), as nn.BatchNorm3d in training."""
    if not training:
        return bn.running_mean, bn.running_var
    m1 = core_shift_sum / count
    var = (core_shift_sq / count - m1 * m1).clamp_min(0.0)
    mean = shift + m1
    if bn.track_running_stats:
        with torch.no_grad():
            bn.num_batches_tracked += 1
            momentum = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
            bn.running_mean.mul_(1 - momentum).add_(momentum * mean.detach().to(bn.running_mean.dtype))
            unbiased = var.detach() * (count / max(count - 1.0, 1.0))
            bn.running_var.mul_(1 - momentum).add_(momentum * unbiased.to(bn.running_var.dtype))
    return mean, var


def gather_first_block(x: torch.Tensor, conv1: nn.Conv3d, bn1: nn.BatchNorm3d, conv2: nn.Conv3d,
                       bn2: nn.BatchNorm3d, tile: int = 2) -> torch.Tensor:
    """``conv1-BN-ReLU-conv2-BN-ReLU-maxpool 2`` of FastV2CNet on ``x`` ``(N, 1, G, G, G)``, computed
    on the tiles near occupied voxels; BatchNorm as its ``training`` flag says. Returns
    ``(N, 16, G/2, G/2, G/2)`` in the convs' compute dtype (channels_last_3d strides)."""
    if x.dim() != 5 or x.shape[1] != 1 or not (x.shape[2] == x.shape[3] == x.shape[4]):
        raise ValueError(f"x must have shape (N, 1, G, G, G), got {tuple(x.shape)}")
    n, g = x.shape[0], x.shape[2]
    h = g // 2
    if g % 2 or h % tile:
        raise ValueError(f"tile must divide G / 2 = {h}, got {tile}")
    training = bn1.training
    xs = x[:, 0]
    occupied = (xs.reshape(n, h, 2, h, 2, h, 2) != 0).any(dim=6).any(dim=4).any(dim=2)
    idx = _tiles_of(_near_mask(occupied, 1), tile, bucket=False)  # each tile once: sums and gradients
    nt = h // tile
    count = float(n) * g ** 3
    side = 2 * tile + 4
    patches = _gather(F.pad(xs, (2, 2, 2, 2, 2, 2)), idx, side, 2 * tile).unsqueeze(1)  # (B, 1, side^3)
    z1 = F.conv3d(patches.to(conv1.weight.dtype), conv1.weight, conv1.bias)  # (B, 16, 2t+2, ...); autocast may cast
    dtype = z1.dtype  # the compute dtype (bf16 under autocast): activations and the output keep it
    acc = torch.promote_types(conv1.weight.dtype, torch.float32)  # statistics and BatchNorm at least in float32
    b1 = conv1.bias.to(acc)  # conv1's output wherever its 3x3x3 input is empty
    # BatchNorm 1: every position belongs to one tile's core; cores of unlisted tiles are all b1.
    core1 = z1[:, :, 1:-1, 1:-1, 1:-1].to(acc) - b1.view(1, -1, 1, 1, 1)
    mean1, var1 = _statistics(core1.sum(dim=(0, 2, 3, 4)), (core1 * core1).sum(dim=(0, 2, 3, 4)), count, b1, bn1,
                              training)
    a1 = torch.relu(_batch_norm(z1.to(acc), bn1, mean1, var1))
    a1 = (a1 * _edge_mask(idx, tile, nt, a1.dtype).unsqueeze(1)).to(dtype)
    c1 = torch.relu(_batch_norm(b1.view(1, -1), bn1, mean1, var1))[0]  # (16,) the empty positions' a1
    z2 = F.conv3d(a1.contiguous(memory_format=torch.channels_last_3d), conv2.weight,
                  conv2.bias).to(acc)  # (B, 16, 2t, 2t, 2t): the tiles' cores
    # conv2 of the constant field c1 with zero padding: one value per face class (a 3^3 grid).
    field = c1.view(1, -1, 1, 1, 1).expand(1, -1, 3, 3, 3)
    bg2 = F.conv3d(field, conv2.weight.to(acc), conv2.bias.to(acc), padding=1)[0]  # (16, 3, 3, 3)
    shift2 = bg2[:, 1, 1, 1]
    d2 = z2 - shift2.view(1, -1, 1, 1, 1)
    empty = (_class_counts(g) * n - _face_counts(idx, tile, nt)).to(bg2.dtype)  # (3, 3, 3) empty positions
    dbg = bg2 - shift2.view(-1, 1, 1, 1)
    s2 = d2.sum(dim=(0, 2, 3, 4)) + (dbg * empty).sum(dim=(1, 2, 3))
    q2 = (d2 * d2).sum(dim=(0, 2, 3, 4)) + (dbg * dbg * empty).sum(dim=(1, 2, 3))
    mean2, var2 = _statistics(s2, q2, count, shift2, bn2, training)
    tiles_out = F.max_pool3d(torch.relu(_batch_norm(z2, bn2, mean2, var2)), 2)  # (B, 16, t, t, t)
    a2_bg = torch.relu(_batch_norm(bg2.unsqueeze(0), bn2, mean2, var2))[0]  # (16, 3, 3, 3) by voxel class
    # Pooled background per pooled class: a 6-voxel axis (low, inside x4, high) pooled to 3 blocks.
    six = torch.tensor([0, 1, 1, 1, 1, 2], device=x.device)
    pooled = F.max_pool3d(a2_bg[:, six][:, :, six][:, :, :, six].unsqueeze(0), 2)[0]  # (16, 3, 3, 3)
    kind = torch.ones(h, dtype=torch.long, device=x.device)
    kind[0], kind[-1] = 0, 2
    background = pooled[:, kind][:, :, kind][:, :, :, kind].permute(1, 2, 3, 0)  # (h, h, h, 16)
    out = background.unsqueeze(0).expand(n, h, h, h, 16).to(dtype).clone()
    if idx.shape[0]:
        r = torch.arange(tile, device=x.device)
        z, y, xx = (idx[:, a, None] * tile + r for a in (1, 2, 3))
        out = out.index_put((idx[:, 0, None, None, None], z[:, :, None, None], y[:, None, :, None],
                             xx[:, None, None, :]), tiles_out.permute(0, 2, 3, 4, 1).to(dtype))
    return out.permute(0, 4, 1, 2, 3)
