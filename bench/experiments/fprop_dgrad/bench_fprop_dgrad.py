"""Forward + backward of the trunk's 3^3 convolutions at the --fast step's shapes, as nn.Conv3d (cuDNN's
data-gradient kernels) and as FpropGradConv3d (the input gradient from a forward convolution), taking
turns in one process; CUDA events, bf16, channels_last_3d, as the step runs them.

    python3 bench/experiments/fprop_dgrad/bench_fprop_dgrad.py --out DIR     # on a GPU
    python3 bench/experiments/fprop_dgrad/bench_fprop_dgrad.py --device cpu --batch 2 --repeats 2  # smoke

Also times each form's input gradient alone (``torch.autograd.grad`` of x only), the part the
swap changes. Writes DIR/bench_fprop_dgrad.json.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fprop_dgrad import swap_convs  # noqa: E402

#: (name, in channels, out channels, side): FastV2CNet's 3^3 convolutions at grid 88 after the first block.
LAYERS = (("res1.conv1", 16, 32, 44), ("res1.conv2", 32, 32, 44), ("res2.conv1", 32, 64, 22),
          ("res2.conv2", 64, 64, 22), ("mid", 64, 64, 11), ("up", 32, 32, 22))


def timed(fn, device, warmup: int, repeats: int) -> list[float]:
    """Milliseconds of ``fn()`` per call (CUDA events on a GPU), after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            out.append(start.elapsed_time(end))
        else:
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) * 1e3)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--turns", type=int, default=3, help="rounds of alternation between the two forms")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = False  # as the step runs (cuDNN's heuristics)
    rows = []
    for name, cin, cout, side in LAYERS:
        torch.manual_seed(0)
        plain = nn.Conv3d(cin, cout, 3, padding=1).to(device, dtype).to(memory_format=torch.channels_last_3d)
        swapped = copy.deepcopy(plain)
        swap_convs(swapped)
        x = torch.randn(args.batch, cin, side, side, side, device=device, dtype=dtype)
        x = x.contiguous(memory_format=torch.channels_last_3d).requires_grad_(True)
        dy = torch.randn_like(plain(x))
        times = {"conv3d": [], "fprop_dgrad": []}
        dx_times = {"conv3d": [], "fprop_dgrad": []}
        for _ in range(args.turns):
            for form, module in (("conv3d", plain), ("fprop_dgrad", swapped)):
                def step(m=module):
                    m(x).backward(dy)

                def dx_only(m=module):
                    torch.autograd.grad(m(x), x, dy)

                times[form] += timed(step, device, 3, args.repeats)
                dx_times[form] += timed(dx_only, device, 3, args.repeats)
        row = {"layer": name, "in": cin, "out": cout, "side": side, "batch": args.batch, "dtype": str(dtype)}
        for form in times:
            row[f"{form}_fwd_bwd_ms"] = statistics.median(times[form])
            row[f"{form}_fwd_dx_ms"] = statistics.median(dx_times[form])
        row["fwd_bwd_ratio"] = row["conv3d_fwd_bwd_ms"] / row["fprop_dgrad_fwd_bwd_ms"]
        row["fwd_dx_ratio"] = row["conv3d_fwd_dx_ms"] / row["fprop_dgrad_fwd_dx_ms"]
        rows.append(row)
        print(f"{name:11s} {cin:3d}->{cout:3d} at {side}^3: fwd+bwd {row['conv3d_fwd_bwd_ms']:7.3f} ms as conv3d, "
              f"{row['fprop_dgrad_fwd_bwd_ms']:7.3f} with the fprop dgrad ({row['fwd_bwd_ratio']:.2f}x); "
              f"fwd+dx {row['conv3d_fwd_dx_ms']:7.3f} / {row['fprop_dgrad_fwd_dx_ms']:7.3f} ({row['fwd_dx_ratio']:.2f}x)",
              flush=True)
    total = {form: sum(r[f"{form}_fwd_bwd_ms"] for r in rows) for form in ("conv3d", "fprop_dgrad")}
    print(f"all layers: {total['conv3d']:.3f} ms against {total['fprop_dgrad']:.3f} "
          f"({total['conv3d'] / total['fprop_dgrad']:.3f}x)")
    if args.out:
        card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
        result = {"bench": "fprop_dgrad", "card": card, "device": str(device), "torch": torch.__version__,
                  "cudnn": torch.backends.cudnn.version() if device.type == "cuda" else None,
                  "repeats": args.repeats, "turns": args.turns, "rows": rows, "total_ms": total}
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, "bench_fprop_dgrad.json")
        with open(path + ".tmp", "w") as f:
            json.dump(result, f, indent=1)
        os.replace(path + ".tmp", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
