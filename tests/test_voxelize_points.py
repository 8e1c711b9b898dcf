"""``voxelize_points`` (issue 16, item 6): ragged 3D point clouds in mm -> occupancy grids.

Every back end (conftest's names: numpy, cpp, warp-cpu, warp-cuda; Warp skipped with its reason
where it cannot run) equals the NumPy reference bit for bit; the reference itself equals a scalar
float32 loop written from the spec; points on voxel faces and outside the grid land where the
spec says; ``voxelize_points(depth_to_points(crop))`` equals ``voxelize_depth(crop)``; bad input
is refused with the argument, cloud and point named.
"""

import math

import numpy as np
import pytest
import torch
from conftest import BACKENDS, assert_grids_equal, make_backend
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fastv2c
from fastv2c import voxel as dispatcher
from fastv2c.spec import Intrinsics, VoxelGrid, affine_maps, augmentation_params
from fastv2c.testing import msra_like_batch
from fastv2c.voxel import reference

FAST = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SMALL = VoxelGrid(cube_mm=200.0, grid=16, margin=2)


def _points(backend, points):
    """``points`` as ``backend`` takes them (a tensor on its device for Warp, dtype kept)."""
    return points if backend.device is None else torch.as_tensor(np.asarray(points)).to(backend.device)


def _voxelize(backend, points, offsets, refs, aug=None, out=None, **kwargs):
    return backend.module.voxelize_points(_points(backend, points), offsets, refs, aug, out, **kwargs)


def _np(result):
    return result.float().cpu().numpy() if isinstance(result, torch.Tensor) else np.asarray(result)


def _ragged(clouds):
    """A list of ``(M_i, 3)`` arrays -> ``(points (P, 3), offsets (N + 1,) int64)``."""
    offsets = np.zeros(len(clouds) + 1, np.int64)
    offsets[1:] = np.cumsum([len(c) for c in clouds])
    points = np.concatenate(clouds).astype(np.float32) if clouds else np.zeros((0, 3), np.float32)
    return points.reshape(-1, 3), offsets


def _scalar_oracle(points, offsets, refs, aug, grid):
    """The spec written out per point with NumPy float32 scalars (no arrays, no fused multiply-add)."""
    n, g = offsets.shape[0] - 1, grid.grid
    A, b = affine_maps(refs, np.tile([1.0, 0, 0, 0, 0], (n, 1)) if aug is None else aug, grid)
    out = np.zeros((n, 1, g, g, g), np.uint8)
    for i in range(n):
        for x, y, z in np.asarray(points[offsets[i]:offsets[i + 1]], np.float32):
            w = [((A[i, k, 0] * x + A[i, k, 1] * y) + A[i, k, 2] * z) + b[i, k] for k in range(3)]
            assert all(type(v) is np.float32 for v in w)
            f = [math.floor(float(v)) if math.isfinite(v) else -1 for v in w]
            if all(0 <= v < g for v in f):
                out[i, 0, f[2], f[1], f[0]] = 1
    return out


@st.composite
def cloud_batches(draw):
    """Random clouds around random reference points, partly outside the cube, some on whole mm or
    snapped next to voxel faces; empty clouds and empty batches included."""
    n = draw(st.integers(0, 4))
    grid = VoxelGrid(cube_mm=draw(st.sampled_from([200.0, 150.0, 256.0])), grid=draw(st.sampled_from([1, 3, 16])),
                     margin=2)
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    refs = rng.uniform(-200, 200, (n, 3)) + [0, 0, 500]
    clouds = []
    for i in range(n):
        m = int(draw(st.sampled_from([0, 1, 17, 300])))
        p = refs[i] + rng.normal(0.0, grid.cube_mm * 0.4, (m, 3))
        snap = rng.random(m) < 0.3
        p[snap] = np.round(p[snap])  # whole mm, as depth sensors give them
        clouds.append(p)
    points, offsets = _ragged(clouds)
    if n and points.shape[0] and draw(st.booleans()):  # a few points exactly on faces under identity
        k = grid.grid / grid.cube_mm
        face = (np.round((points[:, 0] - refs[0, 0]) * k) / k + refs[0, 0]).astype(np.float32)
        points[: offsets[1], 0] = face[: offsets[1]]
    aug = augmentation_params(draw(st.integers(0, 99)), draw(st.integers(0, 9)), np.arange(n)) \
        if draw(st.booleans()) else None
    return points, offsets, refs, aug, grid


# ---- bit-exact on random clouds --------------------------------------------------------------------

@FAST
@given(batch=cloud_batches())
def test_reference_equals_the_spec_written_per_point(batch):
    points, offsets, refs, aug, grid = batch
    got = reference.voxelize_points(points, offsets, refs, aug, grid=grid)
    assert got.shape == (offsets.shape[0] - 1, 1, grid.grid, grid.grid, grid.grid) and got.dtype == np.uint8
    assert_grids_equal(got, _scalar_oracle(points, offsets, refs, aug, grid))


@pytest.mark.parametrize("name", BACKENDS)
@FAST
@given(batch=cloud_batches())
def test_every_backend_equals_the_reference_on_random_clouds(name, batch):
    backend = make_backend(name)
    points, offsets, refs, aug, grid = batch
    want = reference.voxelize_points(points, offsets, refs, aug, grid=grid)
    assert_grids_equal(_np(_voxelize(backend, points, offsets, refs, aug, grid=grid)), want)


def test_cpp_threads_stream_path_and_many_pieces_agree():
    """Clouds of about 9,000 points (several 4,096-point pieces), 1 and 2 threads, and a float32 batch
    over 16 MB (the streamed scatter): all equal the reference."""
    backend = make_backend("cpp")
    b = msra_like_batch(8, seed=21)
    points, offsets = _ragged([reference.depth_to_points(b.crop(i), b.boxes[i]) for i in range(b.n)])
    assert np.diff(offsets).min() > 4096
    aug = augmentation_params(3, 1, np.arange(b.n))
    want = reference.voxelize_points(points, offsets, b.refs, aug)
    for threads in (1, 2):
        for dtype in (np.uint8, np.float32):
            got = backend.module.voxelize_points(points, offsets, b.refs, aug, dtype=dtype, threads=threads)
            assert got.dtype == dtype
            assert_grids_equal(got.astype(np.uint8), want)


# ---- faces and outside -----------------------------------------------------------------------------

# cube 256 mm, G = 16: A = I / 16 exactly; refs (128, 128, 128) make b = 0, so w = p / 16 to the bit.
FACE_GRID = VoxelGrid(cube_mm=256.0, grid=16, margin=2)
FACE_REF = np.array([[128.0, 128.0, 128.0]])
_f = np.float32
FACE_W = [0.0, -0.0, 1.0, 0.5, 7.0, 15.0, 16.0, float(np.nextafter(_f(16), _f(0))), float(np.nextafter(_f(0), _f(-1))),
          float(np.nextafter(_f(1), _f(0))), -1.0, 1e-30, -1e-30, 17.0, 1e30, -1e30]


def _expected_voxel(w):
    f = math.floor(w)
    return f if 0 <= f < 16 else None


@pytest.mark.parametrize("name", BACKENDS)
def test_points_on_faces_and_outside_the_grid(name):
    """w exactly on integer faces, on 0 and G, one ulp either side, tiny and huge values, on every axis:
    a point on a face goes to the upper voxel, [0, G) is half-open, everything else is dropped."""
    backend = make_backend(name)
    clouds, want = [], np.zeros((0, 1, 16, 16, 16), np.uint8)
    for axis in range(3):
        for w in FACE_W:
            p = np.full(3, 8.5 * 16, np.float64)  # the other coordinates in the middle of voxel 8
            p[axis] = w * 16.0  # exact: a power of two
            clouds.append(p[None].astype(np.float32))
            grid = np.zeros((1, 1, 16, 16, 16), np.uint8)
            f = _expected_voxel(w)
            if f is not None:
                idx = [8, 8, 8]
                idx[axis] = f
                grid[0, 0, idx[2], idx[1], idx[0]] = 1
            want = np.concatenate([want, grid])
    points, offsets = _ragged(clouds)
    refs = np.repeat(FACE_REF, len(clouds), axis=0)
    assert_grids_equal(reference.voxelize_points(points, offsets, refs, grid=FACE_GRID), want)
    assert_grids_equal(_np(_voxelize(backend, points, offsets, refs, grid=FACE_GRID)), want)


@pytest.mark.parametrize("name", BACKENDS)
def test_far_and_overflowing_points_are_dropped(name):
    """Finite points whose w overflows to inf (or inf - inf = NaN) fall outside, never wrap into the grid."""
    backend = make_backend(name)
    big = np.float32(3e38)
    points = np.array([[big, big, big], [big, -big, 0], [-big, big, big], [0, 0, -big], [0, 0, 500]], np.float32)
    offsets = np.array([0, 5])
    refs = np.zeros((1, 3)) + [0, 0, 500]
    tiny = VoxelGrid(cube_mm=0.001, grid=1024, margin=0)  # A = 1024000 I: every product above overflows
    aug = np.array([[1.0, 0.7, 0, 0, 0]])
    want = reference.voxelize_points(points, offsets, refs, aug, grid=tiny)
    assert want.sum() == 1  # only (0, 0, 500), the reference point itself
    assert_grids_equal(_np(_voxelize(backend, points, offsets, refs, aug, grid=tiny)), want)


# ---- points from depth equal depth -----------------------------------------------------------------

@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("camera", ["msra", "other"])
def test_points_of_a_depth_crop_voxelize_like_the_crop(name, camera):
    """voxelize_points(depth_to_points(crop, box, intr), ...) == voxelize_depth(crop, ...), augmented."""
    backend = make_backend(name)
    intr = Intrinsics() if camera == "msra" else Intrinsics(fx=365.1, fy=364.7, cx=257.3, cy=205.9, width=512, height=424)
    b = msra_like_batch(4, seed=5, intrinsics=intr)
    aug = augmentation_params(11, 2, np.arange(b.n))
    points, offsets = _ragged([reference.depth_to_points(b.crop(i), b.boxes[i], intr) for i in range(b.n)])
    from_depth = reference.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, intrinsics=intr)
    assert from_depth.sum() > 1000
    got = _np(_voxelize(backend, points, offsets, b.refs, aug))
    assert_grids_equal(got, from_depth)
    depth = backend.depth(b.depth) if backend.device is not None else b.depth
    assert_grids_equal(got, _np(backend.module.voxelize_depth(depth, b.boxes, b.offsets, b.refs, aug, intrinsics=intr)))


def test_public_entry_point_and_float64_points():
    """fastv2c.voxelize_points dispatches to every back end; float64 points are rounded to float32 once."""
    assert "voxelize_points" in fastv2c.__all__ and fastv2c.voxelize_points is dispatcher.voxelize_points
    rng = np.random.default_rng(0)
    p64 = rng.normal([0, 0, 400], 60, (500, 3))
    offsets = np.array([0, 200, 200, 500])
    refs = np.array([[0, 0, 400.0]] * 3)
    want = reference.voxelize_points(p64.astype(np.float32), offsets, refs)
    assert want[0].sum() > 0 and want[1].sum() == 0 and want[2].sum() > 0  # cloud 1 is empty
    for backend in dispatcher.available_backends():
        assert_grids_equal(_np(fastv2c.voxelize_points(p64, offsets, refs, backend=backend)), want)


# ---- out, dtypes, empty batches --------------------------------------------------------------------

@pytest.mark.parametrize("name", BACKENDS)
def test_out_is_zeroed_filled_and_returned(name):
    backend = make_backend(name)
    points, offsets = _ragged([np.array([[0, 0, 400.0], [20, 0, 400]]), np.zeros((0, 3)), np.array([[0, 20, 410.0]])])
    refs = np.array([[0, 0, 400.0]] * 3)
    want = reference.voxelize_points(points, offsets, refs, grid=SMALL)
    assert want[1].sum() == 0 and want.sum() == 3
    for shape in ((3, 1, 16, 16, 16), (3, 16, 16, 16)):
        for dtype in (np.uint8, np.float32):
            out = np.full(shape, 7, dtype)
            if backend.device is not None:
                out = torch.from_numpy(out).to(backend.device)
            got = _voxelize(backend, points, offsets, refs, out=out, grid=SMALL)
            assert got is out
            assert_grids_equal(_np(got).reshape(want.shape), want)
    fresh = _voxelize(backend, points, offsets, refs, grid=SMALL, dtype=np.float32)
    assert tuple(fresh.shape) == (3, 1, 16, 16, 16)
    assert_grids_equal(_np(fresh), want)


@pytest.mark.parametrize("name", BACKENDS)
def test_empty_batch_and_empty_clouds(name):
    backend = make_backend(name)
    got = _voxelize(backend, np.zeros((0, 3), np.float32), np.zeros(1, np.int64), np.zeros((0, 3)), grid=SMALL)
    assert tuple(got.shape) == (0, 1, 16, 16, 16)
    got = _voxelize(backend, np.zeros((0, 3), np.float32), np.zeros(3, np.int64), np.zeros((2, 3)), grid=SMALL)
    assert tuple(got.shape) == (2, 1, 16, 16, 16) and _np(got).sum() == 0


def test_warp_tensors_stay_tensors_and_bfloat16():
    backend = make_backend("warp-cpu")
    points, offsets = _ragged([np.array([[0, 0, 400.0], [10, 0, 400]])])
    refs = np.array([[0, 0, 400.0]])
    want = reference.voxelize_points(points, offsets, refs, grid=SMALL)
    got = backend.module.voxelize_points(torch.from_numpy(points), torch.from_numpy(offsets), torch.from_numpy(refs),
                                         grid=SMALL, dtype=torch.bfloat16)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.bfloat16
    assert_grids_equal(_np(got), want)
    got = backend.module.voxelize_points(points, offsets, refs, grid=SMALL)
    assert isinstance(got, np.ndarray)
    assert_grids_equal(got, want)


# ---- bad input -------------------------------------------------------------------------------------

P, OFF = _ragged([np.array([[0, 0, 400.0], [1, 2, 401]]), np.zeros((0, 3)), np.array([[3, 4, 402.0], [5, 6, 403],
                                                                                      [7, 8, 404]])])
REFS = np.array([[0, 0, 400.0]] * 3)


def _raises(exc, words, call, *args, **kwargs):
    with pytest.raises(exc) as info:
        call(*args, **kwargs)
    for w in words:
        assert w in str(info.value), f"{w!r} not in {str(info.value)!r}"


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_points_name_cloud_and_point(name, value):
    backend = make_backend(name)
    points = P.copy()
    points[3, 1] = value  # cloud 2 (cloud 1 is empty), its second point
    points[4, 0] = np.nan  # a later one: the first is reported
    _raises(ValueError, ("points must be finite", "cloud 2, point 1 (points[3])", f"(5.0, {np.float32(value)}, 403.0)"),
            _voxelize, backend, points, OFF, REFS, grid=SMALL)


def test_cpp_reports_the_first_bad_point_over_threads_and_pieces():
    backend = make_backend("cpp")
    rng = np.random.default_rng(1)
    points = rng.normal([0, 0, 400], 50, (7 * 9000, 3)).astype(np.float32)
    offsets = np.arange(0, 7 * 9000 + 1, 9000)
    points[9000 + 6000, 2] = np.nan  # cloud 1, in its second 4,096-point piece
    points[9000 + 7000, 2] = np.inf
    points[4 * 9000 + 5, 0] = np.nan  # a later cloud, in another thread's slice
    refs = np.tile([[0, 0, 400.0]], (7, 1))
    for threads in (1, 2, 3):
        for dtype in (np.uint8, np.float32):  # float32 x 7 x 88^3 > 16 MB: the streamed scatter too
            _raises(ValueError, ("cloud 1, point 6000 (points[15000])",), backend.module.voxelize_points,
                    points, offsets, refs, threads=threads, dtype=dtype)


@pytest.mark.parametrize("name", BACKENDS)
def test_float64_points_beyond_float32_are_refused(name):
    backend = make_backend(name)
    points = P.astype(np.float64)
    points[2, 0] = 1e39
    _raises(ValueError, ("points must fit float32", "(1e+39, 4.0, 402.0)", "cloud 2, point 0 (points[2])"),
            _voxelize, backend, points, OFF, REFS, grid=SMALL)


BAD = [
    (dict(points=P.astype(np.int32)), TypeError, "points must be float32 (or float64, rounded to float32) points in mm, got dtype int32"),
    (dict(points=P.astype(np.float16)), TypeError, "got dtype float16"),
    (dict(points=P[:, :2]), ValueError, "points must have shape (P, 3) as (x, y, z) in mm, got (5, 2)"),
    (dict(points=P.reshape(-1)), ValueError, "points must have shape (P, 3)"),
    (dict(points=np.stack([P, P])), ValueError, "concatenate the N clouds into one (P, 3) array and pass offsets"),
    (dict(offsets=np.array([1, 2, 2, 5])), ValueError, "offsets[0] must be 0, got 1"),
    (dict(offsets=np.array([0, 2, 2, 4])), ValueError, "offsets[-1] must equal len(points) = 5, got 4"),
    (dict(offsets=np.array([0, 3, 2, 5])), ValueError, "offsets must be non-decreasing; offsets[2] = 2 < offsets[1] = 3"),
    (dict(offsets=np.array([0, -2, 2, 5])), ValueError, "offsets must be non-decreasing"),
    (dict(offsets=np.zeros(0, np.int64)), ValueError, "offsets must have shape (N + 1,) for N clouds, got (0,)"),
    (dict(offsets=OFF[None]), ValueError, "offsets must have 1 dimension(s)"),
    (dict(offsets=OFF + 0.5), TypeError, "offsets must hold integers"),
    (dict(refs=REFS[:2]), ValueError, "refs must have shape (3, 3), got (2, 3)"),
    (dict(refs=REFS[:, :2]), ValueError, "refs must have shape (3, 3)"),
    (dict(refs=None), TypeError, "refs is required"),
    (dict(refs=REFS + [np.nan, 0, 0]), ValueError, "refs must be finite"),
    (dict(aug=np.zeros((3, 5))), ValueError, "aug[0, 0] (scale) must be positive"),
    (dict(aug=np.ones((2, 5))), ValueError, "aug must have shape (3, 5)"),
    (dict(grid=16), TypeError, "grid must be a fastv2c.spec.VoxelGrid"),
    (dict(dtype=np.int64), TypeError, "dtype must be uint8"),
    (dict(out=np.zeros((2, 1, 16, 16, 16), np.uint8)), ValueError, "out must have shape (3, 1, 16, 16, 16)"),
    (dict(out=np.zeros((3, 1, 16, 16, 16), np.int16)), TypeError, ("out must", "uint8 or float32", "int16")),
]


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("changes, exc, words", BAD, ids=[f"{i}-{str(w)[:28]}" for i, (_, _, w) in enumerate(BAD)])
def test_bad_input_is_refused_by_name(name, changes, exc, words):
    backend = make_backend(name)
    args = dict(points=P, offsets=OFF, refs=REFS, aug=None, out=None, grid=SMALL)
    args.update(changes)
    if backend.device is not None and isinstance(args["out"], np.ndarray) and backend.device.type != "cpu":
        args["out"] = torch.from_numpy(args["out"]).to(backend.device)
    kwargs = {k: args[k] for k in ("grid",)}
    if "dtype" in args:
        kwargs["dtype"] = args["dtype"]
    _raises(exc, (words,) if isinstance(words, str) else words, _voxelize, backend, args["points"], args["offsets"], args["refs"], args["aug"],
            args["out"], **kwargs)


def test_dispatcher_options():
    _raises(ValueError, ("check_values=False is a backend='warp' option",), fastv2c.voxelize_points,
            P, OFF, REFS, grid=SMALL, backend="cpp", check_values=False)
    _raises(ValueError, ("backend must be one of",), fastv2c.voxelize_points, P, OFF, REFS, backend="cuda")
    _raises(ValueError, ("threads must be a positive integer",), fastv2c.voxelize_points, P, OFF, REFS, threads=0)


def test_native_module_guards_itself():
    """Direct calls that skip the Python checks still get ValueError/TypeError, never a crash."""
    core = pytest.importorskip("fastv2c.voxel._core")
    affine = np.zeros((3, 12), np.float32)
    out = np.zeros((3, 4, 4, 4), np.uint8)
    _raises(ValueError, ("offsets must be non-decreasing and at most the number of points",), core.voxelize_points,
            P, np.array([0, 9, 2, 5]), affine, out, 4, 1)
    _raises(ValueError, ("offsets[-1] must equal the number of points",), core.voxelize_points,
            P, np.array([0, 1, 2, 3]), affine, out, 4, 1)
    _raises(ValueError, ("offsets must have shape (N + 1,)",), core.voxelize_points,
            P, np.zeros(0, np.int64), affine[:0], out[:0], 4, 1)
    _raises(TypeError, ("points must have dtype float32",), core.voxelize_points, P.astype(np.float64), OFF, affine, out, 4, 1)
    _raises(ValueError, ("points has the wrong shape",), core.voxelize_points, P[:, :2].copy(), OFF, affine, out, 4, 1)
    _raises(ValueError, ("affine has the wrong shape",), core.voxelize_points, P, OFF, affine[:2], out, 4, 1)
    _raises(ValueError, ("out has",), core.voxelize_points, P, OFF, affine, out[:2], 4, 1)
    _raises(TypeError, ("out must be uint8 or float32",), core.voxelize_points, P, OFF, affine, out.astype(np.int16), 4, 1)
    _raises(ValueError, ("grid",), core.voxelize_points, P, OFF, affine, out, 0, 1)
    _raises(ValueError, ("threads",), core.voxelize_points, P, OFF, affine, out, 4, 0)


_small_arrays = st.sampled_from([np.zeros((0, 3), np.float32), P, P.astype(np.float64), OFF, OFF[:2], np.array([0, 9]),
                                 np.zeros((3, 12), np.float32), np.zeros((1, 12), np.float32),
                                 np.zeros((3, 4, 4, 4), np.uint8), np.zeros((3, 64), np.float32), np.zeros(1, np.int64)])


@settings(max_examples=80, deadline=None)
@given(points=_small_arrays, offsets=_small_arrays, affine=_small_arrays, out=_small_arrays,
       grid=st.integers(-1, 5), threads=st.integers(-1, 3))
def test_fuzz_native_points(points, offsets, affine, out, grid, threads):
    core = pytest.importorskip("fastv2c.voxel._core")
    try:
        core.voxelize_points(points, offsets, affine, out.copy(), grid, threads)
    except (ValueError, TypeError):
        pass
