"""Argument checks shared by every back end: each message names the argument and what was expected.

Structural checks only (dtype, shape, boxes, offsets, finite parameters): they cost O(N)
per batch. Depth *values* (NaN, inf, negative) are checked by each back end while it reads
the pixels, so the fast paths do not pay a second pass over the data.
"""

from __future__ import annotations

import numpy as np

from fastv2c.spec import Intrinsics, VoxelGrid

DEPTH_DTYPES = (np.dtype(np.float32), np.dtype(np.uint16))
OUT_DTYPES = (np.dtype(np.uint8), np.dtype(np.float32))


def as_array(name: str, value, dtype=None, ndim: int | None = None, shape: tuple | None = None) -> np.ndarray:
    """``value`` as a C-contiguous ndarray, converted to ``dtype`` (a copy only when needed)."""
    if value is None:
        raise TypeError(f"{name} is required, got None")
    if type(value) is np.ndarray and value.flags.c_contiguous and (dtype is None or value.dtype == dtype) \
            and value.dtype != object:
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
    if dtype is not None:
        dtype = np.dtype(dtype)
        if arr.dtype != dtype:
            if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
                raise TypeError(f"{name} must be numeric, got dtype {arr.dtype}")
            if np.issubdtype(dtype, np.integer) and not np.issubdtype(arr.dtype, np.integer):
                whole = np.isfinite(arr) & (arr == np.round(arr))
                if not np.all(whole):
                    raise TypeError(f"{name} must hold integers, got dtype {arr.dtype} with fractional or non-finite values")
            arr = arr.astype(dtype)
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    if shape is not None:
        _check_shape(name, arr, shape)
    return np.ascontiguousarray(arr)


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


def check_depth_values(name: str, depth: np.ndarray, offsets: np.ndarray | None = None) -> None:
    """NaN, inf and negative depths are errors (0 means 'no measurement')."""
    if depth.dtype == np.uint16 or depth.size == 0:
        return
    bad = ~(np.isfinite(depth) & (depth >= 0))
    if np.any(bad):
        flat = int(np.flatnonzero(bad.reshape(-1))[0])
        where = f"flat index {flat}"
        if offsets is not None:
            frame = int(np.searchsorted(offsets, flat, side="right") - 1)
            where = f"frame {frame}, pixel {flat - int(offsets[frame])}"
        raise ValueError(f"{name} must hold finite, non-negative depths (0 = no data); found {depth.reshape(-1)[flat]} at {where}")


# Rows of a (4, 6) map whose products with (left, top, right, bottom) must all be >= 0 (after the
# offsets below): left, top, W - right, H - bottom, right - left - 1, bottom - top - 1. One
# matrix product and one min instead of a dozen small ufunc calls.
_BOX_TERMS = np.array([[1, 0, 0, 0, -1, 0], [0, 1, 0, 0, 0, -1], [0, 0, -1, 0, 1, 0], [0, 0, 0, -1, 0, 1]],
                      dtype=np.int64)


def _boxes_inside(boxes: np.ndarray, intrinsics: Intrinsics) -> bool:
    terms = boxes @ _BOX_TERMS
    terms += (0, 0, intrinsics.width, intrinsics.height, -1, -1)
    return bool(terms.min() >= 0)


def check_boxes(boxes, n: int | None, intrinsics: Intrinsics) -> np.ndarray:
    """``(N, 4)`` int64 boxes ``(left, top, right, bottom)``, half-open, inside the image."""
    boxes = as_array("boxes", boxes, dtype=np.int64, ndim=2)
    if boxes.shape[1] != 4 or (n is not None and boxes.shape[0] != n):
        raise ValueError(f"boxes must have shape ({'N' if n is None else n}, 4) as (left, top, right, bottom), got {boxes.shape}")
    if boxes.shape[0] and _boxes_inside(boxes, intrinsics):
        return boxes
    left, top, right, bottom = boxes.T
    bad = (left < 0) | (top < 0) | (right > intrinsics.width) | (bottom > intrinsics.height) | (right <= left) | (bottom <= top)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"boxes[{i}] = {tuple(int(x) for x in boxes[i])} must satisfy 0 <= left < right <= {intrinsics.width} "
            f"and 0 <= top < bottom <= {intrinsics.height}")
    return boxes


def check_offsets(offsets, boxes: np.ndarray, total: int) -> np.ndarray:
    """``(N + 1,)`` int64 offsets into the flat depth array, consistent with the boxes."""
    n = boxes.shape[0]
    offsets = as_array("offsets", offsets, dtype=np.int64, ndim=1)
    if offsets.shape[0] != n + 1:
        raise ValueError(f"offsets must have shape (N + 1,) = ({n + 1},) for {n} boxes, got {offsets.shape}")
    widths, heights = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    if offsets[0] == 0 and np.array_equal(offsets[1:] - offsets[:-1], widths * heights) and offsets[-1] == total:
        return offsets  # boxes are valid (positive areas), so equal sizes also mean non-decreasing
    if offsets[0] != 0:
        raise ValueError(f"offsets[0] must be 0, got {int(offsets[0])}")
    if offsets[-1] != total:
        raise ValueError(f"offsets[-1] must equal depth.size = {total}, got {int(offsets[-1])}")
    sizes = np.diff(offsets)
    if np.any(sizes < 0):
        i = int(np.flatnonzero(sizes < 0)[0])
        raise ValueError(f"offsets must be non-decreasing; offsets[{i + 1}] = {int(offsets[i + 1])} < offsets[{i}] = {int(offsets[i])}")
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    if np.any(sizes != areas):
        i = int(np.flatnonzero(sizes != areas)[0])
        raise ValueError(f"frame {i}: offsets give {int(sizes[i])} pixels but boxes[{i}] has area {int(areas[i])}")
    return offsets


def check_refs(refs, n: int) -> np.ndarray:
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


def check_out(out, n: int, grid: VoxelGrid, dtype=np.uint8) -> np.ndarray:
    """A caller-given ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` grid, or a new one when ``None``."""
    g = grid.grid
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


def check_threads(threads) -> int:
    """``None`` means all cores; otherwise a positive int."""
    import os
    if threads is None:
        return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
    return int(threads)


def check_batch(depth, boxes, offsets, refs, aug, intrinsics: Intrinsics):
    """All structural checks of a ragged batch; returns the normalised arrays."""
    depth = check_depth("depth", depth)
    if depth.ndim != 1:
        raise ValueError(f"depth must be the flat concatenation of the crops (1-D), got shape {depth.shape}; "
                         "use voxelize_depth_padded for an (N, H, W) batch")
    boxes = check_boxes(boxes, None, intrinsics)
    n = boxes.shape[0]
    offsets = check_offsets(offsets, boxes, depth.size)
    refs = check_refs(refs, n)
    aug = check_aug(aug, n)
    return depth, boxes, offsets, refs, aug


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
