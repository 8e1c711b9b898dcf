"""Pure NumPy reference of every kernel: the oracle the tests compare all back ends with.

Written for clarity, not speed, and following :mod:`fastv2c.spec` to the letter: the
per-pixel arithmetic is float32 in the spec's order (NumPy never fuses multiply-add),
the per-frame maps come from :func:`fastv2c.spec.affine_maps`.
"""

from __future__ import annotations

import numpy as np

from fastv2c import checks as check
from fastv2c.crops import CropBatch
from fastv2c.spec import (DEFAULT_GRID, MAX_DEPTH_MM, MSRA_INTRINSICS, REFINE_ITERATIONS, REFINE_TOLERANCE_MM,
                          Intrinsics, VoxelGrid, affine_maps, linear_index)


def depth_to_points(crop: np.ndarray, box, intrinsics: Intrinsics = MSRA_INTRINSICS) -> np.ndarray:
    """World points (mm, float32, ``(M, 3)``) of the non-zero pixels of one crop, row-major order.

    ``crop`` is ``(bottom - top, right - left)`` depth in mm; ``box`` is ``(left, top, right, bottom)``.
    """
    crop = check.check_depth("crop", crop)
    left, top, right, bottom = (int(x) for x in check.check_boxes(np.asarray(box).reshape(1, 4), 1, intrinsics)[0])
    if crop.shape != (bottom - top, right - left):
        raise ValueError(f"crop must have shape {(bottom - top, right - left)} for box {box}, got {crop.shape}")
    check.check_depth_values("crop", crop)
    return _crop_points(crop, (left, top, right, bottom), intrinsics)


def _crop_points(crop: np.ndarray, box, intrinsics: Intrinsics) -> np.ndarray:
    """:func:`depth_to_points` of a crop of a checked batch (its shape, box and values checked already)."""
    left, top = int(box[0]), int(box[1])
    rows, cols = np.nonzero(crop)
    d = crop[rows, cols].astype(np.float32)
    cx, cy, ifx, ify = intrinsics.pixel_constants()
    u = (cols + left).astype(np.float32)
    v = (rows + top).astype(np.float32)
    x = ((u - cx) * ifx) * d
    y = ((cy - v) * ify) * d
    return np.stack([x, y, d], axis=1).astype(np.float32)


def points_to_pixels(points: np.ndarray, intrinsics: Intrinsics = MSRA_INTRINSICS) -> np.ndarray:
    """``(M, 3)`` world points -> ``(M, 3)`` float64 ``(u, v, depth)``, the inverse projection."""
    p = check.as_array("points", points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {p.shape}")
    check.check_finite("points", p)
    if np.any(p[:, 2] <= 0):
        raise ValueError("points must lie in front of the camera (z > 0)")
    u = p[:, 0] * intrinsics.fx / p[:, 2] + intrinsics.cx
    v = intrinsics.cy - p[:, 1] * intrinsics.fy / p[:, 2]
    return np.stack([u, v, p[:, 2]], axis=1)


def pixels_to_points(uvd: np.ndarray, intrinsics: Intrinsics = MSRA_INTRINSICS) -> np.ndarray:
    """``(M, 3)`` float64 ``(u, v, depth)`` -> ``(M, 3)`` float64 world points, the inverse of
    :func:`points_to_pixels` (the spec's back-projection, in float64: for labels, not voxels)."""
    a = check.as_array("uvd", uvd, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"uvd must have shape (M, 3), got {a.shape}")
    check.check_finite("uvd", a)
    x = (a[:, 0] - intrinsics.cx) * a[:, 2] / intrinsics.fx
    y = (intrinsics.cy - a[:, 1]) * a[:, 2] / intrinsics.fy
    return np.stack([x, y, a[:, 2]], axis=1)


def reference_point(points: np.ndarray, cube_mm: float = DEFAULT_GRID.cube_mm) -> np.ndarray:
    """Centre of mass refined in a cube (docs/design.md §3), float64 ``(3,)``.

    ``r0`` = mean of all points; then up to 10 times ``r`` = mean of the points with
    ``max|p - r| <= cube_mm / 2``, stopping once ``r`` moves less than 0.01 mm.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        raise ValueError("reference_point: the frame has no valid (non-zero) depth pixels")
    check.check_finite("points", p)
    half = check.check_cube(cube_mm) / 2.0
    r = p.mean(axis=0)
    for _ in range(REFINE_ITERATIONS):
        inside = np.max(np.abs(p - r), axis=1) <= half
        if not np.any(inside):
            break
        new = p[inside].mean(axis=0)
        moved = float(np.linalg.norm(new - r))
        r = new
        if moved < REFINE_TOLERANCE_MM:
            break
    return r


def frames(depth: np.ndarray, boxes: np.ndarray, offsets: np.ndarray):
    """Yield ``(index, crop2d, box)`` of a ragged batch."""
    for i, (left, top, right, bottom) in enumerate(boxes):
        yield i, depth[offsets[i]:offsets[i + 1]].reshape(bottom - top, right - left), boxes[i]


def reference_points(depth, boxes, offsets, intrinsics: Intrinsics = MSRA_INTRINSICS,
                     cube_mm: float = DEFAULT_GRID.cube_mm) -> np.ndarray:
    """:func:`reference_point` of every frame of a ragged batch, ``(N, 3)`` float64 (``(0, 3)`` for N = 0).

    The array spelling of :func:`reference_points_batch` (the arrays become one :class:`~fastv2c.crops.CropBatch`).
    Raises ValueError for a bad argument or depth value, and naming the frame that has no valid pixel.
    """
    return reference_points_batch(CropBatch(depth, boxes, offsets, intrinsics), cube_mm=cube_mm)


def reference_points_batch(crops: CropBatch, *, cube_mm: float = DEFAULT_GRID.cube_mm) -> np.ndarray:
    """:func:`reference_point` of every crop of a checked :class:`~fastv2c.crops.CropBatch`, ``(N, 3)`` float64."""
    crops = crops.numpy()
    depth, boxes, offsets, intrinsics = crops.depth, crops.boxes, crops.offsets, crops.intrinsics
    cube_mm = check.check_cube(cube_mm)
    check.check_depth_values("depth", depth, offsets)
    out = np.empty((boxes.shape[0], 3), dtype=np.float64)
    for i, crop, box in frames(depth, boxes, offsets):
        pts = _crop_points(crop, box, intrinsics)
        if pts.shape[0] == 0:
            raise ValueError(f"reference_points: frame {i} has no valid (non-zero) depth pixels")
        out[i] = reference_point(pts, cube_mm)
    return out


def _label_8connected(mask: np.ndarray) -> np.ndarray:
    """Connected components (8-neighbourhood) by union-find; labels in raster order of first pixel."""
    h, w = mask.shape
    parent = np.arange(h * w)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    ys, xs = np.nonzero(mask)
    for y, x in zip(ys.tolist(), xs.tolist()):
        here = y * w + x
        for dy, dx in ((-1, -1), (-1, 0), (-1, 1), (0, -1)):
            yy, xx = y + dy, x + dx
            if 0 <= yy < h and 0 <= xx < w and mask[yy, xx]:
                ra, rb = find(here), find(yy * w + xx)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    labels = np.zeros((h, w), dtype=np.int64)
    roots = {}
    for y, x in zip(ys.tolist(), xs.tolist()):
        root = find(y * w + x)
        labels[y, x] = roots.setdefault(root, len(roots) + 1)
    return labels


def segment_hand(image: np.ndarray, cube_mm: float = DEFAULT_GRID.cube_mm):
    """Full depth image -> ``(crop, box)`` of the hand (docs/design.md §3).

    Keeps pixels with ``d0 <= d <= d0 + cube_mm`` (``d0`` the nearest valid depth), then the
    largest 8-connected component (ties: the one whose first pixel comes first in raster
    order); ``box`` is its tight half-open bounding box and ``crop`` zeroes everything else.
    A depth beyond :data:`~fastv2c.spec.MAX_DEPTH_MM` is far background: no data, like 0.
    Raises ValueError for NaN, inf or negative depths and for an image with no valid pixel.
    """
    image = check.check_depth("image", image)
    if image.ndim != 2:
        raise ValueError(f"image must be a 2-D depth image (H, W), got shape {image.shape}")
    cube_mm = check.check_cube(cube_mm)
    check.check_frame_values("image", image)
    valid = (image > 0) & (image <= MAX_DEPTH_MM)
    if not np.any(valid):
        raise ValueError(f"segment_hand: the image has no valid (non-zero) depth pixels: {check.NO_VALID_PIXEL}")
    d0 = image[valid].min()
    mask = valid & (image >= d0) & (image.astype(np.float64) <= float(d0) + cube_mm)
    labels = _label_8connected(mask)
    counts = np.bincount(labels.reshape(-1))
    counts[0] = 0
    keep = labels == int(np.argmax(counts))
    rows, cols = np.nonzero(keep)
    top, bottom, left, right = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    crop = np.where(keep, image, 0)[top:bottom, left:right].astype(image.dtype)
    return crop, np.array([left, top, right, bottom], dtype=np.int64)


def map_points(points: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Continuous grid coordinates ``w`` (float32 ``(M, 3)``) of world points ``(M, 3)`` mm under one
    frame's float32 map: the spec's ``w_k = ((A_k0 * x + A_k1 * y) + A_k2 * z) + b_k`` in float32 and
    in that order, the one NumPy copy of it (depth crops and point clouds both come here)."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    A = np.asarray(A, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # a far point's w may overflow: inf or NaN, outside the grid
        return np.stack([((A[k, 0] * x + A[k, 1] * y) + A[k, 2] * z) + b[k] for k in range(3)], axis=1)


def grid_coordinates(crop: np.ndarray, box, A: np.ndarray, b: np.ndarray,
                     intrinsics: Intrinsics = MSRA_INTRINSICS) -> np.ndarray:
    """Continuous grid coordinates ``w`` (float32 ``(M, 3)``) of a crop's pixels under the float32 map."""
    return map_points(depth_to_points(crop, box, intrinsics), A, b)


def occupied_linear(w: np.ndarray, grid: int) -> np.ndarray:
    """Sorted unique linear indices of the voxels that grid coordinates ``w`` fall into."""
    f = np.floor(w)
    inside = np.all((f >= 0) & (f < grid), axis=1)
    i = f[inside].astype(np.int64)
    return np.unique(linear_index(i[:, 0], i[:, 1], i[:, 2], grid))


def voxelize_depth(depth, boxes, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID,
                   intrinsics: Intrinsics = MSRA_INTRINSICS, dtype=np.uint8) -> np.ndarray:
    """Ragged batch of depth crops -> occupancy grids ``(N, 1, G, G, G)`` (the reference back end).

    Arguments and errors as :func:`fastv2c.voxel.voxelize_depth`; returns ``out`` (new when ``None``).
    The array spelling of :func:`voxelize_batch`.
    """
    return voxelize_batch(CropBatch(depth, boxes, offsets, intrinsics), refs, aug, out, grid=grid, dtype=dtype)


def voxelize_batch(crops: CropBatch, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID,
                   dtype=np.uint8) -> np.ndarray:
    """:func:`voxelize_depth` of a checked :class:`~fastv2c.crops.CropBatch` (its camera the batch's)."""
    crops = crops.numpy()
    n = len(crops)
    refs, aug = check.check_refs(refs, n), check.check_aug(aug, n)
    out = check.check_out(out, n, grid, dtype)
    check.check_depth_values("depth", crops.depth, crops.offsets)
    A, b = affine_maps(refs, aug, grid)
    flat = out.reshape(n, grid.voxels)  # not -1: an empty batch has no size to infer
    flat[...] = 0
    for i, crop, box in frames(crops.depth, crops.boxes, crops.offsets):
        flat[i, occupied_linear(map_points(_crop_points(crop, box, crops.intrinsics), A[i], b[i]), grid.grid)] = 1
    return out


def voxelize_points(points, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID,
                    dtype=np.uint8) -> np.ndarray:
    """Ragged batch of point clouds (mm, camera coordinates) -> occupancy grids ``(N, 1, G, G, G)``
    (the reference back end): spec step 1 on, per point :func:`map_points` then :func:`occupied_linear`.

    Arguments and errors as :func:`fastv2c.voxel.voxelize_points`; returns ``out`` (new when ``None``).
    """
    points, offsets, refs, aug = check.check_point_batch(points, offsets, refs, aug)
    n = offsets.shape[0] - 1
    out = check.check_out(out, n, grid, dtype)
    check.check_point_values("points", points, offsets)
    A, b = affine_maps(refs, aug, grid)
    flat = out.reshape(n, grid.voxels)  # not -1: an empty batch has no size to infer
    flat[...] = 0
    for i in range(n):
        flat[i, occupied_linear(map_points(points[offsets[i]:offsets[i + 1]], A[i], b[i]), grid.grid)] = 1
    return out


def occupied_indices(depth, boxes, offsets, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID,
                     intrinsics: Intrinsics = MSRA_INTRINSICS) -> tuple[np.ndarray, np.ndarray]:
    """Compact grids: per frame the sorted unique int32 linear indices, ragged, with int64 offsets
    (the array spelling of :func:`occupied_indices_batch`)."""
    check.check_grid(grid)
    return occupied_indices_batch(CropBatch(depth, boxes, offsets, intrinsics), refs, aug, grid=grid)


def occupied_indices_batch(crops: CropBatch, refs, aug=None, *,
                           grid: VoxelGrid = DEFAULT_GRID) -> tuple[np.ndarray, np.ndarray]:
    """:func:`occupied_indices` of a checked :class:`~fastv2c.crops.CropBatch`."""
    check.check_grid(grid)
    crops = crops.numpy()
    n = len(crops)
    refs, aug = check.check_refs(refs, n), check.check_aug(aug, n)
    check.check_depth_values("depth", crops.depth, crops.offsets)
    A, b = affine_maps(refs, aug, grid)
    parts = [occupied_linear(map_points(_crop_points(crop, box, crops.intrinsics), A[i], b[i]), grid.grid)
             for i, crop, box in frames(crops.depth, crops.boxes, crops.offsets)]
    index_offsets = np.zeros(len(parts) + 1, dtype=np.int64)
    index_offsets[1:] = np.cumsum([p.size for p in parts])
    indices = np.concatenate(parts).astype(np.int32) if parts else np.zeros(0, np.int32)
    return indices, index_offsets


def joints_to_target(joints, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID) -> np.ndarray:
    """World joints ``(N, J, 3)`` mm -> normalised targets ``y = (w - G/2) / (G/2)``, float64.

    Uses the same float32-rounded map as the voxels, evaluated in float64, so a joint's
    target points into the voxel its depth point would occupy.
    """
    check.check_grid(grid)
    joints, refs, aug = check.check_joint_batch("joints", joints, refs, aug)
    A, b = affine_maps(refs, aug, grid)
    w = np.einsum("nij,nkj->nki", A.astype(np.float64), joints) + b.astype(np.float64)[:, None, :]
    half = grid.grid / 2.0
    return (w - half) / half


def target_to_joints(target, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID) -> np.ndarray:
    """Exact inverse of :func:`joints_to_target`: normalised ``(N, J, 3)`` -> world mm, float64."""
    check.check_grid(grid)
    y, refs, aug = check.check_joint_batch("target", target, refs, aug)
    A, b = affine_maps(refs, aug, grid)
    half = grid.grid / 2.0
    w = y * half + half - b.astype(np.float64)[:, None, :]
    return np.einsum("nij,nkj->nki", np.linalg.inv(A.astype(np.float64)), w)


def near_tile_counts(grids, tile: int = 2, reach: int = 1) -> np.ndarray:
    """``(N,)`` int64: per grid of ``(N, 1, G, G, G)`` (or ``(N, G, G, G)``), the ``tile``-sided tiles of
    the first block's pooled outputs (``G/2`` a side) that hold an output with an occupied voxel in its
    ``(2 reach + 1)^3`` pooled neighbourhood (clipped to the grid): the definition, written plainly.
    ``reach`` 1: the first block's tiles; 3 with ``2 t``-sided tiles: the gather front's ``t``-sided ones."""
    g = np.asarray(grids)
    g = g.reshape(g.shape[0], *g.shape[-3:]) != 0
    n, s = g.shape[0], g.shape[-1] // 2
    near = dilate(g.reshape(n, s, 2, s, 2, s, 2).any(axis=(2, 4, 6)), reach)  # Chebyshev distance reach
    t = s // tile
    return near.reshape(n, t, tile, t, tile, t, tile).any(axis=(2, 4, 6)).reshape(n, -1).sum(axis=1).astype(np.int64)


def dilate(mask: np.ndarray, steps: int = 1) -> np.ndarray:
    """``mask`` (bool ``(..., D, H, W)``) grown by ``steps`` voxels in every direction of its last three
    axes (a 3x3x3 cube each step)."""
    out = mask.copy()
    for _ in range(steps):
        for axis in (-3, -2, -1):
            grown = out.copy()
            lo = [slice(None)] * out.ndim
            hi = [slice(None)] * out.ndim
            lo[axis], hi[axis] = slice(1, None), slice(None, -1)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
            out = grown
    return out
