"""The live loop on recorded streams: frames/s, per-stage latency and accuracy, engines side by side.

A synthetic stream (the generator's whole frames: hand, forearm, wall or table) is recorded as a
PNG folder with its ``intrinsics.json`` at each camera set-up (MSRA's 320 x 240, a 640 x 480 and a
RealSense-like 848 x 480), then played back through :class:`fastv2c.live.sources.PngFolderSource`
and :func:`fastv2c.live.loop.run_live`, exactly as ``fastv2c live --source pngs:DIR`` runs it.

1. Latency: on the ``--latency-camera`` stream, each CPU network engine (torch, ONNX Runtime,
   OpenVINO and their ``-sparse`` forms: those installed) in turn, in this process, ``--repeats``
   rounds of every engine one after the other (so a change of load on a shared machine hits them
   alike); every frame of the stream is processed each time. Per-stage median and p99 (ms) over all
   rounds, frames/s of the whole loop (median of the rounds, and each round's), and each engine's
   speed-up over torch and over dense OpenVINO measured in the same run.
2. Accuracy: on every camera's stream with the shipped checkpoint (trained at MSRA's camera), for
   each engine: mean joint error against the renderer's ground truth, so the cost of another camera
   is known, and the largest joint difference from the torch engine.

The JSON names the CPU (model and the instruction sets that matter here: AVX2, AVX-512, VNNI, bf16,
AMX, read from /proc/cpuinfo) and the load average before and after.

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
from fastv2c.checks import usable_cores
from fastv2c.datasets import write_depth_png
from fastv2c.files import write_json_atomic
from fastv2c.live.loop import LivePipeline, run_live
from fastv2c.live.sources import PngFolderSource, SyntheticSource, write_intrinsics_file
from fastv2c.runtime import cpu_engines
from fastv2c.spec import MSRA_INTRINSICS, Intrinsics

CAMERAS = {"msra-320x240": MSRA_INTRINSICS,
           "vga-640x480": Intrinsics(fx=475.0, fy=475.0, cx=320.0, cy=240.0, width=640, height=480),
           "realsense-848x480": Intrinsics(fx=421.0, fy=421.0, cx=424.0, cy=240.0, width=848, height=480)}
STAGES = ("track", "segment", "com", "localize", "voxelize", "network", "inverse", "filter", "total")
#: /proc/cpuinfo flags recorded in the JSON: the instruction sets the CPU engines' speed depends on.
CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8", "amx_tile")


def cpu_description() -> dict:
    """The CPU's model name and which of :data:`CPU_FLAGS` it has (Linux's /proc/cpuinfo; else the platform)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {"model": platform.processor() or platform.machine(), "flags": None}
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    flags = set(fields.get("flags", "").split())
    return {"model": fields.get("model name", platform.machine()), "flags": {f: f in flags for f in CPU_FLAGS}}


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
    expected = len(list(folder.glob("*.png")))
    if summary["frames"] != expected:
        raise RuntimeError(f"{network}: {summary['frames']} of the stream's {expected} frames processed")
    est = next(iter(pipe._estimators.values()))
    summary["engine"], summary["precision"] = est.network, est.precision
    return summary, results


def pooled(rounds: list) -> dict:
    """One engine's latency over its rounds: per-stage median and p99 over every frame of every round,
    frames/s per round and their median."""
    stages: dict = {}
    for _, results in rounds:
        for r in results:
            for k, v in r.timings.items():
                stages.setdefault(k, []).append(v)
    fps = [s["frames_per_s"] for s, _ in rounds]
    first = rounds[0][0]
    return {"engine": first["engine"], "precision": first["precision"], "frames": first["frames"],
            "repeats": len(rounds), "frames_per_s": float(np.median(fps)), "frames_per_s_rounds": fps,
            "median_ms": {k: float(np.median(v)) for k, v in stages.items()},
            "p99_ms": {k: float(np.percentile(v, 99)) for k, v in stages.items()}}


def largest_difference(results: list, reference: list) -> float | None:
    """Largest joint difference (mm) between two runs over the frames both found."""
    both = [(a.raw_joints, b.raw_joints) for a, b in zip(results, reference) if a.found and b.found]
    return max((float(np.abs(a - b).max()) for a, b in both), default=None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(Path(fastv2c.__file__).parent / "weights" / "model.safetensors"))
    ap.add_argument("--frames", type=int, default=20, help="frames of each gesture (default 20)")
    ap.add_argument("--gestures", type=int, nargs="+", default=[0, 5, 12])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--latency-camera", default="realsense-848x480", choices=CAMERAS)
    ap.add_argument("--engines", nargs="+", default=None, help="CPU engines (default: every installed one)")
    ap.add_argument("--repeats", type=int, default=3, help="rounds of every engine on the latency stream (default 3)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--name", default=None, help="JSON file name (default bench_live_DEVICE.json)")
    args = ap.parse_args(argv)
    import torch

    from fastv2c.runtime import pipeline
    parts = pipeline.load_trained(args.checkpoint, "auto")
    engines = args.engines or ([e for e in cpu_engines.ENGINES if cpu_engines.installed(e)] if args.device == "cpu"
                               else ["torch"])
    work = Path(tempfile.mkdtemp(prefix="fastv2c-bench-live-"))
    truths = {name: record(work / name, intr, args.frames, args.gestures) for name, intr in CAMERAS.items()}
    load_before = os.getloadavg()
    rounds: dict = {e: [] for e in engines}
    for _ in range(args.repeats):
        for engine in engines:
            rounds[engine].append(play(work / args.latency_camera, parts, args.device, engine))
    latency = {e: pooled(r) for e, r in rounds.items()}
    base = latency.get("torch")
    dense_ov = latency.get("openvino")
    print(f"latency on {args.latency_camera} ({len(truths[args.latency_camera])} frames, {args.device}, "
          f"torch threads {torch.get_num_threads()}):")
    print(f"{'engine':<12} {'fps':>6} {'vs torch':>9}  " + " ".join(f"{s:>9}" for s in STAGES) + "   (median / p99 ms)")
    for engine, s in latency.items():
        s["speedup_vs_torch"] = s["frames_per_s"] / base["frames_per_s"] if base else None
        s["speedup_vs_openvino"] = s["frames_per_s"] / dense_ov["frames_per_s"] if dense_ov else None
        med = " ".join(f"{s['median_ms'].get(k, float('nan')):>9.2f}" for k in STAGES)
        p99 = " ".join(f"{s['p99_ms'].get(k, float('nan')):>9.2f}" for k in STAGES)
        ratio = f"{s['speedup_vs_torch']:>8.2f}x" if base else f"{'':>9}"
        print(f"{engine:<12} {s['frames_per_s']:>6.2f} {ratio}  {med}\n{'':<29}{p99}")
        if len(s["frames_per_s_rounds"]) > 1:
            print(f"{'':<12} rounds: " + ", ".join(f"{v:.2f}" for v in s["frames_per_s_rounds"]) + " frames/s")
    best = max(latency, key=lambda e: latency[e]["frames_per_s"])
    accuracy = {name: {"intrinsics": asdict(intr), "engines": {}} for name, intr in CAMERAS.items()}
    for name, truth in truths.items():
        reference = None
        for engine in engines:
            summary, results = play(work / name, parts, args.device, engine)
            reference = results if reference is None else reference
            found = [i for i, r in enumerate(results) if r.found]
            pred = np.stack([results[i].raw_joints for i in found])
            err = np.linalg.norm(pred - truth[found], axis=2)
            diff = largest_difference(results, reference)
            accuracy[name]["engines"][engine] = {
                "frames": len(results), "found": len(found), "mean_error_mm": float(err.mean()),
                "median_error_mm": float(np.median(err)), "frames_per_s": summary["frames_per_s"],
                "max_joint_difference_vs_first_engine_mm": diff}
            shown = "n/a" if diff is None else f"{diff:.4f}"
            print(f"accuracy {name:<18} {engine:<18} {len(found)}/{len(results)} found, mean joint error "
                  f"{err.mean():6.3f} mm, largest difference from {engines[0]} {shown} mm")
    cpu = cpu_description()
    result = {"benchmark": "bench_live", "device": args.device, "cpu": platform.processor() or platform.machine(),
              "cpu_model": cpu["model"], "cpu_flags": cpu["flags"],
              "load_average_before": load_before, "load_average_after": os.getloadavg(), "repeats": args.repeats,
              "cores": usable_cores(),
              "torch_threads": torch.get_num_threads(), "checkpoint": args.checkpoint,
              "latency_camera": args.latency_camera,
              "frames_per_stream": len(truths[args.latency_camera]), "latency": latency, "fastest_engine": best,
              "accuracy": accuracy,
              "note": "synthetic streams recorded as PNG folders and played back through run_live, every frame "
                      "processed, engines in turn within each round; per-stage ms from RealtimeEstimator timings "
                      "plus the tracker and filter (network_front/network_tail: a -sparse engine's sparse first blocks "
                      "and engine tail); accuracy against the renderer, per engine"}
    if args.device == "cuda":
        result["gpu"] = torch.cuda.get_device_name(0)
    if args.out:
        name = args.name or f"bench_live_{args.device}.json"
        print(f"wrote {write_json_atomic(Path(args.out) / name, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
