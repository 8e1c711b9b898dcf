"""FastV2CNet's first residual block and its pool on the tiles the hand changes, after the gather stem.

After :class:`fastv2c.nn.gather.GatherStem` the ``(G/2)^3`` map equals the empty grid's (its
background) except near the hand. The first residual block (``conv3(16->32) -> ReLU ->
conv3(32->32)``, plus a 1x1 skip, ReLU; BatchNorm folded) and its 2x pool are the largest layers
after the stem, and their output too equals the empty grid's except within reach of a changed
input: two 3x3x3 convolutions widen the changed region by two positions, the pool halves it.
:class:`GatherFront` therefore

1. widens the stem's near mask by two positions and marks the pooled output tiles it touches,
2. gathers each marked tile's input patch from the stem's output (``2 tile + 4`` positions a side,
   zero beyond the grid: the stem writes its output with a 2-wide zero halo),
3. runs the block's convolutions without padding on the batch of patches, zeroing the first
   conv's outputs outside the grid (where the dense second conv reads its zero padding), adds the
   skip, ReLU, pools,
4. writes the results over the block's output on the empty grid (computed once, in float64).

Every output of a marked tile is computed as the dense layers compute it (up to summation order)
and every other output is the empty grid's, so the result is the dense layers' up to rounding.
Inference only (BatchNorm folded); :class:`fastv2c.runtime.predictor.FastPredictor` uses it with
``gather_front=True``.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from fastv2c.nn.gather import (GatherStem, _by_class, _classes, _face_rows, _fixed_tiles, _gather, _scatter,
                               _tiles_of, _TileCapacity, _zero_outside_)

#: Positions by which the block's two 3x3x3 convolutions widen the region its input changed.
REACH = 2


def changed_tiles(near: torch.Tensor, tile: int) -> torch.Tensor:
    """``(N, 1, s/t, s/t, s/t)`` from the stem's ``near`` ``(N, 1, h, h, h)``: nonzero at the ``tile``-sided
    tiles whose block outputs may differ from the empty grid's, those with a near stem output within
    :data:`REACH` of them (one pooling: each window is a tile's 2t positions and REACH either side)."""
    return F.max_pool3d(near, 2 * tile + 2 * REACH, 2 * tile, REACH)


def default_front_capacity(grid: int, frames: int = 1, tile: int = 2, eighths: int = 3) -> int:
    """A fixed tile capacity of :class:`GatherFront` for calls of ``frames`` frames at grid side ``grid``:
    ``eighths`` eighths of each frame's ``tile``-sided tiles. A generator frame at 88^3 changes about
    31% of its 2-sided tiles (a batch's share varies less than one frame's), and a fixed capacity is
    computed whole, so more room costs work on every call."""
    per_side = grid // (4 * tile)
    return frames * -(-eighths * per_side ** 3 // 8)


def _folded_residual(residual: nn.Module) -> tuple[nn.Conv3d, nn.Conv3d, nn.Conv3d]:
    """``(conv_a, conv_b, skip)`` of FastV2CNet's first residual block with BatchNorm folded
    (:func:`fastv2c.nn.folding.fold_batchnorm`), checked."""
    body, skip = getattr(residual, "body", None), getattr(residual, "skip", None)
    convs = [m for m in (body or []) if isinstance(m, nn.Conv3d)] + [m for m in (skip or []) if isinstance(m, nn.Conv3d)]
    if body is None or skip is None or any(isinstance(m, nn.BatchNorm3d) for m in residual.modules()) or len(convs) != 3:
        raise ValueError("GatherFront needs FastV2CNet's first residual block with BatchNorm folded "
                         "(fastv2c.nn.folding.fold_batchnorm)")
    a, b, s = convs
    shapes = [(c.in_channels, c.out_channels, c.kernel_size, c.padding) for c in convs]
    if shapes != [(16, 32, (3, 3, 3), (1, 1, 1)), (32, 32, (3, 3, 3), (1, 1, 1)), (16, 32, (1, 1, 1), (0, 0, 0))] \
            or any(c.bias is None for c in convs):
        raise ValueError(f"GatherFront supports FastV2CNet's 16 -> 32 residual block (3x3x3 convs with padding 1 "
                         f"and a 1x1 skip, all with bias), got {shapes}")
    return a, b, s


class GatherFront(_TileCapacity, nn.Module):
    """The gather stem, then the first residual block and its pool on the tiles the hand changes:
    ``(N, 1, G, G, G)`` occupancy -> ``(N, 32, G/4, G/4, G/4)`` (channels_last_3d strides).

    Args:
        stem: the :class:`~fastv2c.nn.gather.GatherStem` before it (a submodule: moved with this one).
        residual: FastV2CNet's first residual block, BatchNorm folded; its convs are copied.
        tile: pooled outputs per tile side; must divide G/4.
        capacity: ``None`` (the changed tiles listed with a host synchronisation), or a fixed number
            of tiles a call, over its frames, as the stem's (both or neither have one). A call with
            more changed tiles computes only the first ``capacity`` (a wrong output): :attr:`overflow`
            then holds how many were left out.
    """

    #: Reads uint8 or float32 occupancy as it is (FastV2CNet skips its floating-point check).
    reads_occupancy = True

    def __init__(self, stem: GatherStem, residual: nn.Module, tile: int = 2, capacity: int | None = None):
        super().__init__()
        if not isinstance(stem, GatherStem):
            raise TypeError(f"stem must be a GatherStem, got {type(stem).__name__}")
        side = stem.grid // 4
        if isinstance(tile, bool) or not isinstance(tile, int) or tile < 1 or side % tile:
            raise ValueError(f"tile must be a positive divisor of grid / 4 = {side}, got {tile!r}")
        self.stem, self.tile, self.side = stem, tile, side
        self.conv_a, self.conv_b, self.skip = (copy.deepcopy(c) for c in _folded_residual(residual))
        for p in (*self.conv_a.parameters(), *self.conv_b.parameters(), *self.skip.parameters()):
            p.requires_grad_(False)
        self.register_buffer("background", self._background(), persistent=False)
        self._init_capacity(capacity)

    @torch.no_grad()
    def _background(self) -> torch.Tensor:
        """``(1, G/4, G/4, G/4, 32)`` float64: the block and pool's output on the empty grid's stem output.

        The stem's background has three kinds of position along each axis (at the low face, inside,
        at the high face), so after two convolutions and the pool only the two pooled outputs nearest
        each face differ from the inside one: the block runs on a 16^3 field of those kinds (pooled
        8^3) and each axis index of the full output is mapped to its kind.
        """
        a, b, s = (copy.deepcopy(c).double().cpu() for c in (self.conv_a, self.conv_b, self.skip))
        field = self.stem._background().permute(0, 4, 1, 2, 3)  # (1, 16, h, h, h)
        small = 16
        if field.shape[2] > small:
            kind = _classes(small, 1, field.shape[2])  # low face, inside, high face
            field = field[:, :, kind][:, :, :, kind][:, :, :, :, kind]
        out = F.max_pool3d(torch.relu(b(torch.relu(a(field))) + s(field)), 2)[0]  # (32, p, p, p)
        if out.shape[1] < self.side:
            out = _by_class(out, _classes(self.side, 2, out.shape[1]))
        return out.permute(1, 2, 3, 0).unsqueeze(0).contiguous()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        fixed = self.capacity is not None
        if fixed != (self.stem.capacity is not None):
            raise ValueError("GatherFront and its stem must both have a tile capacity, or neither "
                             f"(front {self.capacity}, stem {self.stem.capacity})")
        n = x.shape[0]
        out = self._forward_fixed(x) if fixed else self._forward_listed(x)
        return out[:n].permute(0, 4, 1, 2, 3)

    def _forward_fixed(self, x: torch.Tensor) -> torch.Tensor:
        """``(N + 1, s, s, s, 32)`` from :attr:`capacity` tiles (the stem's scratch frame N last), no host sync."""
        stem_out, near = self.stem.forward_fixed(x, halo=REACH)
        idx, _ = _fixed_tiles(changed_tiles(near, self.tile), 1, self.capacity, self.overflow)
        out = self._background_buffer(stem_out.shape[0], x.device)
        _scatter(out, idx, self._tiles(stem_out, idx, None), self.tile)
        return out

    @torch.compiler.disable  # a data-dependent tile count: tracing it would recompile for every count
    def _forward_listed(self, x: torch.Tensor) -> torch.Tensor:
        stem_out, near = self.stem.forward_with_near(x, halo=REACH)
        idx = _tiles_of(changed_tiles(near, self.tile), 1)
        out = self._background_buffer(stem_out.shape[0], x.device)
        if idx.shape[0]:
            _scatter(out, idx, self._tiles(stem_out, idx, _face_rows(idx, self.side // self.tile)), self.tile)
        return out


    def tiles_needed(self, x: torch.Tensor) -> torch.Tensor:
        """The number (a 0-d tensor on ``x``'s device) of tiles the hand changes in ``x`` (N, 1, G, G, G):
        the ``capacity`` that computes all of them."""
        return (changed_tiles(self.stem.near(self.stem._frames(x)), self.tile) != 0).sum()

    def _background_buffer(self, frames: int, device) -> torch.Tensor:
        s = self.side
        out = torch.empty((frames, s, s, s, 32), dtype=self.conv_a.weight.dtype, device=device)
        out.copy_(self.background.expand(frames, s, s, s, 32))
        return out

    def _tiles(self, stem_out: torch.Tensor, idx: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        """``(B, 32, tile, tile, tile)``: the pooled block outputs of the tiles ``idx``."""
        t = self.tile
        patches = _gather(stem_out, idx, 2 * t + 4, 2 * t, channels_last=True)  # (B, 16, 2t+4, 2t+4, 2t+4)
        y = F.conv3d(patches, self.conv_a.weight, self.conv_a.bias).relu_()
        y = _zero_outside_(y, idx, rows, t, self.side // t, 1)  # (B, 32, 2t+2, ...)
        y = F.conv3d(y, self.conv_b.weight, self.conv_b.bias)
        y = y + F.conv3d(patches[:, :, REACH:-REACH, REACH:-REACH, REACH:-REACH], self.skip.weight, self.skip.bias)
        return F.max_pool3d(y.relu_(), 2)
