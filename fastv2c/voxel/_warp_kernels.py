"""NVIDIA Warp kernels of the voxel transform (:mod:`fastv2c.spec`); launched from :mod:`fastv2c.voxel.warp`.

Importing this module imports Warp, so only :func:`fastv2c.voxel.warp.kernels` imports it, after the
kernel cache is configured. All kernels live in this one module so Warp compiles them once
(one module hash) per device and cache folder.

Conventions shared by the kernels:

* ``cam`` is ``vec4(cx, cy, ifx, ify)`` in float32 (:meth:`Intrinsics.pixel_constants`).
* ``affine`` is ``(N, 12)`` float32 rows ``A00 A01 A02 b0 A10 ... b2`` (:func:`spec.pack_affine`).
* ``bad`` is a one-element int32 array preset to ``BAD_NONE``; a kernel that meets an invalid
  depth (NaN, inf, negative, beyond :data:`fastv2c.spec.MAX_DEPTH_MM`) lowers it to that pixel's
  flat index with an integer ``atomic_min`` (deterministic: the lowest bad index wins).
* Every kernel stays inside its arrays even when boxes or offsets are inconsistent (the
  host checks them unless the caller opts out), so bad input never becomes a wild write.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from fastv2c.spec import MAX_DEPTH_MM

# No gradients are ever needed: skipping the adjoints shortens the first compile. fuse_fp=False
# turns off multiply-add contraction (clang -ffp-contract=off, NVRTC --fmad=false), which the spec
# forbids: with it the kernels can agree with the NumPy reference bit for bit.
wp.set_module_options({"enable_backward": False, "fuse_fp": False})

BAD_NONE = 2147483647
MAX_DEPTH = wp.constant(float(MAX_DEPTH_MM))


@wp.func
def find_segment(offsets: wp.array(dtype=wp.int32), count: int, i: int) -> int:
    """Largest ``f`` in ``[0, count)`` with ``offsets[f] <= i`` (binary search over ``count + 1`` offsets)."""
    lo = int(0)
    hi = count
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if offsets[mid] <= i:
            lo = mid
        else:
            hi = mid
    return lo


@wp.func
def depth_is_bad(d: float) -> bool:
    """NaN, inf, negative (not -0) or beyond ``MAX_DEPTH``: NaN fails both comparisons, +inf the second."""
    return not (d >= 0.0 and d <= MAX_DEPTH)


@wp.func
def pixel_point(col: int, row: int, left: int, top: int, d: float, cam: wp.vec4) -> wp.vec3:
    """The spec's float32 projection ``x = ((u - cx) * ifx) * d``, ``y = ((cy - v) * ify) * d``, ``z = d``."""
    u = float(col + left)
    v = float(row + top)
    x = ((u - cam[0]) * cam[2]) * d
    y = ((cam[1] - v) * cam[3]) * d
    return wp.vec3(x, y, d)


@wp.func
def voxel_of(affine: wp.array2d(dtype=float), n: int, p: wp.vec3, grid: int) -> int:
    """Linear index ``((n*G + iz)*G + iy)*G + ix`` of the voxel ``p`` falls into, or -1 outside the grid."""
    g = float(grid)
    wx = wp.floor(((affine[n, 0] * p[0] + affine[n, 1] * p[1]) + affine[n, 2] * p[2]) + affine[n, 3])
    wy = wp.floor(((affine[n, 4] * p[0] + affine[n, 5] * p[1]) + affine[n, 6] * p[2]) + affine[n, 7])
    wz = wp.floor(((affine[n, 8] * p[0] + affine[n, 9] * p[1]) + affine[n, 10] * p[2]) + affine[n, 11])
    # Compare as floats first: a far-away point must not overflow the int conversion. Written as
    # "not inside" so a NaN coordinate (every comparison false) is outside too, never int(NaN).
    if not (wx >= 0.0 and wx < g and wy >= 0.0 and wy < g and wz >= 0.0 and wz < g):
        return -1
    return ((n * grid + int(wz)) * grid + int(wy)) * grid + int(wx)


@wp.kernel
def voxelize_ragged(depth: wp.array(dtype=float), offsets: wp.array(dtype=wp.int32),
                    boxes: wp.array2d(dtype=wp.int32), affine: wp.array2d(dtype=float), cam: wp.vec4,
                    frames: int, grid: int, one: Any, out: wp.array(dtype=Any), bad: wp.array(dtype=wp.int32)):
    """One thread per pixel of the flat ragged depth; ``out`` is the flat ``N * G**3`` grid."""
    i = wp.tid()
    d = depth[i]
    if depth_is_bad(d):
        wp.atomic_min(bad, 0, i)
        return
    if d == 0.0:
        return
    n = find_segment(offsets, frames, i)
    left = boxes[n, 0]
    width = boxes[n, 2] - left
    if width <= 0:
        return
    local = i - offsets[n]
    row = local // width
    idx = voxel_of(affine, n, pixel_point(local - row * width, row, left, boxes[n, 1], d, cam), grid)
    if idx >= 0:
        out[idx] = one


@wp.kernel
def voxelize_padded(depth: wp.array3d(dtype=float), boxes: wp.array2d(dtype=wp.int32),
                    affine: wp.array2d(dtype=float), cam: wp.vec4, grid: int, one: Any,
                    out: wp.array(dtype=Any), bad: wp.array(dtype=wp.int32)):
    """Launch ``(N, H, W)``; crop ``n`` is ``depth[n, :h_n, :w_n]``, the rest is padding and ignored."""
    n, row, col = wp.tid()
    left = boxes[n, 0]
    top = boxes[n, 1]
    if col >= boxes[n, 2] - left or row >= boxes[n, 3] - top:
        return
    d = depth[n, row, col]
    if depth_is_bad(d):
        wp.atomic_min(bad, 0, (n * depth.shape[1] + row) * depth.shape[2] + col)
        return
    if d == 0.0:
        return
    idx = voxel_of(affine, n, pixel_point(col, row, left, top, d, cam), grid)
    if idx >= 0:
        out[idx] = one


@wp.kernel
def voxelize_points_ragged(points: wp.array(dtype=wp.vec3), offsets: wp.array(dtype=wp.int32),
                           affine: wp.array2d(dtype=float), clouds: int, grid: int, one: Any,
                           out: wp.array(dtype=Any), bad: wp.array(dtype=wp.int32)):
    """One thread per point of the ragged clouds (``(x, y, z)`` mm); ``out`` is the flat ``N * G**3`` grid.
    A NaN or infinite coordinate lowers ``bad`` to the point's row."""
    i = wp.tid()
    p = points[i]
    if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])):
        wp.atomic_min(bad, 0, i)
        return
    if clouds <= 0:  # unchecked offsets [0] with points: no cloud to write into
        return
    idx = voxel_of(affine, find_segment(offsets, clouds, i), p, grid)
    if idx >= 0:
        out[idx] = one


#: Output element type -> the concrete overloads (declared up front so the module compiles once).
#: int16 carries the bits of bfloat16, written through a view (bf16 1.0 = 0x3F80, exact).
RAGGED = {}
PADDED = {}
POINTS = {}
for _dtype in (wp.uint8, wp.float32, wp.int16):
    RAGGED[_dtype] = wp.overload(voxelize_ragged, {"one": _dtype, "out": wp.array(dtype=_dtype)})
    PADDED[_dtype] = wp.overload(voxelize_padded, {"one": _dtype, "out": wp.array(dtype=_dtype)})
    POINTS[_dtype] = wp.overload(voxelize_points_ragged, {"one": _dtype, "out": wp.array(dtype=_dtype)})


@wp.kernel
def scan_depth(depth: wp.array(dtype=float), bad: wp.array(dtype=wp.int32)):
    """Value check alone (for the reference-point path, which reads each pixel many times)."""
    i = wp.tid()
    if depth_is_bad(depth[i]):
        wp.atomic_min(bad, 0, i)


@wp.func
def add_pixel(s: wp.vec3d, c: int, d: float, local: int, width: int, left: int, top: int, cam: wp.vec4,
              r: wp.vec3d, half: wp.float64, everything: bool):
    """``(s, c)`` with the pixel ``local`` of depth ``d`` added when it is a point (in the cube, unless
    ``everything``)."""
    if d > 0.0 and not wp.isinf(d):
        row = local // width
        p32 = pixel_point(local - row * width, row, left, top, d, cam)
        p = wp.vec3d(wp.float64(p32[0]), wp.float64(p32[1]), wp.float64(p32[2]))
        q = p - r
        if everything or wp.max(wp.max(wp.abs(q[0]), wp.abs(q[1])), wp.abs(q[2])) <= half:
            return s + p, c + 1
    return s, c


@wp.func
def frame_sums(depth: wp.array(dtype=float), start: int, stop: int, left: int, top: int, width: int,
               cam: wp.vec4, r: wp.vec3d, half: wp.float64, everything: bool, lane: int):
    """One lane's float64 sum and count of a frame's points (pixels ``start + lane``, then every
    ``block_dim`` on, added in that order): all of them when ``everything``, else those within
    ``half`` of ``r`` per axis. Four pixels are loaded before any is added, so their loads overlap."""
    s = wp.vec3d(0.0, 0.0, 0.0)
    c = int(0)
    step = wp.block_dim()
    i = start + lane
    while i + 3 * step < stop:
        d0 = depth[i]
        d1 = depth[i + step]
        d2 = depth[i + 2 * step]
        d3 = depth[i + 3 * step]
        s, c = add_pixel(s, c, d0, i - start, width, left, top, cam, r, half, everything)
        s, c = add_pixel(s, c, d1, i + step - start, width, left, top, cam, r, half, everything)
        s, c = add_pixel(s, c, d2, i + 2 * step - start, width, left, top, cam, r, half, everything)
        s, c = add_pixel(s, c, d3, i + 3 * step - start, width, left, top, cam, r, half, everything)
        i = i + 4 * step
    while i < stop:
        s, c = add_pixel(s, c, depth[i], i - start, width, left, top, cam, r, half, everything)
        i = i + step
    return s, c


@wp.kernel
def refine_frames(depth: wp.array(dtype=float), offsets: wp.array(dtype=wp.int32),
                  boxes: wp.array2d(dtype=wp.int32), cam: wp.vec4, half: wp.float64, tolerance: wp.float64,
                  iterations: int, refs: wp.array(dtype=wp.vec3d), empty: wp.array(dtype=wp.int32)):
    """One block per frame (``launch_tiled``): the centre of mass refined in the cube, in one launch.

    Each lane sums its strided pixels in order and the block adds the lanes with ``tile_sum``, so the
    reduction is fixed (deterministic; on the CPU, one lane: raster order, as the C++ core sums).
    Every lane computes the same mean from the block's sums, so all take the same branches.
    """
    n, lane = wp.tid()
    start = wp.max(offsets[n], 0)
    stop = wp.min(offsets[n + 1], depth.shape[0])  # unchecked offsets never read outside depth
    left = boxes[n, 0]
    width = wp.max(boxes[n, 2] - left, 1)
    r = wp.vec3d(0.0, 0.0, 0.0)
    for step in range(iterations + 1):
        s, c = frame_sums(depth, start, stop, left, boxes[n, 1], width, cam, r, half, step == 0, lane)
        sx = wp.tile_sum(wp.tile(s[0]))
        sy = wp.tile_sum(wp.tile(s[1]))
        sz = wp.tile_sum(wp.tile(s[2]))
        count = wp.tile_sum(wp.tile(c))[0]
        if count == 0:
            if step == 0:  # no valid pixel at all: flag it, and leave NaN rather than a plausible point
                nan = wp.float64(wp.nan)
                r = wp.vec3d(nan, nan, nan)
                if lane == 0:
                    wp.atomic_min(empty, 0, n)
            break
        new = wp.vec3d(sx[0], sy[0], sz[0]) / wp.float64(count)
        moved = wp.length(new - r)
        r = new
        if step > 0 and moved < tolerance:
            break
    if lane == 0:
        refs[n] = r
