"""Depth images of a posed hand by analytic ray casting, vectorised over pixels in NumPy.

Camera rays pass through pixel centres: ``d = ((u - cx) / fx, (cy - v) / fy, 1)``, so the ray
parameter ``t`` of a hit IS its depth z (mm). Each primitive (tapered capsule = convex hull
of two spheres; ellipsoid; background plane) is intersected only over the pixels of its own
projected bounding box and the depth image keeps the nearest hit. Sensor effects (noise,
whole millimetres, lost and mixed pixels at edges, holes) are applied by :func:`sensor_effects`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from fastv2c.spec import MSRA_INTRINSICS, Intrinsics
from fastv2c.synth.hand_model import Capsule, Ellipsoid, HandGeometry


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
        if stride == 1 and 0 <= left <= right <= intrinsics.width and 0 <= top <= bottom <= intrinsics.height:
            # Inside the image: views of the whole image's rays (the same values, computed once).
            X, Y, DD = _image_rays(intrinsics)
            sl = (slice(top, bottom), slice(left, right))
            return RayGrid(left, top, 1, X[sl], Y[sl], DD[sl])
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


@functools.lru_cache(maxsize=8)
def _image_rays(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``X, Y, DD`` of every pixel of the image (read-only), as :meth:`RayGrid.for_box` computes them."""
    u = (np.arange(0, intrinsics.width, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    v = (intrinsics.cy - np.arange(0, intrinsics.height, dtype=np.float64)) / intrinsics.fy
    X, Y = np.meshgrid(u, v)
    out = (X, Y, X * X + Y * Y + 1.0)
    for a in out:
        a.setflags(write=False)
    return out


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


def _capsule_bounds(c: Capsule) -> tuple[np.ndarray, np.ndarray]:
    r = max(c.ra, c.rb)
    return np.minimum(c.a, c.b) - r, np.maximum(c.a, c.b) + r


def _ellipsoid_bounds(e: Ellipsoid) -> tuple[np.ndarray, np.ndarray]:
    half = np.abs(e.R) @ e.s  # extent of the box around the rotated ellipsoid
    return e.c - half, e.c + half


def primitive_bounds(geom: HandGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned 3D boxes ``lo, hi`` ``(P, 3)`` of the primitives: capsules first, then ellipsoids."""
    bounds = [_capsule_bounds(c) for c in geom.capsules] + [_ellipsoid_bounds(e) for e in geom.ellipsoids]
    return (np.array([lo for lo, _ in bounds]).reshape(-1, 3), np.array([hi for _, hi in bounds]).reshape(-1, 3))


def _sphere_hit(X, Y, DD, c: np.ndarray, r: float) -> np.ndarray:
    """Nearest positive ``t`` of rays ``t d`` into the sphere (centre ``c``, radius ``r``); inf on a miss."""
    cd = c[0] * X + c[1] * Y + c[2]  # c . d
    disc = cd * cd - DD * (c @ c - r * r)
    t = (cd - np.sqrt(np.maximum(disc, 0.0))) / DD
    t[(disc < 0) | (t <= 0)] = np.inf
    return t


def cone_hit(X, Y, DD, c: Capsule) -> np.ndarray:
    """Nearest ``t`` on the cone part of the tapered capsule ``c`` (tangent to both end spheres); inf on a miss.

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
    # The quadratic's coefficients, in place (the same arithmetic as the formulas, fewer temporaries):
    # de = e.d, wd = w.d, m = de sin(phi), A = c2 (d.d - de^2) - m^2, B = c2 (wd - we de) + k m.
    tmp = np.multiply(Y, e[1])
    de = np.multiply(X, e[0])
    de += tmp
    de += e[2]
    wd = np.multiply(X, w[0])
    np.multiply(Y, w[1], out=tmp)
    wd += tmp
    wd += w[2]
    m = de * sphi
    A = np.multiply(de, de)
    np.subtract(DD, A, out=A)
    A *= c2
    np.multiply(m, m, out=tmp)
    A -= tmp
    B = np.multiply(de, we)
    np.subtract(wd, B, out=B)
    B *= c2
    np.multiply(m, k, out=tmp)
    B += tmp
    C = c2 * (w @ w - we * we) - k * k
    disc = np.multiply(B, B)
    np.multiply(A, C, out=tmp)
    disc -= tmp
    best = np.full(X.shape, np.inf)
    hit = np.flatnonzero(disc >= 0)  # the roots only where the ray meets the infinite cone
    if hit.size == 0:
        return best
    A, B, de = A.reshape(-1)[hit], B.reshape(-1)[hit], de.reshape(-1)[hit]
    sq = np.sqrt(disc.reshape(-1)[hit])
    h_lo, h_hi = c.ra * sphi, L + c.rb * sphi
    near = np.full(hit.size, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for t in ((-B - sq) / A, (-B + sq) / A):
            h = we + t * de
            ok = (t > 0) & (h >= h_lo) & (h <= h_hi) & (t < near)
            near[ok] = t[ok]
    best.reshape(-1)[hit] = near
    return best


def capsule_hit(X, Y, DD, c: Capsule) -> np.ndarray:
    """Nearest ``t`` on the tapered capsule (two end spheres + the cone tangent to both); inf on a miss."""
    best = np.minimum(cone_hit(X, Y, DD, c), _sphere_hit(X, Y, DD, c.a, c.ra))
    return np.minimum(best, _sphere_hit(X, Y, DD, c.b, c.rb))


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
    """``[(kind, part, pixel box)]`` (boxes unclipped) of the surfaces the renderer intersects.

    Each capsule is split into its cone (``"cone"``, the Capsule) and its end spheres
    (``"sphere"``, ``(centre, radius)``), each over its own box: a sphere's box is much smaller
    than its capsule's, and a sphere shared by two capsules of a finger is cast once.
    """
    parts, bounds = [], []
    seen = set()
    for c in geom.capsules:
        parts.append(("cone", c))
        bounds.append(_capsule_bounds(c))
        for centre, radius in ((c.a, c.ra), (c.b, c.rb)):
            key = (*centre.tolist(), float(radius))
            if key in seen:
                continue
            seen.add(key)
            parts.append(("sphere", (centre, float(radius))))
            bounds.append((centre - radius, centre + radius))
    for e in geom.ellipsoids:
        parts.append(("ellipsoid", e))
        bounds.append(_ellipsoid_bounds(e))
    boxes = project_boxes(np.array([lo for lo, _ in bounds]).reshape(-1, 3),
                          np.array([hi for _, hi in bounds]).reshape(-1, 3), intrinsics)
    return [(kind, part, tuple(int(x) for x in box)) for (kind, part), box in zip(parts, boxes)]


def _part_hit(kind: str, part, X, Y, DD) -> np.ndarray:
    if kind == "cone":
        return cone_hit(X, Y, DD, part)
    if kind == "sphere":
        return _sphere_hit(X, Y, DD, *part)
    return ellipsoid_hit(X, Y, DD, part)


def union_box(boxes, intrinsics: Intrinsics = MSRA_INTRINSICS) -> tuple[int, int, int, int]:
    """Union of pixel boxes, clipped to the image."""
    b = np.array(boxes).reshape(-1, 4)
    return (max(int(b[:, 0].min()), 0), max(int(b[:, 1].min()), 0),
            min(int(b[:, 2].max()), intrinsics.width), min(int(b[:, 3].max()), intrinsics.height))


def render_depth(geom: HandGeometry, box, intrinsics: Intrinsics = MSRA_INTRINSICS,
                 prims=None, stride: int = 1, labels: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Exact depth (float64 mm, inf = no hit) of ``geom`` (camera frame) over pixel ``box``.

    Returns ``(depth (h, w), label (h, w) int16)``; ``label`` is the index of the nearest
    part in ``prims`` order (:func:`primitive_boxes`; -1 where nothing is hit). ``stride`` > 1 casts only every
    ``stride``-th ray in each direction. ``labels=False`` skips the labels (returns None for them).
    """
    rays = RayGrid.for_box(box, intrinsics, stride)
    depth = np.full(rays.X.shape, np.inf)
    label = np.full(rays.X.shape, -1, dtype=np.int16) if labels else None
    prims = primitive_boxes(geom, intrinsics) if prims is None else prims
    with np.errstate(divide="ignore", invalid="ignore"):
        for i, (kind, prim, pbox) in enumerate(prims):
            sl, X, Y, DD = rays.sub(pbox)
            if X.size == 0:
                continue
            t = _part_hit(kind, prim, X, Y, DD)
            if label is None:
                np.minimum(depth[sl], t, out=depth[sl])
                continue
            nearer = t < depth[sl]
            depth[sl][nearer] = t[nearer]
            label[sl][nearer] = i
    return depth, label


#: Farthest depth the sensor reports (mm); beyond it a pixel has no data.
MAX_RANGE_MM = 1500.0
#: Depth noise (sd, mm) at 320 mm: with it the neighbour-pixel depth steps match docs/design.md §4 (median 1, p90 4 mm).
NOISE_MM = 0.75


def plane_depth(box, normal, offset: float, intrinsics: Intrinsics = MSRA_INTRINSICS,
                max_range: float = MAX_RANGE_MM) -> np.ndarray:
    """Depth of the plane ``normal . p = offset`` over ``box``; inf where the ray misses it or
    meets it beyond ``max_range`` mm."""
    rays = RayGrid.for_box(box, intrinsics)
    nd = normal[0] * rays.X + normal[1] * rays.Y + normal[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = offset / nd
    return np.where(np.isfinite(t) & (t > 0) & (t <= max_range), t, np.inf)


def _neighbour_steps(d: np.ndarray, valid: np.ndarray):
    """Per pixel: the largest depth step to a valid 4-neighbour, that neighbour's depth, and
    whether any 4-neighbour has no return (the pixel lies on a silhouette against nothing)."""
    h, w = d.shape
    step = np.zeros_like(d)
    other = d.copy()
    edge = np.zeros(d.shape, dtype=bool)
    # Beyond the image border is not "nothing": pad with the border pixels themselves.
    pd = np.pad(d, 1, mode="edge")
    pv = np.pad(valid, 1, mode="edge")
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nd = pd[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        nv = pv[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        mag = np.where(nv & valid, np.abs(nd - d), 0.0)
        larger = mag > step
        step = np.where(larger, mag, step)
        other = np.where(larger, nd, other)
        edge |= valid & ~nv
    return step, other, edge


def _small_holes(valid: np.ndarray, rng: np.random.Generator, per_kpixel: float) -> np.ndarray:
    """Mask of small discs (radius 1-2.5 pixels), about ``per_kpixel`` per 1,000 valid pixels,
    centred on valid pixels."""
    h, w = valid.shape
    holes = np.zeros(valid.shape, dtype=bool)
    ys, xs = np.nonzero(valid)
    n = min(int(rng.poisson(per_kpixel * ys.size / 1000.0)), ys.size)
    for k in (rng.choice(ys.size, size=n, replace=False) if n else ()):
        r = rng.uniform(1.0, 2.5)
        ri = int(np.ceil(r))
        t, b, l, rr = max(ys[k] - ri, 0), min(ys[k] + ri + 1, h), max(xs[k] - ri, 0), min(xs[k] + ri + 1, w)
        yy, xx = np.ogrid[t:b, l:rr]
        holes[t:b, l:rr] |= (yy - ys[k]) ** 2 + (xx - xs[k]) ** 2 <= r * r
    return holes


def sensor_effects(depth: np.ndarray, rng: np.random.Generator, intrinsics: Intrinsics = MSRA_INTRINSICS,
                   noise_mm: float = NOISE_MM, noise_ref_mm: float = 320.0, slope_noise: float = 0.5,
                   steep_start_deg: float = 75.0, steep_full_deg: float = 88.0, drop_steep: float = 0.7,
                   drop_edge: float = 0.3, jump_mm: float = 10.0, flying: float = 0.3,
                   holes_per_kpixel: float = 0.2) -> np.ndarray:
    """Exact depth (inf = nothing) -> what a time-of-flight sensor such as MSRA's reports:
    float32 whole millimetres, 0 = no data. Each effect and why:

    - Noise: Gaussian, ``noise_mm`` at ``noise_ref_mm``, growing with depth squared (the returned
      light falls as 1/d^2 and the phase noise as 1/signal) and by ``slope_noise`` per unit of
      surface slope (a tilted surface returns less light).
    - Grazing angles: pixels whose surface turns away from the camera (slope angle from
      ``steep_start_deg`` to ``steep_full_deg``) are lost with up to ``drop_steep`` probability
      (too little light comes back).
    - Silhouettes against nothing: a pixel next to one with no return is lost with ``drop_edge``
      probability (its footprint is partly empty and the sensor's confidence test rejects it).
    - Flying pixels: at a depth jump of more than ``jump_mm`` (an occluding edge: finger over
      palm, hand over background) a pixel's footprint sees both surfaces and, with ``flying``
      probability, reports a depth between them: a mix with up to half of the far side's.
    - Small holes: about ``holes_per_kpixel`` discs of 1-2.5 pixels per 1,000 with no data (dark or
      specular spots that return too little light).
    - Whole millimetres, as the data set stores them.
    """
    valid = np.isfinite(depth)
    d = np.where(valid, depth, 0.0)
    step, other, edge = _neighbour_steps(d, valid)
    footprint = np.maximum(d, 1.0) / intrinsics.fx
    ratio = step / footprint
    p_drop = np.zeros_like(d)
    # Only surfaces steeper than steep_start_deg can be lost (the arctan of the rest is not needed).
    steep = np.flatnonzero(ratio.reshape(-1) > np.tan(np.radians(steep_start_deg)) * (1 - 1e-9))
    angle = np.degrees(np.arctan(ratio.reshape(-1)[steep]))
    p_drop.reshape(-1)[steep] = drop_steep * np.clip((angle - steep_start_deg) / (steep_full_deg - steep_start_deg),
                                                     0.0, 1.0)
    p_drop = np.maximum(p_drop, np.where(edge, drop_edge, 0.0))
    keep = valid & (rng.random(d.shape) >= p_drop)
    mixed = keep & (step > jump_mm) & (rng.random(d.shape) < flying)
    d = np.where(mixed, d + rng.uniform(0.0, 0.5, d.shape) * (other - d), d)
    keep &= ~_small_holes(keep, rng, holes_per_kpixel)
    slope = np.minimum(ratio, 4.0)
    sigma = noise_mm * np.square(d / noise_ref_mm) * (1.0 + slope_noise * slope)
    noisy = np.round(d + sigma * rng.standard_normal(d.shape))
    return np.where(keep & (noisy > 0), noisy, 0.0).astype(np.float32)
