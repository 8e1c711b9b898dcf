"""FastV2CNet forward time per frame: the eager fp32 baseline, then each inference step added.

Rows (each measured in the same run against the eager baseline of the same batch):
eager fp32 -> + folded BatchNorm -> + bf16 -> + channels_last_3d -> + cuDNN autotuning
(``cudnn.benchmark``) -> + CUDA graph; and
``torch.compile(mode="max-autotune")`` at batch 64 only, with its compile time. On CUDA also the
gather stem (``FastPredictor(gather_stem=True)``: the first block only on the tiles near the hand),
the gather front after it (``gather_front=True``: the first residual block and its pool only on the
tiles the hand changes), and at batch 64 the gather stem (conv and matmul first conv) with the rest of
the network compiled, with and without the front; on the CPU the gather stem as
``FastPredictor.fastest`` runs it, and the front after it. (The Warp sparse stem is an
experiment now: ``bench/experiments/warp_stem/bench_warp_stem.py``.)

    python bench/bench_inference.py --out DIR            # on the GPU machine
    python bench/bench_inference.py --quick --device cpu  # smoke run here

Inputs are real voxelized frames (several sets, rotated, so no run hits a cached input): crops from the
synthetic generator (bench/frames.py generator_batch, 64 distinct, tiled, each copy augmented
differently), or with ``--workload blobs`` the MSRA-like blobs of fastv2c.testing.msra_like_batch.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fastv2c import spec  # noqa: E402
from fastv2c.runtime.predictor import FastPredictor, cpu_has_bf16, flops_per_frame  # noqa: E402
from fastv2c.nn.gather import default_capacity  # noqa: E402
from fastv2c.nn.gather_front import default_front_capacity  # noqa: E402
from fastv2c.nn.model import FastV2CNet  # noqa: E402
from frames import add_workload_argument, make_workload, summary_line  # noqa: E402  (bench/frames.py)

#: Dense peak rates of the cards this project is lent (TFLOP/s, SXM datasheets).
PEAK_TFLOPS = {"H100": {"bf16": 989.0, "tf32": 494.0, "fp32": 67.0},
               "H200": {"bf16": 989.0, "tf32": 494.0, "fp32": 67.0}}


#: A step's tile capacity: a fifth of each frame's tiles (set per batch size).
FIFTH_OF_THE_TILES = "a fifth of the tiles"
#: The gather front's: half of each frame's tiles.
HALF_OF_THE_FRONT_TILES = "half of the front's tiles"

def card_name(device: torch.device) -> str:
    if device.type != "cuda":
        return platform.processor() or "cpu"
    return torch.cuda.get_device_name(device)


def peak_for(card: str, precision: str) -> float | None:
    for key, rates in PEAK_TFLOPS.items():
        if key in card:
            return rates[precision]
    return None


def real_inputs(batch: int, grid: int, sets: int, device, workload: str = "generator"):
    """``sets`` different batches of voxelized frames of ``workload`` (C++ voxelizer if built, else
    NumPy), and the workload's summary."""
    from fastv2c.voxel import voxelize_depth
    try:
        import fastv2c.voxel.cpp  # noqa: F401
        backend = "cpp"
    except ImportError:
        backend = "numpy"
    g = spec.VoxelGrid(grid=grid)
    frames, summary = make_workload(workload, batch * sets, blob_seed=7)
    aug = spec.augmentation_params(0, 0, np.arange(frames.n))
    grids = voxelize_depth(frames.depth, frames.boxes, frames.offsets, frames.refs, aug, grid=g,
                           dtype=np.float32, backend=backend)
    t = torch.from_numpy(grids).to(device)
    return [t[i * batch:(i + 1) * batch] for i in range(sets)], summary


def time_per_batch(fn, inputs, device, warmup: int, repeats: int) -> float:
    """Median seconds of ``fn(x)`` over rotating inputs, synchronised (CUDA events on GPU)."""
    for i in range(warmup):
        fn(inputs[i % len(inputs)])
    times = []
    for i in range(repeats):
        x = inputs[i % len(inputs)]
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn(x)
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3)
        else:
            t0 = time.perf_counter()
            fn(x)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="folder for inference.json")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batches", default="1,4,64,256")
    ap.add_argument("--grid", type=int, default=88)
    ap.add_argument("--quick", action="store_true", help="tiny smoke run (small grid, batches 1,4)")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--repeats", type=int, default=50, help="timed calls per row (median), after a fifth as many warm-ups")
    ap.add_argument("--only-compile", action="store_true",
                    help="batch 64: the eager fp32 baseline, the bf16 + channels_last + cudnn.benchmark row, and the "
                         "torch.compile rows (whole network; the gather stem with the rest compiled); "
                         "writes inference_compile.json")
    ap.add_argument("--out-name", default=None,
                    help="the result file's name in --out (default inference.json, with --only-compile "
                         "inference_compile.json)")
    ap.add_argument("--match", default=None,
                    help="comma-separated parts of row names: run only the rows whose name holds one (the eager "
                         "fp32 baseline of each batch runs first all the same)")
    add_workload_argument(ap)
    args = ap.parse_args()
    device = torch.device(args.device)
    if args.quick:
        args.grid, args.batches = min(args.grid, 24), "1,4"
    if args.only_compile:
        args.batches = "64"
    batches = [int(b) for b in args.batches.split(",")]
    warmup, repeats = (2, 5) if args.quick else (max(2, args.repeats // 5), args.repeats)
    torch.manual_seed(0)
    model = FastV2CNet(grid=args.grid).eval()
    flops = flops_per_frame(model)
    card = card_name(device)
    # bf16 only where the hardware computes it: emulated on a CPU without bf16 instructions it takes
    # seconds a frame and measures nothing a user would run.
    native_bf16 = device.type == "cuda" or cpu_has_bf16()
    steps = [("eager fp32", dict(fold_bn=False)), ("+ folded BN", dict(fold_bn=True))]
    if native_bf16:
        steps += [("+ bf16", dict(fold_bn=True, dtype=torch.bfloat16)),
                  ("+ channels_last_3d", dict(fold_bn=True, dtype=torch.bfloat16, channels_last=True))]
    else:
        steps.append(("+ channels_last_3d (fp32: no bf16 instructions)", dict(fold_bn=True, channels_last=True)))
    if device.type == "cuda":
        fast = dict(fold_bn=True, dtype=torch.bfloat16, channels_last=True, cudnn_benchmark=True)
        steps.append(("+ cudnn.benchmark", fast))
        steps.append(("+ CUDA graph", dict(fast, cuda_graph=True)))
        # The first block as cuDNN convs on the gathered patches near the hand (fastv2c.nn.gather.GatherStem).
        steps.append(("+ gather stem (torch)", dict(fast, gather_stem=True)))
        # The first residual block and its pool too on the tiles the hand changes (fastv2c.nn.gather_front).
        steps.append(("+ gather front (torch)", dict(fast, gather_stem=True, gather_front=True)))
        # The same with a fixed tile count (a fifth of each frame's tiles), so a CUDA graph holds it.
        steps.append(("+ gather stem, fixed tiles + CUDA graph", dict(fast, gather_stem=True, cuda_graph=True,
                                                                      tile_capacity=FIFTH_OF_THE_TILES)))
    else:  # what FastPredictor.fastest picks on the CPU: the gather stem, channels_last, bf16 where native
        dtype = torch.bfloat16 if cpu_has_bf16() else torch.float32
        steps.append((f"+ gather stem (FastPredictor.fastest, {'bf16' if dtype == torch.bfloat16 else 'fp32'})",
                      dict(fold_bn=True, dtype=dtype, channels_last=True, gather_stem=True)))
        steps.append(("+ gather front", dict(fold_bn=True, dtype=dtype, channels_last=True, gather_stem=True,
                                             gather_front=True)))
    rows = []
    workloads = {}

    def save() -> None:  # after every row: a run cut short at its time limit keeps what it measured
        if not args.out:
            return
        result = dict(card=card, device=str(device), torch=torch.__version__, cuda=torch.version.cuda,
                      cudnn_tf32=torch.backends.cudnn.allow_tf32, grid=args.grid, flops_per_frame=flops,
                      repeats=repeats, workload=args.workload, workloads=workloads, rows=rows)
        os.makedirs(args.out, exist_ok=True)
        name = args.out_name or ("inference_compile.json" if args.only_compile else "inference.json")
        path = os.path.join(args.out, name)
        with open(path + ".tmp", "w") as f:
            json.dump(result, f, indent=1)
        os.replace(path + ".tmp", path)

    for batch in batches:
        inputs, workloads[str(batch)] = real_inputs(batch, args.grid, 3, device, args.workload)
        print(f"batch {batch:4d}  inputs: {summary_line(workloads[str(batch)])}", flush=True)
        base = None
        # --only-compile: the eager baseline and the fastest uncompiled row (cuDNN autotuning on a GPU,
        # the gather stem as FastPredictor.fastest runs it on a CPU)
        fastest = next(s for s in steps if s[0] == "+ cudnn.benchmark" or "FastPredictor.fastest" in s[0])
        variants = [steps[0], fastest] if args.only_compile else list(steps)
        if batch == 64 and not args.no_compile and device.type == "cuda":
            variants.append(("torch.compile max-autotune", dict(fold_bn=True, dtype=torch.bfloat16, channels_last=True,
                                                                 cudnn_benchmark=True, compile_mode="max-autotune")))
            # The whole network compiled; the gather stem inside it is not traced (torch.compiler.disable),
            # so it runs eagerly and the layers after it are compiled (the rows' earlier name, "tail", kept).
            for first in ("conv", "matmul"):
                what = "gather stem" + (" (matmul)" if first == "matmul" else "")
                variants.append((f"{what} + torch.compile max-autotune tail",
                                 dict(fold_bn=True, dtype=torch.bfloat16, channels_last=True, cudnn_benchmark=True,
                                      gather_stem=True, first=first, compile_mode="max-autotune")))
            # With a fixed tile count the stem has no host synchronisation: the whole network compiled
            # (the stem traced too) and replayed from a CUDA graph.
            variants.append(("gather stem (matmul), fixed tiles + torch.compile max-autotune + CUDA graph",
                             dict(fold_bn=True, dtype=torch.bfloat16, channels_last=True, cudnn_benchmark=True,
                                  gather_stem=True, first="matmul", compile_mode="max-autotune", cuda_graph=True,
                                  tile_capacity=FIFTH_OF_THE_TILES)))
            # The same with the first residual block and its pool on the tiles the hand changes too.
            variants.append(("gather stem (matmul) + gather front, fixed tiles + torch.compile max-autotune + CUDA graph",
                             dict(fold_bn=True, dtype=torch.bfloat16, channels_last=True, cudnn_benchmark=True,
                                  gather_stem=True, first="matmul", compile_mode="max-autotune", cuda_graph=True,
                                  tile_capacity=FIFTH_OF_THE_TILES, gather_front=True,
                                  front_capacity=HALF_OF_THE_FRONT_TILES)))
        if args.match:
            wanted = [w for w in args.match.split(",") if w]
            variants = variants[:1] + [v for v in variants[1:] if any(w in v[0] for w in wanted)]
        for name, opts in variants:
            if opts.get("tile_capacity") == FIFTH_OF_THE_TILES:
                opts = dict(opts, tile_capacity=default_capacity(args.grid, batch))
            if opts.get("front_capacity") == HALF_OF_THE_FRONT_TILES:
                opts = dict(opts, front_capacity=default_front_capacity(args.grid, batch))
            try:
                pred = FastPredictor(model, device=device, **opts)
                t0 = time.perf_counter()
                pred(inputs[0])
                if device.type == "cuda":
                    torch.cuda.synchronize()
                first_call = time.perf_counter() - t0
                sec = time_per_batch(pred, inputs, device, warmup, repeats)
            except Exception as exc:  # one failing variant must not lose the others' rows
                print(f"batch {batch:4d}  {name:28s} FAILED: {type(exc).__name__}: {exc}", flush=True)
                rows.append(dict(batch=batch, variant=name, error=f"{type(exc).__name__}: {exc}"))
                save()
                continue
            base = sec if base is None else base
            precision = "bf16" if opts.get("dtype") == torch.bfloat16 else (
                "tf32" if device.type == "cuda" and torch.backends.cudnn.allow_tf32 else "fp32")
            tflops = flops * batch / sec / 1e12
            peak = peak_for(card, precision)
            row = dict(batch=batch, variant=name, precision=precision, ms_per_batch=sec * 1e3,
                       ms_per_frame=sec * 1e3 / batch, speedup_vs_eager=base / sec, tflops=tflops,
                       peak_fraction=(tflops / peak) if peak else None)
            if "compile" in name:
                row["compile_s"] = first_call
            if opts.get("tile_capacity") is not None:  # > 0: the last call ran again with every tile (slow)
                row["tiles_left_out"] = pred.tiles_left_out()
            rows.append(row)
            save()
            print(f"batch {batch:4d}  {name:28s} {row['ms_per_frame']:9.4f} ms/frame  x{row['speedup_vs_eager']:5.2f}"
                  f"  {tflops:7.1f} TFLOP/s" + (f"  {100 * row['peak_fraction']:5.1f}% of {precision} peak" if peak else "")
                  + (f"  (compile {first_call:.0f} s)" if "compile" in name else ""), flush=True)
            del pred
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
