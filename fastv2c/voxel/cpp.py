"""The C++ back end: validates in Python (:mod:`fastv2c.checks`), then calls ``fastv2c.voxel._core``.

Same functions and signatures as :mod:`fastv2c.voxel.reference`, plus ``threads=`` (default: all
cores; results never depend on it) and the batched :func:`segment_hands`. Depth values
(NaN, inf, negative, and in crops beyond :data:`fastv2c.spec.MAX_DEPTH_MM`) are checked inside
the native loops, which report the first bad pixel; the error is :func:`fastv2c.checks.depth_error`.
"""

from __future__ import annotations

import functools

import numpy as np

from fastv2c.voxel import _core
from fastv2c import checks as check
from fastv2c.crops import CropBatch
from fastv2c.voxel.reference import points_to_pixels  # per-point and tiny: the NumPy version is the one
from fastv2c.spec import DEFAULT_GRID, MSRA_INTRINSICS, Intrinsics, VoxelGrid, affine_maps, pack_affine

__all__ = ["voxelize_depth", "voxelize_batch", "voxelize_points", "reference_points", "reference_points_batch",
           "occupied_indices", "occupied_indices_batch", "depth_to_points", "segment_hand", "segment_hands",
           "points_to_pixels"]


def _camera(intrinsics: Intrinsics) -> tuple[float, float, float, float]:
    return tuple(float(c) for c in intrinsics.pixel_constants())


def _raise_bad(name: str, bad, per_frame: bool = True, crop: bool = True) -> None:
    """Turn the native kernel's ``(frame, pixel, value)`` report into :func:`fastv2c.checks.depth_error`."""
    if bad is None:
        return
    frame, pixel, value = bad
    where = f"frame {frame}, pixel {pixel}" if per_frame else f"flat index {pixel}"
    raise check.depth_error(name, value, where, crop=crop)


def _affine(refs: np.ndarray, aug: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    A, b = affine_maps(refs, aug, grid)
    return pack_affine(A, b)


@functools.lru_cache(maxsize=16)
def _camera_of(intrinsics: Intrinsics) -> tuple[float, float, float, float]:
    return _camera(intrinsics)


def _fast_voxelize(depth, boxes, offsets, refs, aug, out, grid, intrinsics, dtype, threads):
    """The common call (NumPy arrays already of the right dtypes and shapes) in one native call that
    makes every structural check of the slow path itself; ``None`` when it does not apply, so that
    the Python checks run and raise their one wording of the error. The maps are built natively;
    their float64 cos/sin stay NumPy's (a libm's ``std::cos`` may differ in the last bit)."""
    if type(grid) is not VoxelGrid or type(intrinsics) is not Intrinsics:
        return None
    if threads is None:
        threads = check.check_threads(None)
    elif type(threads) is not int or not 1 <= threads <= check.MAX_THREADS:
        return None
    if out is None:
        try:
            dtype = np.dtype(dtype)
        except TypeError:
            return None
        if type(boxes) is not np.ndarray or boxes.ndim != 2 or dtype not in check.OUT_DTYPES:
            return None
        g = grid.grid
        out = np.zeros((boxes.shape[0], 1, g, g, g), dtype=dtype)
    elif type(out) is not np.ndarray:
        return None
    if aug is None:
        cos = sin = None
    elif type(aug) is np.ndarray and aug.dtype == np.float64 and aug.ndim == 2 and aug.shape[1] == 5:
        theta = aug[:, 1]
        with np.errstate(invalid="ignore"):  # inf is refused by the checks: no warning first
            cos, sin = np.cos(theta), np.sin(theta)
    else:
        return None
    bad = _core.voxelize_checked(depth, boxes, offsets, refs, aug, cos, sin, out, grid.grid, float(grid.cube_mm),
                                 _camera_of(intrinsics), intrinsics.width, intrinsics.height, threads)
    if bad is False:
        return None
    if bad is not None:
        _raise_bad("depth", bad)
    return out


def voxelize_depth(depth, boxes, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID,
                   intrinsics: Intrinsics = MSRA_INTRINSICS, dtype=np.uint8, threads: int | None = None) -> np.ndarray:
    """Ragged batch of depth crops -> occupancy grids, fused in one native pass per frame.

    Args: as :func:`fastv2c.voxel.voxelize_depth`. ``depth`` ``(P,)`` float32/uint16, ``boxes``
    ``(N, 4)``, ``offsets`` ``(N + 1,)``, ``refs`` ``(N, 3)`` mm, ``aug`` ``(N, 5)`` or ``None``;
    ``out`` ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` uint8/float32, C-contiguous.

    Returns:
        ``out`` (a new ``(N, 1, G, G, G)`` array of ``dtype`` when ``None``), each frame zeroed then filled.

    The array spelling of :func:`voxelize_batch`: arrays that are already what the checks would
    return are checked in the one native call, the others become a :class:`~fastv2c.crops.CropBatch`.
    """
    done = _fast_voxelize(depth, boxes, offsets, refs, aug, out, grid, intrinsics, dtype, threads)
    if done is not None:
        return done
    return _voxelize_checked(CropBatch(depth, boxes, offsets, intrinsics), refs, aug, out, grid, dtype, threads)


def voxelize_batch(crops: CropBatch, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID, dtype=np.uint8,
                   threads: int | None = None) -> np.ndarray:
    """:func:`voxelize_depth` of a checked :class:`~fastv2c.crops.CropBatch` (its camera the batch's)."""
    crops = crops.numpy()
    done = _fast_voxelize(crops.depth, crops.boxes, crops.offsets, refs, aug, out, grid, crops.intrinsics, dtype,
                          threads)
    if done is not None:
        return done
    return _voxelize_checked(crops, refs, aug, out, grid, dtype, threads)


def _voxelize_checked(crops: CropBatch, refs, aug, out, grid, dtype, threads) -> np.ndarray:
    """The slow path: refs, aug, out and threads checked (and converted) in Python, the crops as built."""
    n = len(crops)
    refs, aug = check.check_refs(refs, n), check.check_aug(aug, n)
    out = check.check_out(out, n, grid, dtype)
    threads = check.check_threads(threads)
    bad = _core.voxelize(crops.depth, crops.boxes, crops.offsets, _affine(refs, aug, grid), out, grid.grid,
                         _camera(crops.intrinsics), threads)
    _raise_bad("depth", bad)
    return out


def voxelize_points(points, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID, dtype=np.uint8,
                    threads: int | None = None) -> np.ndarray:
    """Ragged batch of point clouds -> occupancy grids, one native pass per cloud (the depth path's scatter).

    Args: as :func:`fastv2c.voxel.voxelize_points`: ``points`` ``(P, 3)`` float32 mm (float64 rounded
    to float32 once), ``offsets`` ``(N + 1,)``, ``refs`` ``(N, 3)``, ``aug`` ``(N, 5)`` or ``None``.
    NaN and inf coordinates are found in the native loop, which reports the first such point.

    Returns:
        ``out`` (a new ``(N, 1, G, G, G)`` array of ``dtype`` when ``None``), each grid zeroed then filled.
    """
    points, offsets, refs, aug = check.check_point_batch(points, offsets, refs, aug)
    out = check.check_out(out, offsets.shape[0] - 1, grid, dtype)
    threads = check.check_threads(threads)
    bad = _core.voxelize_points(points, offsets, _affine(refs, aug, grid), out, grid.grid, threads)
    if bad is not None:
        cloud, point, _ = bad
        flat = int(offsets[cloud]) + int(point)
        raise check.point_error("points", points[flat], check.point_location(flat, offsets))
    return out


def occupied_indices(depth, boxes, offsets, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID,
                     intrinsics: Intrinsics = MSRA_INTRINSICS, threads: int | None = None):
    """Compact grids: per frame the sorted unique int32 linear indices ``(iz*G + iy)*G + ix``.

    Returns:
        ``(indices, index_offsets)``: ``(K,)`` int32 and ``(N + 1,)`` int64; frame i's voxels are
        ``indices[index_offsets[i]:index_offsets[i + 1]]``.
    """
    check.check_grid(grid)
    return occupied_indices_batch(CropBatch(depth, boxes, offsets, intrinsics), refs, aug, grid=grid, threads=threads)


def occupied_indices_batch(crops: CropBatch, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID,
                           threads: int | None = None):
    """:func:`occupied_indices` of a checked :class:`~fastv2c.crops.CropBatch`."""
    check.check_grid(grid)
    crops = crops.numpy()
    n = len(crops)
    refs, aug = check.check_refs(refs, n), check.check_aug(aug, n)
    threads = check.check_threads(threads)
    indices, index_offsets, bad = _core.occupied_indices(crops.depth, crops.boxes, crops.offsets,
                                                         _affine(refs, aug, grid), grid.grid,
                                                         _camera(crops.intrinsics), threads)
    _raise_bad("depth", bad)
    return indices, index_offsets


def reference_points(depth, boxes, offsets, *, intrinsics: Intrinsics = MSRA_INTRINSICS,
                     cube_mm: float = DEFAULT_GRID.cube_mm, threads: int | None = None) -> np.ndarray:
    """Centre-of-mass reference point of every crop (docs/design.md §3), ``(N, 3)`` float64 mm (the array
    spelling of :func:`reference_points_batch`): arrays that are already what the checks would return
    are checked in the native call, the others become a :class:`~fastv2c.crops.CropBatch`."""
    done = _fast_reference_points(depth, boxes, offsets, intrinsics, cube_mm, threads)
    if done is not None:
        return done
    return reference_points_batch(CropBatch(depth, boxes, offsets, intrinsics), cube_mm=cube_mm, threads=threads)


def _fast_reference_points(depth, boxes, offsets, intrinsics, cube_mm, threads):
    """The common call (a segmentation's arrays: the one-frame path's, every frame) without the Python
    checks: the native call checks the offsets against the boxes and every depth value; the boxes'
    image bounds are checked here. ``None`` when anything is off, so that the checked path raises its
    one wording of the error."""
    if not (type(depth) is np.ndarray and depth.ndim == 1 and depth.dtype in (np.float32, np.uint16)
            and depth.flags.c_contiguous and type(boxes) is np.ndarray and boxes.dtype == np.int64
            and boxes.ndim == 2 and boxes.shape[1] == 4 and boxes.shape[0] > 0 and boxes.flags.c_contiguous
            and type(offsets) is np.ndarray and offsets.dtype == np.int64 and offsets.shape == (boxes.shape[0] + 1,)
            and offsets.flags.c_contiguous and type(intrinsics) is Intrinsics and type(cube_mm) is float
            and 0.0 < cube_mm < np.inf and type(threads) is int and 1 <= threads <= check.MAX_THREADS):
        return None
    if not check.boxes_inside(boxes, intrinsics):
        return None
    try:
        refs, bad, empty = _core.reference_points(depth, boxes, offsets, _camera(intrinsics), cube_mm, threads)
    except ValueError:
        return None
    if bad is not None or empty >= 0:
        return None
    return refs


def reference_points_batch(crops: CropBatch, *, cube_mm: float = DEFAULT_GRID.cube_mm,
                           threads: int | None = None) -> np.ndarray:
    """:func:`reference_points` of a checked :class:`~fastv2c.crops.CropBatch`."""
    crops = crops.numpy()
    cube_mm = check.check_cube(cube_mm)
    threads = check.check_threads(threads)
    refs, bad, empty = _core.reference_points(crops.depth, crops.boxes, crops.offsets, _camera(crops.intrinsics),
                                              cube_mm, threads)
    _raise_bad("depth", bad)
    if empty >= 0:
        raise ValueError(f"reference_points: frame {empty} has no valid (non-zero) depth pixels")
    return refs


def depth_to_points(crop, box, intrinsics: Intrinsics = MSRA_INTRINSICS) -> np.ndarray:
    """World points (mm, float32, ``(M, 3)``) of a crop's non-zero pixels (a NumPy one-off, as the reference)."""
    from fastv2c.voxel.reference import depth_to_points as ref
    return ref(crop, box, intrinsics)


def segment_hands(images, cube_mm: float = DEFAULT_GRID.cube_mm, threads: int | None = None, *,
                  name: str = "images"):
    """Segment the hand in each of N full depth images (docs/design.md §3), natively and in parallel.

    Args:
        images: ``(N, H, W)`` float32 or uint16 depth in mm (0 = no data; beyond
            :data:`fastv2c.spec.MAX_DEPTH_MM` is far background, also no data).
        cube_mm: depth band kept behind the nearest valid pixel.
        name: what errors call ``images`` (a caller that takes them under another name passes its own).

    Returns:
        ``(depth, boxes, offsets)``: the crops as a ragged batch ready for :func:`voxelize_depth`
        (``(P,)`` of the images' dtype, ``(N, 4)`` int64 half-open boxes, ``(N + 1,)`` int64).

    Raises:
        ValueError naming the image and pixel of a NaN, inf or negative depth, or the image with no valid pixel.
    """
    images = check.check_depth(name, images)
    if images.ndim != 3:
        raise ValueError(f"{name} must have shape (N, H, W), got {images.shape}")
    if images.shape[1] == 0 or images.shape[2] == 0:
        raise ValueError(f"{name} must have a positive height and width, got shape {images.shape}")
    cube_mm = check.check_cube(cube_mm)
    threads = check.check_threads(threads)
    flat, boxes, offsets, bad, empty = _core.segment_hands(images, cube_mm, threads)
    if bad is not None:
        frame, pixel, value = bad
        where = f"frame {frame}, pixel {pixel} (row {pixel // images.shape[2]}, column {pixel % images.shape[2]})"
        raise check.depth_error(name, value, where, crop=False)
    if empty >= 0:
        raise ValueError(f"segment_hands: image {empty} has no valid (non-zero) depth pixels ({name}[{empty}]): "
                         f"{check.NO_VALID_PIXEL}")
    return flat, boxes, offsets


def segment_hand(image, cube_mm: float = DEFAULT_GRID.cube_mm):
    """Full ``(H, W)`` depth image -> ``(crop, box)`` of the hand, identical to the reference."""
    image = check.check_depth("image", image)
    if image.ndim != 2:
        raise ValueError(f"image must be a 2-D depth image (H, W), got shape {image.shape}")
    if image.size == 0:
        raise ValueError(f"image must have a positive height and width, got shape {image.shape}")
    cube_mm = check.check_cube(cube_mm)
    flat, boxes, _, bad, empty = _core.segment_hands(image[None], cube_mm, 1)
    _raise_bad("image", bad, per_frame=False, crop=False)
    if empty >= 0:
        raise ValueError(f"segment_hand: the image has no valid (non-zero) depth pixels: {check.NO_VALID_PIXEL}")
    left, top, right, bottom = (int(x) for x in boxes[0])
    return flat.reshape(bottom - top, right - left), boxes[0].copy()


def near_tile_counts(grids, tile: int = 2, threads: int | None = None, reach: int = 1) -> np.ndarray:
    """:func:`fastv2c.voxel.reference.near_tile_counts` natively (``grids`` uint8 or float32)."""
    return _core.near_tile_counts(np.ascontiguousarray(grids), int(tile), int(reach), check.check_threads(threads))


def near_tile_counts_compact(indices, index_offsets, grid: int, tile: int = 2, threads: int | None = None,
                             reach: int = 1) -> np.ndarray:
    """:func:`fastv2c.voxel.near_tile_counts_compact` natively (``indices`` int32, ``index_offsets`` int64)."""
    return _core.near_tile_counts_compact(indices, index_offsets, int(grid), int(tile), int(reach),
                                          check.check_threads(threads))
