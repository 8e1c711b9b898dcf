"""The per-frame maps the C++ core builds for the public call equal fastv2c.spec.affine_maps bit for bit.

The float64 cos/sin stay NumPy's (they are passed in): a libm's std::cos/std::sin agree with NumPy's
on the AVX2 machine this was written on, but NumPy may dispatch float64 trig to its own SIMD code on
other CPUs, and the last bit could differ there. Everything else (the scale, the products, the
einsum's order of the A r sum, the rounding to float32) is checked here, bit for bit.
"""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fastv2c.voxel import _core
from fastv2c.spec import VoxelGrid, affine_maps, augmentation_params, identity_augmentation, pack_affine

FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def native(refs, aug, grid):
    if aug is None:
        return _core.affine_maps(refs, None, None, None, grid.grid, float(grid.cube_mm))
    theta = aug[:, 1]
    return _core.affine_maps(refs, aug, np.cos(theta), np.sin(theta), grid.grid, float(grid.cube_mm))


def assert_bits_equal(got, want):
    assert got.dtype == want.dtype == np.float32 and got.shape == want.shape
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))  # -0.0 != 0.0 too


finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


@FAST
@given(n=st.integers(0, 9), data=st.data(),
       grid=st.sampled_from([VoxelGrid(), VoxelGrid(grid=32), VoxelGrid(cube_mm=250.0, grid=64), VoxelGrid(grid=1)]))
def test_affine_maps_bit_equal(n, data, grid):
    refs = np.array(data.draw(st.lists(st.tuples(finite, finite, st.floats(1.0, 2000.0)), min_size=n, max_size=n)),
                    dtype=np.float64).reshape(n, 3)
    aug = np.array(data.draw(st.lists(st.tuples(st.floats(1e-3, 10.0), st.floats(-7.0, 7.0), finite, finite, finite),
                                      min_size=n, max_size=n)), dtype=np.float64).reshape(n, 5)
    assert_bits_equal(native(refs, aug, grid), pack_affine(*affine_maps(refs, aug, grid)))
    assert_bits_equal(native(refs, None, grid), pack_affine(*affine_maps(refs, identity_augmentation(n), grid)))


def test_affine_maps_bit_equal_paper_augmentation():
    rng = np.random.default_rng(18)
    n = 20000
    refs = np.column_stack([rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), rng.uniform(150, 1500, n)])
    for epoch in range(3):
        aug = augmentation_params(7, epoch, np.arange(n))
        assert_bits_equal(native(refs, aug, VoxelGrid()), pack_affine(*affine_maps(refs, aug, VoxelGrid())))


def test_numpy_and_libm_trig_on_this_cpu():
    """Recorded, not required: whether NumPy's float64 cos/sin equal the C library's here (math.cos is libm's)."""
    import math
    theta = np.random.default_rng(0).uniform(-0.7, 0.7, 2000)
    same = sum(np.cos(t) == math.cos(t) and np.sin(t) == math.sin(t) for t in theta)
    print(f"NumPy float64 cos/sin equal libm's on {same} of {theta.size} angles")
