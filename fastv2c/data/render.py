"""Depth images of a posed hand by analytic ray casting, vectorised over pixels in NumPy.

Camera rays pass through pixel centres: ``d = ((u - cx) / fx, (cy - v) / fy, 1)``, so the ray
parameter ``t`` of a hit IS its depth z (mm). Each primitive (tapered capsule = convex hull
of two spheres; ellipsoid; background plane) is intersected only over the pixels of its own
projected bounding box and the depth image keeps the nearest hit. Sensor effects (noise,
whole millimetres, dropped pixels on steep silhouettes) are applied by :func:`sensor_effects`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fastv2c.spec import MSRA_INTRINSICS, Intrinsics
from fastv2c.data.hand_model import Capsule, Ellipsoid, HandGeometry


@dataclass
class RayGrid:
    """Ray directions of a rectangle of pixels ``[left, right) x [top, bottom)``."""

    left: int
    top: int
    stride: int
    X: np.ndarray   # (h, w) float64 (u - cx) / fx
    Y: np.ndarray   # (h, w) float64 (cy - v) / fy
    DD: np.ndarray  # (h, w) d . d

    @staticmethod
    def for_box(box, intrinsics: Intrinsics = MSRA_INTRINSICS, stride: int = 1) -> "RayGrid":
        """Rays of every ``stride``-th pixel of ``box`` (``stride > 1``: a coarse preview)."""
        left, top, right, bottom = (int(x) for x in box)
        u = (np.arange(left, right, stride, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
        v = (intrinsics.cy - np.arange(top, bottom, stride, dtype=np.float64)) / intrinsics.fy
        X, Y = np.meshgrid(u, v)
        return RayGrid(left, top, int(stride), X, Y, X * X + Y * Y + 1.0)

    def sub(self, box) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray, np.ndarray]:
        """Slices of pixel ``box`` (clipped to this grid) and the ray arrays there."""
        l, t, r, b = box
        h, w = self.X.shape
        s = self.stride
        sl = (slice(max(-(-(t - self.top) // s), 0), min(-(-(b - self.top) // s), h)),
              slice(max(-(-(l - self.left) // s), 0), min(-(-(r - self.left) // s), w)))
        return sl, self.X[sl], self.Y[sl], self.DD[sl]


def project_boxes(lo: np.ndarray, hi: np.ndarray, intrinsics: Intrinsics = MSRA_INTRINSICS) -> np.ndarray:
    """Conservative pixel boxes ``(P, 4)`` int64 ``(left, top, right, bottom)`` (unclipped) of the
    3D boxes ``[lo, hi]`` ``(P, 3)`` in front of the camera (z > 0)."""
    lo = np.asarray(lo, dtype=np.float64).reshape(-1, 3)
    hi = np.asarray(hi, dtype=np.float64).reshape(-1, 3)
    zs = np.stack([lo[:, 2], hi[:, 2]], axis=1)[:, None, :]  # (P, 1, 2)
    us = intrinsics.cx + intrinsics.fx * np.stack([lo[:, 0], hi[:, 0]], axis=1)[:, :, None] / zs
    vs = intrinsics.cy - intrinsics.fy * np.stack([lo[:, 1], hi[:, 1]], axis=1)[:, :, None] / zs
    us, vs = us.reshape(-1, 4), vs.reshape(-1, 4)
    return np.stack([np.floor(us.min(1) - 0.5), np.floor(vs.min(1) - 0.5),
                     np.ceil(us.max(1) + 0.5) + 1, np.ceil(vs.max(1) + 0.5) + 1], axis=1).astype(np.int64)


def primitive_bounds(geom: HandGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned 3D boxes ``lo, hi`` ``(P, 3)`` of the primitives: capsules first, then ellipsoids."""
    lo, hi = [], []
    for c in geom.capsules:
        a, b = c.a, c.b
        if c.cut is not None:  # only the first ``cut`` mm along the axis can be hit
            L = np.linalg.norm(b - a)
            b = a + min(1.0, (c.cut + c.ra) / max(L, 1e-9)) * (b - a)
        r = max(c.ra, c.rb)
        lo.append(np.minimum(a, b) - r)
        hi.append(np.maximum(a, b) + r)
    for e in geom.ellipsoids:
        half = np.abs(e.R) @ e.s  # extent of the box around the rotated ellipsoid
        lo.append(e.c - half)
        hi.append(e.c + half)
    return np.array(lo).reshape(-1, 3), np.array(hi).reshape(-1, 3)


def _sphere_hit(X, Y, DD, c: np.ndarray, r: float) -> np.ndarray:
    """Nearest positive ``t`` of rays ``t d`` into the sphere (centre ``c``, radius ``r``); inf on a miss."""
    cd = c[0] * X + c[1] * Y + c[2]  # c . d
    disc = cd * cd - DD * (c @ c - r * r)
    t = (cd - np.sqrt(np.maximum(disc, 0.0))) / DD
    t[(disc < 0) | (t <= 0)] = np.inf
    return t


def capsule_hit(X, Y, DD, c: Capsule) -> np.ndarray:
    """Nearest ``t`` on the tapered capsule (two end spheres + the cone tangent to both); inf on a miss.

    Cone: with axis ``e`` from ``a`` to ``b`` (length L) and ``sin(phi) = (ra - rb) / L``, a point at
    axial height ``h`` and distance ``rho`` from the axis is on it when
    ``rho cos(phi) + h sin(phi) = ra``, for ``ra sin(phi) <= h <= L + rb sin(phi)``. A ray enters
    the hull through a sphere or the cone (the flat caps lie inside the spheres), so the
    nearest hit is the minimum of the three.
    """
    axis = c.b - c.a
    L = float(np.linalg.norm(axis))
    e = axis / L
    sphi = (c.ra - c.rb) / L
    c2 = 1.0 - sphi * sphi
    w = -c.a  # ray origin (camera) minus a
    we = float(w @ e)
    k = c.ra - we * sphi
    de = e[0] * X + e[1] * Y + e[2]
    wd = w[0] * X + w[1] * Y + w[2]
    m = de * sphi
    A = c2 * (DD - de * de) - m * m
    B = c2 * (wd - we * de) + k * m
    C = c2 * (w @ w - we * we) - k * k
    disc = B * B - A * C
    hit = disc >= 0
    sq = np.sqrt(np.where(hit, disc, 0.0))
    h_lo, h_hi = c.ra * sphi, L + c.rb * sphi
    with np.errstate(divide="ignore", invalid="ignore"):
        best = np.full(X.shape, np.inf)
        for t in ((-B - sq) / A, (-B + sq) / A):
            h = we + t * de
            ok = hit & (t > 0) & (h >= h_lo) & (h <= h_hi) & (t < best)
            best[ok] = t[ok]
    best = np.minimum(best, _sphere_hit(X, Y, DD, c.a, c.ra))
    best = np.minimum(best, _sphere_hit(X, Y, DD, c.b, c.rb))
    if c.cut is not None:
        # A segmented crop keeps the visible surface up to the cut and nothing behind it.
        with np.errstate(invalid="ignore"):
            best[we + best * de > c.cut] = np.inf
    return best


def ellipsoid_hit(X, Y, DD, e: Ellipsoid) -> np.ndarray:
    """Nearest ``t`` on the ellipsoid; inf on a miss (the ray is mapped to a unit-sphere problem)."""
    M = e.R.T / e.s[:, None]  # world -> unit-sphere coordinates (directions)
    o = -(M @ e.c)
    d0 = M[0, 0] * X + M[0, 1] * Y + M[0, 2]
    d1 = M[1, 0] * X + M[1, 1] * Y + M[1, 2]
    d2 = M[2, 0] * X + M[2, 1] * Y + M[2, 2]
    a = d0 * d0 + d1 * d1 + d2 * d2
    b = o[0] * d0 + o[1] * d1 + o[2] * d2
    disc = b * b - a * (o @ o - 1.0)
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def primitive_boxes(geom: HandGeometry, intrinsics: Intrinsics = MSRA_INTRINSICS):
    """``[(kind, primitive, pixel box)]`` for every primitive (boxes unclipped)."""
    boxes = project_boxes(*primitive_bounds(geom), intrinsics)
    prims = [("capsule", c) for c in geom.capsules] + [("ellipsoid", e) for e in geom.ellipsoids]
    return [(kind, prim, tuple(int(x) for x in box)) for (kind, prim), box in zip(prims, boxes)]


def union_box(boxes, intrinsics: Intrinsics = MSRA_INTRINSICS) -> tuple[int, int, int, int]:
    """Union of pixel boxes, clipped to the image."""
    b = np.array(boxes).reshape(-1, 4)
    return (max(int(b[:, 0].min()), 0), max(int(b[:, 1].min()), 0),
            min(int(b[:, 2].max()), intrinsics.width), min(int(b[:, 3].max()), intrinsics.height))


def render_depth(geom: HandGeometry, box, intrinsics: Intrinsics = MSRA_INTRINSICS,
                 prims=None, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (float64 mm, inf = no hit) of ``geom`` (camera frame) over pixel ``box``.

    Returns ``(depth (h, w), label (h, w) int16)``; ``label`` is the index of the nearest
    primitive in ``prims`` order (-1 where nothing is hit). ``stride`` > 1 casts only every
    ``stride``-th ray in each direction.
    """
    rays = RayGrid.for_box(box, intrinsics, stride)
    depth = np.full(rays.X.shape, np.inf)
    label = np.full(rays.X.shape, -1, dtype=np.int16)
    prims = primitive_boxes(geom, intrinsics) if prims is None else prims
    with np.errstate(divide="ignore", invalid="ignore"):
        for i, (kind, prim, pbox) in enumerate(prims):
            sl, X, Y, DD = rays.sub(pbox)
            if X.size == 0:
                continue
            t = capsule_hit(X, Y, DD, prim) if kind == "capsule" else ellipsoid_hit(X, Y, DD, prim)
            nearer = t < depth[sl]
            depth[sl][nearer] = t[nearer]
            label[sl][nearer] = i
    return depth, label


#: Farthest depth the sensor reports (mm); beyond it a pixel has no data.
MAX_RANGE_MM = 1500.0


def plane_depth(box, normal, offset: float, intrinsics: Intrinsics = MSRA_INTRINSICS,
                max_range: float = MAX_RANGE_MM) -> np.ndarray:
    """Depth of the plane ``normal . p = offset`` over ``box``; inf where the ray misses it or
    meets it beyond ``max_range`` mm."""
    rays = RayGrid.for_box(box, intrinsics)
    nd = normal[0] * rays.X + normal[1] * rays.Y + normal[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = offset / nd
    return np.where(np.isfinite(t) & (t > 0) & (t <= max_range), t, np.inf)


def sensor_effects(depth: np.ndarray, rng: np.random.Generator, intrinsics: Intrinsics = MSRA_INTRINSICS,
                   noise_mm: float = 0.7, noise_ref_mm: float = 320.0, steep_start_deg: float = 75.0, steep_full_deg: float = 88.0,
                   drop_steep: float = 0.7, drop_edge: float = 0.3, slope_noise: float = 0.5) -> np.ndarray:
    """Exact depth (inf = nothing) -> what a depth sensor reports: float32 whole mm, 0 = no data.

    Adds Gaussian noise (``noise_mm`` at ``noise_ref_mm``, growing with depth squared as a
    structured-light sensor's does, and by ``slope_noise`` per unit of surface slope), rounds to whole millimetres and drops pixels where the
    surface turns away from the camera (slope angle from ``steep_start_deg`` up to
    ``steep_full_deg``, with up to ``drop_steep`` probability) and, with ``drop_edge``
    probability, pixels on the silhouette.
    """
    valid = np.isfinite(depth)
    d = np.where(valid, depth, 0.0)
    # Largest depth step to a valid 4-neighbour, per mm of pixel footprint, gives the slope.
    step = np.zeros_like(d)
    edge = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        diff = np.diff(d, axis=axis)
        both = np.logical_and(np.delete(valid, -1, axis=axis), np.delete(valid, 0, axis=axis))
        one = np.logical_xor(np.delete(valid, -1, axis=axis), np.delete(valid, 0, axis=axis))
        mag = np.where(both, np.abs(diff), 0.0)
        pad_lo = [(0, 0), (0, 0)]
        pad_hi = [(0, 0), (0, 0)]
        pad_lo[axis] = (1, 0)
        pad_hi[axis] = (0, 1)
        step = np.maximum(step, np.maximum(np.pad(mag, pad_lo), np.pad(mag, pad_hi)))
        edge |= np.pad(one, pad_lo) | np.pad(one, pad_hi)
    footprint = np.maximum(d, 1.0) / intrinsics.fx
    angle = np.degrees(np.arctan(step / footprint))
    p_drop = drop_steep * np.clip((angle - steep_start_deg) / (steep_full_deg - steep_start_deg), 0.0, 1.0)
    p_drop = np.maximum(p_drop, np.where(edge, drop_edge, 0.0))
    keep = valid & (rng.random(d.shape) >= p_drop)
    # Noise grows with depth squared (structured light) and on surfaces seen at a grazing angle.
    slope = np.minimum(step / footprint, 4.0)
    sigma = noise_mm * np.square(d / noise_ref_mm) * (1.0 + slope_noise * slope)
    noisy = np.round(d + sigma * rng.standard_normal(d.shape))
    return np.where(keep & (noisy > 0), noisy, 0.0).astype(np.float32)
