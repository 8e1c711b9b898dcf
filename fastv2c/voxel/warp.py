"""``backend="warp"``: the voxel transform as NVIDIA Warp kernels on torch tensors, CUDA or CPU.

Same functions and arguments as :mod:`fastv2c.voxel.reference`; inputs may be torch tensors (all on
one device: the device of ``depth``, or of ``points`` for :func:`voxelize_points`) or NumPy arrays
(moved to a torch CPU tensor, or, for the small per-frame arrays, to ``depth``'s device). Results
follow ``depth`` (``points``): torch tensors on its device for a tensor, NumPy arrays for a NumPy
array (a caller's ``out`` is returned as given).
Tensors are shared with Warp without copies and kernels run on torch's current CUDA stream,
so the calls compose with torch code; the grid is written straight into ``out``.

Warp is imported and initialised on the first call, not when :mod:`fastv2c` is imported, with
its kernel cache in ``$FASTV2C_CACHE/warp`` (default ``~/.cache/fastv2c/warp``). The first call
on a machine compiles all kernels of :mod:`fastv2c.voxel._warp_kernels` at once (on Warp's CPU device
through its bundled Clang; on CUDA through NVRTC), which takes seconds; later runs load them from
the cache (timings in the README).
Under CUDA graph capture, make one call on the capture stream first so the module is loaded.

``check_values=True`` (the default) checks the values of the inputs: boxes and offsets are
checked on the host before the launch, depth NaN/inf/negative/beyond ``MAX_DEPTH_MM`` by a flag
that the kernel sets, read back after it. Both sync a GPU. Pass ``check_values=False`` inside
CUDA graph capture or ``torch.compile``: then only metadata (device, dtype, shape, contiguity) is
checked; kernels still never read or write outside their arrays, but results for invalid values
are undefined.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np
import torch

from fastv2c import checks as check
from fastv2c.crops import CropBatch
from fastv2c.spec import (DEFAULT_GRID, MSRA_INTRINSICS, REFINE_ITERATIONS, REFINE_TOLERANCE_MM, Intrinsics, VoxelGrid,
                   affine_maps, pack_affine)

#: Output dtypes the kernels write (bfloat16 through an int16 view of its bits).
OUT_DTYPES = (torch.uint8, torch.float32, torch.bfloat16)
DEPTH_DTYPES = (torch.float32, torch.uint16)
_INT32_MAX = 2**31 - 1
_MAX_CELLS = _INT32_MAX  # kernels index the flat N * G**3 output grid with int32
#: Threads of a CUDA block of the reference-point kernel, one block a frame (fixed, so the summation
#: order is too). Warp's CPU device runs one lane a block.
REFINE_BLOCK = 512

_lock = threading.Lock()
_kernels = None
_streams: dict = {}


def cache_dir() -> Path:
    """Where Warp keeps compiled kernels: ``$FASTV2C_CACHE/warp`` or ``~/.cache/fastv2c/warp``."""
    root = os.environ.get("FASTV2C_CACHE")
    if root:
        return Path(root).expanduser() / "warp"
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "fastv2c" / "warp"


def kernels():
    """The kernel module, importing and initialising Warp on first use (cache dir set before ``wp.init``)."""
    global _kernels
    if _kernels is None:
        with _lock:
            if _kernels is None:
                try:
                    import warp as wp
                except ImportError as exc:  # warp-lang is the optional extra fastv2c[gpu]
                    raise ImportError("backend='warp' needs NVIDIA Warp: pip install 'fastv2c[gpu]' "
                                      "(or pip install warp-lang)", name="warp") from exc
                if wp.config.kernel_cache_dir is None:  # respect a cache folder the user chose
                    wp.config.kernel_cache_dir = str(cache_dir())
                if wp.config.log_level == wp.LOG_INFO:  # no banner or per-module load lines
                    wp.config.log_level = wp.LOG_WARNING
                _init_without_driver_warning(wp)
                from fastv2c.voxel import _warp_kernels
                _kernels = _warp_kernels
    return _kernels


#: The line Warp's native init prints to fd 2 on every machine without a CUDA driver (no option turns it off).
_NO_DRIVER_LINE = b"Could not find or load the NVIDIA CUDA driver"


def _init_without_driver_warning(wp) -> None:
    """``wp.init()`` with its no-CUDA-driver warning dropped and any other output on fd 2 written back.

    Warp 1.x prints that line from C (``fprintf(stderr)``) whenever ``libcuda`` does not load, with no
    config setting or init option against it, so fd 2 itself is redirected for the call. A CUDA
    tensor later still gets a clear error (:func:`_wp_device_and_stream`).
    """
    import sys
    import tempfile
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no fd 2 (a daemon) or a stderr without one
        wp.init()
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()  # Python's own writes during init belong to the capture too
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            kept = [line for line in captured.read().splitlines(keepends=True) if _NO_DRIVER_LINE not in line]
            if kept:
                os.write(2, b"".join(kept))


def _warp_lib():
    """The ``warp`` module, initialised by :func:`kernels` (which names the extra to install when missing)."""
    kernels()
    import warp
    return warp


def _wp_device_and_stream(device: torch.device):
    """Warp device for a torch device, and for CUDA the Warp view of torch's current stream."""
    wp = _warp_lib()
    if device.type == "cpu":
        return "cpu", None
    if device.type != "cuda":
        raise ValueError(f"backend='warp' runs on CPU or CUDA tensors, got device {device}")
    ts = torch.cuda.current_stream(device)
    key = (device.index, ts.cuda_stream)
    stream = _streams.get(key)
    if stream is None:
        if not wp.is_cuda_available():
            raise RuntimeError(f"depth is on {device} but Warp could not load the NVIDIA CUDA driver (libcuda); "
                               "fix the driver install, or pass CPU tensors for Warp's CPU device")
        stream = _streams[key] = wp.stream_from_torch(ts)
    return stream.device, stream


def _wp(t: torch.Tensor, dtype=None):
    wp = _warp_lib()
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


# ---------------------------------------------------------------------------------------- inputs

def _depth_tensor(depth, ndim: int) -> torch.Tensor:
    """``depth`` as a float32 torch tensor (uint16 widened exactly), dtype/shape/contiguity/size checked."""
    if not isinstance(depth, torch.Tensor):
        arr = check.check_depth("depth", depth)
        if arr.ndim != ndim:
            raise ValueError(_depth_shape_message(ndim, arr.shape))
        depth = torch.from_numpy(arr.astype(np.float32, copy=False))
    check.check_tensor("depth", depth, dtypes=DEPTH_DTYPES)
    if depth.dim() != ndim:
        raise ValueError(_depth_shape_message(ndim, tuple(depth.shape)))
    if depth.numel() > _INT32_MAX:  # kernels index pixels with int32 (NumPy input too)
        raise ValueError(f"depth has {depth.numel()} pixels, more than the 2**31 - 1 one launch can address; split the batch")
    return depth if depth.dtype == torch.float32 else depth.to(torch.float32)


def _for_caller(result: torch.Tensor, depth):
    """``result`` in the caller's type: a NumPy array (no copy, CPU) when ``depth`` was not a tensor."""
    return result if isinstance(depth, torch.Tensor) else result.numpy()


def _depth_shape_message(ndim: int, shape) -> str:
    if ndim == 1:
        return (f"depth must be the flat concatenation of the crops (1-D), got shape {shape}; "
                "use voxelize_depth_padded for an (N, H, W) batch")
    return f"depth must have shape (N, H, W), got {shape}"


def _numpy(value):
    """A host copy (a sync for GPU tensors) of a per-frame argument, for the NumPy checks."""
    return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value


def _on_device(value, device, dtype) -> torch.Tensor:
    """Small per-frame array -> contiguous tensor of ``dtype`` on ``device``."""
    if isinstance(value, torch.Tensor):
        return value.to(device=device, dtype=dtype).contiguous()
    arr = np.ascontiguousarray(value)
    if not arr.flags.writeable:  # a CropBatch's boxes: torch warns on read-only arrays
        arr = arr.copy()
    return torch.as_tensor(arr, dtype=dtype).to(device)


def _metadata(name: str, value, device, shape) -> None:
    """The checks that need no values (for ``check_values=False`` on GPU tensors)."""
    if isinstance(value, torch.Tensor):
        check.check_tensor(name, value, device=device, shape=shape)
        if value.dtype == torch.bool or value.is_complex():
            raise TypeError(f"{name} must be a real numeric tensor, got dtype {value.dtype}")
    else:
        check.as_array(name, value, shape=shape)


def _upload(device, parts: list) -> list:
    """NumPy arrays of 4-byte dtypes -> tensors on ``device``: on CUDA one pinned, asynchronous copy
    (a pageable copy would wait for all queued GPU work, e.g. the previous training step)."""
    if device.type == "cpu":
        return [torch.from_numpy(np.ascontiguousarray(p)) for p in parts]
    words = [np.ascontiguousarray(p).reshape(-1).view(np.int32) for p in parts]
    staged = torch.empty(sum(w.size for w in words), dtype=torch.int32, pin_memory=True)
    if staged.numel():
        staged.numpy()[:] = np.concatenate(words)
    on_device = staged.to(device, non_blocking=True)
    out, at = [], 0
    for p, w in zip(parts, words):
        t = on_device[at:at + w.size]
        at += w.size
        out.append((t.view(torch.float32) if p.dtype == np.float32 else t).view(p.shape))
    return out


def _frame_inputs(depth_t, boxes, offsets, refs, aug, *, check_values: bool, intrinsics: Intrinsics,
                  grid: VoxelGrid, padded_shape=None, checked: bool = False):
    """Per-frame arguments checked and on ``depth``'s device: int32 boxes ``(N, 4)``, int32 offsets
    ``(N + 1,)`` (``None`` without ``offsets``), float32 packed maps ``(N, 12)`` (``None`` without
    ``refs``), and N. ``checked``: ``boxes`` and ``offsets`` are a :class:`~fastv2c.crops.CropBatch`'s,
    checked when it was built (host arrays), so only ``refs`` and ``aug`` are checked here.

    Host arrays (NumPy, or all on a CPU device) are always checked (it costs no sync), the maps are
    the exact :func:`spec.affine_maps`, and all go up in one copy. When any is a GPU tensor, the
    work stays on the GPU: values are checked on a host copy only with ``check_values``, and the
    maps come from :func:`fastv2c.voxel.torch_spec.affine_maps_torch` (same float64 formula).
    """
    check.check_grid(grid)
    check.check_intrinsics(intrinsics)  # also on the unchecked path: _cam would take a 4-tuple as pixel constants
    device = depth_t.device
    given = {"boxes": boxes, "offsets": offsets, "refs": refs, "aug": aug}
    for name, value in given.items():
        if isinstance(value, torch.Tensor) and value.device != device:
            raise ValueError(f"{name} is on {value.device} but depth is on {device}; put all inputs on one device")
    on_host = device.type == "cpu" or not any(isinstance(v, torch.Tensor) for v in given.values())
    if on_host or check_values:
        boxes_h = boxes if checked else check.check_boxes(_numpy(boxes), None, intrinsics)
        n = boxes_h.shape[0]
        offsets_h = offsets if checked or offsets is None else \
            check.check_offsets(_numpy(offsets), boxes_h, depth_t.numel())
        if refs is not None:
            refs_h, aug_h = check.check_refs(_numpy(refs), n), check.check_aug(_numpy(aug), n)
        if padded_shape is not None:
            _check_padded_boxes(boxes_h, padded_shape)
    if on_host:
        parts = [boxes_h.astype(np.int32)]
        if offsets is not None:
            parts.append(offsets_h.astype(np.int32))
        if refs is not None:
            parts.append(pack_affine(*affine_maps(refs_h, aug_h, grid)))
        tensors = _upload(device, parts)
        boxes_t = tensors.pop(0)
        offsets_t = tensors.pop(0) if offsets is not None else None
        affine_t = tensors.pop(0) if refs is not None else None
        return boxes_t, offsets_t, affine_t, n
    if not check_values:
        _metadata("boxes", boxes, device, (None, 4))
        n = int((boxes.shape if isinstance(boxes, torch.Tensor) else np.shape(boxes))[0])
        if offsets is not None:
            _metadata("offsets", offsets, device, (n + 1,))
        if refs is not None:
            _metadata("refs", refs, device, (n, 3))
        if aug is not None:
            _metadata("aug", aug, device, (n, 5))
    boxes_t = _on_device(boxes, device, torch.int32)
    offsets_t = None if offsets is None else _on_device(offsets, device, torch.int32)
    affine_t = None
    if refs is not None:
        from fastv2c.voxel.torch_spec import affine_maps_torch, pack_affine_torch
        aug_t = None if aug is None else _on_device(aug, device, torch.float64)
        affine_t = pack_affine_torch(*affine_maps_torch(_on_device(refs, device, torch.float64), aug_t, grid))
    return boxes_t, offsets_t, affine_t, n


def _maps(refs, aug, n: int, device, *, check_values: bool, grid: VoxelGrid) -> torch.Tensor:
    """Only the packed ``(N, 12)`` maps, with the rules of :func:`_frame_inputs`."""
    for name, value in (("refs", refs), ("aug", aug)):
        if isinstance(value, torch.Tensor) and value.device != device:
            raise ValueError(f"{name} is on {value.device} but the batch is on {device}; put all inputs on one device")
    on_host = device.type == "cpu" or not any(isinstance(v, torch.Tensor) for v in (refs, aug))
    if on_host or check_values:
        refs_h, aug_h = check.check_refs(_numpy(refs), n), check.check_aug(_numpy(aug), n)
    if on_host:
        return _upload(device, [pack_affine(*affine_maps(refs_h, aug_h, grid))])[0]
    _metadata("refs", refs, device, (n, 3))
    from fastv2c.voxel.torch_spec import affine_maps_torch, pack_affine_torch
    aug_t = None if aug is None else _on_device(aug, device, torch.float64)
    return pack_affine_torch(*affine_maps_torch(_on_device(refs, device, torch.float64), aug_t, grid))


def _check_padded_boxes(boxes: np.ndarray, shape) -> None:
    h, w = boxes[:, 3] - boxes[:, 1], boxes[:, 2] - boxes[:, 0]
    bad = (h > shape[1]) | (w > shape[2])
    if boxes.shape[0] != shape[0]:
        raise ValueError(f"boxes must have shape ({shape[0]}, 4) for depth of shape {tuple(shape)}, got {boxes.shape}")
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"boxes[{i}] = {tuple(int(x) for x in boxes[i])} needs a {h[i]} x {w[i]} crop, "
                         f"which does not fit the padded depth of shape {tuple(shape[1:])}")


def _out_dtype(dtype) -> torch.dtype:
    if isinstance(dtype, torch.dtype):
        t = dtype
    elif isinstance(dtype, str) and dtype in ("bfloat16", "bf16"):
        t = torch.bfloat16
    else:
        try:
            t = {np.dtype(np.uint8): torch.uint8, np.dtype(np.float32): torch.float32}.get(np.dtype(dtype))
        except TypeError:
            t = None
    if t not in OUT_DTYPES:
        raise TypeError(f"dtype must be uint8, float32 or bfloat16, got {dtype!r}")
    return t


def _out_tensor(out, n: int, grid: VoxelGrid, dtype, device, numpy_result: bool = False):
    """``(out tensor, value to return)``: a caller's grid (tensor or NumPy array) checked, or a new one
    (its NumPy view when ``numpy_result``; TypeError for bfloat16 then, which NumPy lacks)."""
    g = grid.grid
    _check_cells(n, g)  # before allocating a new grid; the launches check again for a caller's ``out``
    if out is None:
        t = torch.empty((n, 1, g, g, g), dtype=_out_dtype(dtype), device=device)
        if numpy_result and t.dtype == torch.bfloat16:
            raise TypeError("dtype bfloat16 has no NumPy equivalent: pass depth as a torch tensor for a bfloat16 "
                            "grid, or dtype=np.uint8 / np.float32")
        return t, (t.numpy() if numpy_result else t)
    given = out
    if isinstance(out, np.ndarray):
        if device.type != "cpu":
            raise ValueError(f"out is a NumPy array but depth is on {device}; pass a tensor on {device}")
        if not out.flags.writeable:
            raise ValueError("out must be writeable (it is filled in place)")
        out = torch.from_numpy(out)
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"out must be a torch.Tensor or numpy.ndarray, got {type(out).__name__}")
    check.check_tensor("out", out, device=device, dtypes=OUT_DTYPES)
    if tuple(out.shape) not in ((n, 1, g, g, g), (n, g, g, g)):
        raise ValueError(f"out must have shape ({n}, 1, {g}, {g}, {g}) or ({n}, {g}, {g}, {g}), got {tuple(out.shape)}")
    return out, given


def _target(out: torch.Tensor):
    """Flat Warp view of ``out`` and the value of an occupied voxel, per dtype."""
    wp = _warp_lib()
    flat = out.view(-1)
    if out.dtype == torch.bfloat16:
        return _wp(flat.view(torch.int16)), wp.int16(0x3F80), wp.int16
    if out.dtype == torch.float32:
        return _wp(flat), wp.float32(1.0), wp.float32
    return _wp(flat), wp.uint8(1), wp.uint8


def _cam(cam):
    """``vec4(cx, cy, ifx, ify)`` from an :class:`Intrinsics` or its four float32 pixel constants."""
    wp = _warp_lib()
    if isinstance(cam, Intrinsics):
        cam = cam.pixel_constants()
    return wp.vec4(*(float(c) for c in cam))


def _bad_flag(device) -> torch.Tensor:
    return torch.full((1,), _INT32_MAX, dtype=torch.int32, device=device)


def _raise_bad_depth(flag: torch.Tensor, depth_flat: torch.Tensor, offsets_t) -> None:
    """Read the kernel's flag (a sync on GPU) and raise the same message as :func:`check_depth_values`."""
    first = int(flag.item())
    if first == _INT32_MAX:
        return
    where = check.pixel_location(first, None if offsets_t is None else offsets_t.cpu().numpy())
    raise check.depth_error("depth", float(depth_flat[first].item()), where)


# ------------------------------------------------------------------------------------ voxelizers

def _check_cells(n: int, grid: int, out=None) -> None:
    """Refuse a launch whose flat output (``n * grid**3`` cells, or ``out``'s size) int32 cannot index."""
    cells = max(int(n) * int(grid) ** 3, 0 if out is None else out.numel())
    if cells > _MAX_CELLS:
        raise ValueError(f"{n} frames of {grid}^3 voxels ({cells} cells) exceeds 2**31-1 cells, the most one launch "
                         f"can address with int32 indices; split the batch")


def _zero_and_prepare(depth_t, out, n: int, grid: int):
    """Check the cell count and zero ``out``; ``None`` for an empty batch, else the kernels, Warp device,
    stream and output view. Every launch (checked calls, unchecked calls, the torch custom ops) goes
    through here, so the int32 cell limit holds for a caller-provided ``out`` too."""
    _check_cells(n, grid, out)
    k = kernels()
    out.zero_()
    if depth_t.numel() == 0:
        return None
    device, stream = _wp_device_and_stream(depth_t.device)
    return (k, device, stream, *_target(out))


def launch_ragged(depth_t, offsets_t, boxes_t, affine_t, out, grid: int, cam, flag) -> None:
    """Zero ``out`` and launch the ragged kernel on checked device tensors (no sync; graph-capturable).

    ``depth_t`` float32 ``(P,)``, ``offsets_t`` int32 ``(N + 1,)``, ``boxes_t`` int32 ``(N, 4)``,
    ``affine_t`` float32 ``(N, 12)``, ``cam`` the four floats of :meth:`Intrinsics.pixel_constants`,
    ``flag`` int32 ``(1,)`` preset to ``2**31 - 1`` (lowered to the first bad pixel's index).
    """
    wp = _warp_lib()
    launch = _zero_and_prepare(depth_t, out, boxes_t.shape[0], grid)
    if launch is None:
        return
    k, device, stream, target, one, wtype = launch
    wp.launch(k.RAGGED[wtype], dim=depth_t.numel(), device=device, stream=stream,
              inputs=[_wp(depth_t), _wp(offsets_t), _wp(boxes_t), _wp(affine_t), _cam(cam),
                      boxes_t.shape[0], grid, one, target, _wp(flag)])


def launch_padded(depth_t, boxes_t, affine_t, out, grid: int, cam, flag) -> None:
    """Zero ``out`` and launch the padded kernel, ``depth_t`` float32 ``(N, H, W)`` (no sync; graph-capturable)."""
    wp = _warp_lib()
    launch = _zero_and_prepare(depth_t, out, depth_t.shape[0], grid)
    if launch is None:
        return
    k, device, stream, target, one, wtype = launch
    wp.launch(k.PADDED[wtype], dim=tuple(depth_t.shape), device=device, stream=stream,
              inputs=[_wp(depth_t), _wp(boxes_t), _wp(affine_t), _cam(cam), grid, one, target, _wp(flag)])


def voxelize_depth(depth, boxes, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID,
                   intrinsics: Intrinsics = MSRA_INTRINSICS, dtype=np.uint8, check_values: bool = True):
    """Ragged batch of depth crops -> occupancy grids ``(N, 1, G, G, G)`` on ``depth``'s device.

    Args:
        depth: ``(P,)`` float32 or uint16 tensor/array, the crops row-major and concatenated.
        boxes: ``(N, 4)`` integer ``(left, top, right, bottom)``; offsets: ``(N + 1,)`` integer.
        refs: ``(N, 3)`` mm; aug: ``(N, 5)`` ``(scale, theta_rad, tx, ty, tz)`` or ``None``.
        out: optional ``(N, 1, G, G, G)`` or ``(N, G, G, G)`` uint8/float32/bfloat16 tensor on the
            same device (or a NumPy array for CPU input), zeroed and filled in place.
        dtype: dtype of a new ``out``: ``np.uint8``/``np.float32``, or torch uint8/float32/bfloat16.
        check_values: check values (syncs a GPU); see the module docstring.

    Returns:
        ``out``; when ``None``, a new torch tensor on ``depth``'s device, or a NumPy array when
        ``depth`` is one (then ``dtype`` bfloat16 is a TypeError).

    The array spelling of :func:`voxelize_batch` (the arrays become a :class:`~fastv2c.crops.CropBatch`),
    except with ``check_values=False`` and boxes or offsets on a GPU: then only their metadata is checked.
    """
    check.require("refs", refs)
    if _unchecked_on_device(depth, boxes, offsets, check_values):
        depth_t = _depth_tensor(depth, 1)
        inputs = _frame_inputs(depth_t, boxes, offsets, refs, aug, check_values=False, intrinsics=intrinsics, grid=grid)
        return _voxelize_ragged(depth, depth_t, inputs, out, grid, intrinsics, dtype, check_values=False)
    return voxelize_batch(CropBatch(depth, boxes, offsets, intrinsics), refs, aug, out, grid=grid, dtype=dtype,
                          check_values=check_values)


def voxelize_batch(crops: CropBatch, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID, dtype=np.uint8,
                   check_values: bool = True):
    """:func:`voxelize_depth` of a checked :class:`~fastv2c.crops.CropBatch` on its depth's device (a NumPy
    batch runs on Warp's CPU device and gives NumPy arrays)."""
    check.require("refs", refs)
    depth_t = _depth_tensor(crops.depth, 1)
    inputs = _frame_inputs(depth_t, crops.boxes, crops.offsets, refs, aug, check_values=check_values,
                           intrinsics=crops.intrinsics, grid=grid, checked=True)
    return _voxelize_ragged(crops.depth, depth_t, inputs, out, grid, crops.intrinsics, dtype, check_values=check_values)


def _unchecked_on_device(depth, boxes, offsets, check_values: bool) -> bool:
    """The graph-capture form: ``check_values=False`` with GPU tensors for the crops, which a
    :class:`~fastv2c.crops.CropBatch` would copy to the host (a sync) to check."""
    on_gpu = isinstance(depth, torch.Tensor) and depth.device.type != "cpu"
    return not check_values and on_gpu and any(isinstance(v, torch.Tensor) for v in (boxes, offsets))


def _voxelize_ragged(depth, depth_t, inputs, out, grid: VoxelGrid, intrinsics: Intrinsics, dtype, *,
                     check_values: bool):
    """Allocate or check ``out``, launch the ragged kernel, read its flag when ``check_values``."""
    boxes_t, offsets_t, affine_t, n = inputs
    device = depth_t.device
    out_t, result = _out_tensor(out, n, grid, dtype, device, not isinstance(depth, torch.Tensor))
    flag = _bad_flag(device)
    launch_ragged(depth_t, offsets_t, boxes_t, affine_t, out_t, grid.grid, intrinsics, flag)
    if check_values:
        _raise_bad_depth(flag, depth_t, offsets_t)
    return result


def voxelize_depth_padded(depth, boxes, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID,
                          intrinsics: Intrinsics = MSRA_INTRINSICS, dtype=np.uint8, check_values: bool = True):
    """:func:`voxelize_depth` for a fixed-shape ``(N, H, W)`` batch: crop i is ``depth[i, :h_i, :w_i]``.

    The form for CUDA graphs and ``torch.compile`` (shapes do not depend on the crops); values
    outside each crop are padding and never read as depth. Returns as :func:`voxelize_depth`.
    """
    check.require("refs", refs)
    depth_t = _depth_tensor(depth, 3)
    device = depth_t.device
    boxes_t, _, affine_t, n = _frame_inputs(depth_t, boxes, None, refs, aug, check_values=check_values,
                                            intrinsics=intrinsics, grid=grid, padded_shape=tuple(depth_t.shape))
    if n != depth_t.shape[0]:
        raise ValueError(f"boxes must have shape ({depth_t.shape[0]}, 4) for depth of shape {tuple(depth_t.shape)}, "
                         f"got {tuple(boxes_t.shape)}")
    out_t, result = _out_tensor(out, n, grid, dtype, device, not isinstance(depth, torch.Tensor))
    flag = _bad_flag(device)
    launch_padded(depth_t, boxes_t, affine_t, out_t, grid.grid, intrinsics, flag)
    if check_values:
        _raise_bad_depth(flag, depth_t.view(-1), None)
    return result


# ---------------------------------------------------------------------------------- point clouds

POINT_DTYPES = (torch.float32, torch.float64)


def _points_tensor(points: torch.Tensor) -> torch.Tensor:
    """A ``(P, 3)`` points tensor as float32 (float64 rounded once, on its device); metadata checked, no sync."""
    if points.dtype not in POINT_DTYPES:
        raise check.points_dtype_error("points", points.dtype)
    if points.dim() != 2 or points.shape[1] != 3:
        raise check.points_shape_error("points", points.shape)
    check.check_tensor("points", points)
    if points.shape[0] > _INT32_MAX:  # one thread per point, int32 offsets
        raise ValueError(f"points has {points.shape[0]} rows, more than the 2**31 - 1 one launch can address; split the batch")
    return points if points.dtype == torch.float32 else points.to(torch.float32)


def _cloud_offsets(offsets, total: int, device, *, check_values: bool):
    """``(offsets int32 (N + 1,) on device, N)``: host arrays always checked, a GPU tensor only with
    ``check_values`` (a sync); unchecked, only its metadata."""
    if isinstance(offsets, torch.Tensor) and offsets.device != device:
        raise ValueError(f"offsets is on {offsets.device} but points is on {device}; put all inputs on one device")
    on_device = isinstance(offsets, torch.Tensor) and device.type != "cpu"
    if not on_device or check_values:
        offsets_h = check.check_point_offsets(_numpy(offsets), total)
        if not on_device:
            return _upload(device, [offsets_h.astype(np.int32)])[0], offsets_h.shape[0] - 1
    else:
        _metadata("offsets", offsets, device, (None,))
        if offsets.shape[0] == 0:
            raise ValueError("offsets must have shape (N + 1,) for N clouds, got (0,); an empty batch has offsets [0]")
    return _on_device(offsets, device, torch.int32), int(offsets.shape[0]) - 1


def launch_points(points_t, offsets_t, affine_t, out, grid: int, flag) -> None:
    """Zero ``out`` and launch the point kernel on checked device tensors (no sync; graph-capturable).

    ``points_t`` float32 ``(P, 3)``, ``offsets_t`` int32 ``(N + 1,)``, ``affine_t`` float32 ``(N, 12)``,
    ``flag`` int32 ``(1,)`` preset to ``2**31 - 1`` (lowered to the first non-finite point's row).
    """
    wp = _warp_lib()
    n = offsets_t.shape[0] - 1
    launch = _zero_and_prepare(points_t, out, n, grid)
    if launch is None:
        return
    k, device, stream, target, one, wtype = launch
    wp.launch(k.POINTS[wtype], dim=points_t.shape[0], device=device, stream=stream,
              inputs=[_wp(points_t, dtype=wp.vec3), _wp(offsets_t), _wp(affine_t), n, grid, one, target, _wp(flag)])


def voxelize_points(points, offsets, refs, aug=None, out=None, *, grid: VoxelGrid = DEFAULT_GRID, dtype=np.uint8,
                    check_values: bool = True):
    """Ragged batch of point clouds -> occupancy grids ``(N, 1, G, G, G)`` on ``points``' device.

    Args:
        points: ``(P, 3)`` float32 (or float64, rounded to float32 once) tensor/array, mm, the clouds concatenated.
        offsets: ``(N + 1,)`` integer, cloud i is ``points[offsets[i]:offsets[i + 1]]``.
        refs, aug, out, dtype, check_values: as :func:`voxelize_depth` (``check_values`` also covers the
            NaN/inf flag the kernel sets).

    Returns:
        ``out``; when ``None``, a new torch tensor on ``points``' device, or a NumPy array when ``points`` is one.
    """
    check.require("refs", refs)
    check.check_grid(grid)
    if isinstance(points, torch.Tensor):
        given = points
        points_t = _points_tensor(points)
        offsets_t, n = _cloud_offsets(offsets, points_t.shape[0], points_t.device, check_values=check_values)
    else:  # NumPy: the host checks, float64 rounded (and its overflow refused) as the other back ends do
        given = check.points_array("points", points)
        offsets_t, n = _cloud_offsets(offsets, given.shape[0], torch.device("cpu"), check_values=check_values)
        points_t = _points_tensor(torch.from_numpy(check.points_float32("points", given, offsets_t.numpy())))
    device = points_t.device
    affine_t = _maps(refs, aug, n, device, check_values=check_values, grid=grid)
    out_t, result = _out_tensor(out, n, grid, dtype, device, not isinstance(points, torch.Tensor))
    flag = _bad_flag(device)
    launch_points(points_t, offsets_t, affine_t, out_t, grid.grid, flag)
    if check_values:
        first = int(flag.item())
        if first != _INT32_MAX:  # the row as the caller gave it (a float64 one that overflowed float32 reads so)
            row = given[first]
            row = row.detach().cpu().numpy() if isinstance(row, torch.Tensor) else row
            raise check.point_error("points", row, check.point_location(first, offsets_t.cpu().numpy()))
    return result


def occupied_indices(depth, boxes, offsets, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID,
                     intrinsics: Intrinsics = MSRA_INTRINSICS, check_values: bool = True):
    """Compact grids: per frame the sorted unique int32 linear voxel indices, and int64 offsets ``(N + 1,)``.

    Voxelizes into a uint8 grid on the device and compacts it there (one sync, for the count).
    Returns ``(indices (K,) int32, index_offsets (N + 1,) int64)``, tensors on ``depth``'s device or
    NumPy arrays when ``depth`` is one; an empty batch gives no indices and offsets ``[0]``.
    """
    check.require("refs", refs)
    depth_t = _depth_tensor(depth, 1)
    grids = voxelize_depth(depth_t, boxes, offsets, refs, aug, grid=grid, intrinsics=intrinsics,
                           dtype=torch.uint8, check_values=check_values)
    return _compact(grids, grid, depth)


def occupied_indices_batch(crops: CropBatch, refs, aug=None, *, grid: VoxelGrid = DEFAULT_GRID,
                           check_values: bool = True):
    """:func:`occupied_indices` of a checked :class:`~fastv2c.crops.CropBatch`."""
    check.require("refs", refs)
    device_batch = crops if isinstance(crops.depth, torch.Tensor) else crops.to("cpu")
    grids = voxelize_batch(device_batch, refs, aug, grid=grid, dtype=torch.uint8, check_values=check_values)
    return _compact(grids, grid, crops.depth)


def _compact(grids: torch.Tensor, grid: VoxelGrid, depth):
    """Dense uint8 grids -> ``(indices, index_offsets)`` on their device, in ``depth``'s type."""
    flat = grids.view(grids.shape[0], grid.voxels)  # not -1: an empty batch has no size to infer
    frame, index = torch.nonzero(flat, as_tuple=True)  # row-major: sorted by frame, then index
    counts = torch.bincount(frame, minlength=flat.shape[0])
    index_offsets = torch.zeros(flat.shape[0] + 1, dtype=torch.int64, device=flat.device)
    index_offsets[1:] = torch.cumsum(counts, 0)
    return _for_caller(index.to(torch.int32), depth), _for_caller(index_offsets, depth)


# ----------------------------------------------------------------------------- reference points

def reference_points(depth, boxes, offsets, *, intrinsics: Intrinsics = MSRA_INTRINSICS,
                     cube_mm: float = DEFAULT_GRID.cube_mm, check_values: bool = True):
    """Centre-of-mass reference point of every crop (docs/design.md §3), ``(N, 3)`` float64 mm: a tensor on
    ``depth``'s device, or a NumPy array when ``depth`` is one.

    Float64 and a fixed reduction (one block a frame: each lane sums every ``REFINE_BLOCK``-th
    pixel in order, then the block adds the lanes in a fixed tree), so the result is deterministic;
    the whole refinement is one launch. Raises ``ValueError`` naming the frame when a crop has no
    valid pixel (with ``check_values=False`` that frame's point is NaN instead). The array spelling of
    :func:`reference_points_batch`, as :func:`voxelize_depth` is of :func:`voxelize_batch`.
    """
    if _unchecked_on_device(depth, boxes, offsets, check_values):
        depth_t = _depth_tensor(depth, 1)
        inputs = _frame_inputs(depth_t, boxes, offsets, None, None, check_values=False, intrinsics=intrinsics,
                               grid=DEFAULT_GRID)
        return _refine(depth, depth_t, inputs, intrinsics, check.check_cube(cube_mm), check_values=False)
    return reference_points_batch(CropBatch(depth, boxes, offsets, intrinsics), cube_mm=cube_mm,
                                  check_values=check_values)


def reference_points_batch(crops: CropBatch, *, cube_mm: float = DEFAULT_GRID.cube_mm, check_values: bool = True):
    """:func:`reference_points` of a checked :class:`~fastv2c.crops.CropBatch` on its depth's device."""
    depth_t = _depth_tensor(crops.depth, 1)
    inputs = _frame_inputs(depth_t, crops.boxes, crops.offsets, None, None, check_values=check_values,
                           intrinsics=crops.intrinsics, grid=DEFAULT_GRID, checked=True)
    return _refine(crops.depth, depth_t, inputs, crops.intrinsics, check.check_cube(cube_mm),
                   check_values=check_values)


def _refine(depth, depth_t, inputs, intrinsics: Intrinsics, cube_mm: float, *, check_values: bool):
    """The reference-point kernel on checked device inputs: ``(N, 3)`` float64 in ``depth``'s type."""
    boxes_t, offsets_t, _, n = inputs
    device = depth_t.device
    refs = torch.zeros((n, 3), dtype=torch.float64, device=device)
    if n == 0:
        return _for_caller(refs, depth)
    if check_values:
        flag = _bad_flag(device)
        wp = _warp_lib()
        wdev, stream = _wp_device_and_stream(device)
        wp.launch(kernels().scan_depth, dim=depth_t.numel(), device=wdev, stream=stream,
                  inputs=[_wp(depth_t), _wp(flag)])
    empty = _bad_flag(device)
    launch_refine(depth_t, offsets_t, boxes_t, intrinsics, cube_mm, refs, empty)
    if check_values:
        _raise_bad_depth(flag, depth_t, offsets_t)
        frame = int(empty.item())
        if frame != _INT32_MAX:
            raise ValueError(f"reference_points: frame {frame} has no valid (non-zero) depth pixels")
    return _for_caller(refs, depth)


def launch_refine(depth_t, offsets_t, boxes_t, cam, cube_mm: float, refs, empty, *, block: int = REFINE_BLOCK) -> None:
    """Launch the reference-point kernel on device tensors (no sync; graph-capturable): ``refs``
    float64 ``(N, 3)`` filled, ``empty`` int32 ``(1,)`` preset to ``2**31 - 1`` lowered to the first
    frame with no valid pixel (its row NaN). ``depth_t`` float32 ``(P,)``, ``offsets_t`` int32
    ``(N + 1,)``, ``boxes_t`` int32 ``(N, 4)``, ``cam`` as :func:`launch_ragged`'s; values unchecked
    (the kernel skips zero and inf depths and never reads outside ``depth_t``). ``block``: CUDA
    threads a frame (the summation order depends on it; ``bench/bench_refine.py`` times the choices)."""
    wp = _warp_lib()
    n = boxes_t.shape[0]
    if n == 0:
        return
    wdev, stream = _wp_device_and_stream(depth_t.device)
    wp.launch_tiled(kernels().refine_frames, dim=[n], block_dim=block, device=wdev, stream=stream,
                    inputs=[_wp(depth_t), _wp(offsets_t), _wp(boxes_t), _cam(cam), wp.float64(cube_mm / 2.0),
                            wp.float64(REFINE_TOLERANCE_MM), REFINE_ITERATIONS, _wp(refs, dtype=wp.vec3d),
                            _wp(empty)])
