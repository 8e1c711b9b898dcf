"""Benchmark workloads: frames from the synthetic generator, or the older MSRA-like blobs.

``generator_batch`` gives a :class:`fastv2c.CropBatch` of hand crops rendered by
:mod:`fastv2c.synth` (the generator the training data comes from), with the spec's reference
point of each crop; ``msra_like_batch`` (``fastv2c.testing``) the lumpy ellipses the voxelizer
benchmarks timed before. ``make_workload`` picks one by name (``--workload generator|blobs``), and
``workload_summary`` / ``summary_line`` describe it (pixels per frame, box size) for the printed
header and the JSON, so a result says what it was measured on.

The benchmarks import this file as ``frames`` (``python bench/<script>.py`` puts ``bench/`` first on
``sys.path``).
"""

from __future__ import annotations

import functools

import numpy as np

from fastv2c.crops import CropBatch
from fastv2c.testing import msra_like_batch

#: The workloads a benchmark's ``--workload`` takes; the first is the default.
WORKLOADS = ("generator", "blobs")
#: How many different frames :func:`generator_batch` renders at most (the rest are tiled copies).
DISTINCT = 64
#: Length of the sequence each frame is drawn from (one viewpoint sweep of the generator).
SEQUENCE_FRAMES = 120
_SUBJECTS, _GESTURES = 9, 17


@functools.lru_cache(maxsize=4096)
def _frame(seed: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distinct frame ``k`` of ``seed``: (crop, box, reference point), read-only, cached in the process.

    Subject ``k % 9`` and gesture ``k % 17`` (9 and 17 are coprime, so the first 153 frames are 153
    different sequences), at a frame of its sequence drawn from ``(seed, k)``: a pure function of
    ``(seed, k)``, so a batch with fewer distinct frames is a prefix of one with more."""
    from fastv2c import synth
    from fastv2c.voxel.reference import depth_to_points, reference_point

    subject, gesture = k % _SUBJECTS, k % _GESTURES
    i = int(np.random.default_rng([seed, k]).integers(SEQUENCE_FRAMES))
    plan = synth.plan_sequence(seed, subject, gesture, SEQUENCE_FRAMES)
    frame = synth.render_frame(plan, seed, subject, gesture, i)
    crop = np.ascontiguousarray(frame.crop, dtype=np.float32)
    box = np.asarray(frame.box, dtype=np.int64).reshape(4)
    ref = np.asarray(reference_point(depth_to_points(crop, box)), dtype=np.float64)
    for a in (crop, box, ref):
        a.setflags(write=False)
    return crop, box, ref


def generator_batch(n: int, seed: int = 0, dtype=np.float32, distinct: int = DISTINCT) -> CropBatch:
    """``n`` hand crops from :mod:`fastv2c.synth`, spread over subjects and gestures, as a
    :class:`~fastv2c.CropBatch` (depth float32 or uint16 whole mm, 0 = no hand; refs = the
    spec's reference point of each crop, ``reference_point(depth_to_points(crop, box))``).

    Deterministic in ``seed``. At most ``distinct`` different frames are rendered (``min(n, distinct)``);
    batch frame ``i`` is distinct frame ``i % distinct``. Why tiling is fair: rendering costs about
    20-100 ms a frame on one core, so 256 different frames would cost the benchmark several seconds
    to tens of seconds before it times anything, while a voxelizer's cost per frame depends on the
    frame's pixel count and box size (the loop runs over the box, the scatter over the hand pixels),
    which tiling preserves. Each copy is a separate stretch of the flat depth array, and the
    benchmarks' per-index augmentation maps each copy to a different grid. Rendered frames are
    cached in the process (keyed by ``(seed, k)``: generator_batch(64) then (8) renders 64 frames).
    """
    n, distinct = int(n), int(distinct)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if distinct < 1:
        raise ValueError(f"distinct must be >= 1, got {distinct}")
    count = min(n, distinct)
    made = [_frame(int(seed), k) for k in range(count)]
    pick = [made[i % count] for i in range(n)]
    offsets = np.zeros(n + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([crop.size for crop, _, _ in pick])
    depth = (np.concatenate([crop.reshape(-1) for crop, _, _ in pick]) if n else np.zeros(0, np.float32))
    return CropBatch(depth=depth.astype(dtype),
                     boxes=np.array([box for _, box, _ in pick], dtype=np.int64).reshape(n, 4),
                     offsets=offsets, refs=np.array([ref for _, _, ref in pick], dtype=np.float64).reshape(n, 3))


def make_workload(workload: str, n: int, *, blob_seed: int, seed: int = 0, dtype=np.float32,
                  distinct: int = DISTINCT) -> tuple[CropBatch, dict]:
    """``(batch, summary)`` of ``n`` frames of ``workload``: ``"generator"`` (:func:`generator_batch`
    with ``seed`` and ``distinct``) or ``"blobs"`` (``msra_like_batch(n, seed=blob_seed)``, as the
    benchmark used before, so its old numbers stay reproducible)."""
    if workload == "generator":
        batch = generator_batch(n, seed=seed, dtype=dtype, distinct=distinct)
        info = {"source": "fastv2c.synth (bench/frames.py generator_batch)", "seed": int(seed),
                "distinct_frames": min(int(n), int(distinct))}
    elif workload == "blobs":
        batch = msra_like_batch(n, seed=blob_seed, dtype=dtype)
        info = {"source": "fastv2c.testing.msra_like_batch", "seed": int(blob_seed), "distinct_frames": int(n)}
    else:
        raise ValueError(f"workload must be one of {WORKLOADS}, got {workload!r}")
    return batch, workload_summary(batch, workload=workload, **info)


def workload_summary(batch: CropBatch, **info) -> dict:
    """What a batch holds, for the JSON: frames, hand (non-zero) pixels per frame (mean, median, min,
    max), box width, height and pixels (mean), mean hand depth; ``info`` (workload, source, ...) first."""
    n = batch.n
    hand = np.array([np.count_nonzero(batch.depth[batch.offsets[i]:batch.offsets[i + 1]]) for i in range(n)],
                    dtype=np.int64)
    w = (batch.boxes[:, 2] - batch.boxes[:, 0]).astype(np.float64)
    h = (batch.boxes[:, 3] - batch.boxes[:, 1]).astype(np.float64)
    nz = batch.depth[batch.depth > 0]

    def stat(f, a) -> float:
        return float(f(a)) if a.size else 0.0
    return {**info, "frames": int(n), "hand_pixels_mean": stat(np.mean, hand),
            "hand_pixels_median": stat(np.median, hand), "hand_pixels_min": int(hand.min()) if n else 0,
            "hand_pixels_max": int(hand.max()) if n else 0, "pixels_total": int(batch.depth.size),
            "hand_pixels_total": int(hand.sum()), "box_width_mean": stat(np.mean, w),
            "box_height_mean": stat(np.mean, h), "box_pixels_mean": stat(np.mean, w * h),
            "hand_depth_mm_mean": stat(np.mean, nz.astype(np.float64))}


def summary_line(summary: dict) -> str:
    """One line of :func:`workload_summary`'s dict, for a benchmark's printed header."""
    s = summary
    distinct = s.get("distinct_frames", s["frames"])
    tiled = f", {distinct} distinct, tiled" if distinct < s["frames"] else ""
    return (f"workload {s.get('workload', '?')}: {s['frames']} frames{tiled} ({s.get('source', '?')}, seed "
            f"{s.get('seed', '?')}); hand pixels/frame mean {s['hand_pixels_mean']:,.0f}, median "
            f"{s['hand_pixels_median']:,.0f} ({s['hand_pixels_min']:,}-{s['hand_pixels_max']:,}); box mean "
            f"{s['box_width_mean']:.0f} x {s['box_height_mean']:.0f} ({s['box_pixels_mean']:,.0f} px); "
            f"mean depth {s['hand_depth_mm_mean']:.0f} mm")


def add_workload_argument(parser) -> None:
    """``--workload generator|blobs`` (default generator) on an argparse parser."""
    parser.add_argument("--workload", choices=WORKLOADS, default=WORKLOADS[0],
                        help=f"frames to time: 'generator' (fastv2c.synth crops, {DISTINCT} distinct, "
                             "tiled; default) or 'blobs' (fastv2c.testing.msra_like_batch, the earlier workload)")
