"""The centre-of-mass kernel (``fastv2c.voxel.warp.launch_refine``) on the GPU, per block size.

One kernel launch refines every frame's centre of mass (one block a frame). At batch 1 its time is
latency: a lane walks its share of the crop once a pass, for up to 11 passes. This times the launch
for each block size at batch 1 (the one-frame path's case, replayed from a CUDA graph as
``RealtimeEstimator`` runs it) and batch 64, on generator-v2 frames, and checks each result against
the C++ core's (float64, another summation order: within 1e-9 mm).

    python3 bench/bench_refine.py --out DIR            # on the GPU machine
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from bench_e2e import render_frames, versions  # noqa: E402
from fastv2c.files import write_json_atomic  # noqa: E402
from fastv2c.runtime import pipeline  # noqa: E402
from fastv2c.spec import DEFAULT_GRID, MSRA_INTRINSICS  # noqa: E402
from fastv2c.voxel import warp as W  # noqa: E402
from fastv2c.voxel.cpp import reference_points as cpp_reference_points  # noqa: E402

BLOCKS = (64, 128, 256, 512, 1024)


def device_batch(images: list, device):
    flat, boxes, offsets = pipeline.segment(np.stack(images), DEFAULT_GRID.cube_mm)
    want = cpp_reference_points(flat, boxes, offsets, intrinsics=MSRA_INTRINSICS, cube_mm=DEFAULT_GRID.cube_mm)
    tensors = (torch.from_numpy(flat.astype(np.float32)).to(device), torch.from_numpy(offsets.astype(np.int32)).to(device),
               torch.from_numpy(boxes.astype(np.int32)).to(device))
    return tensors, want


def time_block(tensors, n: int, block: int, repeats: int) -> tuple[float, np.ndarray]:
    """Median device ms of one launch (graph replays), and its refs."""
    depth, offsets, boxes = tensors
    refs = torch.zeros((n, 3), dtype=torch.float64, device=depth.device)
    empty = torch.zeros(1, dtype=torch.int32, device=depth.device)
    launch = lambda: W.launch_refine(depth, offsets, boxes, MSRA_INTRINSICS, DEFAULT_GRID.cube_mm, refs, empty,  # noqa: E731
                                     block=block)
    side = torch.cuda.Stream()
    with torch.cuda.stream(side):
        launch()  # loads the module outside the capture
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, stream=side):
        launch()
    start, stop = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    times = []
    for _ in range(repeats):
        start.record()
        graph.replay()
        stop.record()
        stop.synchronize()
        times.append(start.elapsed_time(stop))
    return float(np.median(times)), refs.cpu().numpy()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="folder for bench_refine.json")
    ap.add_argument("--frames", type=int, default=64, help="distinct frames (batch-1 figures: the median over them)")
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("bench_refine.py times CUDA launches: run it on a GPU machine")
    device = torch.device("cuda")
    info = versions(device)
    images = render_frames(args.frames)
    rows = {}
    for block in BLOCKS:
        one, worst = [], 0.0
        try:
            for img in images:
                tensors, want = device_batch([img], device)
                ms, got = time_block(tensors, 1, block, args.repeats)
                one.append(ms)
                worst = max(worst, float(np.abs(got - want).max()))
            tensors, want = device_batch(images, device)
            ms64, got = time_block(tensors, len(images), block, args.repeats)
        except Exception as exc:  # a block the kernel cannot launch with (registers): say so, go on
            rows[str(block)] = dict(error=f"{type(exc).__name__}: {exc}")
            print(f"block {block:5d}: {rows[str(block)]['error']}")
            torch.cuda.synchronize()
            continue
        worst = max(worst, float(np.abs(got - want).max()))
        rows[str(block)] = dict(batch1_ms=float(np.median(one)), batch_ms=ms64, max_abs_diff_mm_vs_cpp=worst)
        print(f"block {block:5d}: batch 1 {np.median(one):.4f} ms, batch {len(images)} {ms64:.4f} ms, "
              f"max |warp - C++| {worst:.2e} mm")
    result = dict(bench="refine", **info, frames=len(images), repeats=args.repeats, default_block=W.REFINE_BLOCK,
                  blocks=rows)
    if args.out:
        path = write_json_atomic(os.path.join(args.out, "bench_refine.json"), result, indent=1, sort_keys=False)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
