"""Argument checks shared by every back end: each message names the argument and what was expected.

Structural checks only (dtype, shape, boxes, offsets, finite parameters): they cost O(N)
per batch. Depth *values* (NaN, inf, negative, beyond :data:`fastv2c.spec.MAX_DEPTH_MM`) and
point coordinates (NaN, inf) are checked by each back end while it reads them, so the fast
paths do not pay a second pass over the data; :func:`depth_error` and :func:`point_error` give
all of them one wording.
"""

from __future__ import annotations

import numbers

import numpy as np

from fastv2c.spec import MAX_DEPTH_MM, MAX_JOINT_MM, Intrinsics, VoxelGrid

DEPTH_DTYPES = (np.dtype(np.float32), np.dtype(np.uint16))
OUT_DTYPES = (np.dtype(np.uint8), np.dtype(np.float32))
#: Largest box coordinate: no depth image is 2**24 pixels wide, and below it the box arithmetic
#: (areas, offsets) stays far inside int64 and the pixel indices inside the int32 of the Warp kernels.
MAX_BOX_COORD = 2 ** 24
#: Most CPU threads one call may ask for (far above any machine's cores; a typo like 2**40 is an error).
MAX_THREADS = 1024
# A uint16 depth cannot exceed MAX_DEPTH_MM, so uint16 crops need no value pass at all.
_UINT16_ALWAYS_VALID = MAX_DEPTH_MM >= np.iinfo(np.uint16).max


def require(name: str, value) -> None:
    """TypeError ``"<name> is required, got None"`` for a missing argument (the wording of every back end)."""
    if value is None:
        raise TypeError(f"{name} is required, got None")


def as_array(name: str, value, dtype=None, ndim: int | None = None, shape: tuple | None = None) -> np.ndarray:
    """``value`` as a C-contiguous ndarray, converted to ``dtype`` (a copy only when needed).

    Raises TypeError for None, non-numeric or complex values (never drops an imaginary part) and
    for fractional values where ``dtype`` is an integer type; ValueError for values outside an
    integer ``dtype``'s range (never wrapped) and for a wrong ``ndim``/``shape``.
    """
    require(name, value)
    if type(value) is np.ndarray and value.flags.c_contiguous and (dtype is None or value.dtype == dtype) \
            and value.dtype.kind not in "Oc":
        arr = value  # the common case, kept cheap: batches of 8 frames pay this per call
        if ndim is not None and arr.ndim != ndim:
            raise ValueError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
        if shape is not None:
            _check_shape(name, arr, shape)
        return arr
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise TypeError(f"{name} must be array-like, got {type(value).__name__}: {exc}") from None
    if arr.dtype == object:
        raise TypeError(f"{name} must be a numeric array, got dtype object")
    if arr.dtype.kind == "c":
        raise TypeError(f"{name} must be real, got complex dtype {arr.dtype}")
    if dtype is not None and arr.dtype != np.dtype(dtype):
        arr = _convert(name, arr, np.dtype(dtype))
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    if shape is not None:
        _check_shape(name, arr, shape)
    return np.ascontiguousarray(arr)


def _convert(name: str, arr: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``arr`` cast to ``dtype``, refusing what the cast would change: for an integer ``dtype``,
    fractions and non-finite values (TypeError) and values outside its range (ValueError)."""
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise TypeError(f"{name} must be numeric, got dtype {arr.dtype}")
    if np.issubdtype(dtype, np.integer) and arr.size and arr.dtype != np.bool_:
        if not np.issubdtype(arr.dtype, np.integer):
            whole = np.isfinite(arr) & (arr == np.round(arr))
            if not np.all(whole):
                raise TypeError(f"{name} must hold integers, got dtype {arr.dtype} with fractional or non-finite values")
        info = np.iinfo(dtype)
        low, high = arr.min().item(), arr.max().item()  # Python scalars compare exactly with the int bounds
        if low < info.min or high > info.max:
            bad = low if low < info.min else high
            raise ValueError(f"{name} holds {bad}, outside the {dtype} range [{info.min}, {info.max}]")
    return arr.astype(dtype)


def _check_shape(name: str, arr: np.ndarray, shape: tuple) -> None:
    if len(shape) != arr.ndim or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")


def check_depth(name: str, depth) -> np.ndarray:
    """Depth pixels as float32 or uint16 (other numeric types are refused, never silently rounded)."""
    if hasattr(depth, "detach") and hasattr(depth, "cpu"):
        depth = depth.detach().cpu().numpy()
    arr = np.asarray(depth)
    if arr.dtype == np.float64:
        as32 = arr.astype(np.float32)
        finite = np.isfinite(arr)
        if np.any(as32[finite] != arr[finite]):
            raise TypeError(f"{name} has float64 values that float32 cannot hold exactly; pass float32 or uint16")
        arr = as32
    if arr.dtype not in DEPTH_DTYPES:
        raise TypeError(f"{name} must be float32 or uint16 depth in mm, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr)


def check_finite(name: str, arr: np.ndarray) -> None:
    if arr.size and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} must be finite; found {arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}")


def depth_error(name: str, value, where: str, *, crop: bool = True) -> ValueError:
    """The one wording of a refused depth value, for every back end.

    ``where`` names the pixel (:func:`pixel_location`); ``crop`` says the limit
    :data:`~fastv2c.spec.MAX_DEPTH_MM` applies (hand crops), ``False`` for full frames, where a
    far pixel is no data rather than an error.
    """
    limit = f" of at most {MAX_DEPTH_MM:g} mm" if crop else ""
    return ValueError(f"{name} must hold finite, non-negative depths{limit} (0 = no data); "
                      f"found {str(np.float32(value))} at {where}")  # str: the float32's shortest form, 1e+30


def pixel_location(flat: int, offsets: np.ndarray | None = None) -> str:
    """``"frame f, pixel p"`` of flat index ``flat`` in a ragged batch, or ``"flat index i"`` without offsets."""
    if offsets is None:
        return f"flat index {flat}"
    frame = int(np.searchsorted(offsets, flat, side="right") - 1)
    return f"frame {frame}, pixel {flat - int(offsets[frame])}"


def bad_joint_row(joints) -> tuple[int, str] | None:
    """The first row of ``(N, ..., 3)`` joint coordinates (mm) holding a value that is not finite or
    lies beyond :data:`~fastv2c.spec.MAX_JOINT_MM`: ``(row, what it holds)``, or ``None``.

    The readers of label files check with it before casting to float32 (where 1e300 becomes inf)
    and name the file and line themselves.
    """
    rows = np.asarray(joints, dtype=np.float64)
    if rows.size == 0:
        return None
    rows = rows.reshape(rows.shape[0], -1, 3)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(rows) & (np.abs(rows) <= MAX_JOINT_MM)
    bad = ~good.all(axis=(1, 2))
    if not bad.any():
        return None
    row = int(np.flatnonzero(bad)[0])
    joint, axis = (int(i) for i in np.argwhere(~good[row])[0])
    value = float(rows[row, joint, axis])
    where = f"joint {joint} {'xyz'[axis]} = {value:g}"
    if not np.isfinite(value):
        return row, f"a NaN or infinite value ({where})"
    return row, (f"a value beyond the {MAX_JOINT_MM:g} mm (10 m) a hand joint may lie from the camera on any "
                 f"axis ({where} mm: wrong units, or a damaged label)")


def check_depth_values(name: str, depth, offsets: np.ndarray | None = None) -> None:
    """Hand-crop depths: NaN, inf, negative and beyond ``MAX_DEPTH_MM`` are errors (0 means 'no measurement').

    ``depth`` a NumPy array, or a float32/uint16 torch tensor (tested on its device: one synchronisation).
    Raises the :func:`depth_error` of the first bad pixel, located by ``offsets`` when given.
    """
    tensor = not isinstance(depth, np.ndarray)
    uint16 = (not depth.is_floating_point()) if tensor else depth.dtype == np.uint16  # tensors: float32 or uint16
    if (depth.numel() if tensor else depth.size) == 0 or (uint16 and _UINT16_ALWAYS_VALID):
        return
    bad = ~((depth >= 0) & (depth <= MAX_DEPTH_MM))  # NaN fails both comparisons, inf the second
    if bool(bad.any()):
        if tensor:
            depth, bad = depth.cpu().numpy(), bad.cpu().numpy()
        flat = int(np.flatnonzero(bad.reshape(-1))[0])
        raise depth_error(name, depth.reshape(-1)[flat], pixel_location(flat, offsets))


#: Why a full frame has no valid pixel (every back end's wording).
NO_VALID_PIXEL = f"every pixel is 0 or farther than {MAX_DEPTH_MM:g} mm (no data)"


def check_frame_values(name: str, image: np.ndarray) -> None:
    """Full-frame depths: NaN, inf and negative are errors; far ones are not (the caller treats them as no data)."""
    if image.dtype == np.uint16 or image.size == 0:
        return
    bad = ~(np.isfinite(image) & (image >= 0))
    if np.any(bad):
        flat = int(np.flatnonzero(bad.reshape(-1))[0])
        raise depth_error(name, image.reshape(-1)[flat], pixel_location(flat), crop=False)


# Rows of a (4, 6) map whose products with (left, top, right, bottom) must all be >= 0 (after the
# offsets below): left, top, W - right, H - bottom, right - left - 1, bottom - top - 1. One
# matrix product and one min instead of a dozen small ufunc calls.
_BOX_TERMS = np.array([[1, 0, 0, 0, -1, 0], [0, 1, 0, 0, 0, -1], [0, 0, -1, 0, 1, 0], [0, 0, 0, -1, 0, 1]],
                      dtype=np.int64)


def _extent(size) -> int:
    """An image side as boxes may reach it: at most :data:`MAX_BOX_COORD`."""
    return min(int(size), MAX_BOX_COORD)


def _boxes_inside(boxes: np.ndarray, width: int, height: int) -> bool:
    # Viewed as uint64 a negative coordinate is huge, so one max bounds all to [0, MAX_BOX_COORD]
    # first: then the int64 products below cannot wrap (2**63 - 1 and 399 - 2**63 used to pass).
    if int(boxes.view(np.uint64).max()) > MAX_BOX_COORD:
        return False
    terms = boxes @ _BOX_TERMS
    terms += (0, 0, width, height, -1, -1)
    return bool(terms.min() >= 0)


def boxes_inside(boxes: np.ndarray, intrinsics: Intrinsics) -> bool:
    """Whether every one of the ``(N, 4)`` int64 boxes lies inside ``intrinsics``' image, as
    :func:`check_boxes` requires (a fast path's test; the check itself names the first that does not)."""
    return _boxes_inside(boxes, _extent(intrinsics.width), _extent(intrinsics.height))


def check_boxes(boxes, n: int | None, intrinsics: Intrinsics) -> np.ndarray:
    """``(N, 4)`` int64 boxes ``(left, top, right, bottom)``, half-open, inside the image.

    Raises TypeError for a non-:class:`Intrinsics` camera or non-integer boxes; ValueError naming
    the first box outside the image (or with a coordinate beyond :data:`MAX_BOX_COORD`).
    """
    check_intrinsics(intrinsics)
    boxes = as_array("boxes", boxes, dtype=np.int64, ndim=2)
    if boxes.shape[1] != 4 or (n is not None and boxes.shape[0] != n):
        raise ValueError(f"boxes must have shape ({'N' if n is None else n}, 4) as (left, top, right, bottom), got {boxes.shape}")
    width, height = _extent(intrinsics.width), _extent(intrinsics.height)
    if boxes.shape[0] == 0 or _boxes_inside(boxes, width, height):
        return boxes
    left, top, right, bottom = boxes.T  # comparisons only from here: no arithmetic that could wrap
    bad = (left < 0) | (top < 0) | (right > width) | (bottom > height) | (right <= left) | (bottom <= top)
    i = int(np.flatnonzero(bad)[0])
    capped = " (2**24 at most: the kernels index pixels with 32-bit integers)" \
        if max(intrinsics.width, intrinsics.height) > MAX_BOX_COORD else ""
    raise ValueError(f"boxes[{i}] = {tuple(int(x) for x in boxes[i])} must satisfy 0 <= left < right <= {width} "
                     f"and 0 <= top < bottom <= {height}{capped}")


def check_offsets(offsets, boxes: np.ndarray, total: int) -> np.ndarray:
    """``(N + 1,)`` int64 offsets into the flat depth array, consistent with the (checked) boxes.

    Raises ValueError naming the first offset that does not start at 0, end at ``total``, grow, or
    match its box's area.
    """
    n = boxes.shape[0]
    offsets = as_array("offsets", offsets, dtype=np.int64, ndim=1)
    if offsets.shape[0] != n + 1:
        raise ValueError(f"offsets must have shape (N + 1,) = ({n + 1},) for {n} boxes, got {offsets.shape}")
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    # All offsets in [0, total] (one uint64 max) keeps the differences exact: areas of 2**48 used to
    # wrap around 2**64 back to offsets[-1] == 0 and send the kernels past the end of depth.
    if offsets[0] == 0 and offsets[-1] == total and int(offsets.view(np.uint64).max()) <= total \
            and np.array_equal(offsets[1:] - offsets[:-1], areas):
        return offsets
    _check_offset_bounds(offsets, total, "depth.size")
    sizes = np.diff(offsets)  # exact now: every offset lies in [0, total]
    if np.any(sizes != areas):
        i = int(np.flatnonzero(sizes != areas)[0])
        raise ValueError(f"frame {i}: offsets give {int(sizes[i])} pixels but boxes[{i}] has area {int(areas[i])}")
    return offsets


def _check_offset_bounds(offsets: np.ndarray, total: int, total_name: str) -> None:
    """What every ragged batch's offsets share: start at 0, end at ``total``, never fall (comparisons
    only, so nothing wraps); ValueError naming the first offset that does not."""
    if offsets[0] != 0:
        raise ValueError(f"offsets[0] must be 0, got {int(offsets[0])}")
    if offsets[-1] != total:
        raise ValueError(f"offsets[-1] must equal {total_name} = {total}, got {int(offsets[-1])}")
    falling = offsets[1:] < offsets[:-1]
    if np.any(falling):
        i = int(np.flatnonzero(falling)[0])
        raise ValueError(f"offsets must be non-decreasing; offsets[{i + 1}] = {int(offsets[i + 1])} < offsets[{i}] = {int(offsets[i])}")


def check_refs(refs, n: int) -> np.ndarray:
    """``(N, 3)`` finite float64 reference points in mm (TypeError for None or complex, ValueError otherwise)."""
    refs = as_array("refs", refs, dtype=np.float64, shape=(n, 3))
    check_finite("refs", refs)
    return refs


def check_aug(aug, n: int) -> np.ndarray:
    """``(N, 5)`` float64 ``(scale, theta_rad, tx, ty, tz)``; ``None`` means identity."""
    if aug is None:
        from fastv2c.spec import identity_augmentation
        return identity_augmentation(n)
    aug = as_array("aug", aug, dtype=np.float64, shape=(n, 5))
    check_finite("aug", aug)
    if np.any(aug[:, 0] <= 0):
        i = int(np.flatnonzero(aug[:, 0] <= 0)[0])
        raise ValueError(f"aug[{i}, 0] (scale) must be positive, got {aug[i, 0]}")
    return aug


def check_joint_batch(name: str, points, refs, aug):
    """``(N, J, 3)`` finite float64 joints (or targets) with their per-frame refs and augmentation."""
    points = as_array(name, points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"{name} must have shape (N, J, 3), got {points.shape}")
    check_finite(name, points)
    n = points.shape[0]
    return points, check_refs(refs, n), check_aug(aug, n)


def check_cube(cube_mm) -> float:
    """``cube_mm`` as a float: TypeError for a non-number, ValueError unless positive and finite."""
    if isinstance(cube_mm, bool) or not isinstance(cube_mm, numbers.Real):
        raise TypeError(f"cube_mm must be a number of mm, got {type(cube_mm).__name__} {cube_mm!r}")
    value = float(cube_mm)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"cube_mm must be a positive finite number of mm, got {cube_mm!r}")
    return value


def check_grid(grid) -> VoxelGrid:
    """``grid`` itself when it is a :class:`VoxelGrid`; TypeError otherwise (an int side is the usual slip)."""
    if isinstance(grid, VoxelGrid):
        return grid
    hint = f"; pass grid=VoxelGrid(grid={int(grid)})" \
        if isinstance(grid, numbers.Integral) and not isinstance(grid, bool) else ""
    raise TypeError(f"grid must be a fastv2c.spec.VoxelGrid, got {type(grid).__name__} {grid!r}{hint}")


def check_intrinsics(intrinsics) -> Intrinsics:
    """``intrinsics`` itself when it is an :class:`Intrinsics`; TypeError otherwise."""
    if isinstance(intrinsics, Intrinsics):
        return intrinsics
    raise TypeError(f"intrinsics must be a fastv2c.spec.Intrinsics, got {type(intrinsics).__name__} {intrinsics!r}; "
                    "pass intrinsics=Intrinsics(fx=..., fy=..., cx=..., cy=..., width=..., height=...)")


def check_out(out, n: int, grid: VoxelGrid, dtype=np.uint8) -> np.ndarray:
    """A caller-given ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` grid, or a new one when ``None``."""
    g = check_grid(grid).grid
    if out is None:
        dtype = np.dtype(dtype)
        if dtype not in OUT_DTYPES:
            raise TypeError(f"dtype must be uint8 or float32, got {dtype}")
        return np.zeros((n, 1, g, g, g), dtype=dtype)
    if not isinstance(out, np.ndarray):
        raise TypeError(f"out must be a numpy.ndarray, got {type(out).__name__}")
    if out.dtype not in OUT_DTYPES:
        raise TypeError(f"out must be uint8 or float32, got dtype {out.dtype}")
    if out.shape not in ((n, 1, g, g, g), (n, g, g, g)):
        raise ValueError(f"out must have shape ({n}, 1, {g}, {g}, {g}) or ({n}, {g}, {g}, {g}), got {out.shape}")
    if not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError("out must be C-contiguous and writeable (it is filled in place)")
    return out


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one, else the CPU count), at least 1."""
    import os
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def check_tile(tile, grid: int, name: str = "tile") -> int:
    """``tile`` as the side (pooled voxels) of the gather block's tiles on a grid of side ``grid``: a
    positive divisor of ``grid / 2`` (ValueError otherwise, naming the argument ``name``)."""
    half = int(grid) // 2
    if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < 1 or half % tile:
        raise ValueError(f"{name} must be a positive divisor of G / 2 = {half}, got {tile!r}")
    return int(tile)


def check_threads(threads) -> int:
    """``None`` means all cores (:func:`usable_cores`); otherwise an int in ``[1, MAX_THREADS]`` (ValueError otherwise)."""
    if threads is None:
        return usable_cores()
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or not 1 <= threads <= MAX_THREADS:
        raise ValueError(f"threads must be a positive integer of at most {MAX_THREADS}, or None for all cores; "
                         f"got {threads!r}")
    return int(threads)


def check_crops(depth, boxes, offsets, intrinsics: Intrinsics):
    """The structural checks of a ragged batch of crops: flat ``(P,)`` depth, ``(N, 4)`` boxes inside the
    image, ``(N + 1,)`` offsets that fit them; returns the normalised ``(depth, boxes, offsets)``.

    :class:`fastv2c.CropBatch` makes them when it is built, once; the functions that take a batch
    do not repeat them (their ``refs`` and ``aug`` are :func:`check_refs` and :func:`check_aug`'s).
    """
    depth = check_depth("depth", depth)
    if depth.ndim != 1:
        raise ValueError(f"depth must be the flat concatenation of the crops (1-D), got shape {depth.shape}; "
                         "use voxelize_depth_padded for an (N, H, W) batch")
    boxes = check_boxes(boxes, None, intrinsics)
    return depth, boxes, check_offsets(offsets, boxes, depth.size)


def check_batch(depth, boxes, offsets, refs, aug, intrinsics: Intrinsics):
    """:func:`check_crops` plus ``refs`` and ``aug``, on loose arrays (the 0.3 spelling, kept for
    callers of it; :class:`fastv2c.CropBatch` checks its crops once when built)."""
    depth, boxes, offsets = check_crops(depth, boxes, offsets, intrinsics)
    n = boxes.shape[0]
    return depth, boxes, offsets, check_refs(refs, n), check_aug(aug, n)


# ---- point clouds ----------------------------------------------------------------------------

POINT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def points_array(name: str, points) -> np.ndarray:
    """``(P, 3)`` float32 or float64 points as given (a torch tensor comes to the host), shape and
    dtype checked: TypeError for another dtype, ValueError for another shape. No conversion yet."""
    if hasattr(points, "detach") and hasattr(points, "cpu"):
        points = points.detach().cpu().numpy()
    require(name, points)
    try:
        arr = np.asarray(points)
    except Exception as exc:  # ragged lists and the like
        raise TypeError(f"{name} must be array-like, got {type(points).__name__}: {exc}") from None
    if arr.dtype not in POINT_DTYPES:
        raise points_dtype_error(name, arr.dtype)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise points_shape_error(name, arr.shape)
    return arr


def points_dtype_error(name: str, dtype) -> TypeError:
    """The wording of a points array of another dtype than float32/float64 (NumPy or torch)."""
    return TypeError(f"{name} must be float32 (or float64, rounded to float32) points in mm, "
                     f"got dtype {str(dtype).replace('torch.', '')}")


def points_shape_error(name: str, shape) -> ValueError:
    """The wording of a points array that is not ``(P, 3)`` (NumPy or torch)."""
    shape = tuple(int(s) for s in shape)
    hint = "; concatenate the N clouds into one (P, 3) array and pass offsets" if len(shape) == 3 and shape[2] == 3 else ""
    return ValueError(f"{name} must have shape (P, 3) as (x, y, z) in mm, got {shape}{hint}")


def point_location(flat: int, offsets: np.ndarray) -> str:
    """``"cloud c, point p (points[flat])"`` of row ``flat`` of a ragged batch of point clouds."""
    cloud = int(np.searchsorted(offsets, flat, side="right") - 1)  # skips empty clouds ending at flat
    return f"cloud {cloud}, point {flat - int(offsets[cloud])} (points[{flat}])"


def point_error(name: str, point, where: str) -> ValueError:
    """The one wording of a refused point, for every back end: ``point`` is the row as the caller gave
    it, so a finite float64 row is one that float32 cannot hold (it rounded to infinity)."""
    row = np.asarray(point).reshape(-1)
    as_str = (lambda v: str(np.float32(v))) if row.dtype == np.float32 else (lambda v: str(float(v)))  # shortest forms
    shown = "(" + ", ".join(as_str(v) for v in row) + ")"
    if np.all(np.isfinite(row)):
        return ValueError(f"{name} must fit float32 (they are rounded to float32 once); "
                          f"found {shown}, beyond the float32 range, at {where}")
    return ValueError(f"{name} must be finite (x, y, z) in mm; found {shown} at {where}")


def check_point_offsets(offsets, total: int) -> np.ndarray:
    """``(N + 1,)`` int64 offsets of N clouds in ``total`` points: from 0 to ``total``, non-decreasing
    (equal neighbours are an empty cloud). ValueError naming the first offset that is not."""
    offsets = as_array("offsets", offsets, dtype=np.int64, ndim=1)
    if offsets.shape[0] == 0:
        raise ValueError("offsets must have shape (N + 1,) for N clouds, got (0,); an empty batch has offsets [0]")
    if offsets[0] == 0 and offsets[-1] == total and bool(np.all(offsets[1:] >= offsets[:-1])):
        return offsets
    _check_offset_bounds(offsets, total, "len(points)")
    return offsets


def check_point_values(name: str, points: np.ndarray, offsets: np.ndarray) -> None:
    """NaN and inf coordinates are errors: the :func:`point_error` of the first bad point."""
    if points.size == 0:
        return
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        flat = int(np.flatnonzero(~finite)[0])
        raise point_error(name, points[flat], point_location(flat, offsets))


def points_float32(name: str, arr: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """:func:`points_array`'s result as C-contiguous float32: float64 rounded to nearest once; a finite
    float64 coordinate beyond the float32 range is a ValueError naming cloud and point."""
    if arr.dtype == np.float32:
        return np.ascontiguousarray(arr)
    with np.errstate(over="ignore"):
        as32 = np.ascontiguousarray(arr, dtype=np.float32)
    overflow = np.isinf(as32).any(axis=1) & np.isfinite(arr).all(axis=1)
    if np.any(overflow):
        flat = int(np.flatnonzero(overflow)[0])
        raise point_error(name, arr[flat], point_location(flat, offsets))
    return as32


def check_point_batch(points, offsets, refs, aug):
    """All structural checks of a ragged batch of point clouds, in argument order; returns
    ``(points (P, 3) float32, offsets (N + 1,) int64, refs (N, 3), aug (N, 5))``. Coordinate values
    are the back ends' (:func:`check_point_values`)."""
    arr = points_array("points", points)
    offsets = check_point_offsets(offsets, arr.shape[0])
    n = offsets.shape[0] - 1
    return points_float32("points", arr, offsets), offsets, check_refs(refs, n), check_aug(aug, n)


def check_tensor(name: str, t, *, device=None, dtypes=None, shape: tuple | None = None):
    """Metadata checks of a torch tensor, none of which syncs a GPU: device, dtype, shape, contiguity.

    ``shape`` entries of ``None`` match any size; ``dtypes`` is a tuple of torch dtypes.
    """
    if device is not None and t.device != device:
        raise ValueError(f"{name} is on {t.device} but the batch is on {device}; put all inputs on one device")
    if dtypes is not None and t.dtype not in dtypes:
        raise TypeError(f"{name} must have dtype {' or '.join(str(d).replace('torch.', '') for d in dtypes)}, got {t.dtype}")
    if shape is not None and (t.dim() != len(shape) or any(s is not None and s != a for s, a in zip(shape, t.shape))):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if not t.is_contiguous():
        raise ValueError(f"{name} must be contiguous (got strides {t.stride()}); call .contiguous() first")
    return t
