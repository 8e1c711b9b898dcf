"""``fastv2c demo``: the whole pipeline end to end on a small built-in default, on the CPU.

1. generate a small synthetic MSRA-format set (9 subjects x 17 gestures x a few frames)
2. preprocess it into a packed store (reference points by the C++ core)
3. time the voxelizer back ends on the store's frames
4. train FastV2CNet briefly at a SMALL grid (the 88^3 network is too slow to train on a CPU in a demo)
5. evaluate on at most 100 held-out frames, write the paper's plots
6. predict a few held-out frames at full size (88^3) with the checkpoint that ships in the package

Every step reuses what an earlier run left in ``--out``, so a second ``make demo`` is quick.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from fastv2c.nn.weights import SHIPPED_MODEL as DEFAULT_CHECKPOINT


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="demo_out", help="output folder (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=8, help="frames per sequence (default: %(default)s)")
    parser.add_argument("--grid", type=int, default=24, help="grid side of the demo training (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=600, help="training steps (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--test-subject", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT),
                        help="full-size checkpoint used for step 6 (default: the one shipped in the package)")


def _say(step: str, text: str) -> None:
    print(f"[{step}] {text}", flush=True)


def voxelizer_throughput(store, n: int = 64) -> dict:
    """Frames per second of each CPU back end on ``n`` store frames at 88^3, uint8, identity augmentation."""
    import os

    from fastv2c.spec import augmentation_params
    from fastv2c.voxel import voxelize_depth

    idx = np.linspace(0, len(store) - 1, n).astype(np.int64)
    b = store.gather(idx)
    aug = augmentation_params(0, 0, idx)
    out = np.empty((n, 1, 88, 88, 88), np.uint8)
    rates = {}
    for backend, threads, repeats in (("numpy", None, 1), ("cpp", 1, 5), ("cpp", os.cpu_count(), 5)):
        voxelize_depth(b["depth"], b["boxes"], b["offsets"], b["refs"], aug, out=out, backend=backend, threads=threads)
        t0 = time.perf_counter()
        for _ in range(repeats):
            voxelize_depth(b["depth"], b["boxes"], b["offsets"], b["refs"], aug, out=out, backend=backend,
                           threads=threads)
        sec = (time.perf_counter() - t0) / repeats
        rates[backend if threads is None else f"{backend} x{threads} threads"] = n / sec
    return rates


def run(args) -> int:
    import torch

    from fastv2c.data.preprocess import preprocess
    from fastv2c.data.store import FrameStore
    from fastv2c.data.synth import SynthOptions, generate
    from fastv2c.eval.evaluate import evaluate_fold
    from fastv2c.runtime.predictor import cpu_has_bf16
    from fastv2c.train.trainer import TrainConfig, train

    torch.set_num_threads(max(1, torch.get_num_threads()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    data = out / "msra"
    summary = generate(data, SynthOptions(seed=args.seed, frames_per_sequence=args.frames), progress=True)
    _say("1 synth", f"{data}: {summary['frames_written'] + summary['frames_skipped']} frames in MSRA format "
                    f"({summary['frames_written']} written now)")

    store_dir = out / "store"
    if not (store_dir / "manifest.json").is_file():
        preprocess(data, store_dir, progress=True)
    store = FrameStore.open(store_dir)
    _say("2 preprocess", f"{store_dir}: {len(store)} frames, depth {store.depth.dtype}, refs: centre of mass")

    rates = voxelizer_throughput(store)
    _say("3 voxelize", "88^3 uint8 grids, frames/s: " + ", ".join(f"{k} {v:,.0f}" for k, v in rates.items()))

    run_dir = out / f"train_grid{args.grid}"
    weights = run_dir / "model.safetensors"
    if not weights.is_file():
        cfg = TrainConfig(store=str(store_dir), test_subject=args.test_subject, out=str(run_dir), grid=args.grid,
                          batch_size=args.batch_size, epochs=1000, max_steps=args.steps, lr=1e-3, seed=args.seed,
                          eval_frames=64, log_every=20, checkpoint_every=max(args.steps // 2, 1), device="cpu",
                          # bf16 autocast + channels_last where this CPU has bf16 instructions (faster there:
                          # docs/benchmarks.md), float32 elsewhere
                          amp="bf16" if cpu_has_bf16() else "none", channels_last=cpu_has_bf16())
        result = train(cfg)
        weights = result.weights
        first, last = result.losses[0][1], float(np.mean([v for _, v in result.losses[-20:]]))
        _say("4 train", f"SMALL GRID {args.grid}^3, {result.steps} steps of {args.batch_size} "
                        f"({'bf16 autocast' if cfg.amp == 'bf16' else 'float32'}): loss {first:.4f} -> "
                        f"{last:.4f}; weights {weights}")
    else:
        _say("4 train", f"reusing {weights} (SMALL GRID {args.grid}^3); delete it to train again")

    res = evaluate_fold(weights, store_dir, args.test_subject, out_dir=out / "eval", max_frames=100, progress=False)
    _say("5 evaluate", f"SMALL GRID {args.grid}^3, subject {args.test_subject} held out, {res['frames_evaluated']} frames: "
                       f"mean joint error {res['mean_error_mm']:.1f} mm; plots and JSON in {out / 'eval'}")

    ckpt = Path(args.checkpoint)
    if ckpt.is_file():
        from fastv2c.runtime.estimator import HandPoseEstimator
        from fastv2c.cli.predict import predict_files

        est = HandPoseEstimator.from_checkpoint(ckpt, device="cpu")
        test = np.flatnonzero(np.asarray(store.subject) == args.test_subject)
        picks = test[np.linspace(0, len(test) - 1, 4).astype(int)]
        files = [data / f"P{store.subject[i]}" / _gesture(store, i) / f"{int(store.frame[i]):06d}_depth.bin"
                 for i in picks]
        pred = predict_files(est, files, out=out / "predict" / "joints.json", plot=True)
        errs = [float(np.linalg.norm(np.array(f["joints_mm"]) - store.joints[i], axis=-1).mean())
                for f, i in zip(pred["frames"], picks)]
        _say("6 predict", f"full size {est.grid.grid}^3 with {ckpt.name} (refs: {est.ref_source}): "
                          f"mean joint error on {len(files)} frames {np.mean(errs):.1f} mm; "
                          f"{out / 'predict' / 'joints.json'} and {len(pred.get('plots', []))} skeleton PNGs")
    else:
        _say("6 predict", f"no full-size checkpoint at {ckpt}; skipped")
    (out / "demo.json").write_text(json.dumps({"voxelizer_frames_per_s": rates, "eval": {
        k: res[k] for k in ("frames_evaluated", "mean_error_mm", "median_error_mm") if k in res}}, indent=1) + "\n")
    _say("done", f"{time.perf_counter() - t_start:.0f} s; everything is under {out}/")
    return 0


def _gesture(store, i: int) -> str:
    from fastv2c.data.msra_format import GESTURES
    return GESTURES[int(store.gesture[i])]
