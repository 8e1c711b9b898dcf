"""torch integration: the batched voxelization as a ``torch.library`` custom op, and the joint transform.

* ``torch.ops.fastv2c.voxelize_padded`` / ``voxelize_ragged``: the Warp kernels of
  :mod:`fastv2c.voxel.warp` registered with fake (meta) implementations, so ``torch.compile`` can trace
  a model that voxelizes inside ``forward`` and CUDA graphs can capture it (no host sync inside).
  :func:`voxelize_padded` is the friendly wrapper: refs and augmentation in, grid out.
* :func:`affine_maps_torch`: :func:`fastv2c.spec.affine_maps` in torch (float64, then float32), on
  the device of its inputs.
* :func:`joints_to_target` / :func:`target_to_joints`: :mod:`fastv2c.voxel.reference`'s joint transform for
  tensors on any device, differentiable, for training.

Importing this module imports torch, not Warp (Warp loads on the first voxelization).
"""

from __future__ import annotations

import torch

from fastv2c import checks as check
from fastv2c.spec import DEFAULT_GRID, MSRA_INTRINSICS, Intrinsics, VoxelGrid

_OUT_DTYPES = (torch.uint8, torch.float32, torch.bfloat16)


def _as_tensor(value, device, dtype=torch.float64) -> torch.Tensor:
    return torch.as_tensor(value, dtype=dtype, device=device)


def affine_maps_torch(refs: torch.Tensor, aug: torch.Tensor | None = None, grid: VoxelGrid = DEFAULT_GRID):
    """Per-frame maps ``A`` ``(N, 3, 3)`` and ``b`` ``(N, 3)``, float32, on ``refs``' device.

    The formula of :func:`fastv2c.spec.affine_maps64` (``A = s (G/C) Rz(theta)``,
    ``b = G/2 + t - A r``) in float64, rounded to float32. ``aug`` is ``(N, 5)``
    ``(scale, theta_rad, tx, ty, tz)`` or ``None`` for identity.
    """
    refs = refs.to(torch.float64)
    n = refs.shape[0]
    if aug is None:
        scale = torch.ones(n, dtype=torch.float64, device=refs.device)
        theta = torch.zeros_like(scale)
        shift = torch.zeros((n, 3), dtype=torch.float64, device=refs.device)
    else:
        aug = aug.to(device=refs.device, dtype=torch.float64)
        scale, theta, shift = aug[:, 0], aug[:, 1], aug[:, 2:5]
    k = scale * (grid.grid / grid.cube_mm)
    cos, sin = torch.cos(theta), torch.sin(theta)
    zero = torch.zeros_like(k)
    A = torch.stack([k * cos, -k * sin, zero, k * sin, k * cos, zero, zero, zero, k], dim=1).view(n, 3, 3)
    # A r summed left to right, as the reference's einsum does.
    Ar = (A[:, :, 0] * refs[:, None, 0] + A[:, :, 1] * refs[:, None, 1]) + A[:, :, 2] * refs[:, None, 2]
    b = (grid.grid / 2.0 + shift) - Ar
    return A.to(torch.float32), b.to(torch.float32)


def pack_affine_torch(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(N, 12)`` float32 rows ``A00 A01 A02 b0 A10 ...`` (:func:`fastv2c.spec.pack_affine`)."""
    return torch.cat([A, b[:, :, None]], dim=2).reshape(-1, 12).contiguous()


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


# ------------------------------------------------------------------------------- joint transform

def _joint_inputs(name: str, values: torch.Tensor, refs, aug):
    if not isinstance(values, torch.Tensor) or not values.is_floating_point():
        raise TypeError(f"{name} must be a floating-point torch.Tensor, got {type(values).__name__}"
                        + (f" of dtype {values.dtype}" if isinstance(values, torch.Tensor) else ""))
    if values.dim() != 3 or values.shape[2] != 3:
        raise ValueError(f"{name} must have shape (N, J, 3), got {tuple(values.shape)}")
    n = values.shape[0]
    refs = _as_tensor(refs, values.device)
    if tuple(refs.shape) != (n, 3):
        raise ValueError(f"refs must have shape ({n}, 3), got {tuple(refs.shape)}")
    if aug is not None:
        aug = _as_tensor(aug, values.device)
        if tuple(aug.shape) != (n, 5):
            raise ValueError(f"aug must have shape ({n}, 5), got {tuple(aug.shape)}")
    return refs, aug


def joints_to_target(joints: torch.Tensor, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID) -> torch.Tensor:
    """World joints ``(N, J, 3)`` mm -> normalised targets ``(A p + b - G/2) / (G/2)``.

    The voxels' float32 maps, evaluated in float64; the result has ``joints``' dtype and device
    and is differentiable with respect to ``joints``.
    """
    refs, aug = _joint_inputs("joints", joints, refs, aug)
    A, b = affine_maps_torch(refs, aug, grid)
    w = torch.einsum("nij,nkj->nki", A.double(), joints.double()) + b.double()[:, None, :]
    half = grid.grid / 2.0
    return ((w - half) / half).to(joints.dtype)


def target_to_joints(target: torch.Tensor, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID) -> torch.Tensor:
    """Exact inverse of :func:`joints_to_target`: normalised ``(N, J, 3)`` -> world mm, ``target``'s dtype."""
    refs, aug = _joint_inputs("target", target, refs, aug)
    A, b = affine_maps_torch(refs, aug, grid)
    half = grid.grid / 2.0
    w = target.double() * half + half - b.double()[:, None, :]
    return torch.einsum("nij,nkj->nki", torch.linalg.inv(A.double()), w).to(target.dtype)
