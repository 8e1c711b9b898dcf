"""The spec module: the collapsed affine map equals the V2V chain step by step; augmentation is a pure function."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fastv2c import spec


def chain_step_by_step(p, r, aug, grid: spec.VoxelGrid):
    """docs/design.md §3 steps 1-4 written out literally, in float64."""
    s, theta, t = aug[0], aug[1], np.asarray(aug[2:5])
    C, G, m = grid.cube_mm, grid.grid, grid.margin
    c = (p - r) / (C / 2)
    v = (c + 1) * G / 2 + m
    q = (G + 2 * m) / 2
    R = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    v2 = (R @ (s * (v - q)).T).T + q
    return v2 + t - m


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), g=st.sampled_from([8, 16, 88]), margin=st.integers(0, 6),
       cube=st.floats(50, 400))
def test_affine_map_equals_the_chain(seed, g, margin, cube):
    rng = np.random.default_rng(seed)
    grid = spec.VoxelGrid(cube_mm=cube, grid=g, margin=margin)
    ref = rng.uniform(-200, 200, 3) + [0, 0, 400]
    aug = spec.augmentation_params(seed, 0, [0])[0]
    pts = ref + rng.uniform(-cube, cube, (20, 3))
    A, b = spec.affine_maps64(ref[None], aug[None], grid)
    np.testing.assert_allclose(pts @ A[0].T + b[0], chain_step_by_step(pts, ref, aug, grid), rtol=0, atol=1e-9)


def test_reference_point_maps_to_grid_centre():
    grid = spec.VoxelGrid(grid=88)
    ref = np.array([[10.0, -20.0, 350.0]])
    for aug in (spec.identity_augmentation(1), spec.augmentation_params(3, 1, [7])):
        A, b = spec.affine_maps64(ref, aug, grid)
        np.testing.assert_allclose(A[0] @ ref[0] + b[0], 44.0 + aug[0, 2:5], atol=1e-9)


def test_affine_maps_round_to_float32():
    A, b = spec.affine_maps(np.zeros((2, 3)), spec.augmentation_params(0, 0, [0, 1]))
    A64, b64 = spec.affine_maps64(np.zeros((2, 3)), spec.augmentation_params(0, 0, [0, 1]))
    assert A.dtype == np.float32 and b.dtype == np.float32
    np.testing.assert_array_equal(A, A64.astype(np.float32))
    packed = spec.pack_affine(A, b)
    assert packed.shape == (2, 12)
    np.testing.assert_array_equal(packed[:, [3, 7, 11]], b)
    np.testing.assert_array_equal(packed[:, [0, 1, 2]], A[:, 0])


def test_augmentation_is_a_pure_function_of_seed_epoch_index():
    full = spec.augmentation_params(5, 2, np.arange(100))
    # Any subset, in any order, gives the same rows: independent of worker layout.
    idx = np.array([99, 3, 50, 3])
    np.testing.assert_array_equal(spec.augmentation_params(5, 2, idx), full[idx])
    assert not np.array_equal(spec.augmentation_params(5, 3, np.arange(100)), full)
    assert not np.array_equal(spec.augmentation_params(6, 2, np.arange(100)), full)


def test_augmentation_ranges_are_respected_and_filled():
    aug = spec.augmentation_params(1, 0, np.arange(20000))
    r = spec.PAPER_AUGMENTATION
    assert aug[:, 0].min() >= r.scale[0] and aug[:, 0].max() < r.scale[1]
    deg = np.rad2deg(aug[:, 1])
    assert deg.min() >= -40 and deg.max() < 40
    assert aug[:, 2:].min() >= -7 and aug[:, 2:].max() < 7
    # Roughly uniform: each decile of the scale range holds about a tenth.
    counts = np.histogram(aug[:, 0], bins=10, range=r.scale)[0]
    assert counts.min() > 1700 and counts.max() < 2300
    # Columns are not correlated with each other.
    assert abs(np.corrcoef(aug[:, 0], aug[:, 2])[0, 1]) < 0.05


def test_identity_when_no_ranges():
    np.testing.assert_array_equal(spec.augmentation_params(1, 2, [0, 1], None), spec.identity_augmentation(2))


@pytest.mark.parametrize("kwargs", [dict(grid=0), dict(grid=2.5), dict(margin=-1), dict(cube_mm=0.0),
                                    dict(cube_mm=float("nan"))])
def test_bad_grid_is_refused(kwargs):
    with pytest.raises(ValueError, match="VoxelGrid"):
        spec.VoxelGrid(**kwargs)


def test_bad_intrinsics_and_ranges_are_refused():
    with pytest.raises(ValueError, match="fx"):
        spec.Intrinsics(fx=0)
    with pytest.raises(ValueError, match="scale"):
        spec.AugmentRanges(scale=(1.2, 0.7))
    with pytest.raises(ValueError, match="scale"):
        spec.AugmentRanges(scale=(-1.0, 1.0))


@settings(max_examples=200, deadline=None)
@given(ref=st.tuples(*[st.floats(-2000, 2000, allow_nan=False, width=64)] * 3),
       g=st.sampled_from([16, 24, 88]), cube=st.sampled_from([150.0, 200.0, 250.0]))
def test_identity_offset_is_affine_maps_b_to_the_bit(ref, g, cube):
    grid = spec.VoxelGrid(grid=g, cube_mm=cube)
    ref = np.array(ref, np.float64)
    _, b = spec.affine_maps(ref[None], spec.identity_augmentation(1), grid)
    got = spec.identity_offset(ref, grid)
    assert got.dtype == np.float32 and np.array_equal(got.view(np.uint32), b[0].view(np.uint32))


@settings(max_examples=200, deadline=None)
@given(data=st.data(), n=st.integers(1, 4), g=st.sampled_from([16, 24, 88]),
       cube=st.sampled_from([150.0, 200.0, 250.0]))
def test_identity_inverse_is_target_to_joints_to_the_bit(data, n, g, cube):
    from fastv2c.voxel.reference import target_to_joints

    grid = spec.VoxelGrid(grid=g, cube_mm=cube)
    coords = st.floats(-2000, 2000, allow_nan=False, width=64)
    refs = np.array(data.draw(st.lists(st.tuples(coords, coords, coords), min_size=n, max_size=n)), np.float64)
    outputs = st.floats(-1.5, 1.5, allow_nan=False, width=32)
    target = np.array(data.draw(st.lists(outputs, min_size=n * 21 * 3, max_size=n * 21 * 3)),
                      np.float32).reshape(n, 21, 3)
    want = target_to_joints(target, refs, None, grid=grid)
    got = spec.identity_inverse(target, refs, grid)
    assert got.dtype == np.float64 and got.shape == want.shape
    assert np.array_equal(got, want)
    # The torch twin (the one-frame CUDA graph's inverse), on every device here
    import torch

    from fastv2c.voxel.torch_spec import identity_inverse_torch
    for device in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
        twin = identity_inverse_torch(torch.from_numpy(target).to(device), torch.from_numpy(refs).to(device), grid)
        assert twin.dtype == torch.float64 and np.array_equal(twin.cpu().numpy(), want), device


def test_the_pipelines_inverse_and_centre_of_mass_refuse_what_their_checked_forms_refuse():
    from fastv2c.runtime import pipeline
    from fastv2c.testing import msra_like_batch

    y = np.zeros((1, 21, 3), np.float32)
    for refs in (np.array([[0.0, np.nan, 400.0]]), np.array([[0.0, np.inf, 400.0]])):
        with pytest.raises(ValueError, match="refs must be finite"):
            pipeline.to_millimetres(y, refs, spec.DEFAULT_GRID)
    with pytest.raises(TypeError):
        pipeline.to_millimetres(y.astype(np.complex64), np.zeros((1, 3)), spec.DEFAULT_GRID)
    with pytest.raises(ValueError, match="network output must be finite"):
        pipeline.to_millimetres(np.full((1, 21, 3), np.nan), np.zeros((1, 3)), spec.DEFAULT_GRID)
    b = msra_like_batch(2)
    with pytest.raises(TypeError):
        pipeline.centre_of_mass(b.depth, b.boxes, b.offsets, None, 200.0)
