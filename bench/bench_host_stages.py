"""The one-frame path's host stages alone, on this machine's CPU: segmentation of a full generator
frame and the inverse to mm (``pipeline.to_millimetres``), microseconds a frame (min and median of
five passes over 50 frames). A yardstick for the host a GPU figure came from.

    python bench/bench_host_stages.py
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from bench_e2e import render_frames  # noqa: E402
from fastv2c.runtime import pipeline  # noqa: E402
from fastv2c.spec import DEFAULT_GRID  # noqa: E402


def per_frame_us(fn, frames, passes: int = 5) -> tuple[float, float]:
    times = []
    for _ in range(passes):
        t0 = time.perf_counter()
        for f in frames:
            fn(f)
        times.append((time.perf_counter() - t0) / len(frames) * 1e6)
    return min(times), float(np.median(times))


def main() -> int:
    frames = render_frames(50)
    y = np.random.default_rng(0).random((1, 21, 3))
    ref = np.array([[10.0, -20.0, 350.0]])
    seg = per_frame_us(lambda f: pipeline.segment(f[None], DEFAULT_GRID.cube_mm, threads=1), frames)
    inv = per_frame_us(lambda f: pipeline.to_millimetres(y, ref, DEFAULT_GRID), frames)
    print(f"segment us (min, median) {seg[0]:.1f} {seg[1]:.1f}")
    print(f"to_millimetres us (min, median) {inv[0]:.1f} {inv[1]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
