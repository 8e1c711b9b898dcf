"""Where the FastV2CNet forward spends its time, layer by layer, on the GPU.

For the inference path (BatchNorm folded, bf16) it times every top-level layer of the network on
its own recorded input, in NCDHW and channels_last_3d, with and without cuDNN autotuning, and
prints the ten most expensive CUDA kernels of one whole forward (torch.profiler). This is the
map for speeding up inference: which layers are far from their FLOP or byte floor. Then the first
block (the network's ``stem``) alone, dense against the gather stem (``fastv2c.nn.gather.GatherStem``,
tile 1, 2, 4; conv or matmul first conv), and the op and kernel table of one call of the gather stem
that ``FastPredictor(gather_stem=True, first="matmul")`` builds (the fastest batch path's first block).
The Warp sparse stem is timed by ``bench/experiments/warp_stem/bench_warp_stem.py``.

    python bench/profile_forward.py --out DIR [--batch 64]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fastv2c.nn.folding import fold_batchnorm  # noqa: E402
from fastv2c.nn.gather import GatherStem  # noqa: E402
from fastv2c.nn.model import FastV2CNet  # noqa: E402
from fastv2c.runtime.predictor import FastPredictor, cudnn_autotune  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from bench_inference import real_inputs  # noqa: E402


def layers(net: FastV2CNet) -> list[tuple[str, torch.nn.Module]]:
    """The ``stem`` and ``trunk`` as a flat list of (name, module), Identity (folded BN) dropped
    (the head, a few small matmuls, is in the whole forward's time only)."""
    out = [(f"stem.{name}.{type(m).__name__}", m) for name, m in net.stem.named_children()]
    out += [(f"trunk.{i}.{type(m).__name__}", m) for i, m in enumerate(net.trunk)]
    return [(name, m) for name, m in out if not isinstance(m, torch.nn.Identity)]


def macs(module: torch.nn.Module, x: torch.Tensor, y: torch.Tensor) -> int:
    """Multiply-accumulates of one frame for conv layers (0 for the rest)."""
    from torch.utils.flop_counter import FlopCounterMode
    with FlopCounterMode(display=False) as counter:
        module(x[:1])
    return counter.get_total_flops() // 2


def time_ms(fn, repeats: int = 20, warmup: int = 5) -> float:
    """Median ms of ``fn()``: CUDA events on the GPU, wall clock on the CPU (the --device cpu smoke run)."""
    import time
    cuda = torch.cuda.is_available()
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if cuda:
            a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            fn()
            b.record()
            b.synchronize()
            times.append(a.elapsed_time(b))
        else:
            t = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


@torch.inference_mode()
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--grid", type=int, default=88)
    ap.add_argument("--stem-only", action="store_true", help="only the gather stems against the dense first block")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    dev = torch.device(args.device)
    torch.manual_seed(0)
    dtype = torch.bfloat16 if dev.type == "cuda" else torch.float32
    model = FastV2CNet(grid=args.grid).eval()
    net = fold_batchnorm(model).to(dev, dtype)
    x0 = real_inputs(args.batch, args.grid, 1, dev)[0].to(dtype)
    rows = []
    results = {}
    layouts = () if args.stem_only else (("ncdhw", torch.contiguous_format), ("channels_last", torch.channels_last_3d))
    for fmt_name, fmt in layouts:
        net = net.to(memory_format=fmt)
        for bench in (False, True):
            with cudnn_autotune(bench):
                x = x0.contiguous(memory_format=fmt)
                total = time_ms(lambda: net(x))
                per_layer = []
                for name, m in layers(net):
                    y = m(x)
                    ms = time_ms(lambda: m(x))
                    per_layer.append(dict(layer=name, in_shape=list(x.shape[1:]), out_shape=list(y.shape[1:]),
                                          ms_per_frame=ms / args.batch, gmac_per_frame=macs(m, x, y) / 1e9))
                    x = y
                key = f"{fmt_name}/benchmark={bench}"
                results[key] = dict(total_ms_per_frame=total / args.batch, layers=per_layer)
                print(f"== {key}: whole forward (stem, trunk, head) {total / args.batch:.4f} ms/frame")
                for r in per_layer:
                    tf = r["gmac_per_frame"] * 2 / (r["ms_per_frame"] * 1e-3) / 1e3 if r["ms_per_frame"] else 0
                    print(f"  {r['layer']:32s} {str(r['out_shape']):20s} {r['ms_per_frame'] * 1e3:8.1f} us/frame"
                          f"  {r['gmac_per_frame']:6.3f} GMAC  {tf:6.1f} TFLOP/s")
                rows.append(key)
    # The gather stems against the dense first block they replace; each way timed on its own, so one
    # failing keeps the others' figures.
    net = net.to(memory_format=torch.channels_last_3d)
    xd = x0.contiguous(memory_format=torch.channels_last_3d)
    xu = (x0 != 0).to(torch.uint8).contiguous()
    occupied = float((x0 != 0).float().mean())

    def attempt(table: dict, failed: dict, name: str, make):
        try:
            fn = make()
            with cudnn_autotune(True):
                table[name] = time_ms(fn)
        except Exception as exc:
            print(f"== {name} FAILED: {type(exc).__name__}: {exc}")
            failed[name] = f"{type(exc).__name__}: {exc}"

    def gather(x, **kw):
        m = GatherStem.from_block(net.stem, args.grid, **kw).to(dev, dtype, memory_format=torch.channels_last_3d)
        return lambda: m(x)

    sparse_ms, stem_errors = {}, {}
    with cudnn_autotune(True):
        dense_ms = time_ms(lambda: net.stem(xd))
    for tile in (1, 2, 4):  # the gather stem (fastv2c.nn.gather): cuDNN on the patches near the hand
        for first in ("conv", "matmul"):
            attempt(sparse_ms, stem_errors, f"gather tile {tile} {first}", lambda: gather(xu, tile=tile, first=first))
    results["stem"] = dict(dense_us_per_frame=dense_ms / args.batch * 1e3, occupied_fraction=occupied,
                           sparse_us_per_frame={m: v / args.batch * 1e3 for m, v in sparse_ms.items()})
    if stem_errors:
        results["stem"]["errors"] = stem_errors
    print(f"== first block: dense (cuDNN, channels_last, bf16) {dense_ms / args.batch * 1e3:.1f} us/frame; "
          + "; ".join(f"{m} {v / args.batch * 1e3:.1f} us/frame" for m, v in sparse_ms.items())
          + f"; {100 * occupied:.2f}% of voxels occupied")
    # The kernels of one whole forward in the fastest configuration (channels_last, autotuned).
    from torch.profiler import ProfilerActivity, profile
    activity, sort = ((ProfilerActivity.CUDA, "cuda_time_total") if dev.type == "cuda"
                      else (ProfilerActivity.CPU, "cpu_time_total"))
    # Where the gather stem's time goes: the first block of the fastest batch path (FastPredictor.fastest
    # on CUDA: bf16, channels_last, the gather stem with a matmul conv1), as FastPredictor builds it.
    stem_table = None
    try:
        pred = FastPredictor(model, device=dev, dtype=dtype, channels_last=True, cudnn_benchmark=dev.type == "cuda",
                             gather_stem=True, first="matmul")

        def stem_fn():
            return pred.net.stem(xu)
        with cudnn_autotune(True), torch.no_grad():
            for _ in range(3):
                stem_fn()
            with profile(activities=[ProfilerActivity.CPU] + ([activity] if dev.type == "cuda" else [])) as prof:
                stem_fn()
                if dev.type == "cuda":
                    torch.cuda.synchronize()
        stem_table = prof.key_averages().table(sort_by=sort, row_limit=20)
        print("== gather stem (tile 2, matmul), one call:\n" + stem_table)
    except Exception as exc:
        print(f"== gather stem profile FAILED: {type(exc).__name__}: {exc}")
    net = net.to(memory_format=torch.channels_last_3d)
    x = x0.contiguous(memory_format=torch.channels_last_3d)
    with cudnn_autotune(True):
        for _ in range(3):
            net(x)
        with profile(activities=[activity]) as prof:
            net(x)
            if dev.type == "cuda":
                torch.cuda.synchronize()
    table = prof.key_averages().table(sort_by=sort, row_limit=12)
    print(table)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "profile_forward.json"), "w") as f:
            json.dump(dict(card=torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu", torch=torch.__version__, batch=args.batch,
                           grid=args.grid, results=results, kernels=table, gather_stem_kernels=stem_table),
                      f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
