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


def _near_mask(changed: torch.Tensor, reach: int) -> torch.Tensor:
    """``(N, 1, S, S, S)`` float: 1 within ``reach`` positions (Chebyshev) of a True in ``changed`` (N, S, S, S)."""
    m = changed.unsqueeze(1).to(torch.float16 if changed.is_cuda else torch.float32)
    return F.max_pool3d(m, 2 * reach + 1, 1, reach) if reach else m


def _near_occupied(x: torch.Tensor) -> torch.Tensor:
    """``(N, 1, G/2, G/2, G/2)`` float: 1 at the first block's pooled outputs with an occupied voxel of
    ``x`` (N, G, G, G) within reach (everywhere else that block outputs its empty-grid background)."""
    n, h = x.shape[0], x.shape[1] // 2
    occupied = (x.reshape(n, h, 2, h, 2, h, 2) != 0).any(dim=6).any(dim=4).any(dim=2)  # pooled (N, h, h, h)
    return _near_mask(occupied, 1)  # a pooled output sees input voxels up to two away: pooled distance 1


def _input_patches(x: torch.Tensor, idx: torch.Tensor, tile: int) -> torch.Tensor:
    """``(B, 2t+4, 2t+4, 2t+4)``: the input voxels of ``x`` (N, G, G, G) that the first block's
    ``tile``-sided tiles ``idx`` need (the tile's 2t plus two either side; zero beyond the grid)."""
    return _gather(F.pad(x, (2, 2, 2, 2, 2, 2)), idx, 2 * tile + 4, 2 * tile)


def _tiles_of(near: torch.Tensor, tile: int, bucket: bool = True) -> torch.Tensor:
    """``(B', 4)`` ``(n, tz, ty, tx)`` of the ``tile``-sided tiles of ``near`` (N, 1, S, S, S) holding a 1.

    B' is the count rounded up to one of four sizes an octave (the first tile repeated): the convs
    then see few distinct batch sizes, so cuDNN plans (and ``cudnn.benchmark`` searches) are reused
    instead of made for every frame. A repeated tile is computed and written twice, identically
    (``bucket=False``: each tile once, for sums and gradients that must count it once).
    """
    idx = (F.max_pool3d(near, tile, tile) if tile > 1 else near)[:, 0].nonzero()
    return _bucketed(idx) if bucket else idx


def _bucketed(idx: torch.Tensor) -> torch.Tensor:
    """``idx`` with its first row repeated at the end up to a bucket size (see :func:`_tiles_of`)."""
    b = idx.shape[0]
    if b <= 16:
        return idx
    step = 1 << max(0, b.bit_length() - 3)  # a quarter of the octave [2^k, 2^(k+1))
    padded = -(-b // step) * step
    return torch.cat([idx, idx[:1].expand(padded - b, 4)]) if padded > b else idx


def _gather(padded: torch.Tensor, idx: torch.Tensor, side: int, step: int) -> torch.Tensor:
    """Cubes of ``side`` at ``step * (tz, ty, tx)`` of ``padded`` (N, S, S, S[, C]) -> (B, [C,] side, side, side)."""
    windows = padded.unfold(1, side, step).unfold(2, side, step).unfold(3, side, step)
    return windows[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]]


def _scatter(out: torch.Tensor, idx: torch.Tensor, values: torch.Tensor, tile: int, offset: int = 0) -> None:
    """Write ``values`` (B, C, t, t, t) over the tiles ``idx`` of ``out`` (N, S, S, S, C), in place,
    tile k along an axis starting at position ``offset + t k`` (any strides: indices, not views)."""
    r = torch.arange(tile, device=idx.device)
    z, y, x = (offset + idx[:, a, None] * tile + r for a in (1, 2, 3))  # (B, t) each
    out[idx[:, 0, None, None, None], z[:, :, None, None], y[:, None, :, None], x[:, None, None, :]] = \
        values.permute(0, 2, 3, 4, 1).to(out.dtype)


def _edge_mask(idx: torch.Tensor, tile: int, tiles: int, dtype: torch.dtype) -> torch.Tensor:
    """``(B, 2t+2, 2t+2, 2t+2)``: 0 where the first conv output of a tile's patch lies outside the grid.

    Output j of tile k along an axis is position ``2 t k - 1 + j``: outside for j = 0 of the first
    tile and j = 2t+1 of the last (there the dense next conv reads its zero padding).
    """
    axes = []
    for a in (1, 2, 3):
        m = torch.ones((idx.shape[0], 2 * tile + 2), dtype=dtype, device=idx.device)
        m[:, 0] = (idx[:, a] != 0).to(dtype)
        m[:, -1] = (idx[:, a] != tiles - 1).to(dtype)
        axes.append(m)
    mz, my, mx = axes
    return mz[:, :, None, None] * my[:, None, :, None] * mx[:, None, None, :]


def _face_rows(idx: torch.Tensor, tiles: int) -> torch.Tensor:
    """Rows of ``idx`` whose tile touches a grid face (a host sync: taken right after the tile list's
    own, while the device queue is empty anyway)."""
    return ((idx[:, 1:] == 0) | (idx[:, 1:] == tiles - 1)).any(dim=1).nonzero()[:, 0]


def _zero_outside_(y: torch.Tensor, idx: torch.Tensor, rows: torch.Tensor, tile: int, tiles: int,
                   channel_dim: int) -> torch.Tensor:
    """``y`` (B, ... first conv outputs of the patches ...) with the outputs outside the grid set to 0,
    in place (see :func:`_edge_mask`), on the tiles ``rows`` (:func:`_face_rows`): only tiles at a
    grid face have such outputs, and an MSRA hand sits inside its cube, so most batches list none
    (masking every tile was a full read-modify-write of the largest intermediate for nothing)."""
    if rows.numel():
        mask = _edge_mask(idx[rows], tile, tiles, y.dtype).unsqueeze(channel_dim)
        y[rows] = y[rows] * mask
    return y


def _classes(size: int, low: int, small: int) -> torch.Tensor:
    """Index into a ``small``-sized background of each of ``size`` positions: the ``low`` positions at
    either face keep their own index (face effects reach them), every other one the first inner one."""
    kind = torch.full((size,), low, dtype=torch.long)
    kind[:low] = torch.arange(low)
    kind[size - low:] = torch.arange(small - low, small)
    return kind


def _by_class(values: torch.Tensor, kind: torch.Tensor) -> torch.Tensor:
    """``(C, s, s, s)`` values per face class -> ``(C, S, S, S)``: position ``(z, y, x)`` takes class
    ``(kind[z], kind[y], kind[x])`` (see :func:`_classes`)."""
    return values[:, kind][:, :, kind][:, :, :, kind]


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
        kind = _classes(self.grid // 2, 1, 3)
        full = _by_class(small[0], kind)  # (16, h, h, h)
        return full.permute(1, 2, 3, 0).unsqueeze(0).contiguous()

    def near(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, 1, G/2, G/2, G/2)`` float: 1 at pooled outputs with an occupied voxel within reach
        (everywhere else the output is the background); see :func:`_near_occupied`."""
        return _near_occupied(x)

    def listed_tiles(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 4)`` int64 ``(n, tz, ty, tx)`` of the tiles with an occupied voxel within reach."""
        return _tiles_of(self.near(self._frames(x)), self.tile)

    def _frames(self, x: torch.Tensor) -> torch.Tensor:
        g = self.grid
        if x.dim() == 5 and x.shape[1] == 1:
            x = x[:, 0]
        if x.dim() != 4 or tuple(x.shape[1:]) != (g, g, g):
            raise ValueError(f"x must have shape (N, 1, {g}, {g}, {g}) or (N, {g}, {g}, {g}), got {tuple(x.shape)}")
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.forward_with_near(x)
        return out.permute(0, 4, 1, 2, 3)  # (N, 16, h, h, h), channels_last_3d strides

    @torch.compiler.disable  # a data-dependent tile count: tracing it would recompile for every count
    def forward_with_near(self, x: torch.Tensor, halo: int = 0):
        """``(output, near)``: the output ``(N, h + 2 halo, ..., 16)`` (channels last, zero in the
        ``halo`` positions around the grid, so a next gather needs no padded copy) and :meth:`near`."""
        x = self._frames(x)
        h, n = self.grid // 2, x.shape[0]
        s = h + 2 * halo
        out = torch.empty((n, s, s, s, 16), dtype=self.conv1.weight.dtype, device=x.device)  # always a fresh tensor
        if halo:
            for a in (1, 2, 3):
                out.narrow(a, 0, halo).zero_()
                out.narrow(a, s - halo, halo).zero_()
        inner = out[:, halo:s - halo, halo:s - halo, halo:s - halo] if halo else out
        inner.copy_(self.background.expand(n, h, h, h, 16))
        near = self.near(x)
        idx = _tiles_of(near, self.tile)
        if idx.shape[0]:
            rows = _face_rows(idx, self.grid // (2 * self.tile))
            _scatter(out, idx, self._tiles(x, idx, rows), self.tile, offset=halo)
        return out, near

    def _tiles(self, x: torch.Tensor, idx: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        t = self.tile
        patches = _input_patches(x, idx, t)  # (B, 2t+4, 2t+4, 2t+4)
        c1, c2 = self.conv1, self.conv2
        p1 = 2 * t + 2
        if self.first == "matmul":
            # One input channel is a poor shape for conv kernels; as a matmul over the patches' 3x3x3
            # neighbourhoods conv1 writes its output channels-last, the layout conv2 wants.
            cols = patches.to(c1.weight.dtype).unfold(1, 3, 1).unfold(2, 3, 1).unfold(3, 3, 1)  # (B, p1^3, 3, 3, 3)
            y1 = torch.addmm(c1.bias, cols.reshape(-1, 27), c1.weight.reshape(16, 27).t()).view(-1, p1, p1, p1, 16)
        else:
            y1 = F.conv3d(patches.unsqueeze(1).to(c1.weight.dtype), c1.weight, c1.bias).permute(0, 2, 3, 4, 1)
        y1 = _zero_outside_(y1.relu_(), idx, rows, t, self.grid // (2 * t), -1)  # (B, p1, p1, p1, 16); fresh, so in place
        y2 = F.conv3d(y1.permute(0, 4, 1, 2, 3), c2.weight, c2.bias).relu_()  # (B, 16, 2t, 2t, 2t)
        return F.max_pool3d(y2, 2)


class GatherTrunk(nn.Module):
    """The first block, the residual block 16 -> 32 and its max-pool, each on the tiles near the hand:
    ``(N, 1, G, G, G)`` occupancy -> ``(N, 32, G/4, G/4, G/4)`` (features[:9] of a folded FastV2CNet).

    The first block runs as :class:`GatherStem`; its output (background plus the computed tiles) is
    the residual block's input, which is gathered again for the ``res_tile``-sided output tiles
    (at G/4) within reach of a changed stem output (two 3x3x3 convs: two positions at G/2). Each
    patch runs conv-ReLU-conv plus the 1x1 skip without padding (zeroing the first conv's outputs
    outside the grid), ReLU, max-pool. Elsewhere the output is the background of the whole
    prefix on an empty grid.

    Args:
        conv1, conv2: the folded first block's convolutions.
        residual: the folded :class:`fastv2c.model.Residual3d` (16 -> 32).
        grid: the input side G (a multiple of 8).
        tile, first: the stem's (see :class:`GatherStem`).
        res_tile: output positions (at G/4) per residual tile side; must divide G/4.
    """

    def __init__(self, conv1: nn.Conv3d, conv2: nn.Conv3d, residual: nn.Module, grid: int, tile: int = 2,
                 first: str = "conv", res_tile: int = 2):
        super().__init__()
        self.stem = GatherStem(conv1, conv2, grid, tile=tile, first=first)
        res_tile = int(res_tile)
        if res_tile < 1 or (grid // 4) % res_tile:
            raise ValueError(f"res_tile must be a positive divisor of grid / 4 = {grid // 4}, got {res_tile}")
        self.grid, self.res_tile = int(grid), res_tile
        self.conv_a, self.conv_b, self.skip = _residual_convs(residual)
        for p in self.parameters():
            p.requires_grad_(False)
        self.register_buffer("background", self._background(), persistent=False)

    @torch.no_grad()
    def _background(self) -> torch.Tensor:
        """``(1, G/4, G/4, G/4, 32)`` float64: the prefix's output on an empty grid.

        Along each axis, face effects reach the two outputs (at G/4) nearest each face; every other
        output is alike. So the prefix on an empty 24^3 grid (6 outputs an axis: two low, two
        inner, two high) holds every value (small grids are computed at their own size).
        """
        side = self.grid if self.grid <= 24 else 24
        x = torch.zeros(1, 1, side, side, side, dtype=torch.float64)
        c1, c2, ca, cb, cs = (copy.deepcopy(c).double().cpu() for c in
                              (self.stem.conv1, self.stem.conv2, self.conv_a, self.conv_b, self.skip))
        y = F.max_pool3d(torch.relu(c2(torch.relu(c1(x)))), 2)
        small = F.max_pool3d(torch.relu(cb(torch.relu(ca(y))) + cs(y)), 2)[0]  # (32, s, s, s)
        kind = _classes(self.grid // 4, 2, side // 4) if self.grid > 24 else torch.arange(self.grid // 4)
        full = _by_class(small, kind)
        return full.permute(1, 2, 3, 0).unsqueeze(0).contiguous()

    def listed_tiles(self, near: torch.Tensor) -> torch.Tensor:
        """Residual output tiles within reach of a changed stem output (``near`` from the stem)."""
        return _tiles_of(_near_mask(near[:, 0] > 0, 2), 2 * self.res_tile)

    @torch.compiler.disable  # as GatherStem.forward_with_near
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s1, near = self.stem.forward_with_near(x, halo=2)  # (N, h+4, h+4, h+4, 16), zero outside the grid
        q, n = self.grid // 4, s1.shape[0]
        out = torch.empty((n, q, q, q, 32), dtype=self.conv_a.weight.dtype, device=s1.device)
        out.copy_(self.background.expand(n, q, q, q, 32))
        idx = self.listed_tiles(near)
        if idx.shape[0]:
            _scatter(out, idx, self._tiles(s1, idx, _face_rows(idx, self.grid // (4 * self.res_tile))), self.res_tile)
        return out.permute(0, 4, 1, 2, 3)  # (N, 32, q, q, q), channels_last_3d strides

    def _tiles(self, s1: torch.Tensor, idx: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        t = self.res_tile
        side = 2 * t + 4  # stem outputs a tile needs: its 2t (pooled to t) plus two either side
        patches = _gather(s1, idx, side, 2 * t).contiguous(memory_format=torch.channels_last_3d)  # (B, 16, side^3)
        a = F.conv3d(patches, self.conv_a.weight, self.conv_a.bias).relu_()  # (B, 32, 2t+2, ...)
        a = _zero_outside_(a, idx, rows, t, self.grid // (4 * t), 1)
        b = F.conv3d(a, self.conv_b.weight, self.conv_b.bias)  # (B, 32, 2t, 2t, 2t)
        b += F.conv3d(patches[:, :, 2:-2, 2:-2, 2:-2], self.skip.weight, self.skip.bias)
        return F.max_pool3d(b.relu_(), 2)  # (B, 32, t, t, t)


def _residual_convs(residual: nn.Module):
    """``(conv_a, conv_b, skip)`` of a folded Residual3d (16 -> 32), checked."""
    body = [m for m in residual.body if not isinstance(m, nn.Identity)]
    skip = [m for m in residual.skip if not isinstance(m, nn.Identity)]
    if [type(m) for m in body] != [nn.Conv3d, nn.ReLU, nn.Conv3d] or [type(m) for m in skip] != [nn.Conv3d]:
        raise ValueError("GatherTrunk needs a Residual3d with BatchNorm folded (fastv2c.inference.fold_batchnorm)")
    conv_a, _, conv_b = body
    for c, k in ((conv_a, 3), (conv_b, 3), (skip[0], 1)):
        if c.kernel_size != (k, k, k) or c.stride != (1, 1, 1) or c.bias is None:
            raise ValueError("GatherTrunk expects the residual block's 3x3x3 convs and 1x1x1 skip, stride 1, with bias")
    return copy.deepcopy(conv_a), copy.deepcopy(conv_b), copy.deepcopy(skip[0])
