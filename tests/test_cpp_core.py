"""The C++ core equals the NumPy reference: bit for bit on grids and indices, 1e-6 mm on reference points."""

import math

import numpy as np
import torch
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import assert_grids_equal
from fastv2c.voxel import _core
from fastv2c.voxel import cpp as _cpp
from fastv2c.voxel import reference
from fastv2c.spec import (MSRA_INTRINSICS, VoxelGrid, affine_maps, augmentation_params, identity_augmentation,
                          pack_affine)
from fastv2c.testing import msra_like_batch

CAMERA = tuple(float(c) for c in MSRA_INTRINSICS.pixel_constants())
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def both(depth, boxes, offsets, refs, aug, grid, dtype=np.uint8, threads=2, out_shape5=True):
    """Voxelize with both back ends; the C++ one into a garbage-filled out (stale contents must go)."""
    n, g = boxes.shape[0], grid.grid
    shape = (n, 1, g, g, g) if out_shape5 else (n, g, g, g)
    out = np.full(shape, 7, dtype=dtype)
    got = _cpp.voxelize_depth(depth, boxes, offsets, refs, aug, out, grid=grid, threads=threads)
    assert got is out
    want = reference.voxelize_depth(depth, boxes, offsets, refs, aug, grid=grid, dtype=dtype)
    assert_grids_equal(got.reshape(want.shape), want)
    return want


# ---- hand-built cases through the raw affine: faces, edges, just outside --------------------------

def _one_pixel_frame(d, dtype=np.float32):
    """A 1x1 crop at the principal point (u = cx, v = cy), so x = y = 0 exactly and z = d."""
    box = np.array([[160, 120, 161, 121]], dtype=np.int64)
    return np.array([d], dtype=dtype), box, np.array([0, 1], dtype=np.int64)


def _expected_raw(depth, boxes, offsets, affine, g):
    """Reference grids for an arbitrary packed affine, via the reference's own float32 formulas."""
    n = boxes.shape[0]
    out = np.zeros((n, g ** 3), np.uint8)
    A = affine.reshape(n, 3, 4)[:, :, :3]
    b = affine.reshape(n, 3, 4)[:, :, 3]
    for i, crop, box in reference.frames(depth, boxes, offsets):
        w = reference.grid_coordinates(crop, box, A[i], b[i], MSRA_INTRINSICS)
        out[i, reference.occupied_linear(w, g)] = 1
    return out


def _raw_both(depth, boxes, offsets, affine, g):
    out = np.full((boxes.shape[0], g, g, g), 3, np.uint8)
    assert _core.voxelize(depth, boxes, offsets, affine, out, g, CAMERA, 1) is None
    want = _expected_raw(depth, boxes, offsets, affine, g)
    assert_grids_equal(out.reshape(want.shape), want)
    return out.reshape(want.shape)


EDGE = [0.0, -0.0, 1.0, 0.5, 3.0, 4.0, np.nextafter(np.float32(4), np.float32(0)), np.nextafter(np.float32(0), np.float32(-1)),
        -1.0, np.nextafter(np.float32(1), np.float32(0)), 2.0]


@pytest.mark.parametrize("planar", [True, False])
@pytest.mark.parametrize("g", [1, 2, 5])
def test_faces_edges_and_just_outside(planar, g):
    """w exactly on integer faces, on 0 and G, one ulp inside and outside, for every axis."""
    d = np.float32(300.0)
    values = sorted(set(float(np.float32(v) * (g / 4.0)) for v in EDGE) | {float(g), float(np.nextafter(np.float32(g), np.float32(0)))})
    frames, affines = [], []
    for v0 in values:
        for v2 in values:
            for v1 in (values[0], values[-1], g / 2.0):
                m = np.zeros((3, 4), np.float32)
                m[0, 0] = m[1, 1] = 1.0
                m[2, 2] = 1.0
                if not planar:
                    m[0, 2] = 1e-30  # a non-zero off-plane term: forces the general form, same result here
                m[0, 3], m[1, 3] = v0, v1
                m[2, 3] = np.float32(v2) - d  # z + b2 = v2 exactly (d = 300 is exact, v2 small)
                affines.append(m.reshape(12))
                frames.append(_one_pixel_frame(d))
    depth = np.concatenate([f[0] for f in frames])
    boxes = np.concatenate([f[1] for f in frames])
    offsets = np.arange(len(frames) + 1, dtype=np.int64)
    got = _raw_both(depth, boxes, offsets, np.stack(affines), g)
    assert got.any() and not got.all()  # the case set straddles the grid boundary


def test_general_affine_matches_reference_formula():
    """Full 3x3 maps (off-plane terms non-zero) use the general form, still bit-exact."""
    rng = np.random.default_rng(5)
    b = msra_like_batch(4, seed=9)
    A, bb = affine_maps(b.refs, augmentation_params(1, 2, np.arange(4)), VoxelGrid(grid=24))
    A = A + rng.normal(0, 0.02, A.shape).astype(np.float32)
    _raw_both(b.depth, b.boxes, b.offsets, pack_affine(A, bb), 24)


def test_planar_form_refused_when_x_could_overflow():
    """With tiny focal lengths |(u - cx) / fx| > 1: the general form must be used, NaN/inf handled alike.
    (Depths stop at MAX_DEPTH_MM, so the focal length is what overflows x and y to inf here.)"""
    intr = type(MSRA_INTRINSICS)(fx=1e-35, fy=1e-35)
    depth = np.array([65535.0, 1.0, 60000.0, 0.0], np.float32)
    boxes = np.array([[0, 0, 2, 2]], np.int64)
    offsets = np.array([0, 4], np.int64)
    refs = np.zeros((1, 3))
    got = _cpp.voxelize_depth(depth, boxes, offsets, refs, grid=VoxelGrid(grid=4), intrinsics=intr)
    with np.errstate(over="ignore", invalid="ignore"):
        want = reference.voxelize_depth(depth, boxes, offsets, refs, grid=VoxelGrid(grid=4), intrinsics=intr)
    assert_grids_equal(got, want)


# ---- public API: augmentation extremes, tiny grids ---------------------------------------------

@pytest.mark.parametrize("theta", [0.0, math.pi, -math.pi, math.pi / 2, -math.radians(40), math.radians(40)])
@pytest.mark.parametrize("scale", [0.7, 1.2, 0.05, 3.0])
def test_scale_rotation_extremes(small_batch, scale, theta):
    b = small_batch
    aug = identity_augmentation(b.n)
    aug[:, 0], aug[:, 1] = scale, theta
    aug[:, 2:] = [[7, -7, 7], [-7, 7, -7], [0, 0, 0], [7, 7, 7], [-7, -7, -7], [3.3, -2.1, 0.4]]
    both(b.depth, b.boxes, b.offsets, b.refs, aug, VoxelGrid(grid=16))


@pytest.mark.parametrize("g,margin", [(1, 0), (2, 0), (5, 0), (5, 3), (88, 4)])
def test_tiny_and_full_grids(small_batch, g, margin):
    b = small_batch
    aug = augmentation_params(3, 1, np.arange(b.n))
    both(b.depth, b.boxes, b.offsets, b.refs, aug, VoxelGrid(grid=g, margin=margin, cube_mm=200.0))


@pytest.mark.parametrize("depth_dtype", [np.float32, np.uint16])
@pytest.mark.parametrize("out_dtype", [np.uint8, np.float32])
@pytest.mark.parametrize("shape5", [True, False])
def test_dtypes_and_out_shapes_full_grid(depth_dtype, out_dtype, shape5):
    b = msra_like_batch(3, seed=4, dtype=depth_dtype)
    aug = augmentation_params(0, 0, np.arange(3))
    want = both(b.depth, b.boxes, b.offsets, b.refs, aug, VoxelGrid(), dtype=out_dtype, out_shape5=shape5)
    assert want.sum() > 1000


def test_empty_frames_give_empty_grids(small_batch):
    b = small_batch
    depth = b.depth.copy()
    depth[b.offsets[2]:b.offsets[3]] = 0
    got = both(depth, b.boxes, b.offsets, b.refs, None, VoxelGrid(grid=24))
    assert not got[2].any() and got[1].any()


def test_zero_frames():
    boxes = np.zeros((0, 4), np.int64)
    out = _cpp.voxelize_depth(np.zeros(0, np.float32), boxes, [0], np.zeros((0, 3)), grid=VoxelGrid(grid=4))
    assert out.shape == (0, 1, 4, 4, 4)
    idx, off = _cpp.occupied_indices(np.zeros(0, np.float32), boxes, [0], np.zeros((0, 3)), grid=VoxelGrid(grid=4))
    assert idx.shape == (0,) and off.tolist() == [0]


def test_thread_count_does_not_change_results():
    b = msra_like_batch(10, seed=8)
    aug = augmentation_params(4, 0, np.arange(10))
    grids = [_cpp.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, threads=t) for t in (1, 2, 3, 7)]
    compact = [_cpp.occupied_indices(b.depth, b.boxes, b.offsets, b.refs, aug, threads=t) for t in (1, 2, 3, 7)]
    refs = [_cpp.reference_points(b.depth, b.boxes, b.offsets, threads=t) for t in (1, 2, 3, 7)]
    for k in range(1, 4):
        assert_grids_equal(grids[k], grids[0])
        assert np.array_equal(compact[k][0], compact[0][0]) and np.array_equal(compact[k][1], compact[0][1])
        assert np.array_equal(refs[k], refs[0])
    assert_grids_equal(grids[0], reference.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug))


def test_non_contiguous_and_other_dtype_inputs_are_converted(small_batch):
    b = small_batch
    aug = augmentation_params(0, 3, np.arange(b.n))
    want = reference.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, grid=VoxelGrid(grid=20))
    wide = np.stack([b.depth, np.full_like(b.depth, np.nan)], axis=1)[:, 0]  # strided view
    assert not wide.flags.c_contiguous
    got = _cpp.voxelize_depth(wide, b.boxes.astype(np.int32).T.copy().T, b.offsets.astype(np.int32),
                              b.refs.astype(np.float32).astype(np.float64)[:, :], np.asfortranarray(aug),
                              grid=VoxelGrid(grid=20))
    assert_grids_equal(got, want)


# ---- hypothesis: random small frames and parameters --------------------------------------------

@st.composite
def ragged_batches(draw, max_frames=4):
    n = draw(st.integers(1, max_frames))
    dtype = draw(st.sampled_from([np.float32, np.uint16]))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    crops, boxes = [], []
    for _ in range(n):
        h, w = draw(st.integers(1, 14)), draw(st.integers(1, 14))
        left, top = draw(st.integers(0, 320 - w)), draw(st.integers(0, 240 - h))
        base = draw(st.floats(150, 700))
        crop = base + rng.normal(0, draw(st.sampled_from([0.0, 3.0, 40.0])), (h, w))
        crop = np.round(crop) if dtype == np.uint16 or draw(st.booleans()) else crop
        crop[rng.random((h, w)) < draw(st.floats(0, 0.6))] = 0
        crops.append(np.clip(crop, 0, 65535).astype(dtype).reshape(-1))
        boxes.append([left, top, left + w, top + h])
    depth = np.concatenate(crops)
    offsets = np.concatenate([[0], np.cumsum([c.size for c in crops])]).astype(np.int64)
    boxes = np.array(boxes, np.int64)
    g = draw(st.sampled_from([8, 11, 16, 24]))
    grid = VoxelGrid(cube_mm=draw(st.sampled_from([50.0, 120.0, 200.0])), grid=g, margin=draw(st.integers(0, 4)))
    # Reference points near each frame's centre, jittered so grids are partly outside too.
    refs = []
    for i in range(n):
        cx, cy = (boxes[i, 0] + boxes[i, 2]) / 2, (boxes[i, 1] + boxes[i, 3]) / 2
        z = float(np.median(crops[i][crops[i] > 0])) if np.any(crops[i] > 0) else 400.0
        refs.append([(cx - 160) * z / 241.42, (120 - cy) * z / 241.42, z])
    refs = np.array(refs) + rng.normal(0, draw(st.sampled_from([0.0, 5.0, 40.0])), (n, 3))
    aug = np.stack([rng.uniform(0.5, 1.5, n), rng.uniform(-math.pi, math.pi, n),
                    *(rng.uniform(-8, 8, n) for _ in range(3))], axis=1)
    return depth, boxes, offsets, refs, aug, grid


@FAST
@given(batch=ragged_batches(), out_dtype=st.sampled_from([np.uint8, np.float32]), threads=st.integers(1, 3),
       shape5=st.booleans())
def test_hypothesis_voxelize_bit_exact(batch, out_dtype, threads, shape5):
    depth, boxes, offsets, refs, aug, grid = batch
    both(depth, boxes, offsets, refs, aug, grid, dtype=out_dtype, threads=threads, out_shape5=shape5)


@FAST
@given(batch=ragged_batches())
def test_hypothesis_occupied_indices_equal(batch):
    depth, boxes, offsets, refs, aug, grid = batch
    got = _cpp.occupied_indices(depth, boxes, offsets, refs, aug, grid=grid, threads=2)
    want = reference.occupied_indices(depth, boxes, offsets, refs, aug, grid=grid)
    assert got[0].dtype == np.int32 and got[1].dtype == np.int64
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 10_000), epoch=st.integers(0, 5))
def test_hypothesis_full_grid_msra_like(seed, epoch):
    b = msra_like_batch(2, seed=seed)
    aug = augmentation_params(seed, epoch, np.arange(2))
    both(b.depth, b.boxes, b.offsets, b.refs, aug, VoxelGrid())
    got = _cpp.occupied_indices(b.depth, b.boxes, b.offsets, b.refs, aug)
    want = reference.occupied_indices(b.depth, b.boxes, b.offsets, b.refs, aug)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


# ---- reference points ----------------------------------------------------------------------------

def test_reference_points_match(small_batch):
    b = small_batch
    for dtype in (np.float32, np.uint16):
        depth = b.depth.astype(dtype)
        got = _cpp.reference_points(depth, b.boxes, b.offsets, threads=3)
        want = reference.reference_points(depth, b.boxes, b.offsets)
        assert np.abs(got - want).max() <= 1e-6


@FAST
@given(batch=ragged_batches(), cube=st.sampled_from([20.0, 60.0, 200.0]))
def test_hypothesis_reference_points(batch, cube):
    depth, boxes, offsets = batch[:3]
    nonempty = [i for i in range(boxes.shape[0]) if np.any(depth[offsets[i]:offsets[i + 1]] > 0)]
    if len(nonempty) < boxes.shape[0]:
        with pytest.raises(ValueError, match=f"frame {[i for i in range(boxes.shape[0]) if i not in nonempty][0]} has no valid"):
            _cpp.reference_points(depth, boxes, offsets, cube_mm=cube)
        return
    got = _cpp.reference_points(depth, boxes, offsets, cube_mm=cube, threads=2)
    want = reference.reference_points(depth, boxes, offsets, cube_mm=cube)
    assert np.abs(got - want).max() <= 1e-6


def test_reference_points_empty_frame_named(small_batch):
    b = small_batch
    depth = b.depth.copy()
    depth[b.offsets[4]:b.offsets[5]] = 0
    with pytest.raises(ValueError, match="frame 4 has no valid"):
        _cpp.reference_points(depth, b.boxes, b.offsets)


# ---- invalid depth found inside the kernel ------------------------------------------------------

@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, -1.0, -1e-30])
@pytest.mark.parametrize("fn", ["voxelize_depth", "occupied_indices", "reference_points"])
def test_invalid_depth_reported_like_reference(small_batch, bad, fn):
    b = small_batch
    depth = b.depth.copy()
    depth[b.offsets[3] + 17] = bad
    depth[b.offsets[5] + 2] = np.nan  # a later one: the first must be reported
    args = (depth, b.boxes, b.offsets) if fn == "reference_points" else (depth, b.boxes, b.offsets, b.refs)
    with pytest.raises(ValueError) as want:
        getattr(reference, fn)(*args)
    with pytest.raises(ValueError) as got:
        getattr(_cpp, fn)(*args, threads=3)
    assert str(got.value) == str(want.value)
    assert "frame 3, pixel 17" in str(got.value)


def test_negative_zero_depth_is_no_data():
    depth, boxes, offsets = _one_pixel_frame(-0.0)
    got = _cpp.voxelize_depth(depth, boxes, offsets, [[0, 0, 300.0]], grid=VoxelGrid(grid=8))
    assert not got.any()


# ---- segmentation ------------------------------------------------------------------------------

def _blobs_image(rng, h, w, dtype, k):
    img = np.zeros((h, w), np.float64)
    for _ in range(k):
        r, c = rng.integers(0, h), rng.integers(0, w)
        rr, cc = np.ogrid[:h, :w]
        rad = rng.uniform(1, max(2, min(h, w) / 4))
        img[(rr - r) ** 2 + (cc - c) ** 2 < rad ** 2] = rng.uniform(200, 900)
    img[rng.random((h, w)) < 0.05] = 0
    return np.round(img).astype(dtype)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31), dtype=st.sampled_from([np.float32, np.uint16]), k=st.integers(1, 6),
       cube=st.sampled_from([50.0, 200.0, 1000.0]))
def test_hypothesis_segmentation_matches(seed, dtype, k, cube):
    rng = np.random.default_rng(seed)
    img = _blobs_image(rng, 24, 32, dtype, k)
    if not np.any(img > 0):
        img[3, 4] = 300
    crop, box = _cpp.segment_hand(img, cube)
    want_crop, want_box = reference.segment_hand(img, cube)
    assert np.array_equal(box, want_box) and crop.dtype == want_crop.dtype
    assert np.array_equal(crop, want_crop)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2 ** 31), dtype=st.sampled_from([np.float32, np.uint16]),
       h=st.integers(1, 20), w=st.integers(1, 20), density=st.sampled_from([0.2, 0.45, 0.6, 0.9]))
def test_hypothesis_segmentation_speckle_matches(seed, dtype, h, w, density):
    # Many small components touching along diagonals, equal sizes (ties), a few depths only.
    rng = np.random.default_rng(seed)
    img = np.where(rng.random((h, w)) < density, rng.choice([300, 301, 420, 700], size=(h, w)), 0).astype(dtype)
    if not np.any(img > 0):
        img[rng.integers(0, h), rng.integers(0, w)] = 300
    crop, box = _cpp.segment_hand(img, 120.0)
    want_crop, want_box = reference.segment_hand(img, 120.0)
    assert np.array_equal(box, want_box)
    assert np.array_equal(crop, want_crop)


def test_segmentation_depth_band_edge_is_exact():
    # d0 + C is compared in float64: the float32 just below it is kept, the one just above is not.
    d0, cube = np.float32(300.1), 200.0
    limit = float(d0) + cube
    below = np.nextafter(np.float32(limit), np.float32(0))
    above = np.nextafter(np.float32(limit), np.float32(1e9))
    assert float(below) <= limit < float(above)
    img = np.zeros((3, 8), np.float32)
    img[1, 1], img[1, 2], img[1, 3] = d0, below, above
    crop, box = _cpp.segment_hand(img, cube)
    want_crop, want_box = reference.segment_hand(img, cube)
    assert box.tolist() == want_box.tolist() == [1, 1, 3, 2]
    assert np.array_equal(crop, want_crop)
    u = np.zeros((2, 4), np.uint16)
    u[0, :] = [65535, 65535, 0, 65535]
    crop, box = _cpp.segment_hand(u, 200.0)
    assert box.tolist() == reference.segment_hand(u, 200.0)[1].tolist() == [0, 0, 2, 1]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, -1.0, -1e-30])
def test_segmentation_reports_first_invalid_pixel(bad):
    img = np.full((4, 6), 500.0, np.float32)
    img[0, 0] = -0.0  # negative zero is 'no data', not an error
    img[2, 1] = bad
    img[3, 5] = np.nan
    with pytest.raises(ValueError, match="flat index 13"):
        _cpp.segment_hand(img)
    img[2, 1] = img[3, 5] = 500.0
    crop, box = _cpp.segment_hand(img)
    assert box.tolist() == [0, 0, 6, 4] and crop[0, 0] == 0


def test_segmentation_tie_goes_to_first_in_raster_order():
    img = np.zeros((10, 12), np.float32)
    img[6:8, 1:3] = 300  # 4 pixels, first pixel at row 6
    img[1:3, 8:10] = 310  # 4 pixels, first pixel at row 1: comes first in raster order
    crop, box = _cpp.segment_hand(img, 200.0)
    assert box.tolist() == [8, 1, 10, 3]
    assert box.tolist() == reference.segment_hand(img, 200.0)[1].tolist()


def test_segmentation_tie_uses_first_pixel_not_last():
    # A starts first in raster order but ends last; B, just as large, lies inside A's rows.
    img = np.zeros((8, 8), np.float32)
    img[0:8, 0] = 300   # A: 8 pixels, rows 0-7
    img[2:4, 4:8] = 305  # B: 8 pixels, rows 2-3
    crop, box = _cpp.segment_hand(img, 200.0)
    assert box.tolist() == [0, 0, 1, 8]
    assert box.tolist() == reference.segment_hand(img, 200.0)[1].tolist()


def test_segmentation_consistent_when_subnormals_flush_to_zero():
    # The nearest depth and the band both come from integer keys: with denormals-are-zero on (a
    # process-wide FPU mode some libraries set) the box stays the one found in the default mode.
    img = np.array([[1e-40, 0, 500, 510]], np.float32)
    want = _cpp.segment_hand(img, 200.0)[1].tolist()
    assert want == reference.segment_hand(img, 200.0)[1].tolist() == [0, 0, 1, 1]
    if not torch.set_flush_denormal(True):
        pytest.skip("this CPU cannot flush denormals")
    try:
        assert _cpp.segment_hand(img, 200.0)[1].tolist() == want
    finally:
        torch.set_flush_denormal(False)


def test_segmentation_full_image_and_batch():
    rng = np.random.default_rng(0)
    b = msra_like_batch(3, seed=2)
    images = np.zeros((3, 240, 320), np.float32)
    for i in range(3):
        l, t, r, btm = b.boxes[i]
        images[i, t:btm, l:r] = b.crop(i)
        images[i][rng.random((240, 320)) < 0.002] = 900  # far speckle, outside the depth band
    flat, boxes, offsets = _cpp.segment_hands(images, 200.0, threads=2)
    for i in range(3):
        crop, box = reference.segment_hand(images[i], 200.0)
        assert np.array_equal(boxes[i], box)
        assert np.array_equal(flat[offsets[i]:offsets[i + 1]], crop.reshape(-1))
    grids = _cpp.voxelize_depth(flat, boxes, offsets, _cpp.reference_points(flat, boxes, offsets))
    assert grids.any()


def test_segmentation_errors():
    with pytest.raises(ValueError, match="no valid"):
        _cpp.segment_hand(np.zeros((5, 5), np.float32))
    img = np.ones((5, 5), np.float32)
    img[2, 3] = np.nan
    with pytest.raises(ValueError, match="flat index 13"):
        _cpp.segment_hand(img)
    with pytest.raises(ValueError, match="image 1 has no valid"):
        _cpp.segment_hands(np.stack([np.ones((5, 5), np.float32), np.zeros((5, 5), np.float32)]))
    with pytest.raises(ValueError, match="image must be a 2-D"):
        _cpp.segment_hand(np.ones((2, 5, 5), np.float32))
    with pytest.raises(TypeError, match="float32 or uint16"):
        _cpp.segment_hand(np.ones((5, 5), np.int32))


@pytest.mark.parametrize("n,dtype", [(26, np.uint8), (7, np.float32)])
def test_large_batch_streamed_path(n, dtype):
    """Batches over 16 MB of grids take the scratch-grid + streaming-store path: still bit-exact."""
    b = msra_like_batch(n, seed=n)
    aug = augmentation_params(5, 1, np.arange(n))
    want = both(b.depth, b.boxes, b.offsets, b.refs, aug, VoxelGrid(), dtype=dtype, threads=3)
    out = np.full((n, 1, 88, 88, 88), 5, dtype)
    assert_grids_equal(_cpp.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, out, threads=1), want)
    depth = b.depth.copy()
    depth[b.offsets[n - 2] + 9] = np.nan
    with pytest.raises(ValueError, match=f"frame {n - 2}, pixel 9"):
        _cpp.voxelize_depth(depth, b.boxes, b.offsets, b.refs, aug, out, threads=2)


# ---- the array spelling's native fast path ------------------------------------------------------

@FAST
@given(batch=ragged_batches(), threads=st.sampled_from([1, 2]), u16=st.booleans())
def test_reference_points_fast_path_equals_the_checked_path(batch, threads, u16):
    from fastv2c.crops import CropBatch

    depth, boxes, offsets = batch[:3]
    depth = np.round(depth).astype(np.uint16) if u16 else depth
    if any(not np.any(depth[offsets[i]:offsets[i + 1]] > 0) for i in range(boxes.shape[0])):
        return  # an empty frame takes the checked path (its error is tested above)
    fast = _cpp._fast_reference_points(depth, boxes, offsets, MSRA_INTRINSICS, 200.0, threads)
    assert fast is not None
    want = _cpp.reference_points_batch(CropBatch(depth, boxes, offsets, MSRA_INTRINSICS), cube_mm=200.0,
                                       threads=threads)
    assert np.array_equal(fast, want)


def test_reference_points_fast_path_leaves_bad_arrays_to_the_checks(small_batch):
    """Arrays the checks would refuse get the checks' own errors, not a native one (or none)."""
    from fastv2c.crops import CropBatch

    b = small_batch
    wide = b.boxes.copy()
    wide[2] += (400, 0, 400, 0)  # the same size, outside the 320-pixel-wide image
    short = b.offsets.copy()
    short[3] -= 1  # frame 2's offsets no longer match its box
    for boxes, offsets in ((wide, b.offsets), (b.boxes, short)):
        assert _cpp._fast_reference_points(b.depth, boxes, offsets, MSRA_INTRINSICS, 200.0, 1) is None
        with pytest.raises(ValueError) as want:
            CropBatch(b.depth, boxes, offsets, MSRA_INTRINSICS)
        with pytest.raises(ValueError) as got:
            _cpp.reference_points(b.depth, boxes, offsets, threads=1)
        assert str(got.value) == str(want.value)
