"""Public voxelizer entry points: one signature, the back end chosen by ``backend=``.

Back ends: ``"numpy"`` (the reference, :mod:`fastv2c.reference`), ``"cpp"`` (the C++ core,
:mod:`fastv2c._cpp`) and ``"warp"`` (NVIDIA Warp kernels, :mod:`fastv2c._warp`, on the
device of the input tensors). All follow :mod:`fastv2c.spec`.
"""

from __future__ import annotations

import importlib

import numpy as np

from . import _validate as check
from .spec import DEFAULT_GRID, MSRA_INTRINSICS, Intrinsics, VoxelGrid

BACKENDS = ("numpy", "cpp", "warp")
_MODULES = {"numpy": "fastv2c.reference", "cpp": "fastv2c._cpp", "warp": "fastv2c._warp"}


def backend_module(backend: str):
    """The module implementing ``backend`` (imported on first use, so Warp loads lazily)."""
    if backend not in _MODULES:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return importlib.import_module(_MODULES[backend])


def voxelize_depth(depth, boxes, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID,
                   intrinsics: Intrinsics = MSRA_INTRINSICS, dtype=np.uint8, backend: str = "cpp",
                   threads: int | None = None, check_values: bool = True):
    """Ragged batch of depth crops -> occupancy grids ``(N, 1, G, G, G)``, augmentation fused in.

    Args:
        depth: ``(P,)`` float32 or uint16 depths in mm, the N crops row-major and concatenated;
            0 means no measurement. NaN, inf and negative values are errors.
        boxes: ``(N, 4)`` integer ``(left, top, right, bottom)`` of each crop in the image (half-open).
        offsets: ``(N + 1,)`` int64, crop ``i`` is ``depth[offsets[i]:offsets[i + 1]]``.
        refs: ``(N, 3)`` reference points in mm (centre of the cube).
        aug: ``(N, 5)`` rows ``(scale, theta_rad, tx, ty, tz)`` (see
            :func:`fastv2c.spec.augmentation_params`), or ``None`` for identity.
        out: optional ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` uint8/float32 array (or tensor for
            ``"warp"``), zeroed and filled in place and returned; reuse it across batches.
        grid: cube size, grid side and margin.
        dtype: dtype of a newly allocated ``out``.
        backend: ``"numpy"``, ``"cpp"`` or ``"warp"``.
        threads: CPU threads for ``"cpp"`` (default: all cores); results never depend on it.
        check_values: ``"warp"`` only: check the input values (syncs a GPU); ``False`` under CUDA
            graph capture (the other back ends always check).

    Returns:
        ``out``, with voxel ``out[n, 0, iz, iy, ix] = 1`` where a pixel of frame n lands.
    """
    mod = backend_module(backend)
    kwargs = dict(grid=grid, intrinsics=intrinsics, dtype=dtype)
    if backend == "cpp":
        kwargs["threads"] = threads
    if backend == "warp":
        kwargs["check_values"] = check_values
    elif not check_values:
        raise ValueError(f"check_values=False is a backend='warp' option (the {backend!r} back end always checks)")
    return mod.voxelize_depth(depth, boxes, offsets, refs, aug, out, **kwargs)


def padded_to_ragged(depth, boxes):
    """``(N, H, W)`` padded crops (crop i in ``depth[i, :h_i, :w_i]``) -> flat depth and offsets."""
    depth = check.check_depth("depth", depth)
    if depth.ndim != 3:
        raise ValueError(f"depth must have shape (N, H, W), got {depth.shape}")
    boxes = check.as_array("boxes", boxes, dtype=np.int64, shape=(depth.shape[0], 4))
    heights, widths = boxes[:, 3] - boxes[:, 1], boxes[:, 2] - boxes[:, 0]
    if np.any(heights > depth.shape[1]) or np.any(widths > depth.shape[2]) or np.any(heights <= 0) or np.any(widths <= 0):
        i = int(np.flatnonzero((heights > depth.shape[1]) | (widths > depth.shape[2]) | (heights <= 0) | (widths <= 0))[0])
        raise ValueError(f"boxes[{i}] = {tuple(int(x) for x in boxes[i])} needs a {heights[i]} x {widths[i]} crop, "
                         f"which does not fit the padded depth of shape {depth.shape[1:]}")
    offsets = np.zeros(depth.shape[0] + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(heights * widths)
    flat = np.concatenate([depth[i, :heights[i], :widths[i]].reshape(-1) for i in range(depth.shape[0])]) \
        if depth.shape[0] else np.zeros(0, depth.dtype)
    return flat, offsets


def voxelize_depth_padded(depth, boxes, refs, aug=None, out=None, **kwargs):
    """:func:`voxelize_depth` for an ``(N, H, W)`` padded batch; crop i is ``depth[i, :h_i, :w_i]``."""
    backend = kwargs.get("backend", "cpp")
    mod = backend_module(backend)
    if hasattr(mod, "voxelize_depth_padded"):
        return mod.voxelize_depth_padded(depth, boxes, refs, aug, out, **{k: v for k, v in kwargs.items() if k != "backend"})
    flat, offsets = padded_to_ragged(depth, boxes)
    return voxelize_depth(flat, boxes, offsets, refs, aug, out, **kwargs)


def reference_points(depth, boxes, offsets, *, intrinsics: Intrinsics = MSRA_INTRINSICS,
                     cube_mm: float = DEFAULT_GRID.cube_mm, backend: str = "cpp", threads: int | None = None):
    """Centre-of-mass reference point of every crop (NOTES §3), ``(N, 3)`` float64 mm.

    Raises ``ValueError`` naming the frame when a crop has no valid depth pixel.
    """
    mod = backend_module(backend)
    kwargs = dict(intrinsics=intrinsics, cube_mm=cube_mm)
    if backend == "cpp":
        kwargs["threads"] = threads
    return mod.reference_points(depth, boxes, offsets, **kwargs)


def occupied_indices(depth, boxes, offsets, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID,
                     intrinsics: Intrinsics = MSRA_INTRINSICS, backend: str = "cpp", threads: int | None = None):
    """Compact grids: per frame the sorted unique int32 linear voxel indices, plus int64 offsets ``(N + 1,)``.

    About 4 bytes per occupied voxel instead of ``G**3`` bytes a frame: the form to ship to a GPU
    (expand there with :func:`fastv2c.compact.scatter_occupancy`) or to disk.
    """
    mod = backend_module(backend)
    kwargs = dict(grid=grid, intrinsics=intrinsics)
    if backend == "cpp":
        kwargs["threads"] = threads
    return mod.occupied_indices(depth, boxes, offsets, refs, aug, **kwargs)
