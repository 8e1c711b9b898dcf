"""Shared test helpers. Back-end parametrisation lives here so every kernel test uses one list."""

import numpy as np
import pytest

from fastv2c.testing import msra_like_batch


@pytest.fixture
def small_batch():
    """Six MSRA-like frames (float32 depth)."""
    return msra_like_batch(6, seed=123)


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory):
    """A real preprocessed store of synthetic frames: 9 subjects x 17 gestures x 1 frame (about 15 s once)."""
    from fastv2c.data.preprocess import preprocess
    from fastv2c.data.synth import SynthOptions, generate
    root = tmp_path_factory.mktemp("tiny_store")
    generate(root / "msra", SynthOptions(seed=11, frames_per_sequence=1), workers=1, progress=False)
    return preprocess(root / "msra", root / "store", workers=1, progress=False)


def assert_grids_equal(actual, expected):
    """Bit-exact comparison of occupancy grids with a useful message."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    diff = np.flatnonzero(actual.reshape(-1) != expected.reshape(-1))
    assert diff.size == 0, f"{diff.size} voxels differ, first at flat index {diff[:5]}"


def assert_grids_near(actual, expected, depth, boxes, offsets, refs, aug, grid, intrinsics=None, eps=1e-3,
                      max_fraction=1e-3):
    """Grids equal up to fused multiply-add: every differing voxel must be one that a pixel within
    ``eps`` voxel of a face could fall into on either side, and fewer than ``max_fraction`` of the
    occupied voxels differ (``None``: no limit, for hand-built inputs that sit on faces on purpose)."""
    from fastv2c.voxel import reference
    from fastv2c.spec import MSRA_INTRINSICS, affine_maps, identity_augmentation

    intrinsics = intrinsics or MSRA_INTRINSICS
    actual = np.asarray(actual).reshape(len(boxes), -1).astype(np.float32)
    expected = np.asarray(expected).reshape(len(boxes), -1).astype(np.float32)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    aug = identity_augmentation(len(boxes)) if aug is None else aug
    A, b = affine_maps(refs, aug, grid)
    g = grid.grid
    for n, voxels in zip(*np.nonzero(actual != expected)):
        crop = np.asarray(depth[offsets[n]:offsets[n + 1]]).reshape(boxes[n][3] - boxes[n][1], boxes[n][2] - boxes[n][0])
        w = reference.grid_coordinates(crop, boxes[n], A[n], b[n], intrinsics).astype(np.float64)
        want = np.array([voxels % g, (voxels // g) % g, voxels // (g * g)])
        lo, hi = np.floor(w - eps), np.floor(w + eps)
        reach = np.all((lo == want) | (hi == want), axis=1) & np.any(lo != hi, axis=1)
        assert np.any(reach), f"frame {n}, voxel {tuple(want[::-1])} (z, y, x) differs but no pixel lies within {eps} of its faces"
    ndiff, occupied = int(np.sum(actual != expected)), int(np.sum(expected != 0))
    if max_fraction is not None:
        assert ndiff == 0 or ndiff < max_fraction * occupied, \
            f"{ndiff} of {occupied} occupied voxels differ (limit {max_fraction:.1%})"
