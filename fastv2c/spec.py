"""The voxel transform that every back end follows (docs/design.md §3, made exact).

Per frame, world points p (mm) map to grid coordinates w by one affine map
``w = A p + b`` that composes the V2V-PoseNet chain:

1. ``c = (p - r) / (C / 2)``              normalise around the reference point r
2. ``v = (c + 1) * G / 2 + m``            into the (G + 2m) grid
3. ``v' = Rz(theta) * s * (v - q) + q``   scale and rotate about ``q = (G + 2m) / 2``
4. ``w = v' + t - m``                     translate, crop to G
5. voxel ``floor(w)`` is occupied when ``0 <= floor(w) < G`` on every axis
6. a joint's training target is ``y = (w - G/2) / (G/2)``

Since ``v - q = (G / C) (p - r)``, the chain collapses to
``A = s * (G / C) * Rz(theta)`` and ``b = G/2 + t - A r``. ``A`` and ``b`` are
computed in float64 once per frame and rounded to float32; per pixel, every
back end evaluates, in float32 and in exactly this order (no fused multiply-add)::

    x = ((u - cx) * ifx) * d ;  y = ((cy - v) * ify) * d ;  z = d
    w_k = ((A_k0 * x + A_k1 * y) + A_k2 * z) + b_k

with ``ifx = float32(1 / fx)``, ``ify = float32(1 / fy)``. Grid layout:
``out[n, 0, iz, iy, ix]``, linear index ``(iz * G + iy) * G + ix``.

Augmentation parameters are one row ``(scale, theta_rad, tx, ty, tz)`` per frame
(:data:`AUG_FIELDS`); :func:`augmentation_params` derives them from
``(seed, epoch, frame index)`` alone with a counter-based hash, so they do not
depend on worker count, world size or back end.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

#: MSRA cube side (mm), output grid side (voxels) and crop margin (voxels).
CUBE_MM = 200.0
GRID = 88
MARGIN = 4

#: Farthest depth (mm) a hand crop may hold, and beyond which a full frame's pixel counts as no data:
#: the largest uint16 millimetre value, so every sensor's native mm image fits and far above any
#: depth camera's range (Kinect v2 8 m, RealSense D4xx about 10 m); larger is a unit or data error.
MAX_DEPTH_MM = 65535.0

#: Farthest a hand joint may lie from the camera along any axis (mm): 10 m, beyond every depth camera's
#: range. A label beyond it (or beyond float32, such as 1e300) is a unit or data error, refused by the readers.
MAX_JOINT_MM = 10_000.0

#: Column order of an augmentation row.
AUG_FIELDS = ("scale", "theta_rad", "tx", "ty", "tz")

#: Reference-point refinement (DeepPrior-style centre of mass in a cube).
REFINE_ITERATIONS = 10
REFINE_TOLERANCE_MM = 0.01


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: focal lengths and principal point in pixels, image size."""

    fx: float = 241.42
    fy: float = 241.42
    cx: float = 160.0
    cy: float = 120.0
    width: int = 320
    height: int = 240

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"Intrinsics.{name} must be a positive finite number, got {value!r}")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"Intrinsics.{name} must be finite, got {getattr(self, name)!r}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"Intrinsics image size must be positive, got {self.width}x{self.height}")

    def pixel_constants(self) -> tuple[np.float32, np.float32, np.float32, np.float32]:
        """``(cx, cy, ifx, ify)`` as the float32 values every back end uses."""
        return (np.float32(self.cx), np.float32(self.cy),
                np.float32(1.0 / self.fx), np.float32(1.0 / self.fy))


MSRA_INTRINSICS = Intrinsics()


@dataclass(frozen=True)
class VoxelGrid:
    """Cube side ``cube_mm`` around the reference point, ``grid`` voxels a side, crop ``margin``."""

    cube_mm: float = CUBE_MM
    grid: int = GRID
    margin: int = MARGIN

    def __post_init__(self) -> None:
        if not np.isfinite(self.cube_mm) or self.cube_mm <= 0:
            raise ValueError(f"VoxelGrid.cube_mm must be positive, got {self.cube_mm!r}")
        if int(self.grid) != self.grid or self.grid < 1 or self.grid > 1024:
            raise ValueError(f"VoxelGrid.grid must be an integer in [1, 1024], got {self.grid!r}")
        if int(self.margin) != self.margin or self.margin < 0:
            raise ValueError(f"VoxelGrid.margin must be a non-negative integer, got {self.margin!r}")

    @property
    def voxels(self) -> int:
        """Number of cells in one grid, ``G**3``."""
        return self.grid ** 3


DEFAULT_GRID = VoxelGrid()


@dataclass(frozen=True)
class Geometry:
    """Where a depth pixel lands in the network's input: the camera that took it and the voxel grid
    (cube side, grid side, margin) around its reference point, as one value.

    It travels from a store (the camera and cube it was cut with; the grid side and margin are a
    training run's choice, :meth:`with_grid`) or a checkpoint config to every stage that turns pixels
    into voxels or network outputs into millimetres. Its JSON form (:meth:`to_config`) is the four
    top-level keys every checkpoint config already holds, so no file format changes.
    """

    intrinsics: Intrinsics = MSRA_INTRINSICS
    grid: VoxelGrid = DEFAULT_GRID

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, Intrinsics):
            raise TypeError(f"Geometry.intrinsics must be an Intrinsics, got {type(self.intrinsics).__name__}")
        if not isinstance(self.grid, VoxelGrid):
            raise TypeError(f"Geometry.grid must be a VoxelGrid, got {type(self.grid).__name__}")

    @property
    def cube_mm(self) -> float:
        """Side of the cube around the reference point (mm)."""
        return self.grid.cube_mm

    def with_grid(self, grid: int, margin: int | None = None) -> Geometry:
        """The same camera and cube at grid side ``grid`` (and crop ``margin``, unchanged when ``None``)."""
        margin = self.grid.margin if margin is None else margin
        return Geometry(self.intrinsics, VoxelGrid(cube_mm=self.grid.cube_mm, grid=grid, margin=margin))

    def to_config(self) -> dict:
        """The checkpoint config's keys for this geometry: ``grid``, ``cube_mm``, ``margin``, ``intrinsics``."""
        return {"grid": int(self.grid.grid), "cube_mm": float(self.grid.cube_mm), "margin": int(self.grid.margin),
                "intrinsics": dataclasses.asdict(self.intrinsics)}

    @classmethod
    def from_config(cls, config, default: Geometry | None = None) -> Geometry:
        """The geometry a checkpoint config or store manifest records (:meth:`to_config`'s keys).

        A key it lacks (a file written before the key existed) is taken from ``default`` (the data set's
        geometry: :func:`fastv2c.datasets.geometry_of` passes it); ValueError names a key of the wrong kind.
        """
        default = default or DEFAULT_GEOMETRY
        cam = config.get("intrinsics")
        if cam is not None and not isinstance(cam, dict):
            raise ValueError(f"config['intrinsics'] must be a dict of fx, fy, cx, cy, width, height, got {cam!r}")
        try:
            intrinsics = default.intrinsics if cam is None else Intrinsics(**cam)
        except TypeError as exc:
            raise ValueError(f"config['intrinsics'] {cam!r} is not a camera: {exc}") from None
        grid = VoxelGrid(cube_mm=float(config.get("cube_mm", default.grid.cube_mm)),
                         grid=int(config.get("grid", default.grid.grid)),
                         margin=int(config.get("margin", default.grid.margin)))
        return cls(intrinsics, grid)


DEFAULT_GEOMETRY = Geometry()


@dataclass(frozen=True)
class AugmentRanges:
    """Uniform ranges of the paper's augmentation (docs/design.md §3); ``None`` for identity."""

    scale: tuple[float, float] = (0.7, 1.2)
    rotation_deg: tuple[float, float] = (-40.0, 40.0)
    translation_vox: tuple[float, float] = (-7.0, 7.0)

    def __post_init__(self) -> None:
        for name in ("scale", "rotation_deg", "translation_vox"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"AugmentRanges.{name} must be a finite (low, high) with low <= high, got {(lo, hi)!r}")
        if self.scale[0] <= 0:
            raise ValueError(f"AugmentRanges.scale must be positive, got {self.scale!r}")


PAPER_AUGMENTATION = AugmentRanges()


def identity_augmentation(n: int) -> np.ndarray:
    """``(n, 5)`` float64 rows meaning scale 1, no rotation, no translation."""
    aug = np.zeros((n, len(AUG_FIELDS)), dtype=np.float64)
    aug[:, 0] = 1.0
    return aug


_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        z = (x + _GOLDEN) & _MASK64
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK64
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK64
        return z ^ (z >> np.uint64(31))


def uniform_stream(seed: int, epoch: int, frame_index, count: int) -> np.ndarray:
    """``(len(frame_index), count)`` uniforms in [0, 1), a pure function of the three keys.

    Counter-based (SplitMix64 of the keys chained), so any subset of frames, in any
    order, on any worker, gets the same numbers.
    """
    idx = np.asarray(frame_index, dtype=np.int64).reshape(-1).astype(np.uint64)
    key = _splitmix64(np.uint64(int(seed) & 0xFFFFFFFFFFFFFFFF) ^ np.uint64(0x46617374563243))
    key = _splitmix64(key ^ np.uint64(int(epoch) & 0xFFFFFFFFFFFFFFFF))
    key = _splitmix64(key ^ idx)
    lanes = np.arange(1, count + 1, dtype=np.uint64)
    with np.errstate(over="ignore"):
        bits = _splitmix64(key[:, None] + lanes[None, :] * _GOLDEN)
    return (bits >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def augmentation_params(seed: int, epoch: int, frame_index, ranges: AugmentRanges | None = PAPER_AUGMENTATION) -> np.ndarray:
    """Per-frame augmentation rows ``(scale, theta_rad, tx, ty, tz)``, float64 ``(N, 5)``.

    ``scale`` and ``theta_rad`` scale and rotate the voxel coordinates about the grid's centre (about
    z, in radians: step 3 of the module docstring), and ``tx, ty, tz`` shift them by that many voxels. ``frame_index``: an int or any array of ints (flattened,
    N = its size), the frames' indices in the store. A pure function of ``(seed, epoch,
    frame_index)``; ``ranges=None`` gives identity rows.
    """
    idx = np.asarray(frame_index, dtype=np.int64).reshape(-1)
    if ranges is None:
        return identity_augmentation(idx.size)
    u = uniform_stream(seed, epoch, idx, 5)
    aug = np.empty((idx.size, 5), dtype=np.float64)
    lo, hi = ranges.scale
    aug[:, 0] = lo + (hi - lo) * u[:, 0]
    lo, hi = ranges.rotation_deg
    aug[:, 1] = np.deg2rad(lo + (hi - lo) * u[:, 1])
    lo, hi = ranges.translation_vox
    aug[:, 2:5] = lo + (hi - lo) * u[:, 2:5]
    return aug


def affine_maps64(refs: np.ndarray, aug: np.ndarray, grid: VoxelGrid = DEFAULT_GRID) -> tuple[np.ndarray, np.ndarray]:
    """Exact float64 ``A`` ``(N, 3, 3)`` and ``b`` ``(N, 3)`` of steps 1-4 for each frame."""
    refs = np.asarray(refs, dtype=np.float64).reshape(-1, 3)
    aug = np.asarray(aug, dtype=np.float64).reshape(-1, 5)
    scale, theta = aug[:, 0], aug[:, 1]
    k = scale * (grid.grid / grid.cube_mm)
    cos, sin = np.cos(theta), np.sin(theta)
    A = np.zeros((refs.shape[0], 3, 3), dtype=np.float64)
    A[:, 0, 0] = k * cos
    A[:, 0, 1] = -k * sin
    A[:, 1, 0] = k * sin
    A[:, 1, 1] = k * cos
    A[:, 2, 2] = k
    b = grid.grid / 2.0 + aug[:, 2:5] - np.einsum("nij,nj->ni", A, refs)
    return A, b


def affine_maps(refs: np.ndarray, aug: np.ndarray, grid: VoxelGrid = DEFAULT_GRID) -> tuple[np.ndarray, np.ndarray]:
    """The per-frame map every back end uses: float64 ``A``, ``b`` rounded to float32."""
    A, b = affine_maps64(refs, aug, grid)
    return A.astype(np.float32), b.astype(np.float32)


def identity_offset(ref: np.ndarray, grid: VoxelGrid = DEFAULT_GRID) -> np.ndarray:
    """``b`` of :func:`affine_maps` for one reference point ``(3,)`` under the identity augmentation,
    float32, without building the matrices: there ``A = (G / C) I``, and the off-diagonal terms of
    ``A @ ref`` add only zeros, so ``b = G / 2 - (G / C) ref`` to the bit (a per-frame host hot path)."""
    k = 1.0 * (grid.grid / grid.cube_mm)
    return (grid.grid / 2.0 - k * np.asarray(ref, dtype=np.float64)).astype(np.float32)


def identity_inverse(target: np.ndarray, refs: np.ndarray, grid: VoxelGrid = DEFAULT_GRID) -> np.ndarray:
    """World mm ``(N, J, 3)`` float64 of normalised targets ``(N, J, 3)`` under the identity augmentation:
    ``fastv2c.voxel.reference.target_to_joints(target, refs, None)`` to the bit, without the matrix
    inverse (a per-frame host hot path). ``A = a I`` with ``a`` the float32-rounded ``G / C``; its inverse
    is ``(1 / a) I``, and the inverse's off-diagonal zeros add nothing."""
    a = float(np.float32(1.0 * (grid.grid / grid.cube_mm)))
    half = grid.grid / 2.0
    b = identity_offset(refs, grid).astype(np.float64)
    w = np.asarray(target, dtype=np.float64) * half + half - b[..., None, :]
    return w * (1.0 / a)


def pack_affine(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N, 12)`` float32 rows ``A00 A01 A02 b0 A10 A11 A12 b1 A20 A21 A22 b2`` for native kernels."""
    A = np.asarray(A, dtype=np.float32).reshape(-1, 3, 3)
    b = np.asarray(b, dtype=np.float32).reshape(-1, 3, 1)
    return np.ascontiguousarray(np.concatenate([A, b], axis=2).reshape(-1, 12))


def linear_index(ix, iy, iz, grid: int):
    """Linear voxel index of ``out[n, 0, iz, iy, ix]`` in a ``grid**3`` block."""
    return (iz * grid + iy) * grid + ix
