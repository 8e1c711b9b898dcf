"""The persistent C++ thread pool: reused across calls, safe from several Python threads, fork-safe."""

import multiprocessing as mp
import threading

import numpy as np
import pytest

from fastv2c.voxel import _core
from fastv2c.voxel import cpp as _cpp
from fastv2c.voxel import reference
from fastv2c.spec import VoxelGrid, augmentation_params
from fastv2c.testing import msra_like_batch

GRID = VoxelGrid(grid=32)


def _batch(n, seed):
    b = msra_like_batch(n, seed=seed)
    return b, augmentation_params(seed, 0, np.arange(n))


def _all_outputs(b, aug, threads):
    """Every batched native call on one batch: grids, compact indices, reference points, segmentation."""
    grids = _cpp.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, grid=GRID, threads=threads)
    idx, off = _cpp.occupied_indices(b.depth, b.boxes, b.offsets, b.refs, aug, grid=GRID, threads=threads)
    refs = _cpp.reference_points(b.depth, b.boxes, b.offsets, threads=threads)
    images = np.zeros((b.n, 240, 320), np.float32)
    for i in range(b.n):
        left, top, right, bottom = b.boxes[i]
        images[i, top:bottom, left:right] = b.crop(i)
    seg = _cpp.segment_hands(images, threads=threads)
    return [grids, idx, off, refs, *seg]


def _assert_same(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and g.shape == w.shape
        assert np.array_equal(g, w, equal_nan=True)


def test_repeated_calls_reuse_the_pool_and_agree():
    b, aug = _batch(6, seed=3)
    want = _all_outputs(b, aug, threads=1)
    assert np.array_equal(want[0], reference.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, grid=GRID))
    _all_outputs(b, aug, threads=3)
    workers = _core.pool_workers()
    assert workers >= 2  # a 3-thread call ran on the caller plus two pool workers
    for k in range(30):
        _assert_same(_all_outputs(b, aug, threads=2 + k % 2), want)
    assert _core.pool_workers() == workers  # no thread started per call


def test_concurrent_python_threads_get_identical_results():
    batches = [_batch(5, seed=10 + k) for k in range(4)]
    want = [_all_outputs(b, aug, threads=1) for b, aug in batches]
    errors, results = [], {}

    def work(k):
        try:
            b, aug = batches[k]
            results[k] = [_all_outputs(b, aug, threads=2) for _ in range(8)]
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    assert not any(t.is_alive() for t in threads), "a Python thread hung in a native call"
    assert not errors, errors
    for k in range(4):
        for got in results[k]:
            _assert_same(got, want[k])


def test_error_in_a_worker_slice_is_raised_and_the_pool_stays_usable():
    b, aug = _batch(4, seed=5)
    depth = b.depth.copy()
    depth[b.offsets[3] + 7] = np.nan  # last frame: handled by a pool worker, not the caller
    with pytest.raises(ValueError, match="frame 3, pixel 7"):
        _cpp.voxelize_depth(depth, b.boxes, b.offsets, b.refs, aug, grid=GRID, threads=2)
    with pytest.raises(ValueError, match="frame 3, pixel 7"):
        _cpp.occupied_indices(depth, b.boxes, b.offsets, b.refs, aug, grid=GRID, threads=2)
    _assert_same(_all_outputs(b, aug, threads=2), _all_outputs(b, aug, threads=1))


def _child(queue, seed):
    b, aug = _batch(4, seed=seed)
    out = _all_outputs(b, aug, threads=2)
    queue.put([a.tobytes() for a in out])


def _forked_outputs(seed):
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, seed))
    proc.start()
    try:
        got = queue.get(timeout=600)
    finally:
        proc.join(timeout=600)
        if proc.is_alive():
            proc.kill()
    assert proc.exitcode == 0
    return got


def test_forked_child_can_voxelize_after_the_parent_used_the_pool():
    b, aug = _batch(4, seed=7)
    want = _all_outputs(b, aug, threads=2)  # the parent's pool exists before the fork
    assert _core.pool_workers() >= 1
    assert _forked_outputs(7) == [a.tobytes() for a in want]


def test_fork_while_another_thread_is_inside_a_pool_call():
    # The child inherits a pool that is busy (its lock taken, its workers gone): it must build its own.
    b, aug = _batch(6, seed=9)
    want = [a.tobytes() for a in _all_outputs(*_batch(4, seed=9), threads=1)]
    stop = threading.Event()

    def keep_busy():
        out = np.zeros((b.n, 1, GRID.grid, GRID.grid, GRID.grid), np.uint8)
        while not stop.is_set():
            _cpp.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, out, grid=GRID, threads=2)

    t = threading.Thread(target=keep_busy)
    t.start()
    try:
        for _ in range(3):
            assert _forked_outputs(9) == want
    finally:
        stop.set()
        t.join(timeout=600)
