"""FastV2CNet's first residual block and its pool on the tiles the hand changes, with BatchNorm live.

The training counterpart of :class:`fastv2c.nn.gather_front.GatherFront`. BatchNorm in training
normalises with the batch's statistics over all ``N * h^3`` positions of the ``h = G/2`` map, most
of them far from the hand. Away from it the block's input is the stem's background, one value per
face class (:func:`fastv2c.nn.gather.gather_first_block`'s pooled background, 3 kinds a side), so
each conv's output there depends only on how far a position is from each face: seven kinds a side
(0, 1, 2, inside, h-3, h-2, h-1) after the block's two 3x3x3 convolutions. :func:`gather_front_block`

1. gathers the input patches of the tiles within reach of a changed stem output (zero outside the
   grid) and runs the convolutions on them without padding;
2. runs the same layers densely on a 12^3 field of the background's kinds, which holds the value
   of every kind;
3. takes each BatchNorm's mean and variance from the tiles' cores plus each kind's value times its
   number of positions outside the tiles (:func:`fastv2c.nn.gather._stats_with_background`);
4. normalises, adds the skip, ReLU, pools, and writes the tiles over the pooled background.

Every step is a torch op, so autograd gives the dense block's gradients, including those of the
stem's background values; the running statistics are updated as ``nn.BatchNorm3d`` does.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fastv2c.nn.gather import (_by_class, _channels, _check_block_input, _classes, _edge_mask, _fixed_tiles,
                               _FittedCapacity, _gather, _near_occupied, _scale_shift, _scatter,
                               _stats_with_background, _tiles_of, _uses_batch_stats)
from fastv2c.nn.gather_front import REACH, changed_tiles

#: The side of the background field: three positions at each face that the faces reach, and
#: inside positions between them that they do not.
FIELD = 12
#: The smallest map side (``G/2``) whose seven kinds of position are distinct: three at each face
#: and one inside that neither face reaches (a map of 4 has no such inside, and its faces meet).
MIN_SIDE = 8


def _kinds(h: int, device) -> torch.Tensor:
    """``(h,)``: the kind (0-6) of each position along an axis of the ``h``-sided map (made on
    ``device``: no host-to-device copy a step)."""
    kind = torch.full((h,), 3, dtype=torch.long, device=device)
    kind[:3] = torch.arange(3, device=device)
    kind[h - 3:] = torch.arange(4, 7, device=device)
    return kind


def _kind_counts(idx: torch.Tensor, tile: int, h: int, valid: torch.Tensor | None) -> torch.Tensor:
    """``(7, 7, 7)`` float64: how many core positions of the tiles ``idx`` (rows ``valid``) are of each kind."""
    per_tile = F.one_hot(_kinds(h, idx.device).view(-1, 2 * tile), 7).sum(1).double()  # (h / 2t, 7)
    cz, cy, cx = (per_tile[idx[:, a]] for a in (1, 2, 3))  # (B, 7) each
    if valid is not None:
        cz = cz * valid.to(cz.dtype)[:, None]
    return (cz[:, :, None, None] * cy[:, None, :, None] * cx[:, None, None, :]).sum(0)


def _all_kinds(h: int, frames: int, device) -> torch.Tensor:
    """``(7, 7, 7)`` float64: the positions of each kind in ``frames`` frames."""
    axis = torch.ones(7, dtype=torch.float64, device=device)
    axis[3] = h - 6
    return axis[:, None, None] * axis[None, :, None] * axis[None, None, :] * frames


def _at_kinds(field: torch.Tensor) -> torch.Tensor:
    """``(C, 7, 7, 7)``: the value of each kind in a ``(1, C, FIELD, FIELD, FIELD)`` field (slices, so
    nothing is copied to the device)."""
    v = field[0]
    for axis in (1, 2, 3):
        v = torch.cat([v.narrow(axis, 0, 4), v.narrow(axis, FIELD - 3, 3)], dim=axis)
    return v


def _conv(x: torch.Tensor, conv: nn.Conv3d, batch: bool) -> torch.Tensor:
    """``conv`` on the tiles' patches, without padding (in the autocast dtype, when on). With batch
    statistics a conv's bias cancels in its BatchNorm (added to the running mean only)."""
    return F.conv3d(x, conv.weight, None if batch else conv.bias)


def _conv_field(x: torch.Tensor, conv: nn.Conv3d, batch: bool) -> torch.Tensor:
    """``conv`` on the background field, zero-padded as the dense layer is, in the field's (full) precision."""
    with torch.autocast(x.device.type, enabled=False):
        return F.conv3d(x, conv.weight.to(x.dtype), None if batch else conv.bias.to(x.dtype),
                        padding=conv.padding)


def gather_front_block(stem_out: torch.Tensor, stem_bg: torch.Tensor, near: torch.Tensor, residual: nn.Module,
                       tile: int = 2, capacity: int | None = None, overflow: torch.Tensor | None = None) -> torch.Tensor:
    """FastV2CNet's first residual block and its 2x pool on ``stem_out`` ``(N, 16, h, h, h)``, computed on
    the tiles within reach of ``near`` ``(N, 1, h, h, h)`` (nonzero where ``stem_out`` may differ from its
    background); ``stem_bg`` ``(16, 3, 3, 3)``: the background's value by face class (low face, inside,
    high face along each axis). BatchNorm as each module's ``training`` flag says. Returns
    ``(N, 32, h/2, h/2, h/2)``.

    ``capacity``: ``None`` lists the tiles with a host synchronisation; a number computes that many with
    none (tiles past it are left out, a wrong output, their count written to ``overflow``).
    """
    h = stem_out.shape[2]
    if h < MIN_SIDE:
        raise ValueError(f"gather_front_block needs a map of at least {MIN_SIDE} a side (grid {2 * MIN_SIDE}): "
                         f"on {h} the two faces' kinds of position overlap")
    if (h // 2) % tile:
        raise ValueError(f"tile must divide h / 2 = {h // 2}, got {tile}")
    if capacity is None:
        return _listed_front(stem_out, stem_bg, near, residual, tile)
    return _front(stem_out, stem_bg, near, residual, tile, capacity, overflow)


# Not traced by torch.compile: the listed tile count is data-dependent (as the gather block's).
@torch.compiler.disable
def _listed_front(stem_out, stem_bg, near, residual, tile):
    return _front(stem_out, stem_bg, near, residual, tile, None, None)


def _front(stem_out, stem_bg, near, residual, tile, capacity, overflow):
    """:func:`gather_front_block`, its arguments checked."""
    body, skip = residual.body, residual.skip
    conv_a, bn_a, conv_b, bn_b, conv_s, bn_s = body[0], body[1], body[3], body[4], skip[0], skip[1]
    n, h = stem_out.shape[0], stem_out.shape[2]
    side, t = h // 2, tile
    changed = changed_tiles(near, t)
    if capacity is None:
        idx, valid = _tiles_of(changed, 1, bucket=False), None
    else:  # no more rows than there are tiles (the stem's block does the same)
        idx, valid = _fixed_tiles(changed, 1, min(capacity, n * (side // t) ** 3), overflow)
    # the input channels last with a zero halo of REACH and a zero scratch frame N (the unused rows' target)
    padded = F.pad(stem_out, (REACH,) * 6 + (0, 0, 0, 1)).permute(0, 2, 3, 4, 1)
    patches = _gather(padded, idx, 2 * t + 2 * REACH, 2 * t, channels_last=True)  # (B, 16, 2t+4, ...)
    acc = torch.promote_types(stem_out.dtype, torch.float32)
    count = float(n) * h ** 3
    empty = (_all_kinds(h, n, idx.device) - _kind_counts(idx, t, h, valid)).to(acc)
    kind = _classes(FIELD, 1, 3, stem_bg.device)  # the field's positions: low face, inside, high face
    field = _by_class(stem_bg.to(acc), kind).unsqueeze(0)  # (1, 16, FIELD, FIELD, FIELD)

    def normalised(bn, conv, tiles_z, field_z, core):
        scale, shift = _scale_shift(bn, conv, lambda: _stats_with_background(
            core(tiles_z).to(acc), _at_kinds(field_z), empty, count, valid), count, acc)
        return (torch.addcmul(_channels(shift).to(tiles_z.dtype), tiles_z, _channels(scale).to(tiles_z.dtype)),
                field_z * _channels(scale) + _channels(shift))

    inner = lambda z: z[:, :, 1:-1, 1:-1, 1:-1]  # noqa: E731  (the tiles' cores of a (2t+2)-sided patch)
    whole = lambda z: z  # noqa: E731
    batch_a = _uses_batch_stats(bn_a)
    a, a_field = normalised(bn_a, conv_a, _conv(patches, conv_a, batch_a), _conv_field(field, conv_a, batch_a),
                               inner)
    # outside the grid the dense second conv reads zeros (out of place: ReLU's backward reads its output)
    a = a.relu() * _edge_mask(idx, t, side // t, a.dtype).unsqueeze(1)
    a_field = a_field.relu()
    batch_b, batch_s = _uses_batch_stats(bn_b), _uses_batch_stats(bn_s)
    b, b_field = normalised(bn_b, conv_b, _conv(a, conv_b, batch_b), _conv_field(a_field, conv_b, batch_b), whole)
    core = patches[:, :, REACH:-REACH, REACH:-REACH, REACH:-REACH]
    s, s_field = normalised(bn_s, conv_s, _conv(core, conv_s, batch_s), _conv_field(field, conv_s, batch_s), whole)
    tiles_out = F.max_pool3d((b + s).relu(), 2)  # (B, 32, t, t, t)
    bg = F.max_pool3d((b_field + s_field).relu(), 2)[0]  # (32, FIELD/2, ...): 2 kinds at each face
    out = _by_class(bg, _classes(side, 2, FIELD // 2, bg.device)).permute(1, 2, 3, 0)
    out = out.unsqueeze(0).expand(n + 1, side, side, side, 32).to(tiles_out.dtype).clone()
    if idx.shape[0]:
        _scatter(out, idx, tiles_out, t)
    else:  # no tile: the convs' weights still get their (zero) gradients, as DDP wants every one
        out = out + 0.0 * (b.sum() + s.sum())
    return out[:n].permute(0, 4, 1, 2, 3)


class GatherFrontTiles(_FittedCapacity, nn.Module):
    """The tiles of ``FastV2CNet(gather_front=True)``'s first residual block in training: their side
    and fixed capacity (:meth:`fit_capacity`, as :class:`fastv2c.nn.gather.GatherFirstBlock`'s). No
    parameters: the block is the trunk's own, so the state dict is the dense network's."""

    def __init__(self, tile: int = 2, capacity: int | None = None):
        super().__init__()
        if isinstance(tile, bool) or not isinstance(tile, int) or tile < 1:
            raise ValueError(f"tile must be a positive integer, got {tile!r}")
        self.tile = tile
        self._init_capacity(capacity)

    def tiles_needed(self, x: torch.Tensor) -> torch.Tensor:
        """The front's tiles the hand changes in ``x`` (N, 1, G, G, G): a 0-d tensor on its device (the
        loader's count: :func:`fastv2c.voxel.near_tile_counts` with ``reach=3`` and tiles of ``2 tile``)."""
        _check_block_input(x, 2 * self.tile)
        return (changed_tiles(_near_occupied(x[:, 0]), self.tile) != 0).sum()
