"""The last loose library inputs of issue 14, item 5, over every back end (conftest's ``backend``:
numpy, cpp, warp-cpu, warp-cuda): each is refused with the argument named, or gives the empty result.

Boxes whose arithmetic overflows int64 or int32, ``cube_mm`` not a positive finite number, empty
batches, complex arrays, depths beyond ``MAX_DEPTH_MM`` (an error in crops, no data in full
frames), ``grid=88`` / a tuple for ``intrinsics``, ``threads=2**40``, ``refs=None``; and the Warp
back end's paper-cuts: its CUDA-driver warning on CPU-only machines and NumPy in -> NumPy out.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import make_backend

from fastv2c import voxel as dispatcher
from fastv2c.spec import MAX_DEPTH_MM, Intrinsics, VoxelGrid
from fastv2c.testing import msra_like_batch

GRID = VoxelGrid(grid=8)
B = msra_like_batch(3, seed=77)
WIDE = Intrinsics(width=2 ** 40, height=2 ** 40)  # a camera wider than any box may reach


def _raises(exc, words, call, *args, **kwargs):
    """``call(*args, **kwargs)`` raises ``exc`` whose message holds every one of ``words``."""
    with pytest.raises(exc) as info:
        call(*args, **kwargs)
    for w in words:
        assert w in str(info.value), f"{w!r} not in {str(info.value)!r}"


def _voxelize(backend, depth=None, boxes=None, offsets=None, refs=None, aug=None, **kwargs):
    """``voxelize_depth`` of ``backend`` on B with the given arguments changed (depth on its device)."""
    depth = B.depth if depth is None else depth
    return backend.module.voxelize_depth(backend.depth(depth), B.boxes if boxes is None else boxes,
                                         B.offsets if offsets is None else offsets,
                                         B.refs if refs is None else refs, aug, grid=kwargs.pop("grid", GRID), **kwargs)


def _empty_batch():
    return np.zeros(0, np.float32), np.zeros((0, 4), np.int64), np.zeros(1, np.int64), np.zeros((0, 3))


# ---- boxes and offsets whose arithmetic overflows -------------------------------------------------

OVERFLOW_BOX = [[2 ** 63 - 1, 0, 399 - 2 ** 63, 1]]  # right - left wraps around int64 to +400


def test_box_overflowing_int64_is_refused(backend):
    depth = np.full(400, 300, np.float32)
    words = ("boxes[0] = (9223372036854775807, 0, -9223372036854775409, 1) must satisfy 0 <= left < right <= 320",)
    _raises(ValueError, words, backend.module.reference_points, backend.depth(depth), np.array(OVERFLOW_BOX), [0, 400])
    _raises(ValueError, words, backend.module.voxelize_depth, backend.depth(depth), np.array(OVERFLOW_BOX), [0, 400],
            np.zeros((1, 3)), grid=GRID)


def test_box_beyond_int32_is_refused(backend):
    """Inside a (huge) camera but past 2**24: Warp's int32 pixel indices used to wrap silently."""
    depth = np.full(400, 300, np.float32)
    box = np.array([[2 ** 32, 0, 2 ** 32 + 400, 1]])
    _raises(ValueError, ("boxes[0] = (4294967296, 0, 4294967696, 1)", "2**24 at most"),
            backend.module.reference_points, backend.depth(depth), box, [0, 400], intrinsics=WIDE)


def test_box_area_overflowing_int64_is_refused(backend):
    _raises(ValueError, ("boxes[0]", "<= 16777216"), backend.module.reference_points,
            backend.depth(np.zeros(4, np.float32)), np.array([[0, 0, 2 ** 32, 2 ** 32]]), [0, 4], intrinsics=WIDE)


def test_offsets_wrapping_around_int64_are_refused(backend):
    """65536 boxes of 2**48 pixels: their offsets wrap past 2**64 back to 0 == depth.size, and each
    difference still equals its area, so the old checks (Python and native) let the kernels read
    past the end of an empty depth array."""
    n = 2 ** 16
    boxes = np.tile(np.array([[0, 0, 2 ** 24, 2 ** 24]], np.int64), (n, 1))
    with np.errstate(over="ignore"):
        offsets = np.concatenate([[0], np.cumsum(np.full(n, 2 ** 48, np.int64))])
    assert offsets[-1] == 0
    camera = Intrinsics(width=2 ** 24, height=2 ** 24)
    _raises(ValueError, ("offsets must be non-decreasing",), backend.module.reference_points,
            backend.depth(np.zeros(0, np.float32)), boxes, offsets, intrinsics=camera)


@pytest.mark.parametrize("changes,words", [
    (dict(boxes=np.array([[2 ** 64 - 1, 0, 10, 10]] * 3, np.uint64)), "boxes holds 18446744073709551615, outside"),
    (dict(boxes=np.array([[1e300, 0, 10, 10]] * 3)), "boxes holds 1e+300, outside the int64 range"),
    (dict(offsets=np.array([0, 1, 2, 2.0 ** 63])), "offsets holds 9.223372036854776e+18, outside the int64 range"),
], ids=["uint64-box", "float-box", "float-offset"])
def test_integers_beyond_int64_are_not_wrapped(backend, changes, words):
    """A cast to int64 used to wrap these (2**64 - 1 became -1) before the range checks saw them."""
    _raises(ValueError, (words,), _voxelize, backend, **changes)


def test_native_core_refuses_wrapping_offsets_itself():
    """The same offsets straight to the C++ module, past the Python checks."""
    core = pytest.importorskip("fastv2c.voxel._core")
    n = 2 ** 16
    boxes = np.tile(np.array([[0, 0, 2 ** 24, 2 ** 24]], np.int64), (n, 1))
    with np.errstate(over="ignore"):
        offsets = np.concatenate([[0], np.cumsum(np.full(n, 2 ** 48, np.int64))])
    _raises(ValueError, ("offsets must be non-decreasing and at most the number of depth values",),
            core.reference_points, np.zeros(0, np.float32), boxes, offsets, (160.0, 120.0, 0.004, 0.004), 200.0, 1)


# ---- cube_mm ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("cube", [0, -200, np.nan, np.inf])
def test_bad_cube_refused(backend, cube):
    _raises(ValueError, ("cube_mm must be a positive finite number of mm", f"got {cube!r}"),
            backend.module.reference_points, backend.depth(B.depth), B.boxes, B.offsets, cube_mm=cube)


@pytest.mark.parametrize("cube", ["200", True, 1 + 2j, None])
def test_cube_not_a_number_refused(backend, cube):
    _raises(TypeError, ("cube_mm must be a number of mm",),
            backend.module.reference_points, backend.depth(B.depth), B.boxes, B.offsets, cube_mm=cube)


@pytest.mark.parametrize("cube", [0.0, np.nan])
def test_bad_cube_refused_by_segmentation(host_backend, cube):
    images = np.full((1, 6, 6), 500.0, np.float32)
    _raises(ValueError, ("cube_mm must be a positive finite number of mm",),
            dispatcher.segment_hands, images, cube_mm=cube, backend=host_backend.name)


# ---- empty batches -----------------------------------------------------------------------------------

def test_empty_batch_gives_empty_results(backend):
    depth, boxes, offsets, refs = _empty_batch()
    grids = backend.module.voxelize_depth(backend.depth(depth), boxes, offsets, refs, grid=GRID)
    assert backend.numpy(grids).shape == (0, 1, 8, 8, 8)
    indices, index_offsets = backend.module.occupied_indices(backend.depth(depth), boxes, offsets, refs, grid=GRID)
    assert backend.numpy(indices).shape == (0,) and backend.numpy(indices).dtype == np.int32
    assert backend.numpy(index_offsets).tolist() == [0]
    assert backend.numpy(backend.module.reference_points(backend.depth(depth), boxes, offsets)).shape == (0, 3)


def test_empty_batch_into_a_given_out(backend):
    depth, boxes, offsets, refs = _empty_batch()
    out = np.zeros((0, 1, 8, 8, 8), np.uint8)
    if backend.device is not None:
        out = torch.from_numpy(out).to(backend.device)
    assert backend.module.voxelize_depth(backend.depth(depth), boxes, offsets, refs, None, out, grid=GRID) is out


# ---- complex input -------------------------------------------------------------------------------------

COMPLEX_CASES = [
    (dict(aug=np.tile([1 + 1j, 0, 0, 0, 0], (3, 1))), "aug must be real, got complex dtype complex128"),
    (dict(refs=B.refs + 1j), "refs must be real, got complex dtype complex128"),
    (dict(boxes=B.boxes.astype(np.complex64)), "boxes must be real, got complex dtype complex64"),
    (dict(offsets=B.offsets + 0j), "offsets must be real, got complex dtype complex128"),
]


@pytest.mark.parametrize("changes,words", COMPLEX_CASES, ids=[c[1].split()[0] for c in COMPLEX_CASES])
def test_complex_arrays_refused(backend, changes, words):
    _raises(TypeError, (words,), _voxelize, backend, **changes)


def test_complex_tensor_refused(backend):
    aug = torch.from_numpy(np.tile([1 + 1j, 0, 0, 0, 0], (3, 1)))
    _raises(TypeError, ("aug must be real",), _voxelize, backend, aug=aug)


# ---- depths beyond MAX_DEPTH_MM ---------------------------------------------------------------------

def _far(value, index=10):
    d = B.depth.copy()
    d[index] = value
    return d


def test_far_depth_in_a_crop_is_an_error(backend):
    words = ("depth must hold finite, non-negative depths of at most 65535 mm", "found 1e+30 at frame 0, pixel 10")
    depth = backend.depth(_far(1e30))
    _raises(ValueError, words, backend.module.reference_points, depth, B.boxes, B.offsets)
    _raises(ValueError, words, backend.module.voxelize_depth, depth, B.boxes, B.offsets, B.refs, grid=GRID)
    _raises(ValueError, words, backend.module.occupied_indices, depth, B.boxes, B.offsets, B.refs, grid=GRID)


def test_depth_limit_is_inclusive(backend):
    """65535 mm itself is a depth (the largest uint16); the next float32 is not."""
    at = int(B.offsets[2]) + 4
    backend.module.reference_points(backend.depth(_far(MAX_DEPTH_MM, at)), B.boxes, B.offsets)
    above = np.nextafter(np.float32(MAX_DEPTH_MM), np.float32(np.inf))
    _raises(ValueError, ("found 65535.004 at frame 2, pixel 4",), backend.module.voxelize_depth,
            backend.depth(_far(above, at)), B.boxes, B.offsets, B.refs, grid=GRID)


def test_uint16_crops_reach_the_limit(backend):
    depth = B.depth.astype(np.uint16)
    depth[:50] = 65535
    got = backend.numpy(backend.module.reference_points(backend.depth(depth), B.boxes, B.offsets))
    assert np.all(np.isfinite(got))


def test_native_limit_equals_spec():
    core = pytest.importorskip("fastv2c.voxel._core")
    assert core.max_depth_mm == MAX_DEPTH_MM


def test_far_background_in_a_full_frame_is_no_data(host_backend):
    """A wall beyond the limit is dropped even when the depth band would reach it."""
    image = np.zeros((1, 40, 50), np.float32)
    image[0, 10:20, 5:15] = 500.0
    image[0, :, 30:] = 70000.0
    flat, boxes, offsets = dispatcher.segment_hands(image, cube_mm=1e6, backend=host_backend.name)
    assert boxes.tolist() == [[5, 10, 15, 20]] and offsets.tolist() == [0, 100]
    assert np.all(flat == 500.0)


def test_full_frame_limit_is_inclusive(host_backend):
    image = np.zeros((1, 4, 6), np.float32)
    image[0, 1, 1] = MAX_DEPTH_MM
    image[0, 1, 2] = np.nextafter(np.float32(MAX_DEPTH_MM), np.float32(np.inf))
    flat, boxes, _ = dispatcher.segment_hands(image, backend=host_backend.name)
    assert boxes.tolist() == [[1, 1, 2, 2]] and flat.tolist() == [MAX_DEPTH_MM]


def test_full_frame_with_only_far_pixels_has_no_data(host_backend):
    image = np.zeros((2, 8, 8), np.float32)
    image[0, 2:4, 2:4] = 400.0
    image[1, 3, 3] = 1e30
    _raises(ValueError, ("image 1" if host_backend.name == "cpp" else "the image", "no valid (non-zero) depth pixels",
                         "every pixel is 0 or farther than 65535 mm"),
            dispatcher.segment_hands, image, backend=host_backend.name)


def test_full_frame_nan_is_still_an_error(host_backend):
    image = np.full((1, 4, 6), 70000.0, np.float32)  # far pixels must not hide the NaN behind them
    image[0, 0, :2] = 400.0
    image[0, 2, 3] = np.nan
    _raises(ValueError, ("images" if host_backend.name == "cpp" else "image", "must hold finite, non-negative depths",
                         "found nan"),
            dispatcher.segment_hands, image, backend=host_backend.name)


# ---- grid, intrinsics, threads, refs -----------------------------------------------------------------

def test_int_grid_says_what_to_pass(backend):
    words = ("grid must be a fastv2c.spec.VoxelGrid, got int 88", "pass grid=VoxelGrid(grid=88)")
    _raises(TypeError, words, _voxelize, backend, grid=88)
    _raises(TypeError, words, backend.module.occupied_indices, backend.depth(B.depth), B.boxes, B.offsets, B.refs,
            grid=88)


def test_int_grid_through_the_dispatcher(backend):
    kind = backend.name.split("-")[0]
    _raises(TypeError, ("pass grid=VoxelGrid(grid=88)",), dispatcher.voxelize_depth, backend.depth(B.depth), B.boxes,
            B.offsets, B.refs, grid=88, backend=kind)


def test_tuple_intrinsics_refused(backend):
    words = ("intrinsics must be a fastv2c.spec.Intrinsics, got tuple",)
    camera = (241.42, 241.42, 160.0, 120.0)
    _raises(TypeError, words, _voxelize, backend, intrinsics=camera)
    _raises(TypeError, words, backend.module.reference_points, backend.depth(B.depth), B.boxes, B.offsets,
            intrinsics=camera)


@pytest.mark.parametrize("threads", [2 ** 40, 1025])
def test_absurd_thread_count_refused(threads):
    pytest.importorskip("fastv2c.voxel._core")
    words = ("threads must be a positive integer of at most 1024", f"got {threads}")
    args = (B.depth, B.boxes, B.offsets)
    _raises(ValueError, words, dispatcher.voxelize_depth, *args, B.refs, grid=GRID, backend="cpp", threads=threads)
    _raises(ValueError, words, dispatcher.occupied_indices, *args, B.refs, grid=GRID, backend="cpp", threads=threads)
    _raises(ValueError, words, dispatcher.reference_points, *args, backend="cpp", threads=threads)
    _raises(ValueError, words, dispatcher.segment_hands, np.full((1, 4, 4), 400.0, np.float32), backend="cpp",
            threads=threads)


def test_missing_refs_named(backend):
    _raises(TypeError, ("refs is required, got None",), backend.module.voxelize_depth, backend.depth(B.depth),
            B.boxes, B.offsets, None, grid=GRID)
    _raises(TypeError, ("refs is required, got None",), backend.module.occupied_indices, backend.depth(B.depth),
            B.boxes, B.offsets, None, grid=GRID)


# ---- Warp: the caller's type, and no CUDA-driver warning ---------------------------------------------

@pytest.fixture
def warp_cpu():
    return make_backend("warp-cpu")


def test_warp_numpy_in_numpy_out(warp_cpu):
    w = warp_cpu.module
    grids = w.voxelize_depth(B.depth, B.boxes, B.offsets, B.refs, grid=GRID)
    assert isinstance(grids, np.ndarray) and grids.shape == (3, 1, 8, 8, 8) and grids.dtype == np.uint8
    want = dispatcher.voxelize_depth(B.depth, B.boxes, B.offsets, B.refs, grid=GRID, backend="numpy")
    assert np.array_equal(grids, want)
    indices, index_offsets = w.occupied_indices(B.depth, B.boxes, B.offsets, B.refs, grid=GRID)
    assert isinstance(indices, np.ndarray) and indices.dtype == np.int32
    assert isinstance(index_offsets, np.ndarray) and index_offsets.dtype == np.int64
    refs = w.reference_points(B.depth, B.boxes, B.offsets)
    assert isinstance(refs, np.ndarray) and refs.dtype == np.float64 and refs.shape == (3, 3)
    padded = np.zeros((3, 240, 320), np.float32)
    for i in range(3):
        crop = B.crop(i)
        padded[i, :crop.shape[0], :crop.shape[1]] = crop
    assert np.array_equal(w.voxelize_depth_padded(padded, B.boxes, B.refs, grid=GRID), want)


def test_warp_tensor_in_tensor_out_and_out_returned(warp_cpu):
    w = warp_cpu.module
    assert isinstance(w.voxelize_depth(torch.from_numpy(B.depth), B.boxes, B.offsets, B.refs, grid=GRID), torch.Tensor)
    assert isinstance(w.reference_points(torch.from_numpy(B.depth), B.boxes, B.offsets), torch.Tensor)
    out = torch.zeros((3, 1, 8, 8, 8), dtype=torch.float32)
    assert w.voxelize_depth(B.depth, B.boxes, B.offsets, B.refs, None, out, grid=GRID) is out  # NumPy depth, tensor out


def test_warp_bfloat16_needs_tensor_input(warp_cpu):
    _raises(TypeError, ("dtype bfloat16 has no NumPy equivalent",), warp_cpu.module.voxelize_depth, B.depth, B.boxes,
            B.offsets, B.refs, grid=GRID, dtype=torch.bfloat16)


def test_warp_init_drops_only_the_driver_warning(warp_cpu, capfd):
    """Warp's native init writes the no-driver line to fd 2; everything else there must survive."""
    class FakeWarp:
        @staticmethod
        def init():
            os.write(2, b"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution will not "
                        b"be available.\n")
            os.write(2, b"something else Warp says\n")

    warp_cpu.module._init_without_driver_warning(FakeWarp)
    err = capfd.readouterr().err
    assert "something else Warp says" in err
    assert "CUDA driver" not in err


def test_first_warp_call_prints_no_driver_warning(warp_cpu):
    """A fresh process: the first call initialises Warp (with this machine's driver or none; kernels
    come from the cache the warp_cpu fixture filled)."""
    code = ("import numpy as np\n"
            "from fastv2c.voxel import warp\n"
            "r = warp.reference_points(np.full(4, 300, np.float32), [[0, 0, 2, 2]], [0, 4])\n"
            "print(type(r).__name__)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ndarray"
    assert "CUDA driver" not in done.stderr, done.stderr
