"""End-to-end single-frame latency: full depth image in host memory -> 21 joints in mm on the host.

Times :class:`fastv2c.runtime.realtime.RealtimeEstimator` (segment -> centre of mass -> LocalizationNet ->
Warp voxelization -> FastV2CNet bf16 in CUDA graphs -> inverse transform) on full 320 x 240
synthetic frames (hand + forearm + wall/table, from ``fastv2c.synth`` in full-frame mode),
each frame a different pose, median and p99 of the total over ``--frames`` frames; then the same
frames with the per-stage breakdown (CUDA events between the device stages, which cost a little,
so the total is timed in its own pass); then ``HandPoseEstimator.predict`` (the general path) on
the same frames, side by side in this run.

    python bench/bench_e2e.py --out DIR                    # on the GPU machine (grid 88, 1,000 frames)
    python bench/bench_e2e.py --quick --device cpu         # smoke run here (grid 16, 30 frames)

The model is randomly initialised unless ``--checkpoint`` is given (the time does not depend on
the weights); with ``--no-localizer`` the centre of mass alone gives the reference point.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fastv2c.files import write_json_atomic  # noqa: E402
from fastv2c.runtime.estimator import HandPoseEstimator  # noqa: E402
from fastv2c.runtime.realtime import STAGES, RealtimeEstimator  # noqa: E402

PAPER_MS = {"FastV2C-HandNet (network only, paper)": 0.185, "V2V-PoseNet (paper)": 28.5}


def render_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` full frames, cycling over subjects and gestures, each a different frame of its sequence."""
    from tqdm.auto import tqdm
    from fastv2c import synth
    plans, out = {}, []
    per_seq = max(1, -(-n // (9 * 17)))
    for i in tqdm(range(n), desc="render", unit="frame", dynamic_ncols=True):
        s, g = i % 9, (i // 9) % 17
        key = (s, g)
        if key not in plans:
            plans[key] = synth.plan_sequence(seed, s, g, per_seq)
        out.append(synth.render_frame(plans[key], seed, s, g, (i // (9 * 17)) % per_seq, full_frame=True).crop)
    return out


def build(args):
    from fastv2c.nn.localization import LocalizationNet
    from fastv2c.nn.model import FastV2CNet
    if args.checkpoint:
        est = HandPoseEstimator.from_checkpoint(args.checkpoint, device="cpu")
        return est.model, est.config, est.localizer
    torch.manual_seed(0)
    model = FastV2CNet(grid=args.grid).eval()
    config = dict(grid=args.grid, cube_mm=200.0, margin=4, joints=21, head="dense",
                  intrinsics=dict(fx=241.42, fy=241.42, cx=160.0, cy=120.0, width=320, height=240),
                  ref_source="com" if args.no_localizer else "loc-fold0", test_subject=0, augment=None, seed=0)
    loc = None if args.no_localizer else LocalizationNet(64).eval()
    return model, config, loc


def stats(values_ms) -> dict:
    v = np.asarray(values_ms, dtype=np.float64)
    return dict(median_ms=float(np.median(v)), p99_ms=float(np.percentile(v, 99)), mean_ms=float(v.mean()),
                min_ms=float(v.min()), max_ms=float(v.max()), n=int(v.size))


def versions(device: torch.device) -> dict:
    info = dict(torch=torch.__version__, cuda=torch.version.cuda, cudnn=torch.backends.cudnn.version(),
                python=platform.python_version(), cpu=platform.processor() or platform.machine(),
                cpu_count=os.cpu_count())
    try:
        import warp
        info["warp"] = warp.config.version
    except ImportError:
        info["warp"] = None
    info["card"] = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    return info


def time_loop(fn, frames, warmup: int) -> list[float]:
    for i in range(warmup):
        fn(frames[i % len(frames)])
    out = []
    for img in frames:
        t0 = time.perf_counter()
        fn(img)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def stage_times(rt, frames) -> dict:
    """Per-stage seconds of a second, separately timed pass over ``frames`` (the timings add syncs)."""
    per_stage = {s: [] for s in STAGES + ("total",)}
    for img in frames:
        t = {}
        rt.predict(img, timings=t)
        for k, v in t.items():
            per_stage[k].append(v)
    return per_stage


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="folder for bench_e2e.json")
    ap.add_argument("--quick", action="store_true", help="small grid and few frames (a CPU smoke run)")
    ap.add_argument("--device", default=None, help="cuda (default when present) or cpu")
    ap.add_argument("--grid", type=int, default=None, help="grid side (default 88; 16 with --quick)")
    ap.add_argument("--frames", type=int, default=None, help="timed frames (default 1000; 30 with --quick)")
    ap.add_argument("--general-frames", type=int, default=None,
                    help="frames for HandPoseEstimator.predict (default: all)")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--dtype", choices=("bf16", "fp32"), default=None, help="default bf16 on CUDA, fp32 on CPU")
    ap.add_argument("--no-graph", action="store_true", help="run the device stages eagerly")
    ap.add_argument("--no-localizer", action="store_true", help="centre of mass only (no LocalizationNet)")
    ap.add_argument("--checkpoint", default=None, help="a trained model (.pt/.safetensors) instead of random weights")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (CPU runs)")
    ap.add_argument("--gather-stem", action="store_true",
                    help="the network's first block on the tiles near the hand (with CUDA graphs: a fixed tile count)")
    ap.add_argument("--compile-mode", default=None,
                    help="torch.compile the network in this mode (e.g. max-autotune; compiled in the set-up)")
    args = ap.parse_args()
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    args.grid = args.grid or (16 if args.quick else 88)
    n = args.frames or (30 if args.quick else 1000)
    n_general = min(args.general_frames or n, n)
    if args.quick:
        args.warmup = min(args.warmup, 5)
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = {"bf16": torch.bfloat16, "fp32": torch.float32, None: None}[args.dtype]
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True

    info = versions(device)
    print(f"card {info['card']} | torch {info['torch']} | CUDA {info['cuda']} | cuDNN {info['cudnn']} | "
          f"warp {info['warp']} | {info['cpu_count']} CPUs")
    frames = render_frames(n)
    model, config, loc = build(args)
    t0 = time.perf_counter()
    rt = RealtimeEstimator(model, config, localizer=loc, device=device, dtype=dtype, cuda_graph=not args.no_graph,
                           gather_stem=True if args.gather_stem else None, compile_mode=args.compile_mode)
    setup_s = time.perf_counter() - t0
    print(f"RealtimeEstimator: grid {rt.grid.grid}, {rt.dtype}, voxelizer {rt.voxelizer}, CUDA graphs {rt.graphs}, "
          f"ref source {rt.ref_source}, set up in {setup_s:.2f} s")

    total = time_loop(rt.predict, frames, args.warmup)
    per_stage = stage_times(rt, frames)

    general = HandPoseEstimator(model, config, device=device, localizer=loc)
    gen_frames = frames[:n_general]
    gen_total = time_loop(lambda im: general.predict(im), gen_frames, min(args.warmup, 10))
    diffs = [float(np.abs(rt.predict(im) - general.predict(im)[0]).max()) for im in gen_frames[:50]]

    result = dict(bench="e2e", device=str(device), **info, grid=rt.grid.grid, dtype=str(rt.dtype).replace("torch.", ""),
                  cuda_graphs=rt.graphs, localizer=loc is not None, voxelizer=rt.voxelizer, frames=n,
                  gather_stem=rt.predictor.gather_stem, compile_mode=args.compile_mode,
                  tile_capacity=getattr(rt.predictor.net.stem, "capacity", None),
                  checkpoint=args.checkpoint, setup_s=setup_s, quick=args.quick,
                  realtime=stats(total), stages={k: stats(v) for k, v in per_stage.items()},
                  general=dict(stats(gen_total), backend=general.backend),
                  speedup_median=float(np.median(gen_total) / np.median(total)),
                  max_abs_diff_mm_vs_general=max(diffs), paper_ms=PAPER_MS)
    rs, gs = result["realtime"], result["general"]
    print(f"\nend to end, {n} frames ({info['card']}, grid {rt.grid.grid}, {result['dtype']}):")
    print(f"  RealtimeEstimator.predict     median {rs['median_ms']:8.3f} ms   p99 {rs['p99_ms']:8.3f} ms")
    print(f"  HandPoseEstimator.predict     median {gs['median_ms']:8.3f} ms   p99 {gs['p99_ms']:8.3f} ms "
          f"({n_general} frames, backend {general.backend})")
    print(f"  speed-up (median)             {result['speedup_median']:.2f}x;  V2V-PoseNet 28.5 ms;  target <= 3 ms")
    print(f"  max |realtime - general|      {result['max_abs_diff_mm_vs_general']:.4f} mm (first {len(diffs)} frames)")
    print("  stages (timed pass):          median ms    p99 ms")
    for k in STAGES + ("total",):
        s = result["stages"][k]
        print(f"    {k:<26s}{s['median_ms']:10.4f} {s['p99_ms']:9.4f}")
    if args.out:
        path = write_json_atomic(os.path.join(args.out, "bench_e2e.json"), result, indent=1, sort_keys=False)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
