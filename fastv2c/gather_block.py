"""FastV2CNet's first block with BatchNorm in training mode, computed only on the tiles near the hand.

The inference stems (:mod:`fastv2c.gather_stem`) fold BatchNorm into fixed constants. In training,
BatchNorm normalises with the batch's own statistics over all ``N * G^3`` positions, most of them
empty. Away from the hand every value is still a constant of the layers (conv1's output is its
bias; conv2's depends only on which grid faces a voxel touches), so :func:`gather_first_block`

1. gathers the input patches of the tiles near the hand and runs conv1 on them without padding;
2. takes BatchNorm 1's mean and variance from the tiles' own positions plus the empty positions'
   known value, counted (the conv biases, which cancel in a batch-statistics BatchNorm, are left
   out, so that value is 0; the variance is summed around the mean, a second pass);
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

from .gather_stem import (_bucketed, _by_class, _classes, _edge_mask, _face_rows, _input_patches, _near_occupied,
                          _scatter, _tiles_of)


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


def _affine(bn: nn.BatchNorm3d, mean: torch.Tensor, var: torch.Tensor):
    """Per-channel ``(scale, shift)`` with ``bn(z) = z * scale + shift`` for the given statistics."""
    inv = torch.rsqrt(var + bn.eps)
    scale = inv * bn.weight.to(inv.dtype) if bn.weight is not None else inv
    shift = -mean * scale + (bn.bias.to(inv.dtype) if bn.bias is not None else 0.0)
    return scale, shift


def _update_running(bn: nn.BatchNorm3d, mean: torch.Tensor, var: torch.Tensor, count: float) -> None:
    """The running statistics' update of nn.BatchNorm3d in training (unbiased variance, momentum)."""
    if not (bn.training and bn.track_running_stats):
        return
    with torch.no_grad():
        bn.num_batches_tracked += 1
        momentum = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
        bn.running_mean.mul_(1 - momentum).add_(momentum * mean.detach().to(bn.running_mean.dtype))
        unbiased = var.detach() * (count / max(count - 1.0, 1.0))
        bn.running_var.mul_(1 - momentum).add_(momentum * unbiased.to(bn.running_var.dtype))


def _refined_mean(core: torch.Tensor, mean: torch.Tensor, empty, bg, count: float) -> torch.Tensor:
    """A second pass on a batch mean: ``mean + sum(value - mean) / count`` over the tiles' values
    and the empty positions (value 0 with ``bg`` None, else ``bg`` (C, 3, 3, 3) times the ``empty``
    counts), so its error is set by the spread of the values, not by their size."""
    resid = (core - _channels(mean)).sum(dim=(0, 2, 3, 4))
    if bg is None:
        resid = resid - empty * mean
    else:
        resid = resid + ((bg - mean.view(-1, 1, 1, 1)) * empty).sum(dim=(1, 2, 3))
    return mean + resid / count


def _channels(t: torch.Tensor) -> torch.Tensor:
    """Per-channel view for broadcasting over ``(B, C, D, H, W)``."""
    return t.view(1, -1, 1, 1, 1)


# Not traced by torch.compile (the model around it still is): its tile count is data-dependent and
# steers Python arithmetic (buckets, counts), so tracing would recompile for every new count.
@torch.compiler.disable
def gather_first_block(x: torch.Tensor, conv1: nn.Conv3d, bn1: nn.BatchNorm3d, conv2: nn.Conv3d,
                       bn2: nn.BatchNorm3d, tile: int = 2) -> torch.Tensor:
    """``conv1-BN-ReLU-conv2-BN-ReLU-maxpool 2`` of FastV2CNet on ``x`` ``(N, 1, G, G, G)``, computed
    on the tiles near occupied voxels; BatchNorm as its ``training`` flag says. Returns
    ``(N, 16, G/2, G/2, G/2)`` in the convs' compute dtype (channels_last_3d strides).

    Gradients reach every parameter (the conv biases' are exactly 0 where BatchNorm uses batch
    statistics, which cancel them); gradients with respect to ``x`` are not computed.
    """
    if x.dim() != 5 or x.shape[1] != 1 or not (x.shape[2] == x.shape[3] == x.shape[4]):
        raise ValueError(f"x must have shape (N, 1, G, G, G), got {tuple(x.shape)}")
    if x.requires_grad:
        raise ValueError("gather_first_block computes no gradient with respect to x (it reads only the tiles "
                         "near occupied voxels); pass an input that does not require grad")
    n, g = x.shape[0], x.shape[2]
    h = g // 2
    if g % 2 or h % tile:
        raise ValueError(f"tile must divide G / 2 = {h}, got {tile}")
    dev = x.device
    xs = x[:, 0]
    idx = _tiles_of(_near_occupied(xs), tile, bucket=False)  # each tile once: sums and the scatter
    b, nt, count = idx.shape[0], h // tile, float(n) * g ** 3
    # Only tiles at a grid face have conv1 outputs outside the grid to mask; a hand inside its cube
    # lists none, so the mask pass is usually skipped (checked here, right after the tile list's sync).
    at_face = _face_rows(idx, nt).numel() > 0
    # The convs run on a bucketed batch (the first tile repeated) so cuDNN reuses its plans across
    # steps; the repeats are dropped before any sum, so they get no gradient.
    padded = _bucketed(idx)
    patches = _input_patches(xs, padded, tile).unsqueeze(1)  # (B', 1, (2t+4)^3)
    acc = torch.promote_types(conv1.weight.dtype, torch.float32)  # statistics in float32 at least
    batch1 = bn1.training or bn1.running_mean is None
    batch2 = bn2.training or bn2.running_mean is None
    # With batch statistics a conv's bias cancels in its BatchNorm: leave it out (conv1's empty
    # positions are then exactly 0, no rounding against the tiles) and add it to the running mean only.
    z1 = F.conv3d(patches.to(conv1.weight.dtype), conv1.weight, None if batch1 else conv1.bias)  # (B', 16, 2t+2, ...)
    dtype = z1.dtype  # the compute dtype (bf16 under autocast): activations and the output keep it
    e1 = torch.zeros(16, dtype=acc, device=dev) if batch1 else conv1.bias.to(acc)  # conv1 at empty positions
    if batch1:  # every position is in one tile's core; the cores of unlisted tiles are all 0
        core = z1[:b, :, 1:-1, 1:-1, 1:-1].to(acc)
        empty1 = count - b * (2 * tile) ** 3
        mean1 = _refined_mean(core, core.sum(dim=(0, 2, 3, 4)) / count, empty1, None, count)
        var1 = (((core - _channels(mean1)) ** 2).sum(dim=(0, 2, 3, 4)) + empty1 * mean1 * mean1) / count
        _update_running(bn1, mean1 + conv1.bias.to(acc), var1, count)
    else:
        mean1, var1 = bn1.running_mean.to(acc), bn1.running_var.to(acc)
    scale1, shift1 = _affine(bn1, mean1, var1)
    if batch1:
        shift1 = shift1 + 0.0 * conv1.bias.to(acc)  # keeps the bias in the graph (DDP wants every gradient)
    a1 = torch.relu(torch.addcmul(_channels(shift1).to(dtype), z1, _channels(scale1).to(dtype)))
    if at_face:
        a1 = a1 * _edge_mask(padded, tile, nt, dtype).unsqueeze(1)
    c1 = torch.relu(e1 * scale1 + shift1)  # (16,) a1 at empty positions
    z2 = F.conv3d(a1.contiguous(memory_format=torch.channels_last_3d), conv2.weight,
                  None if batch2 else conv2.bias)[:b]  # (b, 16, 2t, 2t, 2t): the tiles' cores
    with torch.autocast(dev.type, enabled=False):  # the empty positions' values and counts in full precision
        field = c1.view(1, -1, 1, 1, 1).expand(1, -1, 3, 3, 3)
        bg2 = F.conv3d(field, conv2.weight.to(acc), None if batch2 else conv2.bias.to(acc), padding=1)[0]
    empty = (_class_counts(g).to(dev) * n - _face_counts(idx, tile, nt)).to(acc)  # (3, 3, 3) empty positions
    if batch2:
        d2 = z2.to(acc)
        mean2 = (d2.sum(dim=(0, 2, 3, 4)) + (bg2 * empty).sum(dim=(1, 2, 3))) / count
        mean2 = _refined_mean(d2, mean2, empty, bg2, count)
        dev_bg = bg2 - mean2.view(-1, 1, 1, 1)
        var2 = (((d2 - _channels(mean2)) ** 2).sum(dim=(0, 2, 3, 4)) + (dev_bg * dev_bg * empty).sum(dim=(1, 2, 3))) / count
        _update_running(bn2, mean2 + conv2.bias.to(acc), var2, count)
    else:
        mean2, var2 = bn2.running_mean.to(acc), bn2.running_var.to(acc)
    scale2, shift2 = _affine(bn2, mean2, var2)
    if batch2:
        shift2 = shift2 + 0.0 * conv2.bias.to(acc)
    tiles_out = F.max_pool3d(torch.relu(torch.addcmul(_channels(shift2).to(z2.dtype), z2, _channels(scale2).to(z2.dtype))), 2)
    a2_bg = torch.relu(bg2 * scale2.view(-1, 1, 1, 1) + shift2.view(-1, 1, 1, 1))  # (16, 3, 3, 3) by voxel class
    # Pooled background per pooled class: a 6-voxel axis (low, inside x4, high) pooled to 3 blocks.
    six = _classes(6, 1, 3).to(dev)  # (0, 1, 1, 1, 1, 2)
    pooled = F.max_pool3d(_by_class(a2_bg, six).unsqueeze(0), 2)[0]  # (16, 3, 3, 3)
    kind = _classes(h, 1, 3).to(dev)
    background = _by_class(pooled, kind).permute(1, 2, 3, 0)  # (h, h, h, 16)
    out = background.unsqueeze(0).expand(n, h, h, h, 16).to(dtype).clone()
    if b:
        _scatter(out, idx, tiles_out, tile)  # in place on the clone: autograd sees through it
    return out.permute(0, 4, 1, 2, 3)
