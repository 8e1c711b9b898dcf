"""The live loop on recorded streams: frames/s, per-stage latency and accuracy, engines side by side.

A synthetic stream (the generator's whole frames: hand, forearm, wall or table) is recorded as a
PNG folder with its ``intrinsics.json`` at each camera set-up (MSRA's 320 x 240, a 640 x 480 and a
RealSense-like 848 x 480), then played back through :class:`fastv2c.live.sources.PngFolderSource`
and :func:`fastv2c.live.loop.run_live`, exactly as ``fastv2c live --source pngs:DIR`` runs it.

1. Latency: on the ``--latency-camera`` stream, each CPU network engine (torch, ONNX Runtime,
   OpenVINO: those installed) in turn, in this process: per-stage median and p99 (ms), frames/s of
   the whole loop, and each engine's speed-up over torch measured in the same run.
2. Accuracy: on every camera's stream with the shipped checkpoint (trained at MSRA's camera):
   mean joint error against the renderer's ground truth, so the cost of another camera is known.

    .venv/bin/python bench/bench_live.py --frames 20 --out docs/results/cpu-2core
    python3 bench/bench_live.py --device cuda --out $OUT     # on the GPU machine (torch engine)
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import fastv2c
from fastv2c.data.depth_png import write_depth_png
from fastv2c.files import write_json_atomic
from fastv2c.live.loop import LivePipeline, run_live
from fastv2c.live.sources import PngFolderSource, SyntheticSource, write_intrinsics_file
from fastv2c.runtime import cpu_engines
from fastv2c.spec import MSRA_INTRINSICS, Intrinsics

CAMERAS = {"msra-320x240": MSRA_INTRINSICS,
           "vga-640x480": Intrinsics(fx=475.0, fy=475.0, cx=320.0, cy=240.0, width=640, height=480),
           "realsense-848x480": Intrinsics(fx=421.0, fy=421.0, cx=424.0, cy=240.0, width=848, height=480)}
STAGES = ("track", "segment", "com", "localize", "voxelize", "network", "inverse", "filter", "total")


def record(folder: Path, intr: Intrinsics, frames: int, gestures) -> np.ndarray:
    """Write the synthetic stream as PNGs + intrinsics.json; returns its ground truth (N, 21, 3)."""
    folder.mkdir(parents=True, exist_ok=True)
    truth = []
    for f in SyntheticSource(intr, gestures=gestures, frames_per_gesture=frames):
        write_depth_png(folder / f"{f.index:06d}.png", f.depth, "gray16")
        truth.append(f.truth)
    write_intrinsics_file(folder / "intrinsics.json", intr, 1.0)
    return np.stack(truth)


def play(folder: Path, parts, device: str, network: str) -> tuple[dict, list]:
    model, config, loc = parts
    pipe = LivePipeline(model, config, loc, device=device, network=network, smooth=False)
    results = []
    first = PngFolderSource(folder)
    pipe.process(next(iter(first)))  # builds the estimator (and the engine's compiled graph)
    pipe.reset()
    t0 = time.perf_counter()
    summary = run_live(PngFolderSource(folder), pipe, on_result=lambda f, r: results.append(r))
    summary["wall_s"] = time.perf_counter() - t0
    summary["frames_per_s"] = summary["frames"] / summary["wall_s"]
    est = next(iter(pipe._estimators.values()))
    summary["engine"] = est.network
    return summary, results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(Path(fastv2c.__file__).parent / "weights" / "model.safetensors"))
    ap.add_argument("--frames", type=int, default=20, help="frames of each gesture (default 20)")
    ap.add_argument("--gestures", type=int, nargs="+", default=[0, 5, 12])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--latency-camera", default="realsense-848x480", choices=CAMERAS)
    ap.add_argument("--engines", nargs="+", default=None, help="CPU engines (default: every installed one)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import torch

    from fastv2c.runtime import pipeline
    parts = pipeline.load_trained(args.checkpoint, "auto")
    engines = args.engines or ([e for e in cpu_engines.ENGINES if cpu_engines.installed(e)] if args.device == "cpu"
                               else ["torch"])
    work = Path(tempfile.mkdtemp(prefix="fastv2c-bench-live-"))
    truths = {name: record(work / name, intr, args.frames, args.gestures) for name, intr in CAMERAS.items()}
    latency = {}
    for engine in engines:
        summary, _ = play(work / args.latency_camera, parts, args.device, engine)
        latency[engine] = summary
    base = latency.get("torch")
    print(f"latency on {args.latency_camera} ({len(truths[args.latency_camera])} frames, {args.device}, "
          f"torch threads {torch.get_num_threads()}):")
    print(f"{'engine':<12} {'fps':>6} {'vs torch':>9}  " + " ".join(f"{s:>9}" for s in STAGES) + "   (median / p99 ms)")
    for engine, s in latency.items():
        s["speedup_vs_torch"] = s["frames_per_s"] / base["frames_per_s"] if base else None
        med = " ".join(f"{s['median_ms'].get(k, float('nan')):>9.2f}" for k in STAGES)
        p99 = " ".join(f"{s['p99_ms'].get(k, float('nan')):>9.2f}" for k in STAGES)
        ratio = f"{s['speedup_vs_torch']:>8.2f}x" if base else f"{'':>9}"
        print(f"{engine:<12} {s['frames_per_s']:>6.2f} {ratio}  {med}\n{'':<29}{p99}")
    best = max(latency, key=lambda e: latency[e]["frames_per_s"])
    accuracy = {}
    for name, truth in truths.items():
        summary, results = play(work / name, parts, args.device, best)
        found = [i for i, r in enumerate(results) if r.found]
        pred = np.stack([results[i].raw_joints for i in found])
        err = np.linalg.norm(pred - truth[found], axis=2)
        accuracy[name] = {"frames": len(results), "found": len(found), "mean_error_mm": float(err.mean()),
                          "median_error_mm": float(np.median(err)), "frames_per_s": summary["frames_per_s"],
                          "intrinsics": asdict(CAMERAS[name])}
        print(f"accuracy {name:<18} {len(found)}/{len(results)} found, mean joint error {err.mean():6.2f} mm "
              f"(engine {best}, {summary['frames_per_s']:.2f} frames/s)")
    result = {"benchmark": "bench_live", "device": args.device, "cpu": platform.processor() or platform.machine(),
              "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
              "torch_threads": torch.get_num_threads(), "checkpoint": args.checkpoint, "latency_camera": args.latency_camera,
              "frames_per_stream": len(truths[args.latency_camera]), "latency": latency, "fastest_engine": best,
              "accuracy": accuracy,
              "note": "synthetic streams recorded as PNG folders and played back through run_live; per-stage ms "
                      "from RealtimeEstimator timings plus the tracker and filter; accuracy against the renderer"}
    if args.device == "cuda":
        result["gpu"] = torch.cuda.get_device_name(0)
    if args.out:
        print(f"wrote {write_json_atomic(Path(args.out) / f'bench_live_{args.device}.json', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
