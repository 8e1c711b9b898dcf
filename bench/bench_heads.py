"""Controlled small-grid comparison of FastV2CNet heads / dropout / LR on the CPU.

Every run uses the same store, fold, seed, grid, batch, augmentation and step budget; only the
named setting changes. Each run is trained with :func:`fastv2c.train.trainer.train` and scored with
:func:`fastv2c.eval.evaluate.evaluate_fold` on ALL valid held-out frames. Two model-free baselines are
scored on the same frames: every joint at the reference point, and reference + mean training
offset (joint - reference, in mm, averaged over the training frames).

Small grids and short runs need not transfer to 88^3 and full epochs; read the table as
evidence of direction, not as the accuracy of the real model.

Example (about 3 minutes a run on 2 cores)::

    python bench/bench_heads.py /tmp/heads/store --test-subject 3 --grid 24 --steps 300 \
        --out docs/results/cpu-2core/bench_heads.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fastv2c.eval import metrics
from fastv2c.store.frame_store import FrameStore, write_json_atomic
from fastv2c.eval.evaluate import evaluate_fold
from fastv2c.train.config import TrainConfig
from fastv2c.train.trainer import train

# name -> the settings that differ from the shared ones
RUNS = {
    "dense_do0.5_lr3e-4": dict(head="dense", dropout=0.5, lr=3e-4),   # the paper's head
    "dense_do0_lr3e-4": dict(head="dense", dropout=0.0, lr=3e-4),
    "integral_lr3e-4": dict(head="integral", dropout=0.0, lr=3e-4),
    "dense_do0_lr1e-3": dict(head="dense", dropout=0.0, lr=1e-3),
}


def baselines(store_path: str, test_subject: int, refs: str) -> dict:
    """Model-free errors on the valid held-out frames: joints at the ref, and ref + mean training offset."""
    store = FrameStore.open(store_path, refs=refs)
    train_idx, test_idx = store.split(test_subject)
    valid = store.valid()
    train_idx, test_idx = train_idx[valid[train_idx]], test_idx[valid[test_idx]]
    joints = np.asarray(store.joints, dtype=np.float64)
    ref = np.asarray(store.refs, dtype=np.float64)
    mean_offset = (joints[train_idx] - ref[train_idx, None, :]).mean(axis=0)       # (21, 3) mm
    gt = joints[test_idx]
    at_ref = np.repeat(ref[test_idx, None, :], gt.shape[1], axis=1)
    return {
        "joints_at_ref": metrics.summary(at_ref, gt)["mean_error_mm"],
        "ref_plus_mean_offset": metrics.summary(at_ref + mean_offset, gt)["mean_error_mm"],
        "frames": int(test_idx.size),
    }


def run_one(name: str, settings: dict, args, work: Path) -> dict:
    store = FrameStore.open(args.store, refs=args.refs)
    n_train = len(store.split(args.test_subject)[0])
    steps_per_epoch = n_train // args.batch
    epochs = max(1, math.ceil(args.steps / steps_per_epoch))  # the cosine schedule spans epochs * steps_per_epoch
    cfg = TrainConfig(store=args.store, test_subject=args.test_subject, out=str(work / name), grid=args.grid,
                      batch_size=args.batch, epochs=epochs, max_steps=args.steps, schedule=args.schedule,
                      warmup_steps=args.warmup, seed=args.seed, ref_source=args.refs, device="cpu",
                      threads=args.threads, eval_frames=0, progress=False, checkpoint_every=10 ** 9,
                      log_every=10, **settings)
    t0 = time.perf_counter()
    res = train(cfg, overwrite=True)  # its own work folder: a rerun replaces the earlier run
    train_s = time.perf_counter() - t0
    losses = np.array([v for _, v in res.losses], dtype=np.float64)
    tail = losses[-args.loss_tail:]
    t1 = time.perf_counter()
    # beside the run folder, not in it: a rerun's overwrite replaces only a folder that holds a run alone
    ev = evaluate_fold(res.weights, args.store, args.test_subject, out_dir=str(work / f"{name}-eval"), refs=args.refs,
                       device="cpu", progress=False)
    eval_s = time.perf_counter() - t1
    return {
        "name": name, **settings, "steps": int(res.steps), "epochs_in_schedule": epochs,
        "final_loss_mean_last": float(tail.mean()), "loss_tail_steps": int(tail.size),
        "first_loss_mean": float(losses[:args.loss_tail].mean()),
        "mean_error_mm": float(ev["mean_error_mm"]), "median_error_mm": float(ev["median_error_mm"]),
        "frames_evaluated": int(ev["frames_evaluated"]), "train_seconds": train_s, "eval_seconds": eval_s,
        "parameters": int(res.parameters),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("store")
    p.add_argument("--test-subject", type=int, default=3)
    p.add_argument("--refs", default="com", help="reference source in the store (com or loc-foldK)")
    p.add_argument("--grid", type=int, default=24)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=300, help="optimizer steps per run (same for every run)")
    p.add_argument("--schedule", default="cosine", choices=("constant", "cosine"))
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--loss-tail", type=int, default=30, help="steps averaged for the end-of-training loss")
    p.add_argument("--runs", default=",".join(RUNS), help=f"comma list from {list(RUNS)}")
    p.add_argument("--work", default=None, help="folder for checkpoints (default: a temp folder)")
    p.add_argument("--out", default=None, help="write the results JSON here")
    args = p.parse_args(argv)
    names = [n for n in args.runs.split(",") if n]
    for n in names:
        if n not in RUNS:
            p.error(f"--runs: unknown run {n!r}; choose from {list(RUNS)}")
    if not Path(args.store).is_dir():
        p.error(f"store {args.store} does not exist")
    torch.set_num_threads(args.threads)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_heads_"))

    base = baselines(args.store, args.test_subject, args.refs)
    rows = []
    for n in names:
        print(f"[{n}] training {args.steps} steps at grid {args.grid} ...", file=sys.stderr, flush=True)
        rows.append(run_one(n, RUNS[n], args, work))
        r = rows[-1]
        print(f"[{n}] {r['mean_error_mm']:.2f} mm, loss {r['final_loss_mean_last']:.4g}, "
              f"{r['train_seconds']:.0f} s", file=sys.stderr, flush=True)

    print(f"\nfold {args.test_subject}, refs {args.refs}, grid {args.grid}, batch {args.batch}, {args.steps} steps, "
          f"{args.schedule} LR (warm-up {args.warmup}), seed {args.seed}, {base['frames']} held-out frames")
    print(f"{'run':<22} {'head':<9} {'drop':>5} {'lr':>7} {'mm mean':>8} {'mm med':>7} {'loss start':>10} "
          f"{'loss end':>9} {'train s':>8}")
    for r in rows:
        print(f"{r['name']:<22} {r['head']:<9} {r['dropout']:>5.2f} {r['lr']:>7.0e} {r['mean_error_mm']:>8.2f} "
              f"{r['median_error_mm']:>7.2f} {r['first_loss_mean']:>10.4g} {r['final_loss_mean_last']:>9.4g} "
              f"{r['train_seconds']:>8.0f}")
    print(f"{'baseline: joints at ref':<47} {base['joints_at_ref']:>8.2f}")
    print(f"{'baseline: ref + mean training offset':<47} {base['ref_plus_mean_offset']:>8.2f}")

    if args.out:
        result = {"machine": f"{platform.node()} ({os.cpu_count()} CPUs), torch {torch.__version__}, "
                             f"{args.threads} threads, shared with other work",
                  "config": {k: v for k, v in vars(args).items() if k not in ("out", "work")},
                  "baselines_mm": base, "runs": rows,
                  "command": " ".join(["python", "bench/bench_heads.py"] + list(argv if argv is not None else sys.argv[1:]))}
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out, result)
        print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
