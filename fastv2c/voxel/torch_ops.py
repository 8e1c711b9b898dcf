"""torch integration: the batched voxelization as a ``torch.library`` custom op.

* ``torch.ops.fastv2c.voxelize_padded`` / ``voxelize_ragged``: the Warp kernels of
  :mod:`fastv2c.voxel.warp` registered with fake (meta) implementations, so ``torch.compile`` can trace
  a model that voxelizes inside ``forward`` and CUDA graphs can capture it (no host sync inside).
  :func:`voxelize_padded` is the friendly wrapper: refs and augmentation in, grid out.

The maps it builds, and the joint transform for tensors, are in :mod:`fastv2c.voxel.torch_spec`.

Importing this module imports torch, not Warp (Warp loads on the first voxelization).
"""

from __future__ import annotations

import torch

from fastv2c import checks as check
from fastv2c.spec import DEFAULT_GRID, MSRA_INTRINSICS, Intrinsics, VoxelGrid
from fastv2c.voxel.torch_spec import affine_maps_torch, pack_affine_torch

_OUT_DTYPES = (torch.uint8, torch.float32, torch.bfloat16)


# ------------------------------------------------------------------------------------ custom ops

def _new_grid(n: int, grid: int, dtype: torch.dtype, device) -> torch.Tensor:
    return torch.empty((n, 1, grid, grid, grid), dtype=dtype, device=device)


@torch.library.custom_op("fastv2c::voxelize_padded", mutates_args=())
def voxelize_padded_op(depth: torch.Tensor, boxes: torch.Tensor, affine: torch.Tensor, grid: int,
                       cam: list[float], dtype: torch.dtype) -> torch.Tensor:
    """``depth`` float32 ``(N, H, W)``, ``boxes`` int32 ``(N, 4)``, ``affine`` float32 ``(N, 12)`` -> ``(N, 1, G, G, G)``.

    No value checks and no host sync (use :func:`fastv2c.voxel.warp.voxelize_depth_padded` for checked calls).
    """
    from fastv2c.voxel import warp as _warp
    out = _new_grid(depth.shape[0], grid, dtype, depth.device)
    _warp.launch_padded(depth, boxes, affine, out, grid, cam, _warp._bad_flag(depth.device))
    return out


@voxelize_padded_op.register_fake
def _voxelize_padded_fake(depth, boxes, affine, grid, cam, dtype):
    return depth.new_empty((depth.shape[0], 1, grid, grid, grid), dtype=dtype)


@torch.library.custom_op("fastv2c::voxelize_ragged", mutates_args=())
def voxelize_ragged_op(depth: torch.Tensor, offsets: torch.Tensor, boxes: torch.Tensor, affine: torch.Tensor,
                       grid: int, cam: list[float], dtype: torch.dtype) -> torch.Tensor:
    """``depth`` float32 ``(P,)``, ``offsets`` int32 ``(N + 1,)``, ``boxes`` int32 ``(N, 4)``, ``affine`` ``(N, 12)``."""
    from fastv2c.voxel import warp as _warp
    out = _new_grid(boxes.shape[0], grid, dtype, depth.device)
    _warp.launch_ragged(depth, offsets, boxes, affine, out, grid, cam, _warp._bad_flag(depth.device))
    return out


@voxelize_ragged_op.register_fake
def _voxelize_ragged_fake(depth, offsets, boxes, affine, grid, cam, dtype):
    return depth.new_empty((boxes.shape[0], 1, grid, grid, grid), dtype=dtype)


def voxelize_padded(depth: torch.Tensor, boxes: torch.Tensor, refs: torch.Tensor, aug: torch.Tensor | None = None, *,
                    grid: VoxelGrid = DEFAULT_GRID, intrinsics: Intrinsics = MSRA_INTRINSICS,
                    dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Padded ``(N, H, W)`` depth crops -> ``(N, 1, G, G, G)`` grid of ``dtype``, traceable by ``torch.compile``.

    Crop i is ``depth[i, :h_i, :w_i]`` with ``boxes[i] = (left, top, right, bottom)``; ``refs``
    ``(N, 3)`` mm and ``aug`` ``(N, 5)`` or ``None``, all tensors on ``depth``'s device. Only
    metadata is checked (device, dtype, shape, contiguity), so nothing here syncs; depth values
    are trusted (NaN/negative pixels are skipped, never written out of bounds).
    """
    device = depth.device
    check.check_tensor("depth", depth, dtypes=(torch.float32, torch.uint16), shape=(None, None, None))
    n = depth.shape[0]
    check.check_tensor("boxes", boxes, device=device, shape=(n, 4))
    check.check_tensor("refs", refs, device=device, shape=(n, 3))
    if aug is not None:
        check.check_tensor("aug", aug, device=device, shape=(n, 5))
    if dtype not in _OUT_DTYPES:
        raise TypeError(f"dtype must be torch.uint8, torch.float32 or torch.bfloat16, got {dtype}")
    affine = pack_affine_torch(*affine_maps_torch(refs, aug, grid))
    cam = [float(c) for c in intrinsics.pixel_constants()]
    return torch.ops.fastv2c.voxelize_padded(depth.to(torch.float32), boxes.to(torch.int32), affine,
                                             grid.grid, cam, dtype)
