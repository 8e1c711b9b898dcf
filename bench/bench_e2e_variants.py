"""One frame host to host, several :class:`RealtimeEstimator` set-ups side by side in one process.

Each variant is built once; then the frames are timed in blocks, the variants taking turns
(``--rounds`` rounds of ``--block`` frames each), so a machine's slow minute falls on all of them
alike. Per variant: median and p99 of the total, the per-stage medians of a second pass in turns too,
the largest joint difference from the first variant (mm) and each median's ratio to the first's.

    python bench/bench_e2e_variants.py --checkpoint fastv2c/weights/model.safetensors --out DIR \\
        --variants host-centre,device-centre,gather-device-centre
    python bench/bench_e2e_variants.py --quick --device cpu --variants host-centre,device-centre   # smoke run

Variants (:data:`VARIANTS`): ``defaults``, ``host-centre`` (the C++ centre of mass on the host),
``device-centre`` (the centre of mass in the device stages), ``gather-host-centre`` and
``gather-device-centre`` (the fixed-tile gather stem in the graph),
``compiled-device-centre`` and ``gather-compiled-device-centre`` (the network under ``torch.compile``
max-autotune too, dense or with the gather stem), ``front-compiled-device-centre`` (and the gather
front after the stem: the first residual block on the tiles the hand changes).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from bench_e2e import build, render_frames, stats, versions  # noqa: E402
from fastv2c.files import write_json_atomic  # noqa: E402
from fastv2c.runtime.realtime import STAGES, RealtimeEstimator  # noqa: E402

#: Constructor arguments of each variant (on the CPU, the Warp voxelizer for a device centre).
VARIANTS = {
    "defaults": {},
    "host-centre": {"centre": "host"},
    "device-centre": {"centre": "device"},
    "gather-host-centre": {"gather_stem": True, "centre": "host"},
    "gather-device-centre": {"gather_stem": True, "centre": "device"},
    "compiled-device-centre": {"centre": "device", "compile_mode": "max-autotune"},
    "gather-compiled-device-centre": {"gather_stem": True, "centre": "device", "compile_mode": "max-autotune"},
    "front-compiled-device-centre": {"gather_stem": True, "gather_front": True, "centre": "device",
                                     "compile_mode": "max-autotune"},
}


def parse_variants(text: str) -> list[str]:
    names = [v.strip() for v in text.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown or not names:
        raise SystemExit(f"--variants: unknown {unknown or text!r}; choose from {', '.join(VARIANTS)}")
    return names


def interleaved(estimators: dict, frames: list, block: int, rounds: int) -> tuple[dict, dict]:
    """Per estimator, in turns of ``block`` frames: the milliseconds of each untimed frame, then (a
    second pass, also in turns: the stage timings add events and syncs) each stage's milliseconds."""
    totals = {name: [] for name in estimators}
    stages = {name: {s: [] for s in STAGES + ("total",)} for name in estimators}
    for timed in (False, True):
        for r in range(rounds):
            for name, rt in estimators.items():
                for k in range(block):
                    img = frames[(r * block + k) % len(frames)]
                    if timed:
                        t = {}
                        rt.predict(img, timings=t)
                        for stage, ms in t.items():
                            stages[name].setdefault(stage, []).append(ms)
                        continue
                    t0 = time.perf_counter()
                    rt.predict(img)
                    totals[name].append((time.perf_counter() - t0) * 1e3)
    return totals, stages


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", default="host-centre,device-centre", help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--out", default=None, help="folder for bench_e2e_variants.json")
    ap.add_argument("--quick", action="store_true", help="small grid and few frames (a CPU smoke run)")
    ap.add_argument("--device", default=None, help="cuda (default when present) or cpu")
    ap.add_argument("--grid", type=int, default=None, help="grid side (default 88; 16 with --quick)")
    ap.add_argument("--frames", type=int, default=None, help="distinct frames (default 500; 20 with --quick)")
    ap.add_argument("--block", type=int, default=50, help="frames a variant runs before the next takes its turn")
    ap.add_argument("--rounds", type=int, default=None, help="turns of each variant (default 10; 2 with --quick)")
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--no-localizer", action="store_true", help="centre of mass only (no LocalizationNet)")
    ap.add_argument("--checkpoint", default=None, help="a trained model (.pt/.safetensors) instead of random weights")
    args = ap.parse_args()
    names = parse_variants(args.variants)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    args.grid = args.grid or (16 if args.quick else 88)
    n = args.frames or (20 if args.quick else 500)
    rounds = args.rounds or (2 if args.quick else 10)
    block = min(args.block, n) if not args.quick else min(args.block, 5)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    info = versions(device)
    print(f"card {info['card']} | torch {info['torch']} | CUDA {info['cuda']} | warp {info['warp']}")
    frames = render_frames(n)
    model, config, loc = build(args)
    estimators, setup = {}, {}
    for name in names:
        kwargs = dict(VARIANTS[name])
        if device.type == "cpu" and kwargs.get("centre") == "device":
            kwargs["voxelizer"] = "warp"
        t0 = time.perf_counter()
        rt = RealtimeEstimator(model, config, localizer=loc, device=device, **kwargs)
        setup[name] = time.perf_counter() - t0
        for i in range(args.warmup):
            rt.predict(frames[i % n])
        estimators[name] = rt
        print(f"{name}: {kwargs}, CUDA graphs {rt.graphs}, set up in {setup[name]:.1f} s")
    totals, stages = interleaved(estimators, frames, block, rounds)
    first = names[0]
    base = {i: estimators[first].predict(frames[i]) for i in range(min(n, 50))}
    rows = {}
    for name, rt in estimators.items():
        per_stage = stages[name]
        diff = max(float(np.abs(rt.predict(frames[i]) - j).max()) for i, j in base.items())
        rows[name] = dict(kwargs=VARIANTS[name], centre=rt.centre, gather_stem=rt.predictor.gather_stem,
                          compile_mode=VARIANTS[name].get("compile_mode"), setup_s=setup[name], cuda_graphs=rt.graphs,
                          realtime=stats(totals[name]),
                          stage_median_ms={k: float(np.median(v)) for k, v in per_stage.items()},
                          max_abs_diff_mm_vs_first=diff)
    for name, row in rows.items():
        row["median_ratio_to_first"] = row["realtime"]["median_ms"] / rows[first]["realtime"]["median_ms"]
    result = dict(bench="e2e_variants", device=str(device), **info, grid=args.grid, frames=n, block=block,
                  rounds=rounds, localizer=loc is not None, checkpoint=args.checkpoint, quick=args.quick,
                  variants=rows)
    print(f"\n{'variant':<32}{'median ms':>10}{'p99 ms':>9}{'ratio':>7}{'|diff| mm':>10}  "
          + " ".join(f"{s:>8}" for s in STAGES))
    for name, row in rows.items():
        rs = row["realtime"]
        print(f"{name:<32}{rs['median_ms']:10.3f}{rs['p99_ms']:9.3f}{row['median_ratio_to_first']:7.3f}"
              f"{row['max_abs_diff_mm_vs_first']:10.4f}  "
              + " ".join(f"{row['stage_median_ms'][s]:8.3f}" for s in STAGES))
    if args.out:
        # The file keeps the variants' order: the first row is the others' baseline.
        path = write_json_atomic(os.path.join(args.out, "bench_e2e_variants.json"), result, indent=1, sort_keys=False)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
