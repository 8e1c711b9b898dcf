"""Two builds of the C++ core side by side: the host stages of one frame, old against new.

Loads another build's ``_core`` extension (``--old``: a copy of ``fastv2c/voxel/_core*.so`` made
before rebuilding) beside the installed one, checks that both give the same arrays on generator-v2
full frames, then times segmentation and the centre of mass in turns (the best of ``--rounds`` turns
of ``--calls`` calls each), so a busy machine slows both alike.

    cp .venv/lib/python3*/site-packages/fastv2c/voxel/_core*.so /tmp/old/   # before the change
    .venv/bin/pip install -e .                                             # the change, rebuilt
    .venv/bin/python bench/bench_core_ab.py --old /tmp/old/_core*.so
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from bench_e2e import render_frames  # noqa: E402
from fastv2c.spec import DEFAULT_GRID, MSRA_INTRINSICS  # noqa: E402
from fastv2c.voxel import _core as new  # noqa: E402
from fastv2c.voxel.cpp import _camera  # noqa: E402


def load_old(path: str):
    spec = importlib.util.spec_from_file_location("_core", path)
    if spec is None:
        raise SystemExit(f"--old: {path} is not an extension module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def calls(frames: list, threads: int) -> dict:
    """name -> fn(core, i): the host stages of frame ``i`` as ``RealtimeEstimator`` calls them."""
    cube, cam = DEFAULT_GRID.cube_mm, _camera(MSRA_INTRINSICS)
    crops = [new.segment_hands(f[None], cube, threads)[:3] for f in frames]
    return {
        "segment float32": lambda core, i: core.segment_hands(frames[i][None], cube, threads),
        "segment uint16": lambda core, i: core.segment_hands(frames[i].astype(np.uint16)[None], cube, threads),
        "centre of mass": lambda core, i: core.reference_points(*crops[i], cam, cube, threads),
    }


def same(a, b) -> bool:
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    return a == b


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True, help="the other build's _core extension file")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--calls", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    old = load_old(args.old)
    frames = render_frames(args.frames)
    for name, fn in calls(frames, args.threads).items():
        for i in range(len(frames)):
            if not same(fn(old, i), fn(new, i)):
                raise SystemExit(f"{name}: the two builds differ on frame {i}")
        best = {"old": [], "new": []}
        for _ in range(args.rounds):
            for key, core in (("old", old), ("new", new)):
                t0 = time.perf_counter()
                for k in range(args.calls):
                    fn(core, k % len(frames))
                best[key].append((time.perf_counter() - t0) / args.calls * 1e6)
        o, n = min(best["old"]), min(best["new"])
        print(f"{name:<16} old {o:7.1f} us   new {n:7.1f} us   new / old {n / o:.3f}   (same results)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
