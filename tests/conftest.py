"""Shared test helpers. Back-end parametrisation lives here so every kernel test uses one list."""

import numpy as np
import pytest

from fastv2c.testing import msra_like_batch


@pytest.fixture
def small_batch():
    """Six MSRA-like frames (float32 depth)."""
    return msra_like_batch(6, seed=123)


def assert_grids_equal(actual, expected):
    """Bit-exact comparison of occupancy grids with a useful message."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    diff = np.flatnonzero(actual.reshape(-1) != expected.reshape(-1))
    assert diff.size == 0, f"{diff.size} voxels differ, first at flat index {diff[:5]}"
