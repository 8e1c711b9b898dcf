"""The NumPy reference against independent float64 computations and hand-built cases."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fastv2c.voxel import reference as R
from fastv2c import spec
from fastv2c.testing import msra_like_batch

from test_spec import chain_step_by_step

K = spec.MSRA_INTRINSICS


def test_projection_round_trip():
    b = msra_like_batch(2, seed=4)
    pts = R.depth_to_points(b.crop(0), b.boxes[0])
    crop = b.crop(0)
    assert pts.dtype == np.float32 and pts.shape == (np.count_nonzero(crop), 3)
    uvd = R.points_to_pixels(pts)
    rows, cols = np.nonzero(crop)
    np.testing.assert_allclose(uvd[:, 0], cols + b.boxes[0, 0], atol=1e-3)
    np.testing.assert_allclose(uvd[:, 1], rows + b.boxes[0, 1], atol=1e-3)
    np.testing.assert_array_equal(uvd[:, 2], crop[rows, cols])


def test_projection_follows_the_pinhole_model():
    crop = np.zeros((2, 3), np.float32)
    crop[1, 2] = 300
    pts = R.depth_to_points(crop, (158, 120, 161, 122))
    u, v = 160, 121
    np.testing.assert_allclose(pts[0], [(u - 160) * 300 / 241.42, (120 - v) * 300 / 241.42, 300], rtol=1e-6)


def test_uint16_and_float32_depth_agree():
    b = msra_like_batch(3, seed=1)
    a = R.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, grid=spec.VoxelGrid(grid=24))
    c = R.voxelize_depth(b.depth.astype(np.uint16), b.boxes, b.offsets, b.refs, grid=spec.VoxelGrid(grid=24))
    np.testing.assert_array_equal(a, c)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), g=st.sampled_from([8, 16, 32]))
def test_voxels_match_the_chain_in_float64_away_from_faces(seed, g):
    grid = spec.VoxelGrid(grid=g)
    b = msra_like_batch(1, seed=seed)
    aug = spec.augmentation_params(seed, 0, [0])
    out = R.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, grid=grid)
    pts = R.depth_to_points(b.crop(0), b.boxes[0]).astype(np.float64)
    w = chain_step_by_step(pts, b.refs[0], aug[0], grid)
    # Float32 rounding moves a point only near a face: compare the rest exactly.
    safe = np.all(np.abs(w - np.round(w)) > 1e-3, axis=1)
    f = np.floor(w[safe]).astype(np.int64)
    inside = np.all((f >= 0) & (f < g), axis=1)
    expected = np.zeros(g ** 3, np.uint8)
    expected[spec.linear_index(f[inside, 0], f[inside, 1], f[inside, 2], g)] = 1
    got = out.reshape(-1)
    assert np.all(got[expected == 1] == 1)
    unsafe = w[~safe]
    fu = np.floor(unsafe).astype(np.int64)
    near = set(spec.linear_index(fu[:, 0], fu[:, 1], fu[:, 2], g).tolist()) | \
        set(spec.linear_index(*(np.floor(unsafe - 2e-3).astype(np.int64).T), g).tolist())
    extra = set(np.flatnonzero((got == 1) & (expected == 0)).tolist())
    assert extra <= near


def test_point_on_a_face_goes_to_the_upper_voxel_and_floor_is_not_truncation():
    grid = spec.VoxelGrid(cube_mm=8.0, grid=8, margin=0)  # 1 voxel per mm, identity
    ref = np.array([0.0, 0.0, 100.0])
    pts = np.array([[0.0, 0.0, 100.0], [-0.5, 0.0, 100.0], [-4.0, 0.0, 100.0], [-4.25, 0.0, 100.0],
                    [3.999, 0.0, 100.0], [4.0, 0.0, 100.0]], np.float32)
    A, b = spec.affine_maps(ref[None], spec.identity_augmentation(1), grid)
    w = np.stack([((A[0, k, 0] * pts[:, 0] + A[0, k, 1] * pts[:, 1]) + A[0, k, 2] * pts[:, 2]) + b[0, k]
                  for k in range(3)], axis=1)
    idx = R.occupied_linear(w, 8)
    # x = 0 -> w = 4 (upper voxel 4); -0.5 -> 3.5 -> 3; -4 -> 0; -4.25 -> -0.25 floors to -1: outside;
    # 3.999 -> 7; 4.0 -> 8: outside.
    expected = {spec.linear_index(x, 4, 4, 8) for x in (4, 3, 0, 7)}
    assert set(idx.tolist()) == expected


def test_rotation_by_90_degrees_turns_x_into_y():
    grid = spec.VoxelGrid(cube_mm=88.0, grid=88)
    ref = np.array([0.0, 0.0, 300.0])
    p = np.array([[[20.0, 0.0, 300.0]]])
    aug = np.array([[1.0, np.pi / 2, 0, 0, 0]])
    y = R.joints_to_target(p, ref[None], aug, grid=grid)
    np.testing.assert_allclose(y[0, 0], [0.0, 20 / 44, 0.0], atol=1e-6)


def test_joint_round_trip_within_a_micron():
    rng = np.random.default_rng(0)
    refs = rng.uniform(-100, 100, (16, 3)) + [0, 0, 350]
    joints = refs[:, None] + rng.normal(0, 40, (16, 21, 3))
    aug = spec.augmentation_params(0, 0, np.arange(16))
    y = R.joints_to_target(joints, refs, aug)
    back = R.target_to_joints(y.astype(np.float32), refs, aug)
    assert np.abs(back - joints).max() < 1e-3


def test_joint_target_lands_in_its_voxel():
    """A joint placed as a single depth pixel lands in the voxel its target points into."""
    grid = spec.VoxelGrid(grid=32)
    b = msra_like_batch(4, seed=9)
    aug = spec.augmentation_params(2, 1, np.arange(4))
    for i in range(4):
        crop = b.crop(i)
        rows, cols = np.nonzero(crop)
        r, c = rows[len(rows) // 2], cols[len(cols) // 2]
        single = np.zeros_like(crop)
        single[r, c] = crop[r, c]
        joint = R.depth_to_points(single, b.boxes[i]).astype(np.float64)[None]
        y = R.joints_to_target(joint, b.refs[i:i + 1], aug[i:i + 1], grid=grid)[0, 0]
        w = y * grid.grid / 2 + grid.grid / 2
        out = R.voxelize_depth(single.reshape(-1), b.boxes[i:i + 1], [0, single.size], b.refs[i:i + 1],
                               aug[i:i + 1], grid=grid)
        occupied = np.argwhere(out[0, 0])
        if np.all((w >= 0) & (w < grid.grid)):
            np.testing.assert_array_equal(occupied, [np.floor(w).astype(int)[::-1]])  # (iz, iy, ix)
        else:
            assert occupied.size == 0


def test_reference_point_of_a_symmetric_set_and_an_outlier():
    pts = np.array([[10, 0, 300], [-10, 0, 300], [0, 10, 300], [0, -10, 300]], np.float32)
    np.testing.assert_allclose(R.reference_point(pts), [0, 0, 300])
    with_outlier = np.vstack([np.repeat(pts, 50, axis=0), [[0, 0, 1000]]])
    # The first mean is pulled to z ~ 303; the cube iteration drops the outlier.
    np.testing.assert_allclose(R.reference_point(with_outlier), [0, 0, 300], atol=1e-9)
    with pytest.raises(ValueError, match="no valid"):
        R.reference_point(np.zeros((0, 3)))


def test_reference_points_batch_and_empty_frame_error():
    b = msra_like_batch(3, seed=2)
    refs = R.reference_points(b.depth, b.boxes, b.offsets)
    assert refs.shape == (3, 3)
    assert np.all(np.abs(refs - b.refs) < 15)  # near the blob centre (blob is bulged toward the camera)
    depth = b.depth.copy()
    depth[b.offsets[1]:b.offsets[2]] = 0
    with pytest.raises(ValueError, match="frame 1"):
        R.reference_points(depth, b.boxes, b.offsets)


def test_segment_hand_keeps_the_largest_near_component():
    img = np.zeros((240, 320), np.float32)
    img[100:140, 100:150] = 320      # the hand (largest component near d0)
    img[20:25, 20:25] = 310          # a small near blob: same depth band, smaller
    img[150:240, 0:320] = 900        # background beyond d0 + C
    img[139, 150] = 330              # diagonal neighbour: joins by 8-connectivity
    crop, box = R.segment_hand(img)
    assert tuple(box) == (100, 100, 151, 140)
    assert crop[39, 50] == 330 and np.count_nonzero(crop) == 40 * 50 + 1
    with pytest.raises(ValueError, match="no valid"):
        R.segment_hand(np.zeros((240, 320), np.float32))


def test_occupied_indices_expand_to_the_dense_grid():
    grid = spec.VoxelGrid(grid=24)
    b = msra_like_batch(3, seed=5)
    aug = spec.augmentation_params(0, 0, np.arange(3))
    dense = R.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, grid=grid)
    idx, off = R.occupied_indices(b.depth, b.boxes, b.offsets, b.refs, aug, grid=grid)
    assert idx.dtype == np.int32 and off.shape == (4,)
    for i in range(3):
        part = idx[off[i]:off[i + 1]]
        assert np.all(np.diff(part) > 0)
        np.testing.assert_array_equal(np.flatnonzero(dense[i].reshape(-1)), part)


@pytest.mark.parametrize("value", [np.nan, np.inf, -1.0])
def test_bad_depth_values_name_the_frame(value):
    b = msra_like_batch(2, seed=0)
    depth = b.depth.copy()
    depth[b.offsets[1] + 7] = value
    with pytest.raises(ValueError, match="frame 1, pixel 7"):
        R.voxelize_depth(depth, b.boxes, b.offsets, b.refs)


def test_out_is_zeroed_and_both_shapes_accepted():
    grid = spec.VoxelGrid(grid=16)
    b = msra_like_batch(2, seed=3)
    expected = R.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, grid=grid)
    for shape in ((2, 1, 16, 16, 16), (2, 16, 16, 16)):
        for dtype in (np.uint8, np.float32):
            out = np.ones(shape, dtype)
            res = R.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, out=out, grid=grid)
            assert res is out
            np.testing.assert_array_equal(out.reshape(expected.shape), expected.astype(dtype))
