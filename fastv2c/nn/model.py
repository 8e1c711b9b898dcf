"""FastV2CNet: the paper's 3D CNN from an occupancy grid to joint coordinates (docs/design.md §1).

Input ``(N, 1, G, G, G)`` float occupancy (``out[n, 0, iz, iy, ix]``, see :mod:`fastv2c.spec`),
output ``(N, F, 3)`` joint coordinates ``(x, y, z)`` in the normalised target space of the spec
(step 6: ``y = (w - G/2) / (G/2)``); :func:`fastv2c.voxel.reference.target_to_joints` maps them to mm.

Three named parts, each replaceable by a faster module that computes the same function:

- ``stem``: the first block at G^3 (conv-BN-ReLU twice, max-pool), ``(N, 1, G^3) -> (N, 16, (G/2)^3)``;
  :class:`fastv2c.nn.gather.GatherFirstBlock` (training) and :class:`fastv2c.nn.gather.GatherStem`
  (inference, BatchNorm folded) compute it on the tiles near the hand only.
- ``trunk``: the residual blocks, pools, the up-sampling and the 1x1 joint conv, ``-> (N, F, (G/4)^3)``.
- ``head``: :class:`DenseHead` (the paper's Dense 44 -> 11 -> 3 on the last axis, shared across
  the F joints) or :class:`IntegralHead` (per-joint soft-argmax, no dense layers).
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn

from fastv2c.spec import GRID

HEADS = ("dense", "integral")
JOINTS = 21
INIT_STD = 0.005
#: The gather block's tile side (pooled voxels) unless one is given.
GATHER_TILE = 2
#: The gather front's tile side (pooled outputs of the first residual block; ``gather_front``).
FRONT_TILE = 2


def _conv_bn_relu(cin: int, cout: int) -> list[nn.Module]:
    return [nn.Conv3d(cin, cout, 3, padding=1), nn.BatchNorm3d(cout), nn.ReLU(inplace=True)]


def first_block() -> nn.Sequential:
    """The dense first block, its layers named so that faster stems can take them by name."""
    return nn.Sequential(OrderedDict(
        conv1=nn.Conv3d(1, 16, 3, padding=1), bn1=nn.BatchNorm3d(16), relu1=nn.ReLU(inplace=True),
        conv2=nn.Conv3d(16, 16, 3, padding=1), bn2=nn.BatchNorm3d(16), relu2=nn.ReLU(inplace=True),
        pool=nn.MaxPool3d(2)))


class Residual3d(nn.Module):
    """``[conv3-BN-ReLU-conv3-BN] + [conv1-BN] -> ReLU`` (the projection skip changes channels)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.body = nn.Sequential(*_conv_bn_relu(cin, cout), nn.Conv3d(cout, cout, 3, padding=1), nn.BatchNorm3d(cout))
        self.skip = nn.Sequential(nn.Conv3d(cin, cout, 1), nn.BatchNorm3d(cout))
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.body(x) + self.skip(x))


class DenseHead(nn.Sequential):
    """The paper's head: ``(N, F, D, H, W)`` -> reshape ``(N, F, D*H*W)`` -> Dense 44-11-3 -> ``(N, F, 3)``."""

    def __init__(self, cells: int, dropout: float):
        super().__init__(nn.Linear(cells, 44), nn.ReLU(inplace=True), nn.Dropout(dropout),
                         nn.Linear(44, 11), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(11, 3))

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        # reshape, not view: under channels_last_3d the volume is not contiguous in NCDHW order.
        return super().forward(volume.reshape(volume.shape[0], volume.shape[1], -1))


class IntegralHead(nn.Module):
    """Per-joint soft-argmax: ``(N, F, s, s, s)`` logits -> ``(N, F, 3)`` expected normalised ``(x, y, z)``."""

    def __init__(self, grid: int):
        super().__init__()
        side = grid // 4
        # Voxel centre c of the (G/4)^3 map sits at (c + 0.5) * 4 on the G grid; normalised as the target.
        half = grid / 2.0
        coords = ((torch.arange(side, dtype=torch.float32) + 0.5) * 4.0 - half) / half
        self.register_buffer("coords", coords, persistent=False)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        return soft_argmax3d(volume, self.coords)


class FastV2CNet(nn.Module):
    """The FastV2C-HandNet 3D CNN: ``stem`` -> ``trunk`` -> ``head``.

    Args:
        grid: input grid side G (the paper's :data:`fastv2c.spec.GRID`); must be a positive multiple of 8.
        joints: number of joints F (21 for MSRA).
        head: ``"dense"`` (the paper's shared Dense 44-11-3) or ``"integral"`` (soft-argmax).
        dropout: dropout probability of the dense head (0.5 in the paper).
        gather_block: compute the first block only on the tiles near occupied voxels
            (:class:`fastv2c.nn.gather.GatherFirstBlock`; same function, same parameters and keys).
        gather_tile: the tile side (pooled voxels) of ``gather_block``; must divide G/2.
        gather_front: (with ``gather_block``) the first residual block and its pool too only on the
            tiles the hand changes (:func:`fastv2c.nn.gather_front_train.gather_front_block`; the
            same function, BatchNorm live; its capacity in :attr:`front`). The state dict is the same.

    ``forward(x)``: ``x`` ``(N, 1, G, G, G)`` float -> ``(N, F, 3)`` normalised ``(x, y, z)``.
    Raises ``ValueError``/``TypeError`` for another shape or an integer grid. An empty batch
    (N = 0) gives an empty ``(0, F, 3)`` in eval mode and a ``ValueError`` in training mode.
    """

    def __init__(self, grid: int = GRID, joints: int = JOINTS, head: str = "dense", dropout: float = 0.5,
                 gather_block: bool = False, gather_tile: int = GATHER_TILE, gather_front: bool = False):
        super().__init__()
        if isinstance(grid, bool) or not isinstance(grid, int) or grid < 8 or grid % 8:
            raise ValueError(f"grid must be a positive multiple of 8 (three 2x max-pools), got {grid!r}")
        if isinstance(joints, bool) or not isinstance(joints, int) or joints < 1:
            raise ValueError(f"joints must be a positive integer, got {joints!r}")
        if head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {head!r}")
        if not 0.0 <= float(dropout) < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout!r}")
        if gather_block and (isinstance(gather_tile, bool) or not isinstance(gather_tile, int) or gather_tile < 1
                             or (grid // 2) % gather_tile):
            raise ValueError(f"gather_tile must be a positive divisor of grid / 2 = {grid // 2}, got {gather_tile!r}")
        self.grid, self.joints, self.head_kind = grid, joints, head
        self.stem = first_block()                                 # 16 x (G/2)^3
        if gather_block:
            from fastv2c.nn.gather import GatherFirstBlock
            self.stem = GatherFirstBlock(self.stem, gather_tile)
        self.trunk = nn.Sequential(
            Residual3d(16, 32),
            nn.MaxPool3d(2),                                      # 32 x (G/4)^3
            Residual3d(32, 64),
            nn.MaxPool3d(2),                                      # 64 x (G/8)^3
            *_conv_bn_relu(64, 64), *_conv_bn_relu(64, 64),
            nn.ConvTranspose3d(64, 32, 2, stride=2), nn.BatchNorm3d(32), nn.ReLU(inplace=True),  # 32 x (G/4)^3
            *_conv_bn_relu(32, 32), *_conv_bn_relu(32, 32),
            nn.Conv3d(32, joints, 1),                             # F x (G/4)^3, no activation
        )
        self.head = DenseHead((grid // 4) ** 3, dropout) if head == "dense" else IntegralHead(grid)
        self.front = None
        if gather_front:
            if not gather_block:
                raise ValueError("gather_front=True needs gather_block=True (it reads the gather block's tiles)")
            if grid < 16:
                raise ValueError(f"gather_front=True needs a grid of at least 16, got {grid}")
            from fastv2c.nn.gather_front_train import GatherFrontTiles
            self.front = GatherFrontTiles(FRONT_TILE)
        self.reset_parameters()

    @property
    def gather_block(self) -> bool:
        """Whether the first block runs on the tiles near the hand (:class:`~fastv2c.nn.gather.GatherFirstBlock`)."""
        from fastv2c.nn.gather import GatherFirstBlock
        return isinstance(self.stem, GatherFirstBlock)

    def reset_parameters(self) -> None:
        """The paper's init: weights ~ N(0, 0.005), biases 0; BatchNorm weight 1, bias 0."""
        for m in self.modules():
            if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d, nn.Linear)):
                nn.init.normal_(m.weight, 0.0, INIT_STD)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = self.grid
        if x.dim() != 5 or x.shape[1:] != (1, g, g, g):
            raise ValueError(f"FastV2CNet(grid={g}) expects input of shape (N, 1, {g}, {g}, {g}), got {tuple(x.shape)}")
        if not (x.is_floating_point() or getattr(self.stem, "reads_occupancy", False)):
            raise TypeError(f"FastV2CNet expects a floating-point occupancy grid (float32/bfloat16), got {x.dtype}; "
                            "convert uint8 grids with .float()")
        if x.shape[0] == 0:
            if self.training:
                raise ValueError("FastV2CNet got an empty batch (N=0) in training mode: BatchNorm has no "
                                 "statistics to learn from; pass at least one grid")
            return torch.zeros((0, self.joints, 3), dtype=next(self.parameters()).dtype, device=x.device)
        if self.front is not None and self.gather_block:
            return self.head(self.trunk[2:](self._gathered_front(x)))
        return self.head(self.trunk(self.stem(x)))

    def _gathered_front(self, x: torch.Tensor) -> torch.Tensor:
        """The first block, first residual block and pool on their tiles (``gather_front``)."""
        from fastv2c.nn.gather import gather_first_block_parts
        from fastv2c.nn.gather_front_train import gather_front_block
        s, f = self.stem, self.front
        out, bg, near = gather_first_block_parts(x, s.conv1, s.bn1, s.conv2, s.bn2, s.tile, s.first, s.capacity,
                                                 s.overflow)
        return gather_front_block(out, bg, near, self.trunk[0], f.tile, f.capacity, f.overflow)


def soft_argmax3d(volume: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """``(N, F, D, H, W)`` logits -> ``(N, F, 3)`` expected ``(x, y, z)`` under a per-joint softmax.

    ``coords`` holds the normalised coordinate of each index along an axis (the volume is a cube).
    Computed in float32 even under autocast, since exp over ~10^4 cells loses a lot in bf16.
    """
    n, f, d, h, w = volume.shape
    with torch.autocast(volume.device.type, enabled=False):  # else autocast runs the matmuls in bf16
        prob = torch.softmax(volume.float().reshape(n, f, -1), dim=-1).reshape(n, f, d, h, w)
        coords = coords.float()
        px = prob.sum(dim=(2, 3))   # marginal over W (x)
        py = prob.sum(dim=(2, 4))   # over H (y)
        pz = prob.sum(dim=(3, 4))   # over D (z)
        return torch.stack([px @ coords, py @ coords, pz @ coords], dim=-1)


def compile_static(fn, mode: str | None = None):
    """``torch.compile(fn, mode=mode)`` with static shapes: a new batch size compiles a graph of its
    own instead of one with a symbolic batch. With the batch symbolic, inductor's CPU backward of the
    fixed-capacity gather block wrote out of bounds (glibc aborted on a second batch size); every
    fixed-shape kernel this package compiles is meant for one size anyway."""
    return torch.compile(fn, mode=mode, dynamic=False)


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def build_model(config: dict) -> FastV2CNet:
    """A fresh :class:`FastV2CNet` from a checkpoint/training config dict (keys grid, joints, head, dropout)."""
    return FastV2CNet(grid=int(config["grid"]), joints=int(config.get("joints", JOINTS)),
                      head=str(config.get("head", "dense")), dropout=float(config.get("dropout", 0.5)))


# ------------------------------------------------------------------------------ state-dict versions

#: State-dict layout version of :class:`FastV2CNet` (written into checkpoint configs as "layout").
LAYOUT = 2


def upgrade_state_dict(tensors: dict, layout: int) -> dict:
    """Keys of a state dict written with an older :data:`LAYOUT` mapped to today's.

    Layout 1 (fastv2c 0.1.0): one ``features`` Sequential, indices 0-6 the first block and 7-19
    the trunk. Layout 2: ``stem.{conv1,bn1,conv2,bn2}`` and ``trunk.{i - 7}``; the head keys are unchanged.
    """
    if layout == LAYOUT:
        return dict(tensors)
    if layout != 1:
        raise ValueError(f"unknown FastV2CNet state-dict layout {layout!r}; this fastv2c reads layouts 1 and {LAYOUT}")
    stem = {"0": "conv1", "1": "bn1", "3": "conv2", "4": "bn2"}
    out = {}
    for key, value in tensors.items():
        parts = key.split(".")
        if parts[0] == "features":
            i = int(parts[1])
            parts = ["stem", stem[parts[1]]] + parts[2:] if i < 7 else ["trunk", str(i - 7)] + parts[2:]
        out[".".join(parts)] = value
    return out
