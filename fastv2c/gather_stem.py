"""FastV2CNet's first block computed only on the tiles near the hand, by cuDNN on gathered patches.

The first block (``conv3(1->16) -> ReLU -> conv3(16->16) -> ReLU -> maxpool 2``, BatchNorm folded)
is most of the network's inference time, yet an MSRA-like frame occupies about 0.6% of the 88^3
grid. Where no occupied voxel lies within reach of a pooled output, that output is the biases
passed through the layers: a constant that depends only on which grid faces the output's voxels
touch. :class:`GatherStem` therefore

1. marks the pooled tiles (``tile^3`` pooled voxels each) with an occupied voxel within reach,
2. gathers each such tile's input patch (its ``2 tile + 4`` voxels a side, zero beyond the grid),
3. runs both convolutions *without* padding on the batch of patches (cuDNN on a GPU), zeroing the first layer's outputs that lie outside the grid (where the dense conv2 sees
   its zero padding), and pools,
4. writes the results over a copy of the empty-grid output (the background).

Every output of a listed tile is computed exactly as the dense layers compute it (up to the
summation order of the conv kernels), and every other output equals the background, so the
result is the dense block's. Plain torch, inference only: it runs on any device, but it finds the
listed tiles with ``nonzero`` (a host synchronisation), so it cannot be captured in a CUDA graph. The Warp stem (:mod:`fastv2c.sparse_stem`) is the capturable alternative.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn


class GatherStem(nn.Module):
    """The first block on gathered tiles: ``(N, 1, G, G, G)`` occupancy -> ``(N, 16, G/2, G/2, G/2)``.

    Args:
        conv1, conv2: the folded 3x3x3 convolutions (padding 1, with bias); copied.
        grid: the input side G (a multiple of 8).
        tile: pooled voxels per tile side (1, 2 or 4; must divide G/2). Larger tiles gather fewer,
            larger patches (less overlap between patches, more empty voxels computed).
        first: how conv1 (one input channel) runs on the patches: ``"conv"`` (``F.conv3d``) or
            ``"matmul"`` (an ``addmm`` over the unfolded 3x3x3 neighbourhoods).

    The output is in the convs' dtype, ``channels_last_3d`` memory order.
    """

    FIRST = ("conv", "matmul")

    def __init__(self, conv1: nn.Conv3d, conv2: nn.Conv3d, grid: int, tile: int = 2, first: str = "conv"):
        super().__init__()
        grid, tile = int(grid), int(tile)
        if first not in self.FIRST:
            raise ValueError(f"first must be one of {self.FIRST}, got {first!r}")
        self.first = first
        if grid < 8 or grid % 8:
            raise ValueError(f"grid must be a positive multiple of 8, got {grid}")
        if tile < 1 or (grid // 2) % tile:
            raise ValueError(f"tile must be a positive divisor of grid / 2 = {grid // 2}, got {tile}")
        self.grid, self.tile = grid, tile
        self.conv1, self.conv2 = copy.deepcopy(conv1), copy.deepcopy(conv2)
        for p in self.parameters():
            p.requires_grad_(False)
        self.register_buffer("background", self._background(), persistent=False)

    @torch.no_grad()
    def _background(self) -> torch.Tensor:
        """``(1, G/2, G/2, G/2, 16)`` float64: the block's output on an empty grid (5-D, so that
        ``Module.to(memory_format=...)`` accepts it; only its values are used).

        Along each axis a pooled voxel is one of three kinds (its pair touches the low face, the
        high face, or neither), so the dense block on an empty 6^3 grid (pooled 3^3: low, inside,
        high) holds every value; each axis index is then mapped to its kind.
        """
        c1, c2 = copy.deepcopy(self.conv1).double().cpu(), copy.deepcopy(self.conv2).double().cpu()
        small = F.max_pool3d(torch.relu(c2(torch.relu(c1(torch.zeros(1, 1, 6, 6, 6, dtype=torch.float64))))), 2)
        h = self.grid // 2
        kind = torch.ones(h, dtype=torch.long)
        kind[0], kind[-1] = 0, 2
        full = small[0][:, kind][:, :, kind][:, :, :, kind]  # (16, h, h, h)
        return full.permute(1, 2, 3, 0).unsqueeze(0).contiguous()

    def listed_tiles(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 4)`` int64 ``(n, tz, ty, tx)`` of the tiles with an occupied voxel within reach."""
        n, g, h, t = x.shape[0], self.grid, self.grid // 2, self.tile
        occupied = (x.reshape(n, h, 2, h, 2, h, 2) != 0).any(dim=6).any(dim=4).any(dim=2)  # pooled (N, h, h, h)
        # A pooled output sees input voxels up to two away: pooled neighbours at distance 1.
        near = F.max_pool3d(occupied.unsqueeze(1).to(torch.float16 if x.is_cuda else torch.float32), 3, 1, 1)
        tiles = F.max_pool3d(near, t, t)[:, 0] if t > 1 else near[:, 0]
        return tiles.nonzero()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g, h, t = self.grid, self.grid // 2, self.tile
        if x.dim() == 5 and x.shape[1] == 1:
            x = x[:, 0]
        if x.dim() != 4 or tuple(x.shape[1:]) != (g, g, g):
            raise ValueError(f"x must have shape (N, 1, {g}, {g}, {g}) or (N, {g}, {g}, {g}), got {tuple(x.shape)}")
        w = self.conv1.weight
        n = x.shape[0]
        out = self.background.to(w.dtype).expand(n, h, h, h, 16).contiguous()  # (N, h, h, h, 16)
        idx = self.listed_tiles(x) if n else x.new_zeros((0, 4), dtype=torch.long)
        if idx.shape[0]:
            values = self._tiles(x, idx)  # (B, 16, t, t, t)
            nt = h // t
            tiled = out.view(n, nt, t, nt, t, nt, t, 16).permute(0, 1, 3, 5, 2, 4, 6, 7)
            tiled[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]] = values.permute(0, 2, 3, 4, 1).to(out.dtype)
        return out.permute(0, 4, 1, 2, 3)  # (N, 16, h, h, h), channels_last_3d strides

    def _tiles(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        g, t = self.grid, self.tile
        side = 2 * t + 4  # input voxels a patch needs: the tile's 2t plus two either side
        padded = F.pad(x, (2, 2, 2, 2, 2, 2))
        windows = padded.unfold(1, side, 2 * t).unfold(2, side, 2 * t).unfold(3, side, 2 * t)
        patches = windows[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]]  # (B, side, side, side)
        c1, c2 = self.conv1, self.conv2
        p1 = side - 2
        if self.first == "matmul":
            # One input channel is a poor shape for conv kernels; as a matmul over the patches' 3x3x3
            # neighbourhoods conv1 writes its output channels-last, the layout conv2 wants.
            cols = patches.to(c1.weight.dtype).unfold(1, 3, 1).unfold(2, 3, 1).unfold(3, 3, 1)  # (B, p1^3, 3, 3, 3)
            y1 = torch.addmm(c1.bias, cols.reshape(-1, 27), c1.weight.reshape(16, 27).t()).view(-1, p1, p1, p1, 16)
        else:
            y1 = F.conv3d(patches.unsqueeze(1).to(c1.weight.dtype), c1.weight, c1.bias).permute(0, 2, 3, 4, 1)
        y1 = torch.relu(y1) * self._inside_mask(idx, y1.dtype)  # (B, p1, p1, p1, 16)
        y2 = torch.relu(F.conv3d(y1.permute(0, 4, 1, 2, 3), c2.weight, c2.bias))  # (B, 16, 2t, 2t, 2t)
        return F.max_pool3d(y2, 2)

    def _inside_mask(self, idx: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """``(B, 2t+2, 2t+2, 2t+2, 1)``: 0 where a first-layer output of the patch lies outside the grid.

        Output j of tile k along an axis is voxel ``2 t k - 1 + j``: outside for j = 0 of the first
        tile and j = 2t+1 of the last (there the dense conv2 reads its zero padding).
        """
        t, last = self.tile, self.grid // (2 * self.tile) - 1
        axes = []
        for a in (1, 2, 3):
            m = torch.ones((idx.shape[0], 2 * t + 2), dtype=dtype, device=idx.device)
            m[:, 0] = (idx[:, a] != 0).to(dtype)
            m[:, -1] = (idx[:, a] != last).to(dtype)
            axes.append(m)
        mz, my, mx = axes
        return (mz[:, :, None, None] * my[:, None, :, None] * mx[:, None, None, :]).unsqueeze(-1)
