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


@wp.kernel
def refine_partial(depth: wp.array(dtype=float), offsets: wp.array(dtype=wp.int32),
                   boxes: wp.array2d(dtype=wp.int32), chunk_offsets: wp.array(dtype=wp.int32),
                   cam: wp.vec4, frames: int, chunk: int, half: wp.float64, first: int,
                   refs: wp.array(dtype=wp.vec3d), done: wp.array(dtype=wp.int32),
                   part_sum: wp.array(dtype=wp.vec3d), part_count: wp.array(dtype=wp.int32)):
    """Sum of one chunk of one frame's points (all of them on the ``first`` pass, else those in the cube).

    A thread owns ``chunk`` consecutive pixels of one frame and sums them in order, in float64:
    with :func:`refine_finish` summing the chunks in order, the reduction is fixed, so deterministic.
    """
    t = wp.tid()
    if t >= chunk_offsets[frames]:
        return
    n = find_segment(chunk_offsets, frames, t)
    if done[n] != 0:
        return
    start = offsets[n] + (t - chunk_offsets[n]) * chunk
    stop = wp.min(start + chunk, offsets[n + 1])
    start = wp.max(start, 0)
    stop = wp.min(stop, depth.shape[0])
    left = boxes[n, 0]
    width = wp.max(boxes[n, 2] - left, 1)
    r = refs[n]
    s = wp.vec3d(0.0, 0.0, 0.0)
    c = int(0)
    for i in range(start, stop):
        d = depth[i]
        if d > 0.0 and not wp.isinf(d):
            local = i - offsets[n]
            row = local // width
            p32 = pixel_point(local - row * width, row, left, boxes[n, 1], d, cam)
            p = wp.vec3d(wp.float64(p32[0]), wp.float64(p32[1]), wp.float64(p32[2]))
            q = p - r
            if first != 0 or wp.max(wp.max(wp.abs(q[0]), wp.abs(q[1])), wp.abs(q[2])) <= half:
                s = s + p
                c = c + 1
    part_sum[t] = s
    part_count[t] = c


@wp.kernel
def refine_finish(chunk_offsets: wp.array(dtype=wp.int32), part_sum: wp.array(dtype=wp.vec3d),
                  part_count: wp.array(dtype=wp.int32), first: int, tolerance: wp.float64,
                  refs: wp.array(dtype=wp.vec3d), done: wp.array(dtype=wp.int32),
                  empty: wp.array(dtype=wp.int32)):
    """One thread per frame: the new mean of the in-cube points, and whether the frame has converged."""
    n = wp.tid()
    if done[n] != 0:
        return
    s = wp.vec3d(0.0, 0.0, 0.0)
    c = int(0)
    # Clamped: unchecked GPU offsets may point past the partial sums (never read outside them).
    for k in range(wp.max(chunk_offsets[n], 0), wp.min(chunk_offsets[n + 1], part_sum.shape[0])):
        s = s + part_sum[k]
        c = c + part_count[k]
    if c == 0:
        done[n] = 1
        if first != 0:  # no valid pixel at all: flag it, and leave NaN rather than a plausible point
            wp.atomic_min(empty, 0, n)
            refs[n] = wp.vec3d(wp.float64(wp.nan), wp.float64(wp.nan), wp.float64(wp.nan))
        return
    new = s / wp.float64(c)
    if first == 0 and wp.length(new - refs[n]) < tolerance:
        done[n] = 1
    refs[n] = new
