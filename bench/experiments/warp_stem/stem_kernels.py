"""Warp kernels of the sparse stem (:mod:`sparse_stem`): FastV2CNet's first block (its ``stem``)
``conv3(1->16) -> ReLU -> conv3(16->16) -> ReLU -> maxpool 2`` (BatchNorm folded) in one pass.

Why it can skip most of the grid: the input is an occupancy grid that is almost all zeros. Where a
2x2x2 pooling block has no occupied voxel within two voxels, every value that reaches it is a
bias passed through the layers, so its output is a per-channel constant that depends only on which
grid faces its voxels touch (the convs pad with zeros). Those 27 face patterns are tabulated on the
host; only blocks near the hand compute the convolutions. The result is the same function as the
dense layers, up to float32 rounding (summation order).

Imported only by :func:`sparse_stem.stem_kernels`, after the Warp cache is configured.
"""

from __future__ import annotations

from typing import Any

import warp as wp

# No unrolling in Warp's codegen: the nested tap loops would otherwise inline thousands of copies
# (minutes of compile; nvcc may still unroll). Blocks of 64 threads: a frame has only ~5K blocks
# near the hand, and small thread blocks spread them over every SM.
wp.set_module_options({"enable_backward": False, "max_unroll": 0, "block_dim": 64})

CHANNELS = 16
vec16 = wp.types.vector(length=CHANNELS, dtype=wp.float32)
mat16 = wp.types.matrix(shape=(CHANNELS, CHANNELS), dtype=wp.float32)


@wp.kernel
def coarse_occupancy(x: wp.array4d(dtype=Any), coarse: wp.array4d(dtype=wp.uint8)):
    """``coarse[n, z, y, x]`` = 1 where the input's 2x2x2 block at ``(2z, 2y, 2x)`` holds a nonzero."""
    n, z, y, xx = wp.tid()
    hit = int(0)
    for dz in range(2):
        for dy in range(2):
            for dx in range(2):
                if float(x[n, 2 * z + dz, 2 * y + dy, 2 * xx + dx]) != 0.0:
                    hit = 1
    coarse[n, z, y, xx] = wp.uint8(hit)


@wp.func
def face_class(i: int, g: int) -> int:
    """0 on the low face, 2 on the high face, 1 inside (the table's index along one axis)."""
    if i == 0:
        return 0
    if i == g - 1:
        return 2
    return 1


@wp.func
def tap(z: int, y: int, xx: int, k: int) -> wp.vec3i:
    """The neighbour of ``(z, y, x)`` at tap ``k`` of a 3x3x3 kernel, in Conv3d's ``(kD, kH, kW)`` order."""
    return wp.vec3i(z + k // 9 - 1, y + (k // 3) % 3 - 1, xx + k % 3 - 1)


@wp.func
def inside(q: wp.vec3i, g: int) -> bool:
    return q[0] >= 0 and q[0] < g and q[1] >= 0 and q[1] < g and q[2] >= 0 and q[2] < g


@wp.func
def first_layer(x: wp.array4d(dtype=Any), n: int, z: int, y: int, xx: int, g: int,
                w1: wp.array(dtype=vec16), b1: vec16) -> vec16:
    """ReLU(conv1) at one voxel: 16 channels from its 3x3x3 neighbourhood (zero padding)."""
    s = b1
    for k in range(27):
        q = tap(z, y, xx, k)
        if inside(q, g):
            v = float(x[n, q[0], q[1], q[2]])
            if v != 0.0:
                s = s + v * w1[k]
    return wp.max(s, vec16())


@wp.func
def is_active(coarse: wp.array4d(dtype=wp.uint8), n: int, oz: int, oy: int, ox: int, h: int) -> int:
    """1 if an occupied input voxel lies within two voxels of pooled block ``(oz, oy, ox)``."""
    active = int(0)
    for k in range(27):
        q = tap(oz, oy, ox, k)
        if inside(q, h):
            if coarse[n, q[0], q[1], q[2]] != wp.uint8(0):
                active = 1
    return active


@wp.func
def flat_of(n: int, oz: int, oy: int, ox: int, h: int) -> int:
    """The flat pooled index of ``(n, oz, oy, ox)`` (the inverse of :func:`block_of`)."""
    return ((n * h + oz) * h + oy) * h + ox


@wp.func
def block_of(i: int, h: int) -> wp.vec4i:
    """``(n, oz, oy, ox)`` of flat pooled index ``i = ((n * h + oz) * h + oy) * h + ox``."""
    return wp.vec4i(i // (h * h * h), (i // (h * h)) % h, (i // h) % h, i % h)


@wp.func
def background(table: wp.array(dtype=vec16), oz: int, oy: int, ox: int, g: int) -> vec16:
    """The pooled output of an empty block: the max of its eight voxels' face-class constants."""
    best = vec16()  # every output is a ReLU (>= 0), so 0 is a safe start for the max
    for bz in range(2):
        cz = face_class(2 * oz + bz, g)
        for by in range(2):
            cy = face_class(2 * oy + by, g)
            for bx in range(2):
                best = wp.max(best, table[(cz * 3 + cy) * 3 + face_class(2 * ox + bx, g)])
    return best


@wp.func
def second_layer(x: wp.array4d(dtype=Any), n: int, z: int, y: int, xx: int, g: int,
                 w1: wp.array(dtype=vec16), b1: vec16, w2: wp.array(dtype=mat16), b2: vec16) -> vec16:
    """ReLU(conv2(ReLU(conv1))) at one voxel, float32, taps in a fixed order (zero padding)."""
    acc = b2
    for k in range(27):
        p = tap(z, y, xx, k)
        if inside(p, g):
            acc = acc + w2[k] * first_layer(x, n, p[0], p[1], p[2], g, w1, b1)
    return wp.max(acc, vec16())


@wp.func
def computed(x: wp.array4d(dtype=Any), n: int, oz: int, oy: int, ox: int, g: int,
             w1: wp.array(dtype=vec16), b1: vec16, w2: wp.array(dtype=mat16), b2: vec16) -> vec16:
    """The pooled output of a block near the hand: both convolutions in float32, then the max."""
    best = vec16()
    for bz in range(2):
        for by in range(2):
            for bx in range(2):
                best = wp.max(best, second_layer(x, n, 2 * oz + bz, 2 * oy + by, 2 * ox + bx, g, w1, b1, w2, b2))
    return best


@wp.func
def fill_if_empty(coarse: wp.array4d(dtype=wp.uint8), table: wp.array(dtype=vec16), g: int,
                  out: wp.array(dtype=vec16), n: int, oz: int, oy: int, ox: int) -> int:
    """Writes an empty block's constant and returns -1; for a block near the hand, its flat index."""
    h = g // 2
    i = flat_of(n, oz, oy, ox, h)
    if is_active(coarse, n, oz, oy, ox, h) == 0:
        out[i] = background(table, oz, oy, ox, g)
        return -1
    return i


@wp.kernel
def stem_forward(x: wp.array4d(dtype=Any), coarse: wp.array4d(dtype=wp.uint8),
                 w1: wp.array(dtype=vec16), b1: vec16, w2: wp.array(dtype=mat16), b2: vec16,
                 table: wp.array(dtype=vec16), g: int, out: wp.array(dtype=vec16)):
    """One thread per pooled voxel ``(n, oz, oy, ox)``; ``out`` is ``(N * (G/2)^3)`` vec16, i.e.
    ``(N, G/2, G/2, G/2, 16)`` channels-last float32. Threads near the hand and empty ones share warps."""
    n, oz, oy, ox = wp.tid()
    i = fill_if_empty(coarse, table, g, out, n, oz, oy, ox)
    if i >= 0:
        out[i] = computed(x, n, oz, oy, ox, g, w1, b1, w2, b2)


@wp.kernel
def stem_split(coarse: wp.array4d(dtype=wp.uint8), table: wp.array(dtype=vec16), g: int,
               out: wp.array(dtype=vec16), count: wp.array(dtype=wp.int32), work: wp.array(dtype=wp.int32)):
    """Empty blocks get their constant; blocks near the hand are appended to ``work`` (any order)."""
    n, oz, oy, ox = wp.tid()
    i = fill_if_empty(coarse, table, g, out, n, oz, oy, ox)
    if i >= 0:
        out[i] = vec16()  # the start of stem_voxels' max (every value is a ReLU, >= 0); stem_work overwrites
        work[wp.atomic_add(count, 0, 1)] = i


@wp.kernel
def stem_work(x: wp.array4d(dtype=Any), w1: wp.array(dtype=vec16), b1: vec16, w2: wp.array(dtype=mat16),
              b2: vec16, g: int, count: wp.array(dtype=wp.int32), work: wp.array(dtype=wp.int32),
              out: wp.array(dtype=vec16)):
    """The blocks near the hand, packed into full warps; launched over the worst case, extra threads exit."""
    t = wp.tid()
    if t >= count[0]:
        return
    i = work[t]
    b = block_of(i, g // 2)
    out[i] = computed(x, b[0], b[1], b[2], b[3], g, w1, b1, w2, b2)


@wp.kernel
def stem_voxels(x: wp.array4d(dtype=Any), w1: wp.array(dtype=vec16), b1: vec16, w2: wp.array(dtype=mat16),
                b2: vec16, g: int, count: wp.array(dtype=wp.int32), work: wp.array(dtype=wp.int32),
                out: wp.array(dtype=wp.float32)):
    """Eight threads per listed block, one per voxel, pooled by an atomic max (order-free, so exact).

    ``out`` is the flat float32 view of the vec16 output, which stem_split zeroed for listed blocks.
    """
    t = wp.tid()
    slot = t // 8
    if slot >= count[0]:
        return
    i = work[slot]
    v8 = t % 8
    b = block_of(i, g // 2)
    v = second_layer(x, b[0], 2 * b[1] + v8 // 4, 2 * b[2] + (v8 // 2) % 2, 2 * b[3] + v8 % 2, g, w1, b1, w2, b2)
    for c in range(16):
        wp.atomic_max(out, i * 16 + c, v[c])
