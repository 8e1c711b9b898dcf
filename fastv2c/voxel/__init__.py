"""The voxel layer's public entry points: one signature per job, the back end chosen by ``backend=``.

Back ends: ``"numpy"`` (the reference, :mod:`fastv2c.voxel.reference`), ``"cpp"`` (the C++ core,
:mod:`fastv2c.voxel.cpp`) and ``"warp"`` (NVIDIA Warp kernels, :mod:`fastv2c.voxel.warp`, on the
device of the input tensors; the optional extra ``fastv2c[gpu]``). All follow :mod:`fastv2c.spec`.
:func:`available_backends` says which are installed here, :func:`default_backend` which one a
device should use.
"""

from __future__ import annotations

import importlib
import importlib.util

import numpy as np

from fastv2c import checks as check
from fastv2c.spec import DEFAULT_GRID, MSRA_INTRINSICS, Intrinsics, VoxelGrid

BACKENDS = ("numpy", "cpp", "warp")
_MODULES = {"numpy": "fastv2c.voxel.reference", "cpp": "fastv2c.voxel.cpp", "warp": "fastv2c.voxel.warp"}


def backend_module(backend: str):
    """The module implementing ``backend`` (imported on first use, so Warp loads lazily)."""
    if backend not in _MODULES:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return importlib.import_module(_MODULES[backend])


def available_backends() -> tuple[str, ...]:
    """The back ends that import here: ``"numpy"`` always, ``"cpp"`` when the C++ core is built,
    ``"warp"`` when warp-lang is installed (its kernels compile on first use)."""
    found = ["numpy"]
    try:
        importlib.import_module("fastv2c.voxel._core")
        found.append("cpp")
    except ImportError:
        pass
    if importlib.util.find_spec("warp") is not None:
        found.append("warp")
    return tuple(found)


def default_backend(device=None) -> str:
    """``"warp"`` for a CUDA device; otherwise ``"cpp"`` when the C++ core is built, else ``"numpy"``."""
    if device is not None and str(getattr(device, "type", device)).startswith("cuda"):
        return "warp"
    return "cpp" if "cpp" in available_backends() else "numpy"


def segment_hands(images, *, cube_mm: float = DEFAULT_GRID.cube_mm, backend: str | None = None,
                  threads: int | None = None):
    """Segment the hand in each of N full depth images (NOTES §3): ``(N, H, W)`` float32/uint16 mm ->
    ``(depth (P,), boxes (N, 4) int64, offsets (N + 1,) int64)``, a ragged batch of crops.

    0 is no data, and so is a depth beyond :data:`fastv2c.spec.MAX_DEPTH_MM` (far background).
    ``backend``: ``"cpp"`` (native, parallel) or ``"numpy"`` (the reference); default
    :func:`default_backend`. Raises ``ValueError`` naming the image with no valid pixel or a NaN,
    inf or negative value.
    """
    backend = backend or default_backend()
    if backend == "cpp":
        return backend_module("cpp").segment_hands(images, cube_mm, threads=threads)
    if backend != "numpy":
        raise ValueError(f"segment_hands runs on backend 'cpp' or 'numpy', got {backend!r}")
    from fastv2c.voxel.reference import segment_hand
    cube_mm = check.check_cube(cube_mm)
    images = check.check_depth("images", images)
    if images.ndim != 3:
        raise ValueError(f"images must have shape (N, H, W), got {images.shape}")
    parts = [segment_hand(img, cube_mm) for img in images]
    offsets = np.zeros(len(parts) + 1, np.int64)
    offsets[1:] = np.cumsum([c.size for c, _ in parts])
    flat = np.concatenate([c.reshape(-1) for c, _ in parts]) if parts else np.zeros(0, images.dtype)
    boxes = np.stack([b for _, b in parts]).astype(np.int64) if parts else np.zeros((0, 4), np.int64)
    return flat, boxes, offsets


def voxelize_depth(depth, boxes, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID,
                   intrinsics: Intrinsics = MSRA_INTRINSICS, dtype=np.uint8, backend: str = "cpp",
                   threads: int | None = None, check_values: bool = True):
    """Ragged batch of depth crops -> occupancy grids ``(N, 1, G, G, G)``, augmentation fused in.

    Args:
        depth: ``(P,)`` float32 or uint16 depths in mm, the N crops row-major and concatenated;
            0 means no measurement. NaN, inf, negative values and values beyond
            :data:`fastv2c.spec.MAX_DEPTH_MM` are errors naming the frame and pixel.
        boxes: ``(N, 4)`` integer ``(left, top, right, bottom)`` of each crop in the image (half-open).
        offsets: ``(N + 1,)`` int64, crop ``i`` is ``depth[offsets[i]:offsets[i + 1]]``.
        refs: ``(N, 3)`` reference points in mm (centre of the cube).
        aug: ``(N, 5)`` rows ``(scale, theta_rad, tx, ty, tz)`` (see
            :func:`fastv2c.spec.augmentation_params`), or ``None`` for identity.
        out: optional ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` uint8/float32 array (or tensor for
            ``"warp"``), zeroed and filled in place and returned; reuse it across batches.
        grid: cube size, grid side and margin, a :class:`~fastv2c.spec.VoxelGrid` (TypeError otherwise).
        intrinsics: the camera, an :class:`~fastv2c.spec.Intrinsics` (TypeError otherwise).
        dtype: dtype of a newly allocated ``out``.
        backend: ``"numpy"``, ``"cpp"`` or ``"warp"``.
        threads: CPU threads for ``"cpp"`` (default: all cores, at most
            :data:`fastv2c.checks.MAX_THREADS`); results never depend on it.
        check_values: ``"warp"`` only: check the input values (syncs a GPU); ``False`` under CUDA
            graph capture (the other back ends always check).

    Returns:
        ``out``, with voxel ``out[n, 0, iz, iy, ix] = 1`` where a pixel of frame n lands; a new one
        when ``None``: a NumPy array, or for ``"warp"`` with tensor ``depth`` a tensor on its device.
        An empty batch (N = 0) gives ``(0, 1, G, G, G)``.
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

    A NumPy array (for ``"warp"`` with tensor ``depth``, a tensor on its device); ``(0, 3)`` for N = 0.
    Raises ``ValueError`` naming the frame when a crop has no valid depth pixel, and for ``cube_mm``
    not a positive finite number.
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
    (expand there with :func:`fastv2c.voxel.compact.scatter_occupancy`) or to disk. NumPy arrays
    (for ``"warp"`` with tensor ``depth``, tensors on its device); an empty batch gives no indices
    and offsets ``[0]``.
    """
    mod = backend_module(backend)
    kwargs = dict(grid=grid, intrinsics=intrinsics)
    if backend == "cpp":
        kwargs["threads"] = threads
    return mod.occupied_indices(depth, boxes, offsets, refs, aug, **kwargs)
