"""bench/frames.py: the generator workload the voxelizer benchmarks time (consistent, deterministic, tiled)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from fastv2c.voxel.reference import depth_to_points, reference_point, reference_points

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def frames():
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import frames
    finally:
        sys.path.pop(0)
    return frames


def test_generator_batch_is_a_consistent_ragged_batch_of_whole_mm_hand_crops(frames):
    b = frames.generator_batch(5)
    assert b.n == 5 and b.depth.dtype == np.float32
    assert b.boxes.shape == (5, 4) and b.boxes.dtype == np.int64
    assert b.offsets.shape == (6,) and b.offsets[0] == 0 and b.offsets[-1] == b.depth.size
    assert b.refs.shape == (5, 3) and b.refs.dtype == np.float64
    w, h = b.boxes[:, 2] - b.boxes[:, 0], b.boxes[:, 3] - b.boxes[:, 1]
    assert np.all(w > 0) and np.all(h > 0)
    assert np.array_equal(np.diff(b.offsets), w * h)
    assert np.all((b.boxes[:, :2] >= 0) & (b.boxes[:, 2:] <= (320, 240)))
    assert np.all(b.depth == np.round(b.depth)) and np.all(b.depth >= 0)
    for i in range(b.n):
        crop = b.crop(i)
        assert np.count_nonzero(crop) > 0
        # The spec's reference point of each crop.
        np.testing.assert_array_equal(b.refs[i], reference_point(depth_to_points(crop, b.boxes[i])))
    np.testing.assert_allclose(b.refs, reference_points(b.depth, b.boxes, b.offsets), rtol=0, atol=1e-9)
    assert len({b.crop(i).tobytes() for i in range(b.n)}) == 5  # five different frames


def test_generator_batch_is_deterministic_and_tiles_beyond_distinct(frames):
    a, b = frames.generator_batch(5), frames.generator_batch(5)
    for name in ("depth", "boxes", "offsets", "refs"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    t = frames.generator_batch(7, distinct=3)
    for i in range(7):  # frame i is distinct frame i % 3, and the distinct frames are a's first three
        np.testing.assert_array_equal(t.crop(i), a.crop(i % 3))
        np.testing.assert_array_equal(t.boxes[i], a.boxes[i % 3])
        np.testing.assert_array_equal(t.refs[i], a.refs[i % 3])
    u = frames.generator_batch(3, dtype=np.uint16)
    assert u.depth.dtype == np.uint16
    np.testing.assert_array_equal(u.depth, a.depth[:a.offsets[3]])
    assert frames.generator_batch(0).n == 0


def test_workloads_and_their_summary(frames):
    batch, s = frames.make_workload("generator", 5, blob_seed=1)
    assert s["workload"] == "generator" and s["frames"] == 5 and s["distinct_frames"] == 5
    hand = [np.count_nonzero(batch.crop(i)) for i in range(5)]
    assert s["hand_pixels_mean"] == pytest.approx(np.mean(hand)) and s["hand_pixels_total"] == sum(hand)
    assert s["pixels_total"] == batch.depth.size
    line = frames.summary_line(s)
    assert "generator" in line and "\n" not in line
    _, sb = frames.make_workload("blobs", 4, blob_seed=1)
    assert sb["workload"] == "blobs" and 6000 <= sb["hand_pixels_min"] and sb["hand_pixels_max"] <= 12500
    assert "tiled" in frames.summary_line(frames.make_workload("generator", 6, blob_seed=0, distinct=2)[1])
    with pytest.raises(ValueError, match="workload"):
        frames.make_workload("nope", 2, blob_seed=0)
