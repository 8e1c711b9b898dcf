"""Shared test helpers: the back-end parametrisation, the CUDA marker and grid assertions.

Input makers live in :mod:`fastv2c.testing` (the benchmarks use them too); here is what only tests need:

* ``backend``: every voxel back end, ``numpy``, ``cpp``, ``warp-cpu`` and ``warp-cuda``, each skipped
  with its reason where it cannot run; ``host_backend``: the NumPy-array ones (numpy, cpp).
* ``warp_device``: Warp's CPU device, and CUDA when present.
* ``@pytest.mark.cuda``: the test needs a CUDA device (skipped, with the reason, without one).
"""

import importlib
import importlib.util
from dataclasses import dataclass

import numpy as np
import pytest

from fastv2c.testing import msra_like_batch

BACKENDS = ("numpy", "cpp", "warp-cpu", "warp-cuda")
HOST_BACKENDS = ("numpy", "cpp")


def cuda_skip_reason() -> str | None:
    import torch
    if not torch.cuda.is_available():
        return "needs a CUDA device (torch.cuda.is_available() is False)"
    return None


def backend_skip_reason(name: str) -> str | None:
    """Why back end ``name`` cannot run here, or ``None``."""
    from fastv2c.voxel import available_backends
    kind = name.split("-")[0]
    if kind not in available_backends():
        return {"cpp": "the C++ core is not built", "warp": "warp-lang is not installed (pip install 'fastv2c[gpu]')"}[kind]
    if name == "warp-cuda":
        reason = cuda_skip_reason()
        if reason:
            return reason
        import warp as wp
        from fastv2c.voxel.warp import kernels
        kernels()
        if not wp.is_cuda_available():
            return "torch sees CUDA but Warp does not (no driver for Warp)"
    return None


@dataclass(frozen=True)
class Backend:
    """One voxel back end as the tests call it: ``module`` has the back end's functions; ``device`` is
    the torch device its inputs go to (``None`` for the NumPy-array back ends)."""

    name: str
    module: object
    device: object = None

    def depth(self, depth):
        """``depth`` as this back end takes it (a torch tensor on its device for Warp)."""
        if self.device is None:
            return depth
        import torch
        return torch.as_tensor(np.asarray(depth)).to(self.device)

    def numpy(self, result):
        """A back end's result as a NumPy array."""
        return result.cpu().numpy() if hasattr(result, "cpu") else np.asarray(result)


def make_backend(name: str) -> Backend:
    reason = backend_skip_reason(name)
    if reason:
        pytest.skip(f"{name}: {reason}")
    kind = name.split("-")[0]
    module = importlib.import_module({"numpy": "fastv2c.voxel.reference", "cpp": "fastv2c.voxel.cpp",
                                      "warp": "fastv2c.voxel.warp"}[kind])
    device = None
    if kind == "warp":
        import torch
        device = torch.device(name.split("-")[1])
    return Backend(name, module, device)


@pytest.fixture(params=BACKENDS)
def backend(request) -> Backend:
    return make_backend(request.param)


@pytest.fixture(params=HOST_BACKENDS)
def host_backend(request) -> Backend:
    return make_backend(request.param)


@pytest.fixture(params=["cpu", "cuda"], scope="module")
def warp_device(request):
    """A torch device for the Warp back end: CPU always, CUDA when Warp can use it."""
    import torch
    reason = backend_skip_reason(f"warp-{request.param}")
    if reason:
        pytest.skip(f"warp-{request.param}: {reason}")
    return torch.device(request.param)


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: needs a CUDA device (skipped with the reason without one)")


def pytest_collection_modifyitems(config, items):
    reason = None
    for item in items:
        if item.get_closest_marker("cuda") is not None:
            reason = reason or cuda_skip_reason()
            if reason:
                item.add_marker(pytest.mark.skip(reason=reason))


@pytest.fixture
def small_batch():
    """Six MSRA-like frames (float32 depth)."""
    return msra_like_batch(6, seed=123)


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory):
    """A real preprocessed store of synthetic frames: 9 subjects x 17 gestures x 1 frame (about 15 s once)."""
    from fastv2c.store.build import preprocess
    from fastv2c.synth.generator import SynthOptions, generate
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
