"""FastV2CNet's first block computed only on the tiles near the hand: inference and training.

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
result is the dense block's. Plain torch: it runs on any device, but it finds the listed tiles
with ``nonzero`` (a host synchronisation), so it cannot be captured in a CUDA graph.

In training, :class:`GatherFirstBlock` (:func:`gather_first_block`) does the same with BatchNorm
live (batch statistics over all positions, the empty ones counted by face class), so autograd
gives the dense block's gradients; see the section comment before :func:`gather_first_block`.
"""

from __future__ import annotations

import contextlib
import copy
from collections import OrderedDict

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


def _input_patches(x: torch.Tensor, idx: torch.Tensor, tile: int, scratch: bool = False) -> torch.Tensor:
    """``(B, 2t+4, 2t+4, 2t+4)``: the input voxels of ``x`` (N, G, G, G) that the first block's
    ``tile``-sided tiles ``idx`` need (the tile's 2t plus two either side; zero beyond the grid).
    ``scratch``: ``idx`` may also name frame N, an all-zero one (see :func:`_fixed_tiles`)."""
    return _gather(F.pad(x, (2, 2, 2, 2, 2, 2, 0, int(scratch))), idx, 2 * tile + 4, 2 * tile)


def _tiles_of(near: torch.Tensor, tile: int, bucket: bool = True) -> torch.Tensor:
    """``(B', 4)`` ``(n, tz, ty, tx)`` of the ``tile``-sided tiles of ``near`` (N, 1, S, S, S) holding a 1.

    B' is the count rounded up to one of four sizes an octave (the first tile repeated): the convs
    then see few distinct batch sizes, so cuDNN plans (and ``cudnn.benchmark`` searches) are reused
    instead of made for every frame. A repeated tile is computed and written twice, identically
    (``bucket=False``: each tile once, for sums and gradients that must count it once).
    """
    idx = _near_tiles(near, tile)[:, 0].nonzero()
    return _bucketed(idx) if bucket else idx


def _fixed_tiles(near: torch.Tensor, tile: int, capacity: int, overflow: torch.Tensor | None = None):
    """``(idx, valid)``: ``capacity`` rows ``(n, tz, ty, tx)`` of the ``tile``-sided tiles of ``near``
    (N, 1, S, S, S) holding a 1, with no host synchronisation, and ``valid`` (capacity,) bool.

    Rows past the listed tiles point at tile 0 of frame N (a scratch frame the caller appends and cuts
    off again). Tiles past ``capacity`` are left out: their count goes into ``overflow`` (a device
    tensor, when given), for the caller to check.
    """
    n = near.shape[0]
    listed = _near_tiles(near, tile)[:, 0]  # (N, T, T, T)
    if overflow is not None:
        overflow.copy_(torch.clamp((listed != 0).sum() - capacity, min=0))
    idx = torch.nonzero_static(listed, size=capacity, fill_value=-1)
    valid = idx[:, 0] >= 0
    idx = idx.clamp(min=0)  # device arithmetic only: a tensor made from Python values would copy
    idx[:, 0] += (~valid).to(idx.dtype) * n
    return idx, valid


def _near_tiles(near: torch.Tensor, tile: int) -> torch.Tensor:
    """``near`` (N, 1, S, S, S) pooled to its ``tile``-sided tiles: nonzero where a tile holds a 1."""
    return F.max_pool3d(near, tile, tile) if tile > 1 else near


def tiles_needed(x: torch.Tensor, tile: int = 2) -> torch.Tensor:
    """The number (a 0-d int64 tensor on ``x``'s device) of ``tile``-sided tiles of the first block
    near occupied voxels of ``x`` (N, 1, G, G, G): the ``capacity`` that computes all of them."""
    _check_block_input(x, tile)
    return (_near_tiles(_near_occupied(x[:, 0]), tile) != 0).sum()


def default_capacity(grid: int, frames: int = 1, tile: int = 2) -> int:
    """A fixed tile capacity for calls of ``frames`` frames at grid side ``grid``: a fifth of each
    frame's ``tile``-sided tiles (a hand inside its cube is near far fewer; more are run again)."""
    per_side = grid // (2 * tile)
    return frames * -(-per_side ** 3 // 5)


def capacity_rung(tiles: int, step: int = 1024, rungs_per_octave: int = 8) -> int:
    """The smallest capacity >= ``tiles`` of the form ``m * 2**e`` with ``rungs_per_octave <= m <
    2 * rungs_per_octave`` that is also a multiple of ``step`` (at least ``step``; both powers of two):
    at most ``1 / rungs_per_octave`` above ``tiles`` once ``tiles`` is large against ``step``."""
    for name, v in (("tiles", tiles), ("step", step), ("rungs_per_octave", rungs_per_octave)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "tiles" else 1):
            raise ValueError(f"{name} must be a{' non-negative' if name == 'tiles' else ' positive'} int, got {v!r}")
    for name, v in (("step", step), ("rungs_per_octave", rungs_per_octave)):
        if v & (v - 1):  # else a multiple of the step may fall between two rungs
            raise ValueError(f"{name} must be a power of two, got {v}")
    shift = max(0, tiles.bit_length() - rungs_per_octave.bit_length())
    rung = -(-tiles >> shift) << shift  # tiles rounded up to a multiple of 2**shift
    return max(step, -(-rung // step) * step)


def check_capacity(value) -> int | None:
    """``value`` as a fixed tile capacity: ``None`` or a positive int (ValueError otherwise)."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"capacity must be None or a positive number of tiles (a call's, over its frames), "
                         f"got {value!r}")
    return value


@contextlib.contextmanager
def listing_every_tile(module: nn.Module):
    """Within the block, ``module`` (a :class:`GatherStem` or :class:`GatherFirstBlock`) lists every
    tile near the hand (its capacity ``None``), as many as there are."""
    capacity = module.capacity
    module.capacity = None
    try:
        yield module
    finally:
        module.capacity = capacity


def _bucketed(idx: torch.Tensor) -> torch.Tensor:
    """``idx`` with its first row repeated at the end up to a bucket size (see :func:`_tiles_of`)."""
    b = idx.shape[0]
    if b <= 16:
        return idx
    step = 1 << max(0, b.bit_length() - 3)  # a quarter of the octave [2^k, 2^(k+1))
    padded = -(-b // step) * step
    return torch.cat([idx, idx[:1].expand(padded - b, 4)]) if padded > b else idx


def _gather(padded: torch.Tensor, idx: torch.Tensor, side: int, step: int, channels_last: bool = False) -> torch.Tensor:
    """Cubes of ``side`` at ``step * (tz, ty, tx)`` of ``padded`` (N, S, S, S[, C]) -> (B, [C,] side, side, side);
    ``channels_last``: (N, S, S, S, C) -> (B, C, side, side, side) with channels_last_3d strides (what
    channels-last conv weights want, with no reorder)."""
    windows = padded.unfold(1, side, step).unfold(2, side, step).unfold(3, side, step)
    if channels_last:  # (N, nz, ny, nx, C, s, s, s) -> gather (B, s, s, s, C) -> view as (B, C, s, s, s)
        return windows.permute(0, 1, 2, 3, 5, 6, 7, 4)[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]].permute(0, 4, 1, 2, 3)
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


def _zero_outside_(y: torch.Tensor, idx: torch.Tensor, rows: torch.Tensor | None, tile: int, tiles: int,
                   channel_dim: int) -> torch.Tensor:
    """``y`` (B, ... first conv outputs of the patches ...) with the outputs outside the grid set to 0,
    in place (see :func:`_edge_mask`), on the tiles ``rows`` (:func:`_face_rows`): only tiles at a
    grid face have such outputs, and an MSRA hand sits inside its cube, so most batches list none
    and skip a read-modify-write of the largest intermediate. ``rows=None``: every tile (no shape
    depends on the data)."""
    if rows is None:
        return y.mul_(_edge_mask(idx, tile, tiles, y.dtype).unsqueeze(channel_dim))
    if rows.numel():
        mask = _edge_mask(idx[rows], tile, tiles, y.dtype).unsqueeze(channel_dim)
        y[rows] = y[rows] * mask
    return y


def _classes(size: int, low: int, small: int, device=None) -> torch.Tensor:
    """Index into a ``small``-sized background of each of ``size`` positions: the ``low`` positions at
    either face keep their own index (face effects reach them), every other one the first inner one.
    Built on ``device``: a host tensor copied to a GPU inside a step would wait for the stream."""
    kind = torch.full((size,), low, dtype=torch.long, device=device)
    kind[:low] = torch.arange(low, device=device)
    kind[size - low:] = torch.arange(small - low, small, device=device)
    return kind


def _by_class(values: torch.Tensor, kind: torch.Tensor) -> torch.Tensor:
    """``(C, s, s, s)`` values per face class -> ``(C, S, S, S)``: position ``(z, y, x)`` takes class
    ``(kind[z], kind[y], kind[x])`` (see :func:`_classes`)."""
    return values[:, kind][:, :, kind][:, :, :, kind]


def _first_conv_matmul(patches: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """conv1 (one input channel, 3x3x3, no padding) of ``patches`` (B, s, s, s) as one matmul over
    their unfolded neighbourhoods: ``(B, s-2, s-2, s-2, C)``, channels last (the layout conv2 wants).
    One input channel is a poor shape for conv kernels."""
    side, c = patches.shape[1] - 2, weight.shape[0]
    cols = patches.unfold(1, 3, 1).unfold(2, 3, 1).unfold(3, 3, 1).reshape(-1, 27)
    w = weight.reshape(c, 27).t()
    y = torch.mm(cols, w) if bias is None else torch.addmm(bias, cols, w)
    return y.view(-1, side, side, side, c)


class _TileCapacity:
    """The ``capacity`` (checked on every assignment) and ``overflow`` counter of the gather modules."""

    def _init_capacity(self, capacity: int | None) -> None:
        self.capacity = capacity
        # tiles left out by the last call with a capacity (a device counter: reading it syncs)
        self.register_buffer("overflow", torch.zeros(1, dtype=torch.int64), persistent=False)

    @property
    def capacity(self) -> int | None:
        """Tiles computed a call, over its frames (``None``: all those near the hand, listed with a
        host synchronisation); see the class docstring."""
        return self._capacity

    @capacity.setter
    def capacity(self, value) -> None:
        self._capacity = check_capacity(value)


class _FittedCapacity(_TileCapacity):
    """A training module's capacity, grown to each batch's tile count (:meth:`fit_capacity`)."""

    #: Spare room :meth:`fit_capacity` leaves above a batch's tile count, so later batches seldom
    #: need more (each new capacity is a new shape: a recompile under ``torch.compile``).
    HEADROOM = 0.25
    #: Capacities are multiples of this many tiles ...
    CAPACITY_STEP = 1024
    #: ... on a ladder of this many rungs a doubling (:func:`capacity_rung`): runs whose first
    #: batches differ by a few per cent (the folds of a protocol) get one shape, so one compile in
    #: torch.compile's on-disk cache serves them all.
    RUNGS_PER_OCTAVE = 8

    def fit_capacity(self, x: torch.Tensor, needed: int | None = None) -> int:
        """Make :attr:`capacity` hold every tile of the batch ``x`` (N, 1, G, G, G), growing it to
        the batch's count plus :attr:`HEADROOM` when it is ``None`` or too small; returns the count.
        ``needed``: the batch's count made elsewhere (the loader's
        :func:`fastv2c.voxel.near_tile_counts`, summed); ``None`` counts on ``x``'s device
        (:meth:`tiles_needed`), one host synchronisation (it waits for the work queued before it)."""
        if needed is None:
            needed = int(self.tiles_needed(x))
        elif isinstance(needed, bool) or not isinstance(needed, int) or needed < 0:
            raise ValueError(f"needed must be None or a tile count (an int >= 0), got {needed!r}")
        if self.capacity is None or needed > self.capacity:
            self.capacity = capacity_rung(int(needed * (1 + self.HEADROOM)), self.CAPACITY_STEP, self.RUNGS_PER_OCTAVE)
        return needed


class GatherStem(_TileCapacity, nn.Module):
    """The first block on gathered tiles: ``(N, 1, G, G, G)`` occupancy -> ``(N, 16, G/2, G/2, G/2)``.

    Args:
        conv1, conv2: the folded 3x3x3 convolutions (padding 1, with bias); copied.
        grid: the input side G (a multiple of 8).
        tile: pooled voxels per tile side (1, 2 or 4; must divide G/2). Larger tiles gather fewer,
            larger patches (less overlap between patches, more empty voxels computed).
        first: how conv1 (one input channel) runs on the patches: ``"conv"`` (``F.conv3d``) or
            ``"matmul"`` (an ``addmm`` over the unfolded 3x3x3 neighbourhoods).
        capacity: ``None`` (the tiles near the hand are listed with a host synchronisation, as many as
            there are), or a fixed number of tiles per call (over all its frames): no shape then depends on the data, so a
            CUDA graph can hold the stem. A call with more tiles near the hand than ``capacity``
            computes only the first ``capacity`` (a wrong output): :attr:`overflow` (a device tensor)
            then holds how many were left out, 0 otherwise, for the caller to check and run again
            with ``capacity=None``.

    The output is in the convs' dtype, ``channels_last_3d`` memory order.
    """

    FIRST = ("conv", "matmul")
    #: Reads uint8 or float32 occupancy as it is (FastV2CNet skips its floating-point check).
    reads_occupancy = True

    @classmethod
    def from_block(cls, block: nn.Module, grid: int, tile: int = 2, first: str = "conv",
                   capacity: int | None = None) -> "GatherStem":
        """The stem of a folded first block (``conv1``, ``conv2`` children; see
        :func:`fastv2c.nn.folding.fold_batchnorm`), checked to be FastV2CNet's."""
        c1, c2 = getattr(block, "conv1", None), getattr(block, "conv2", None)
        bns = [m for m in block.modules() if isinstance(m, nn.BatchNorm3d)]
        if not (isinstance(c1, nn.Conv3d) and isinstance(c2, nn.Conv3d)) or bns:
            raise ValueError("GatherStem needs FastV2CNet's first block with BatchNorm folded "
                             "(fastv2c.nn.folding.fold_batchnorm)")
        if (c1.in_channels, c1.out_channels, c2.in_channels, c2.out_channels) != (1, 16, 16, 16) or \
                any(c.kernel_size != (3, 3, 3) or c.padding != (1, 1, 1) or c.bias is None for c in (c1, c2)):
            raise ValueError("GatherStem supports FastV2CNet's 1 -> 16 -> 16 block of 3x3x3 convs with padding 1 and bias")
        return cls(c1, c2, grid, tile=tile, first=first, capacity=capacity)

    def __init__(self, conv1: nn.Conv3d, conv2: nn.Conv3d, grid: int, tile: int = 2, first: str = "conv",
                 capacity: int | None = None):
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
        self._init_capacity(capacity)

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
        n = x.shape[0]
        out = self.forward_fixed(x)[0][:n] if self.capacity is not None else self.forward_with_near(x)[0]
        return out.permute(0, 4, 1, 2, 3)  # (N, 16, h, h, h), channels_last_3d strides

    def forward_fixed(self, x: torch.Tensor, halo: int = 0):
        """``(output, near)`` from :attr:`capacity` tiles, with no host synchronisation: the output
        ``(N + 1, h + 2 halo, ..., 16)`` as :meth:`forward_with_near`'s, plus a scratch frame N.

        The unused rows of the tile list point at tile 0 of the scratch frame (an empty one appended
        to the input: cut it off), and every tile is masked at the grid faces, so nothing the rows
        compute depends on how many there are.
        """
        x = self._frames(x)
        near = self.near(x)
        idx, _ = _fixed_tiles(near, self.tile, self.capacity, self.overflow)
        out = self._background_buffer(x.shape[0] + 1, halo, x.device)
        _scatter(out, idx, self._tiles(x, idx, None, scratch=True), self.tile, offset=halo)
        return out, near

    @torch.compiler.disable  # a data-dependent tile count: tracing it would recompile for every count
    def forward_with_near(self, x: torch.Tensor, halo: int = 0):
        """``(output, near)``: the output ``(N, h + 2 halo, ..., 16)`` (channels last, zero in the
        ``halo`` positions around the grid, so a next gather needs no padded copy) and :meth:`near`."""
        x = self._frames(x)
        out = self._background_buffer(x.shape[0], halo, x.device)
        near = self.near(x)
        idx = _tiles_of(near, self.tile)
        if idx.shape[0]:
            rows = _face_rows(idx, self.grid // (2 * self.tile))
            _scatter(out, idx, self._tiles(x, idx, rows), self.tile, offset=halo)
        return out, near

    def _background_buffer(self, frames: int, halo: int, device) -> torch.Tensor:
        """A fresh ``(frames, h + 2 halo, ..., 16)`` tensor: the background inside, zero in the halo."""
        h = self.grid // 2
        s = h + 2 * halo
        out = torch.empty((frames, s, s, s, 16), dtype=self.conv1.weight.dtype, device=device)
        if halo:
            for a in (1, 2, 3):
                out.narrow(a, 0, halo).zero_()
                out.narrow(a, s - halo, halo).zero_()
        inner = out[:, halo:s - halo, halo:s - halo, halo:s - halo] if halo else out
        inner.copy_(self.background.expand(frames, h, h, h, 16))
        return out

    def _tiles(self, x: torch.Tensor, idx: torch.Tensor, rows: torch.Tensor, scratch: bool = False) -> torch.Tensor:
        t = self.tile
        patches = _input_patches(x, idx, t, scratch)  # (B, 2t+4, 2t+4, 2t+4)
        c1, c2 = self.conv1, self.conv2
        p1 = 2 * t + 2
        if self.first == "matmul":
            y1 = _first_conv_matmul(patches.to(c1.weight.dtype), c1.weight, c1.bias)
        else:
            y1 = F.conv3d(patches.unsqueeze(1).to(c1.weight.dtype), c1.weight, c1.bias).permute(0, 2, 3, 4, 1)
        y1 = _zero_outside_(y1.relu_(), idx, rows, t, self.grid // (2 * t), -1)  # (B, p1, p1, p1, 16); fresh, so in place
        y2 = F.conv3d(y1.permute(0, 4, 1, 2, 3), c2.weight, c2.bias).relu_()  # (B, 16, 2t, 2t, 2t)
        return F.max_pool3d(y2, 2)


# ---------------------------------------------------------------- training: BatchNorm with batch statistics
# FastV2CNet's first block with BatchNorm in training mode, computed only on the tiles near the hand.
#
# The inference stems (:mod:`fastv2c.nn.gather`) fold BatchNorm into fixed constants. In training,
# BatchNorm normalises with the batch's own statistics over all ``N * G^3`` positions, most of them
# empty. Away from the hand every value is still a constant of the layers (conv1's output is its
# bias; conv2's depends only on which grid faces a voxel touches), so :func:`gather_first_block`
#
# 1. gathers the input patches of the tiles near the hand and runs conv1 on them without padding;
# 2. takes BatchNorm 1's mean and variance from the tiles' own positions plus the empty positions'
#    known value, counted (the conv biases, which cancel in a batch-statistics BatchNorm, are left
#    out, so that value is 0): the tiles' mean and squared deviations in one pass (``var_mean``),
#    combined with the empty positions' exactly (the parallel-variance formula);
# 3. runs conv2 on the normalised patches (zero outside the grid, where the dense conv pads), and
#    the empty positions' conv2 output for each of the 27 face classes from a 3^3 grid;
# 4. takes BatchNorm 2's statistics the same way (tile positions plus class values times the
#    number of empty positions of each class), normalises, ReLU, max-pools;
# 5. writes the tiles over the pooled background of each face class.
#
# Every step is a torch op, so autograd gives the weight and BatchNorm gradients of the dense
# layers; the running statistics are updated as ``nn.BatchNorm3d`` does. In eval mode the running
# statistics are used instead. The result equals the dense block up to rounding (tests check the
# output, the running statistics and every gradient in float64).


def _face_counts(idx: torch.Tensor, tile: int, tiles: int, valid: torch.Tensor | None = None) -> torch.Tensor:
    """``(3, 3, 3)`` float: how many core positions of the tiles ``idx`` fall in each face class
    (per axis: the low face, inside, the high face); only the rows ``valid`` (bool, when given)."""
    per_axis = []
    for a in (1, 2, 3):
        low = (idx[:, a] == 0).double()
        high = (idx[:, a] == tiles - 1).double()
        per_axis.append(torch.stack([low, 2 * tile - low - high, high], dim=1))  # (B, 3)
    cz, cy, cx = per_axis
    if valid is not None:
        cz = cz * valid.to(cz.dtype)[:, None]
    return (cz[:, :, None, None] * cy[:, None, :, None] * cx[:, None, None, :]).sum(0)


def _class_counts(grid: int, device=None) -> torch.Tensor:
    """``(3, 3, 3)``: positions of one ``grid^3`` frame in each face class (built on ``device``)."""
    axis = torch.ones(3, dtype=torch.float64, device=device)
    axis[1] = grid - 2.0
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


def _channels(t: torch.Tensor) -> torch.Tensor:
    """Per-channel view for broadcasting over ``(B, C, D, H, W)``."""
    return t.view(1, -1, 1, 1, 1)


def _check_block_input(x: torch.Tensor, tile: int) -> None:
    """ValueError unless ``x`` is an ``(N, 1, G, G, G)`` input without grad whose ``G / 2`` ``tile`` divides."""
    if x.dim() != 5 or x.shape[1] != 1 or not (x.shape[2] == x.shape[3] == x.shape[4]):
        raise ValueError(f"x must have shape (N, 1, G, G, G), got {tuple(x.shape)}")
    if x.requires_grad:
        raise ValueError("gather_first_block computes no gradient with respect to x (it reads only the tiles "
                         "near occupied voxels); pass an input that does not require grad")
    g = x.shape[2]
    if g % 2 or (g // 2) % tile:
        raise ValueError(f"tile must divide G / 2 = {g // 2}, got {tile}")


def _uses_batch_stats(bn: nn.BatchNorm3d) -> bool:
    """Whether ``bn`` normalises with the batch's statistics (training, or no running ones kept)."""
    return bn.training or bn.running_mean is None


def _core_moments(core: torch.Tensor):
    """Per channel ``(positions, mean, sum of squared deviations from that mean)`` of the tiles'
    values ``core`` (B, C, ...), in one pass (``torch.var_mean``)."""
    per_channel = core.numel() // max(core.shape[1], 1)
    if per_channel == 0:  # no tile listed (an empty batch): no values, no deviations
        zero = core.new_zeros(core.shape[1])
        return 0.0, zero, zero
    var, mean = torch.var_mean(core, dim=(0, 2, 3, 4), correction=0)
    return float(per_channel), mean, var * per_channel


def _stats_empty_zero(core: torch.Tensor, empty: float, count: float):
    """Batch ``(mean, var)`` per channel of the tiles' values ``core`` (B, C, ...) and ``empty``
    positions of value 0 (conv1 without its bias), ``count`` positions in all."""
    n, mean_c, ss_c = _core_moments(core)
    mean = mean_c * (n / count)
    var = (ss_c + n * (mean_c - mean) ** 2 + empty * mean * mean) / count
    return mean, var


def _valid_moments(core: torch.Tensor, valid: torch.Tensor):
    """:func:`_core_moments` of the rows ``valid`` (bool, (B,)) of ``core`` only; the count is a
    device tensor (no host synchronisation)."""
    w = valid.to(core.dtype).view(-1, 1, 1, 1, 1)
    n = valid.sum().to(core.dtype) * (core[:1, :1].numel())
    mean_c = (core * w).sum(dim=(0, 2, 3, 4)) / n.clamp(min=1.0)
    dev = core - _channels(mean_c)
    return n, mean_c, (dev * dev * w).sum(dim=(0, 2, 3, 4))


def _stats_with_background(core: torch.Tensor, bg: torch.Tensor, empty: torch.Tensor, count: float,
                           valid: torch.Tensor | None = None):
    """Batch ``(mean, var)`` per channel of the tiles' values ``core`` (B, C, ...) (the rows
    ``valid`` only, when given) and the empty positions, ``bg`` (C, 3, 3, 3) by face class times
    their ``empty`` counts (3, 3, 3)."""
    n, mean_c, ss_c = _core_moments(core) if valid is None else _valid_moments(core, valid)
    mean = (n * mean_c + (bg * empty).sum(dim=(1, 2, 3))) / count
    dev_bg = bg - mean.view(-1, 1, 1, 1)
    var = (ss_c + n * (mean_c - mean) ** 2 + (dev_bg * dev_bg * empty).sum(dim=(1, 2, 3))) / count
    return mean, var


def _scale_shift(bn: nn.BatchNorm3d, conv: nn.Conv3d, batch_stats, count: float, acc: torch.dtype):
    """BatchNorm ``bn`` after ``conv`` as per-channel ``(scale, shift)``: from ``batch_stats()``
    (``(mean, var)`` of the conv without its bias; the running statistics updated) when ``bn`` uses
    batch statistics, else from its running ones."""
    batch = _uses_batch_stats(bn)
    if batch:
        mean, var = batch_stats()
        _update_running(bn, mean + conv.bias.to(acc), var, count)
    else:
        mean, var = bn.running_mean.to(acc), bn.running_var.to(acc)
    scale, shift = _affine(bn, mean, var)
    if batch:
        shift = shift + 0.0 * conv.bias.to(acc)  # keeps the bias in the graph (DDP wants every gradient)
    return scale, shift


def _first_layer(patches: torch.Tensor, conv1: nn.Conv3d, bn1: nn.BatchNorm3d, b: int, tile: int, count: float,
                 acc: torch.dtype, first: str = "conv"):
    """conv1 (``first``: ``F.conv3d`` or ``"matmul"``), BatchNorm 1 and ReLU on the patches
    (B', 1, (2t+4)^3), the first ``b`` each tile once: ``(a1, empty_a1)``, the activations
    ``(B', 16, (2t+2)^3)`` in the compute dtype and their value ``(16,)`` at the empty positions."""
    batch = _uses_batch_stats(bn1)
    # With batch statistics a conv's bias cancels in its BatchNorm: leave it out (conv1's empty
    # positions are then exactly 0, no rounding against the tiles) and add it to the running mean only.
    bias = None if batch else conv1.bias
    if first == "matmul":
        dev = patches.device.type
        dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else conv1.weight.dtype
        z1 = _first_conv_matmul(patches[:, 0].to(dtype), conv1.weight.to(dtype),
                                None if bias is None else bias.to(dtype)).permute(0, 4, 1, 2, 3)
    else:
        z1 = F.conv3d(patches.to(conv1.weight.dtype), conv1.weight, bias)  # (B', 16, 2t+2, ...)
    dtype = z1.dtype  # the compute dtype (bf16 under autocast): activations and the output keep it
    e1 = torch.zeros(16, dtype=acc, device=patches.device) if batch else conv1.bias.to(acc)  # conv1 at empty positions
    # every position is in one tile's core; the cores of unlisted tiles are all 0
    empty1 = count - b * (2 * tile) ** 3
    scale1, shift1 = _scale_shift(bn1, conv1, lambda: _stats_empty_zero(z1[:b, :, 1:-1, 1:-1, 1:-1].to(acc), empty1,
                                                                        count), count, acc)
    a1 = torch.relu(torch.addcmul(_channels(shift1).to(dtype), z1, _channels(scale1).to(dtype)))
    return a1, torch.relu(e1 * scale1 + shift1)


def _second_layer(a1: torch.Tensor, e1: torch.Tensor, conv2: nn.Conv3d, bn2: nn.BatchNorm3d, empty: torch.Tensor,
                  b: int, count: float, acc: torch.dtype, valid: torch.Tensor | None = None):
    """conv2, BatchNorm 2, ReLU and max-pool on the first layer's activations ``a1`` (their value
    ``e1`` at the empty positions, whose counts by face class are ``empty``): ``(tiles, background)``,
    the first ``b`` tiles' pooled outputs (b, 16, t, t, t) and the activations (16, 3, 3, 3) of the
    empty positions by voxel face class. ``valid`` (bool, (b,)): only those rows are tiles of the
    batch (the statistics leave the others out)."""
    batch = _uses_batch_stats(bn2)
    z2 = F.conv3d(a1.contiguous(memory_format=torch.channels_last_3d), conv2.weight,
                  None if batch else conv2.bias)[:b]  # (b, 16, 2t, 2t, 2t): the tiles' cores
    with torch.autocast(a1.device.type, enabled=False):  # the empty positions' values in full precision
        field = e1.view(1, -1, 1, 1, 1).expand(1, -1, 3, 3, 3)
        bg2 = F.conv3d(field, conv2.weight.to(acc), None if batch else conv2.bias.to(acc), padding=1)[0]
    scale2, shift2 = _scale_shift(bn2, conv2, lambda: _stats_with_background(z2.to(acc), bg2, empty, count, valid),
                                  count, acc)
    tiles = F.max_pool3d(torch.relu(torch.addcmul(_channels(shift2).to(z2.dtype), z2, _channels(scale2).to(z2.dtype))), 2)
    return tiles, torch.relu(bg2 * scale2.view(-1, 1, 1, 1) + shift2.view(-1, 1, 1, 1))


def _pooled_classes(a2_bg: torch.Tensor) -> torch.Tensor:
    """``(16, 3, 3, 3)``: the block's output away from the hand by pooled face class (low face, inside,
    high face along each axis), from the empty positions' activations ``a2_bg`` (16, 3, 3, 3) by voxel
    face class."""
    # a 6-voxel axis (low, inside x4, high) pooled to 3 blocks
    six = _classes(6, 1, 3, a2_bg.device)  # (0, 1, 1, 1, 1, 2)
    return F.max_pool3d(_by_class(a2_bg, six).unsqueeze(0), 2)[0]


def _pooled_background(pooled: torch.Tensor, h: int) -> torch.Tensor:
    """``(h, h, h, 16)``: the block's output away from the hand, from :func:`_pooled_classes`."""
    return _by_class(pooled, _classes(h, 1, 3, pooled.device)).permute(1, 2, 3, 0)


def gather_first_block(x: torch.Tensor, conv1: nn.Conv3d, bn1: nn.BatchNorm3d, conv2: nn.Conv3d,
                       bn2: nn.BatchNorm3d, tile: int = 2, first: str = "conv", capacity: int | None = None,
                       overflow: torch.Tensor | None = None) -> torch.Tensor:
    """``conv1-BN-ReLU-conv2-BN-ReLU-maxpool 2`` of FastV2CNet on ``x`` ``(N, 1, G, G, G)``, computed
    on the tiles near occupied voxels; BatchNorm as its ``training`` flag says. Returns
    ``(N, 16, G/2, G/2, G/2)`` in the convs' compute dtype (channels_last_3d strides).

    Gradients reach every parameter (the conv biases' are exactly 0 where BatchNorm uses batch
    statistics, which cancel them); gradients with respect to ``x`` are not computed. ``first``:
    conv1 as ``F.conv3d`` (``"conv"``) or as a matmul (``"matmul"``; see :class:`GatherFirstBlock`).

    ``capacity``: ``None`` lists the tiles near the hand with a host synchronisation (as many as
    there are; not traced by ``torch.compile``). A number computes that many tiles with no
    synchronisation and no shape that depends on the data, so ``torch.compile`` traces the block
    with the model; tiles past it are left out (a wrong output), their count written to
    ``overflow`` (a device tensor): size it with :func:`tiles_needed` first.
    """
    return gather_first_block_parts(x, conv1, bn1, conv2, bn2, tile, first, capacity, overflow)[0]


def gather_first_block_parts(x: torch.Tensor, conv1: nn.Conv3d, bn1: nn.BatchNorm3d, conv2: nn.Conv3d,
                             bn2: nn.BatchNorm3d, tile: int = 2, first: str = "conv", capacity: int | None = None,
                             overflow: torch.Tensor | None = None):
    """``(output, background, near)``: :func:`gather_first_block`'s output, its value away from the
    hand by pooled face class ``(16, 3, 3, 3)`` (in the autograd graph: the next layers' gathered
    form reads it, :func:`fastv2c.nn.gather_front_train.gather_front_block`), and ``near``
    ``(N, 1, G/2, G/2, G/2)``, nonzero where the output may differ from that background."""
    _check_block_input(x, tile)
    if check_capacity(capacity) is None:
        return _listed_first_block(x, conv1, bn1, conv2, bn2, tile, first)
    return _fixed_first_block(x, conv1, bn1, conv2, bn2, tile, first, capacity, overflow)


# Not traced by torch.compile (the model around it still is): its tile count is data-dependent and
# steers Python arithmetic (buckets, counts), so tracing would recompile for every new count.
@torch.compiler.disable
def _listed_first_block(x, conv1, bn1, conv2, bn2, tile, first):
    """The block on the tiles listed with a host synchronisation (see :func:`gather_first_block`)."""
    n, g = x.shape[0], x.shape[2]
    h, xs = g // 2, x[:, 0]
    near = _near_occupied(xs)
    idx = _tiles_of(near, tile, bucket=False)  # each tile once: sums and the scatter
    b, nt, count = idx.shape[0], h // tile, float(n) * g ** 3
    # Only tiles at a grid face have conv1 outputs outside the grid to mask; a hand inside its cube
    # lists none, so the mask pass is usually skipped (checked here, right after the tile list's sync).
    at_face = _face_rows(idx, nt).numel() > 0
    # The convs run on a bucketed batch (the first tile repeated) so cuDNN reuses its plans across
    # steps; the repeats are dropped before any sum, so they get no gradient.
    padded = _bucketed(idx)
    patches = _input_patches(xs, padded, tile).unsqueeze(1)  # (B', 1, (2t+4)^3)
    acc = torch.promote_types(conv1.weight.dtype, torch.float32)  # statistics in float32 at least
    a1, e1 = _first_layer(patches, conv1, bn1, b, tile, count, acc, first)
    dtype = a1.dtype
    if at_face:
        a1 = a1 * _edge_mask(padded, tile, nt, dtype).unsqueeze(1)
    empty = (_class_counts(g, x.device) * n - _face_counts(idx, tile, nt)).to(acc)  # (3, 3, 3) empty positions
    tiles_out, a2_bg = _second_layer(a1, e1, conv2, bn2, empty, b, count, acc)
    pooled = _pooled_classes(a2_bg)
    out = _pooled_background(pooled, h).unsqueeze(0).expand(n, h, h, h, 16).to(dtype).clone()
    if b:
        _scatter(out, idx, tiles_out, tile)  # in place on the clone: autograd sees through it
    else:  # no tile: conv1's weight still gets its (zero) gradient, as DDP wants every one
        out = out + 0.0 * a1.sum()
    return out.permute(0, 4, 1, 2, 3), pooled, near


def _fixed_first_block(x, conv1, bn1, conv2, bn2, tile, first, capacity, overflow):
    """The block on ``capacity`` tiles (see :func:`gather_first_block`). The rows past the listed
    tiles are frame N's (all zero, appended here, cut off at the end): conv1 without its bias gives
    exactly 0 there, so BatchNorm 1 counts them as empty positions; BatchNorm 2 leaves them out."""
    n, g = x.shape[0], x.shape[2]
    h, xs = g // 2, x[:, 0]
    nt, count = h // tile, float(n) * g ** 3
    cap = min(capacity, n * nt ** 3)
    near = _near_occupied(xs)
    idx, valid = _fixed_tiles(near, tile, cap, overflow)
    patches = _input_patches(xs, idx, tile, scratch=True).unsqueeze(1)  # (cap, 1, (2t+4)^3)
    acc = torch.promote_types(conv1.weight.dtype, torch.float32)
    a1, e1 = _first_layer(patches, conv1, bn1, cap, tile, count, acc, first)
    a1 = a1 * _edge_mask(idx, tile, nt, a1.dtype).unsqueeze(1)
    empty = (_class_counts(g, x.device) * n - _face_counts(idx, tile, nt, valid)).to(acc)
    tiles_out, a2_bg = _second_layer(a1, e1, conv2, bn2, empty, cap, count, acc, valid)
    pooled = _pooled_classes(a2_bg)
    out = _pooled_background(pooled, h).unsqueeze(0).expand(n + 1, h, h, h, 16).to(a1.dtype).clone()
    _scatter(out, idx, tiles_out, tile)
    return out[:n].permute(0, 4, 1, 2, 3), pooled, near


class GatherFirstBlock(_FittedCapacity, nn.Sequential):
    """FastV2CNet's first block (``conv1 bn1 relu1 conv2 bn2 relu2 pool``, the same children and
    state-dict keys as the dense one) whose forward is :func:`gather_first_block`: the same function,
    computed on the tiles near occupied voxels, in training (batch statistics) and eval mode alike.

    Args:
        block: the dense first block (an ``nn.Sequential`` with those named children); its modules
            are shared, not copied.
        tile: pooled voxels per tile side; must divide G/2.
        first: how conv1 (one input channel) runs on the patches: ``"conv"`` (``F.conv3d``) or
            ``"matmul"`` (a matmul over the unfolded 3x3x3 neighbourhoods, as :class:`GatherStem`'s);
            the attribute of that name may change between steps.
        capacity: ``None`` (the tiles near the hand listed with a host synchronisation; the block
            is not traced by ``torch.compile``) or a fixed number of tiles a call, traced with the
            model (see :func:`gather_first_block`); :meth:`fit_capacity` sizes it for a batch.
    """

    def __init__(self, block: nn.Sequential, tile: int = 2, first: str = "conv", capacity: int | None = None):
        super().__init__(OrderedDict(block._modules))
        if isinstance(tile, bool) or not isinstance(tile, int) or tile < 1:
            raise ValueError(f"tile must be a positive integer, got {tile!r}")
        if first not in GatherStem.FIRST:
            raise ValueError(f"first must be one of {GatherStem.FIRST}, got {first!r}")
        self.tile, self.first = tile, first
        self._init_capacity(capacity)

    def tiles_needed(self, x: torch.Tensor) -> torch.Tensor:
        """The tiles near the hand in ``x`` (a 0-d tensor on its device): :func:`tiles_needed`."""
        return tiles_needed(x, self.tile)  # checks x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return gather_first_block(x, self.conv1, self.bn1, self.conv2, self.bn2, self.tile, self.first,
                                  self.capacity, self.overflow)
