"""The gather stem and the training-mode gather block against the dense first block, side by side.

Frames voxelized at 88^3 by the C++ core (crops from the synthetic generator, bench/frames.py
``generator_batch``, 64 distinct, tiled; or with ``--workload blobs`` the MSRA-like blobs of
``fastv2c.testing.msra_like_batch``, the earlier workload); the first block of a paper-initialised
FastV2CNet, timed as the median of warm calls:

1. inference (BatchNorm folded): the dense ``stem`` against ``GatherStem`` (tile 2);
2. training (BatchNorm with batch statistics): forward + backward of the dense ``stem`` against
   ``gather_first_block`` (tile 2; what ``FastV2CNet(gather_block=True)`` runs), its conv1 as
   ``F.conv3d`` and as a matmul (``first="matmul"``).

Both are checked for equal outputs before they are timed. Runs on the CPU (this machine) or a GPU.

    python bench/bench_gather.py [--frames 16] [--device cpu] [--workload generator|blobs] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch
from frames import add_workload_argument, make_workload, summary_line  # bench/frames.py

from fastv2c.nn.folding import fold_batchnorm
from fastv2c.nn.gather import GatherStem, gather_first_block
from fastv2c.nn.model import FastV2CNet
from fastv2c.spec import VoxelGrid
from fastv2c.voxel import reference_points, voxelize_depth


def median_s(fn, device: torch.device, repeats: int) -> float:
    fn()  # warm-up (plans, caches)
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--grid", type=int, default=88)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", default=None, help="folder for bench_gather.json")
    add_workload_argument(ap)
    args = ap.parse_args()
    dev = torch.device(args.device)
    b, workload = make_workload(args.workload, args.frames, blob_seed=1)
    refs = reference_points(b.depth, b.boxes, b.offsets)
    x = torch.from_numpy(voxelize_depth(b.depth, b.boxes, b.offsets, refs, backend="cpp",
                                      grid=VoxelGrid(grid=args.grid))).float().to(dev)
    torch.manual_seed(0)
    net = FastV2CNet(grid=args.grid, dropout=0.0).to(dev)
    per_frame = {}

    folded = fold_batchnorm(net.eval())
    dense = folded.stem
    stem = GatherStem.from_block(folded.stem, args.grid, tile=2).to(dev)
    with torch.no_grad():
        err = float((stem(x) - dense(x)).abs().max())
        per_frame["inference_dense"] = median_s(lambda: dense(x), dev, args.repeats) / args.frames
        per_frame["inference_gather_stem"] = median_s(lambda: stem(x), dev, args.repeats) / args.frames

    net.train()
    f = block = net.stem  # the dense first block (conv1 bn1 relu1 conv2 bn2 relu2 pool)

    def step(fn):
        for p in net.parameters():
            p.grad = None
        fn().sum().backward()

    with torch.no_grad():  # equal outputs (on a copy of the BatchNorm state, so the timed runs start alike)
        state = {k: v.clone() for k, v in net.state_dict().items()}
        train_err = float((gather_first_block(x, f.conv1, f.bn1, f.conv2, f.bn2, 2) - block(x)).abs().max())
        net.load_state_dict(state)
    per_frame["training_dense"] = median_s(lambda: step(lambda: block(x)), dev, args.repeats) / args.frames
    per_frame["training_gather_block"] = median_s(
        lambda: step(lambda: gather_first_block(x, f.conv1, f.bn1, f.conv2, f.bn2, 2)), dev, args.repeats) / args.frames
    per_frame["training_gather_block_matmul"] = median_s(
        lambda: step(lambda: gather_first_block(x, f.conv1, f.bn1, f.conv2, f.bn2, 2, "matmul")), dev,
        args.repeats) / args.frames

    ratios = {"inference_dense_over_gather_stem": per_frame["inference_dense"] / per_frame["inference_gather_stem"],
              "training_dense_over_gather_block": per_frame["training_dense"] / per_frame["training_gather_block"],
              "training_gather_block_over_matmul": per_frame["training_gather_block"]
              / per_frame["training_gather_block_matmul"]}
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    print(f"{card}, torch {torch.__version__}, {torch.get_num_threads()} threads, {args.frames} frames at "
          f"{args.grid}^3, {100 * float((x != 0).float().mean()):.2f}% occupied; ms per frame, median of {args.repeats}")
    print(f"  {summary_line(workload)}")
    print(f"  inference  dense {1e3 * per_frame['inference_dense']:8.2f}   gather stem  "
          f"{1e3 * per_frame['inference_gather_stem']:8.2f}   x{ratios['inference_dense_over_gather_stem']:.2f}"
          f"   (max |diff| {err:.1e})")
    print(f"  training   dense {1e3 * per_frame['training_dense']:8.2f}   gather block "
          f"{1e3 * per_frame['training_gather_block']:8.2f}   x{ratios['training_dense_over_gather_block']:.2f}"
          f"   (max |diff| {train_err:.1e}; forward + backward)")
    print(f"  training   gather block, conv1 as a matmul {1e3 * per_frame['training_gather_block_matmul']:8.2f}"
          f"   x{ratios['training_gather_block_over_matmul']:.2f} the F.conv3d form")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "bench_gather.json"), "w") as fh:
            json.dump(dict(bench="gather", card=card, torch=torch.__version__, threads=torch.get_num_threads(),
                           frames=args.frames, grid=args.grid, repeats=args.repeats, workload=workload,
                           ms_per_frame={k: 1e3 * v for k, v in per_frame.items()}, ratios=ratios,
                           max_abs_diff=dict(inference=err, training=train_err)), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
