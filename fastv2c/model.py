"""FastV2CNet: the paper's 3D CNN from an occupancy grid to 21 joint coordinates (NOTES §1).

Input ``(N, 1, G, G, G)`` float occupancy (``out[n, 0, iz, iy, ix]``, see :mod:`fastv2c.spec`),
output ``(N, F, 3)`` joint coordinates ``(x, y, z)`` in the normalised target space of the spec
(step 6: ``y = (w - G/2) / (G/2)``); :func:`fastv2c.reference.target_to_joints` maps them to mm.

Two heads on the ``F x (G/4)^3`` feature volume:

- ``"dense"`` (the paper's): reshape to ``(F, (G/4)^3)`` and apply Dense 44 -> 11 -> 3 on the last
  axis, so the dense weights are shared across the F joints.
- ``"integral"``: per-joint soft-argmax (a softmax over the volume, then the expected voxel-centre
  coordinate), no dense layers.
"""

from __future__ import annotations

import torch
from torch import nn

HEADS = ("dense", "integral")
JOINTS = 21
INIT_STD = 0.005


def _conv_bn_relu(cin: int, cout: int) -> list[nn.Module]:
    return [nn.Conv3d(cin, cout, 3, padding=1), nn.BatchNorm3d(cout), nn.ReLU(inplace=True)]


class Residual3d(nn.Module):
    """``[conv3-BN-ReLU-conv3-BN] + [conv1-BN] -> ReLU`` (the projection skip changes channels)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.body = nn.Sequential(*_conv_bn_relu(cin, cout), nn.Conv3d(cout, cout, 3, padding=1), nn.BatchNorm3d(cout))
        self.skip = nn.Sequential(nn.Conv3d(cin, cout, 1), nn.BatchNorm3d(cout))
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.body(x) + self.skip(x))


class FastV2CNet(nn.Module):
    """The FastV2C-HandNet 3D CNN.

    Args:
        grid: input grid side G (88 in the paper); must be a positive multiple of 8.
        joints: number of joints F (21 for MSRA).
        head: ``"dense"`` (the paper's shared Dense 44-11-3) or ``"integral"`` (soft-argmax).
        dropout: dropout probability of the dense head (0.5 in the paper).
        sparse_input: compute the first conv from the occupied voxels only
            (:class:`fastv2c.occupancy_conv.OccupancyConv3d`; same function, same parameters).
        gather_block: compute the whole first block (both convs, their BatchNorms in training or
            eval mode, the max-pool) only on the tiles near occupied voxels
            (:func:`fastv2c.gather_block.gather_first_block`; same function, same parameters).
        gather_tile: the tile side (pooled voxels) of ``gather_block``; must divide G/2.

    ``forward(x)``: ``x`` ``(N, 1, G, G, G)`` float -> ``(N, F, 3)`` normalised ``(x, y, z)``.
    """

    def __init__(self, grid: int = 88, joints: int = JOINTS, head: str = "dense", dropout: float = 0.5,
                 sparse_input: bool = False, gather_block: bool = False, gather_tile: int = 2):
        super().__init__()
        if isinstance(grid, bool) or not isinstance(grid, int) or grid < 8 or grid % 8:
            raise ValueError(f"grid must be a positive multiple of 8 (three 2x max-pools), got {grid!r}")
        if isinstance(joints, bool) or not isinstance(joints, int) or joints < 1:
            raise ValueError(f"joints must be a positive integer, got {joints!r}")
        if head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {head!r}")
        if not 0.0 <= float(dropout) < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout!r}")
        self.grid, self.joints, self.head_kind = grid, joints, head
        self.features = nn.Sequential(
            *_conv_bn_relu(1, 16), *_conv_bn_relu(16, 16),       # 16 x G^3
            nn.MaxPool3d(2),                                      # 16 x (G/2)^3
            Residual3d(16, 32),
            nn.MaxPool3d(2),                                      # 32 x (G/4)^3
            Residual3d(32, 64),
            nn.MaxPool3d(2),                                      # 64 x (G/8)^3
            *_conv_bn_relu(64, 64), *_conv_bn_relu(64, 64),
            nn.ConvTranspose3d(64, 32, 2, stride=2), nn.BatchNorm3d(32), nn.ReLU(inplace=True),  # 32 x (G/4)^3
            *_conv_bn_relu(32, 32), *_conv_bn_relu(32, 32),
            nn.Conv3d(32, joints, 1),                             # F x (G/4)^3, no activation
        )
        side = grid // 4
        if head == "dense":
            self.head = nn.Sequential(
                nn.Linear(side ** 3, 44), nn.ReLU(inplace=True), nn.Dropout(dropout),
                nn.Linear(44, 11), nn.ReLU(inplace=True), nn.Dropout(dropout),
                nn.Linear(11, 3))
        else:
            self.head = None
            # Voxel centre c of the (G/4)^3 map sits at (c + 0.5) * 4 on the G grid; normalise as the target.
            half = grid / 2.0
            coords = ((torch.arange(side, dtype=torch.float32) + 0.5) * 4.0 - half) / half
            self.register_buffer("coords", coords, persistent=False)
        if sparse_input and gather_block:
            raise ValueError("sparse_input and gather_block both replace the first conv; choose one")
        if gather_block and (isinstance(gather_tile, bool) or not isinstance(gather_tile, int) or gather_tile < 1
                             or (grid // 2) % gather_tile):
            raise ValueError(f"gather_tile must be a positive divisor of grid / 2 = {grid // 2}, got {gather_tile!r}")
        self.gather_block, self.gather_tile = bool(gather_block), int(gather_tile)
        if sparse_input:
            from .occupancy_conv import OccupancyConv3d
            self.features[0] = OccupancyConv3d.from_conv(self.features[0])
        self.reset_parameters()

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
        if not x.is_floating_point():
            raise TypeError(f"FastV2CNet expects a floating-point occupancy grid (float32/bfloat16), got {x.dtype}; "
                            "convert uint8 grids with .float()")
        if self.gather_block:
            from .gather_block import gather_first_block
            f = self.features
            y = gather_first_block(x, f[0], f[1], f[3], f[4], self.gather_tile)
            return joint_readout(f[7:](y), self.head, getattr(self, "coords", None), self.joints)
        return joint_readout(self.features(x), self.head, getattr(self, "coords", None), self.joints)


def joint_readout(volume: torch.Tensor, head: nn.Module | None, coords: torch.Tensor | None,
                  joints: int) -> torch.Tensor:
    """The ``F x (G/4)^3`` feature volume -> ``(N, F, 3)``: the dense head, or soft-argmax when ``head`` is None."""
    if head is not None:
        # reshape, not view: under channels_last_3d the volume is not contiguous in NCDHW order.
        return head(volume.reshape(volume.shape[0], joints, -1))
    return soft_argmax3d(volume, coords)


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


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def build_model(config: dict) -> FastV2CNet:
    """A fresh :class:`FastV2CNet` from a checkpoint/training config dict (keys grid, joints, head)."""
    return FastV2CNet(grid=int(config["grid"]), joints=int(config.get("joints", JOINTS)),
                      head=str(config.get("head", "dense")), dropout=float(config.get("dropout", 0.5)))
