"""The voxel layer's public entry points: one signature per job, the back end chosen by ``backend=``.

Back ends: ``"numpy"`` (the reference, :mod:`fastv2c.voxel.reference`), ``"cpp"`` (the C++ core,
:mod:`fastv2c.voxel.cpp`) and ``"warp"`` (NVIDIA Warp kernels, :mod:`fastv2c.voxel.warp`, on the
device of the input tensors; the optional extra ``fastv2c[gpu]``). All follow :mod:`fastv2c.spec`.
:func:`available_backends` says which are installed here, :func:`default_backend` which one a
device should use.

The functions of a batch of crops (:func:`voxelize_depth`, :func:`reference_points`,
:func:`occupied_indices`) take a :class:`fastv2c.CropBatch`, checked once when it was built::

    crops = fastv2c.CropBatch(*segment_hands(images), intrinsics=camera)
    refs = reference_points(crops)
    grids = voxelize_depth(crops, refs)

or, as they always have, the arrays ``(depth, boxes, offsets, ...)`` with ``intrinsics=``: a thin
spelling of the same call that makes the arrays into a batch first. Both give the same bits.
"""

from __future__ import annotations

import importlib
import importlib.util

import numpy as np

from fastv2c import checks as check
from fastv2c.crops import CropBatch, bind_crops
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
    found = ["numpy"] + (["cpp"] if _has_cpp() else [])
    if importlib.util.find_spec("warp") is not None:
        found.append("warp")
    return tuple(found)


def _has_cpp() -> bool:
    """Whether the C++ core imports (a dictionary lookup once it has: the per-frame paths ask)."""
    try:
        importlib.import_module("fastv2c.voxel._core")
        return True
    except ImportError:
        return False


def default_backend(device=None) -> str:
    """``"warp"`` for a CUDA device; otherwise ``"cpp"`` when the C++ core is built, else ``"numpy"``."""
    if device is not None and str(getattr(device, "type", device)).startswith("cuda"):
        return "warp"
    # Not available_backends(): its search for warp-lang walks sys.path, which a per-frame caller
    # (segmentation, centre of mass) would pay every frame.
    return "cpp" if _has_cpp() else "numpy"


def segment_hands(images, *, cube_mm: float = DEFAULT_GRID.cube_mm, backend: str | None = None,
                  threads: int | None = None, name: str = "images"):
    """Segment the hand in each of N full depth images (docs/design.md §3): ``(N, H, W)`` float32/uint16 mm ->
    ``(depth (P,), boxes (N, 4) int64, offsets (N + 1,) int64)``, a ragged batch of crops
    (``fastv2c.CropBatch(*segment_hands(images), intrinsics)`` makes it one).

    0 is no data, and so is a depth beyond :data:`fastv2c.spec.MAX_DEPTH_MM` (far background).
    ``backend``: ``"cpp"`` (native, parallel) or ``"numpy"`` (the reference); default
    :func:`default_backend`. Raises ``ValueError`` naming the image with no valid pixel or a NaN,
    inf or negative value; ``name`` is what the errors call ``images`` (a caller that takes them under
    another name passes its own).
    """
    backend = backend or default_backend()
    if backend not in ("cpp", "numpy"):
        raise ValueError(f"segment_hands runs on backend 'cpp' or 'numpy', got {backend!r}")
    options = _thread_options(backend, threads)
    if backend == "cpp":
        return backend_module("cpp").segment_hands(images, cube_mm, **options, name=name)
    from fastv2c.voxel.reference import segment_hand
    cube_mm = check.check_cube(cube_mm)
    images = check.check_depth(name, images)
    if images.ndim != 3:
        raise ValueError(f"{name} must have shape (N, H, W), got {images.shape}")
    parts = [segment_hand(img, cube_mm) for img in images]
    offsets = np.zeros(len(parts) + 1, np.int64)
    offsets[1:] = np.cumsum([c.size for c, _ in parts])
    flat = np.concatenate([c.reshape(-1) for c, _ in parts]) if parts else np.zeros(0, images.dtype)
    boxes = np.stack([b for _, b in parts]).astype(np.int64) if parts else np.zeros((0, 4), np.int64)
    return flat, boxes, offsets


def _thread_options(backend: str, threads) -> dict:
    """``{"threads": threads}`` for the C++ back end, ``{}`` for the others, after the one check every back
    end applies (:func:`fastv2c.checks.check_threads`: ``None`` or 1 .. MAX_THREADS), so ``threads=0`` is
    the same error on NumPy and Warp as on C++, not ignored."""
    if threads is not None:
        check.check_threads(threads)
    return {"threads": threads} if backend == "cpp" else {}


def _backend_options(backend: str, threads, check_values: bool, **common) -> dict:
    """The keyword arguments a back end's voxelizer takes: ``threads`` for C++, ``check_values`` for Warp."""
    backend_module(backend)  # names the back ends when this one is unknown
    kwargs = dict(common, **_thread_options(backend, threads))
    if backend == "warp":
        kwargs["check_values"] = check_values
    elif not check_values:
        raise ValueError(f"check_values=False is a backend='warp' option (the {backend!r} back end always checks)")
    return kwargs


def voxelize_depth(depth, *args, grid: VoxelGrid = DEFAULT_GRID, intrinsics: Intrinsics | None = None,
                   dtype=np.uint8, backend: str = "cpp", threads: int | None = None, check_values: bool = True,
                   **named):
    """Ragged batch of depth crops -> occupancy grids ``(N, 1, G, G, G)``, augmentation fused in.

    Two spellings of one call::

        voxelize_depth(crops, refs, aug=None, out=None, *, grid, dtype, backend, threads, check_values)
        voxelize_depth(depth, boxes, offsets, refs, aug=None, out=None, *, intrinsics, ...)

    the first with a :class:`fastv2c.CropBatch` (checked when it was built; its camera is used), the
    second with the batch's arrays, which it makes into one (``intrinsics`` default MSRA's camera).

    Args:
        crops: a :class:`fastv2c.CropBatch` (for ``"warp"``, :meth:`~fastv2c.CropBatch.to` a device first
            to run there).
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
        intrinsics: the camera of the arrays, an :class:`~fastv2c.spec.Intrinsics` (TypeError otherwise);
            with a CropBatch leave it out (or pass the batch's own).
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
    kwargs = _backend_options(backend, threads, check_values, grid=grid, dtype=dtype)
    mod = backend_module(backend)
    if isinstance(depth, CropBatch):
        _, (refs, aug, out) = bind_crops("voxelize_depth", depth, args, named, ("refs", "aug", "out"), intrinsics)
        return mod.voxelize_batch(depth, refs, aug, out, **kwargs)
    return mod.voxelize_depth(depth, *args, **named, **kwargs, intrinsics=_camera(intrinsics))


def _camera(intrinsics):
    """The camera of the array spelling: MSRA's when not given."""
    return MSRA_INTRINSICS if intrinsics is None else intrinsics


def voxelize_points(points, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID, dtype=np.uint8,
                    backend: str = "cpp", threads: int | None = None, check_values: bool = True):
    """Ragged batch of 3D point clouds -> occupancy grids ``(N, 1, G, G, G)``, augmentation fused in.

    For data that already are points in mm in camera coordinates (Open3D clouds, ITOP, other
    sensors): the transform of :mod:`fastv2c.spec` from step 1 on, with no camera or pixels. Per
    point, in float32 and in exactly this order (no fused multiply-add)::

        w_k = ((A_k0 * x + A_k1 * y) + A_k2 * z) + b_k      # A, b = fastv2c.spec.affine_maps(refs, aug, grid)

    and voxel ``floor(w)`` is occupied when ``0 <= floor(w) < G`` on every axis; points outside
    the grid are dropped. Every back end gives the same grids bit for bit, and
    ``voxelize_points(depth_to_points(crop, box), ...)`` equals :func:`voxelize_depth` of the crop.

    Args:
        points: ``(P, 3)`` float32 ``(x, y, z)`` in mm (x right, y up, z away from the camera, as
            :func:`fastv2c.voxel.reference.depth_to_points` gives them), the N clouds concatenated.
            float64 is accepted and rounded to float32 once (to nearest), before any arithmetic; a
            float64 value beyond the float32 range is an error. Every point counts: there is no
            "no data" value (drop invalid points before the call). NaN and inf are errors naming the
            cloud and point.
        offsets: ``(N + 1,)`` integers, cloud ``i`` is ``points[offsets[i]:offsets[i + 1]]``: from 0
            to P, non-decreasing; equal neighbours are an empty cloud, which gives an empty grid.
        refs: ``(N, 3)`` reference points in mm (centre of each cube), e.g. the mean of the cloud
            (:func:`fastv2c.voxel.reference.reference_point` refines it as for depth crops).
        aug: ``(N, 5)`` rows ``(scale, theta_rad, tx, ty, tz)`` (see
            :func:`fastv2c.spec.augmentation_params`), or ``None`` for identity.
        out: optional ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` uint8/float32 array (or tensor for
            ``"warp"``), zeroed and filled in place and returned; reuse it across batches.
        grid: cube size, grid side and margin, a :class:`~fastv2c.spec.VoxelGrid` (TypeError otherwise).
        dtype: dtype of a newly allocated ``out``.
        backend: ``"numpy"``, ``"cpp"`` or ``"warp"`` (torch tensors on any one device, CUDA or CPU).
        threads: CPU threads for ``"cpp"`` (default: all cores, at most
            :data:`fastv2c.checks.MAX_THREADS`); results never depend on it.
        check_values: ``"warp"`` only: check offsets and point values (syncs a GPU); ``False`` under
            CUDA graph capture (the other back ends always check).

    Returns:
        ``out``, with voxel ``out[n, 0, iz, iy, ix] = 1`` where a point of cloud n lands; a new one
        when ``None``: a NumPy array, or for ``"warp"`` with tensor ``points`` a tensor on its device.
        An empty batch (``offsets = [0]``, N = 0) gives ``(0, 1, G, G, G)``.

    Raises:
        TypeError for a points dtype other than float32/float64, a missing ``refs``, a ``grid`` that
        is not a :class:`~fastv2c.spec.VoxelGrid`, or a bad ``out`` dtype; ValueError for a wrong
        shape (points not ``(P, 3)``, refs not ``(N, 3)``, aug not ``(N, 5)``, ``out``), offsets that
        do not start at 0, fall, or do not end at P, and for NaN or inf points (naming cloud and point).

    Example::

        pts = np.concatenate([cloud_a, cloud_b]).astype(np.float32)       # (P, 3) mm
        offsets = np.array([0, len(cloud_a), len(pts)])
        refs = np.stack([cloud_a.mean(0), cloud_b.mean(0)])
        grids = fastv2c.voxelize_points(pts, offsets, refs)                 # (2, 1, 88, 88, 88) uint8
    """
    kwargs = _backend_options(backend, threads, check_values, grid=grid, dtype=dtype)
    return backend_module(backend).voxelize_points(points, offsets, refs, aug, out, **kwargs)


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


def reference_points(depth, *args, intrinsics: Intrinsics | None = None, cube_mm: float = DEFAULT_GRID.cube_mm,
                     backend: str = "cpp", threads: int | None = None, **named):
    """Centre-of-mass reference point of every crop (docs/design.md §3), ``(N, 3)`` float64 mm.

    ``reference_points(crops)`` with a :class:`fastv2c.CropBatch`, or ``reference_points(depth, boxes,
    offsets, intrinsics=...)`` with its arrays (as for :func:`voxelize_depth`; the same bits).
    A NumPy array (for ``"warp"`` with a tensor batch, a tensor on its device); ``(0, 3)`` for N = 0.
    Raises ``ValueError`` naming the frame when a crop has no valid depth pixel, and for ``cube_mm``
    not a positive finite number.
    """
    mod = backend_module(backend)
    kwargs = dict(cube_mm=cube_mm, **_thread_options(backend, threads))
    if isinstance(depth, CropBatch):
        bind_crops("reference_points", depth, args, named, (), intrinsics)
        return mod.reference_points_batch(depth, **kwargs)
    return mod.reference_points(depth, *args, **named, **kwargs, intrinsics=_camera(intrinsics))


def occupied_indices(depth, *args, grid: VoxelGrid = DEFAULT_GRID, intrinsics: Intrinsics | None = None,
                     backend: str = "cpp", threads: int | None = None, **named):
    """Compact grids: per frame the sorted unique int32 linear voxel indices, plus int64 offsets ``(N + 1,)``.

    ``occupied_indices(crops, refs, aug=None)`` with a :class:`fastv2c.CropBatch`, or
    ``occupied_indices(depth, boxes, offsets, refs, aug=None, intrinsics=...)`` with its arrays (as
    for :func:`voxelize_depth`; the same bits).
    About 4 bytes per occupied voxel instead of ``G**3`` bytes a frame: the form to ship to a GPU
    (expand there with :func:`fastv2c.voxel.compact.scatter_occupancy`) or to disk. NumPy arrays
    (for ``"warp"`` with a tensor batch, tensors on its device); an empty batch gives no indices
    and offsets ``[0]``.
    """
    mod = backend_module(backend)
    kwargs = dict(grid=grid, **_thread_options(backend, threads))
    if isinstance(depth, CropBatch):
        _, (refs, aug) = bind_crops("occupied_indices", depth, args, named, ("refs", "aug"), intrinsics)
        return mod.occupied_indices_batch(depth, refs, aug, **kwargs)
    return mod.occupied_indices(depth, *args, **named, **kwargs, intrinsics=_camera(intrinsics))


def near_tile_counts(grids, tile: int = 2, *, reach: int = 1, backend: str | None = None,
                     threads: int | None = None) -> np.ndarray:
    """``(N,)`` int64: per occupancy grid of ``grids`` ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` (uint8 or
    float32, nonzero = occupied), the ``tile``-sided tiles near the hand that FastV2CNet's gather block
    computes (:func:`fastv2c.nn.gather.tiles_needed` of each frame, counted on the host). ``reach``:
    how many pooled outputs from an occupied one a tile may start (1 for the gather block; 3, with
    ``tile`` twice the front's, for :class:`fastv2c.nn.gather_front.GatherFront`'s tiles).

    A loader worker counts its batch so the training step can size the block's fixed tile capacity
    without asking the device. ``backend``: ``"cpp"`` or ``"numpy"`` (the reference); default
    :func:`default_backend`. ``G`` must be even and ``tile`` a positive divisor of ``G / 2``.
    """
    backend = backend or default_backend()
    if backend not in ("cpp", "numpy"):
        raise ValueError(f"near_tile_counts runs on backend 'cpp' or 'numpy', got {backend!r}")
    grids = check.as_array("grids", grids)
    if grids.dtype not in (np.uint8, np.float32):
        raise TypeError(f"grids must be uint8 or float32, got {grids.dtype}")
    if grids.ndim not in (4, 5) or (grids.ndim == 5 and grids.shape[1] != 1) \
            or len(set(grids.shape[-3:])) != 1 or grids.shape[-1] < 2 or grids.shape[-1] % 2:
        raise ValueError(f"grids must have shape (N, 1, G, G, G) or (N, G, G, G) with G even, got {grids.shape}")
    tile = check.check_tile(tile, grids.shape[-1])
    reach = _checked_reach(reach)
    options = _thread_options(backend, threads)
    return backend_module(backend).near_tile_counts(grids, tile, reach=reach, **options)


def _checked_reach(reach) -> int:
    if isinstance(reach, bool) or not isinstance(reach, (int, np.integer)) or reach < 0:
        raise ValueError(f"reach must be a non-negative integer, got {reach!r}")
    return int(reach)


def near_tile_counts_compact(indices, index_offsets, grid: int, tile: int = 2, *, reach: int = 1,
                             backend: str | None = None, threads: int | None = None) -> np.ndarray:
    """:func:`near_tile_counts` of compact grids of side ``grid``: frame i's occupied voxels are the
    linear indices ``(iz*G + iy)*G + ix`` in ``indices[index_offsets[i]:index_offsets[i + 1]]`` (the
    form :func:`occupied_indices` gives). ``backend="numpy"`` expands them and counts the dense grids."""
    backend = backend or default_backend()
    if backend not in ("cpp", "numpy"):
        raise ValueError(f"near_tile_counts_compact runs on backend 'cpp' or 'numpy', got {backend!r}")
    if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or grid < 2 or grid % 2:
        raise ValueError(f"grid must be an even side of at least 2, got {grid!r}")
    tile = check.check_tile(tile, grid)
    reach = _checked_reach(reach)
    options = _thread_options(backend, threads)
    if backend == "numpy":
        from fastv2c.voxel.compact import expand_indices
        return near_tile_counts(expand_indices(indices, index_offsets, int(grid)), tile, reach=reach, backend="numpy")
    from fastv2c.voxel.compact import checked_compact
    idx, off = checked_compact(indices, index_offsets, int(grid))
    return backend_module("cpp").near_tile_counts_compact(idx, off, int(grid), tile, reach=reach, **options)
