"""The spec's per-frame maps and joint map in torch: the twins of :func:`fastv2c.spec.affine_maps` and
:func:`fastv2c.voxel.reference.joints_to_target` / ``target_to_joints``, on the device of their inputs.

Same formulas and constants (:class:`fastv2c.spec.VoxelGrid`), float64 then rounded where the spec
rounds, so the Warp back end and the training step build the same float32 maps as the NumPy ones.
"""

from __future__ import annotations

import numpy as np
import torch

from fastv2c.spec import DEFAULT_GRID, VoxelGrid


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


def identity_inverse_torch(target: torch.Tensor, refs: torch.Tensor, grid: VoxelGrid = DEFAULT_GRID) -> torch.Tensor:
    """World mm ``(N, J, 3)`` float64 of normalised targets ``(N, J, 3)`` under the identity augmentation,
    on their device: :func:`fastv2c.spec.identity_inverse` to the bit, unchecked (a per-frame hot path).

    The same operations in the same order, each its own kernel, so nothing is fused into a
    multiply-add; keep it out of ``torch.compile``, which may fuse them.
    """
    k = 1.0 * (grid.grid / grid.cube_mm)
    a = float(np.float32(k))  # G / C rounded to float32, as the float32 maps hold it
    half = grid.grid / 2.0
    b = (half - k * refs.to(torch.float64)).to(torch.float32).to(torch.float64)
    w = target.to(torch.float64) * half + half - b[..., None, :]
    return w * (1.0 / a)


def target_to_joints(target: torch.Tensor, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID) -> torch.Tensor:
    """Exact inverse of :func:`joints_to_target`: normalised ``(N, J, 3)`` -> world mm, ``target``'s dtype."""
    refs, aug = _joint_inputs("target", target, refs, aug)
    A, b = affine_maps_torch(refs, aug, grid)
    half = grid.grid / 2.0
    w = target.double() * half + half - b.double()[:, None, :]
    return torch.einsum("nij,nkj->nki", torch.linalg.inv(A.double()), w).to(target.dtype)
