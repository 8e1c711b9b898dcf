"""The evaluation's loop (``fastv2c.runtime.estimator.predict_crops``, C++ voxels) against the serial
loop it replaced, side by side in turns: voxelize a batch as float32 on the host, copy it to the
device, run the network, wait for the joints, then the next batch. ``predict_crops`` voxelizes the
next batch while the device runs the one before and copies uint8 grids. Both give the same joints.

    python bench/bench_predict_crops.py [--device cuda] [--frames 1024] [--batch 32] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from frames import generator_batch  # noqa: E402
from fastv2c.nn.weights import SHIPPED_MODEL, load_model  # noqa: E402
from fastv2c.runtime import pipeline  # noqa: E402
from fastv2c.runtime.estimator import predict_crops  # noqa: E402
from fastv2c.voxel import voxelize_depth  # noqa: E402


@torch.no_grad()
def serial(model, crops, refs, grid, device, batch: int) -> np.ndarray:
    """The loop before: each batch voxelized (float32), copied, run and read back before the next."""
    out = []
    for s in range(0, len(crops), batch):
        e = min(s + batch, len(crops))
        x = torch.from_numpy(voxelize_depth(crops[s:e], refs[s:e], None, grid=grid, dtype=np.float32,
                                            backend="cpp")).to(device)
        out.append(pipeline.to_millimetres(model(x).double().cpu().numpy(), refs[s:e], grid))
    return np.concatenate(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--frames", type=int, default=1024)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--turns", type=int, default=5)
    p.add_argument("--out", default=None, help="folder for bench_predict_crops.json")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    model, config = load_model(SHIPPED_MODEL)
    model = model.eval().to(device)
    grid = pipeline.grid_from_config(config)
    crops = generator_batch(args.frames)
    refs = np.asarray(crops.refs, np.float64)  # the spec's reference point of each crop
    ways = {"serial": lambda: serial(model, crops, refs, grid, device, args.batch),
            "predict_crops": lambda: predict_crops(model, crops, refs, grid=grid, device=device, backend="cpp",
                                                   batch_size=args.batch)}
    results = {name: way() for name, way in ways.items()}  # warm-up (cuDNN's first calls), and the answers
    diff = float(np.abs(results["serial"] - results["predict_crops"]).max())
    times = {name: [] for name in ways}
    for _ in range(args.turns):
        for name, way in ways.items():
            t0 = time.perf_counter()
            way()
            times[name].append((time.perf_counter() - t0) * 1e3 / args.frames)
    median = {name: float(np.median(t)) for name, t in times.items()}
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    for name in ways:
        print(f"{name:14s} {median[name]:.3f} ms/frame (median of {args.turns} turns)")
    ratio = median["serial"] / median["predict_crops"]
    print(f"serial / predict_crops: {ratio:.3f}; largest joint difference {diff:.2e} mm; {card}")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        result = {"device": str(device), "card": card, "frames": args.frames, "batch": args.batch,
                  "turns": args.turns, "ms_per_frame": median, "all_ms_per_frame": times, "speedup": ratio,
                  "max_joint_difference_mm": diff, "torch": torch.__version__, "time": time.time()}
        with open(os.path.join(args.out, "bench_predict_crops.json"), "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
