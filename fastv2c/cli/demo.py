"""``fastv2c demo``: the whole pipeline end to end on a small built-in default, on the CPU.

1. generate a small synthetic MSRA-format set (9 subjects x 17 gestures x a few frames)
2. preprocess it into a packed store (reference points by the C++ core)
3. time the voxelizer back ends on the store's frames
4. train FastV2CNet briefly at a SMALL grid (the 88^3 network is too slow to train on a CPU in a demo)
5. evaluate on at most 100 held-out frames, write the paper's plots; evaluate the full-size (88^3)
   checkpoint that ships in the package on the same frames (fold 3, its LocalizationNet's refs) and
   draw both success curves in one figure, ``eval/success_compare.png``
6. predict a few held-out frames at full size (88^3) with the shipped checkpoint

Every step reuses what an earlier run left in ``--out``, so a second ``make demo`` is quick.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from fastv2c.cli.progress import add_progress_flag
from fastv2c.spec import GRID
from fastv2c.nn.weights import SHIPPED_MODEL as DEFAULT_CHECKPOINT

#: Held-out frames evaluated in step 5 (both networks, the same frames).
EVAL_FRAMES = 100


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="demo_out", help="output folder (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=8, help="frames per sequence (default: %(default)s)")
    parser.add_argument("--grid", type=int, default=24, help="grid side of the demo training (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=600, help="training steps (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=8, help="frames per training step (default: %(default)s)")
    parser.add_argument("--test-subject", type=int, default=3,
                        help="subject held out of the demo training and evaluated (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data set and the training (default: %(default)s)")
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT),
                        help="full-size checkpoint evaluated in step 5 and used in step 6 (default: the one shipped "
                             "in the package)")
    add_progress_flag(parser)


def _say(step: str, text: str) -> None:
    print(f"[{step}] {text}", flush=True)


def voxelizer_throughput(store, n: int = 64) -> dict:
    """Frames per second of each CPU back end on ``n`` store frames at the paper's grid side
    (:data:`fastv2c.spec.GRID`) in the store's geometry, uint8, the paper's augmentation."""
    from fastv2c.checks import usable_cores
    from fastv2c.spec import augmentation_params
    from fastv2c.voxel import voxelize_depth

    idx = np.linspace(0, len(store) - 1, n).astype(np.int64)
    b = store.gather(idx)
    aug = augmentation_params(0, 0, idx)
    geometry = store.geometry.with_grid(GRID)
    out = np.empty((n, 1, GRID, GRID, GRID), np.uint8)
    args = (b["depth"], b["boxes"], b["offsets"], b["refs"], aug)
    where = dict(grid=geometry.grid, intrinsics=geometry.intrinsics)
    rates = {}
    for backend, threads, repeats in (("numpy", None, 1), ("cpp", 1, 5), ("cpp", usable_cores(), 5)):
        voxelize_depth(*args, out=out, backend=backend, threads=threads, **where)
        t0 = time.perf_counter()
        for _ in range(repeats):
            voxelize_depth(*args, out=out, backend=backend, threads=threads, **where)
        sec = (time.perf_counter() - t0) / repeats
        rates[backend if threads is None else f"{backend} x{threads} threads"] = n / sec
    return rates


def evaluate_full_size(checkpoint: Path, store_dir: Path, test_subject: int, out_dir: Path, progress: bool):
    """Evaluate the full-size ``checkpoint`` on ``test_subject``'s frames with the refs it trained with.

    Those refs (``loc-fold{k}``) come from the LocalizationNet saved beside the checkpoint when the store
    lacks them. Returns ``(results, note)``; results is None (and note says why) when the checkpoint
    held out another subject, whose frames here were its training data.
    """
    from fastv2c.eval.evaluate import evaluate_fold, store_ref_sources
    from fastv2c.nn.weights import load_model
    from fastv2c.train.localizer import apply_localizer

    _, config = load_model(checkpoint)
    fold = config.get("test_subject")
    if fold is not None and int(fold) != int(test_subject):
        return None, (f"{checkpoint.name} held out subject {fold}, not {test_subject}: pass --test-subject {fold} "
                      "to compare the two on its held-out frames")
    source, refs = str(config.get("ref_source", "com")), None
    weights = checkpoint.parent / f"{source}.safetensors"
    if source not in (store_ref_sources(store_dir) or []):
        if weights.is_file():
            apply_localizer(store_dir, weights, test_subject=int(test_subject))
        else:
            refs = "com"  # no saved localizer: the centre of mass, said in the note
    # the fastest inference path: about 3x faster on a CPU, errors within a fraction of a mm (JSON: "fast")
    res = evaluate_fold(checkpoint, store_dir, test_subject, out_dir=out_dir, refs=refs, max_frames=EVAL_FRAMES,
                        progress=progress, fast=True)
    return res, f"refs {res['ref_source']!r}" + (f" (no {weights.name}: larger errors)" if refs else "")


def compare_full_size(checkpoint: Path, store_dir: Path, small: dict, args, eval_dir: Path) -> dict | None:
    """Step 5, second half: the full-size checkpoint on the small run's frames, both curves in one figure.

    Prints what it did and where the figure went; returns the full-size results (None if not comparable).
    """
    full, note = evaluate_full_size(checkpoint, store_dir, args.test_subject, eval_dir / "full_size", progress=False)
    if full is None:
        _say("5 evaluate", f"FULL SIZE {checkpoint.name}: not evaluated; {note}")
        return None
    same = full["frames_evaluated"] == small["frames_evaluated"] and not (
        full["frames_invalid_refs"] or small["frames_invalid_refs"])
    from fastv2c.eval.plots import plot_success_curves
    figure = plot_success_curves(
        [_curve(f"small grid {args.grid}^3, trained here", small),
         _curve(f"full size {full['grid']}^3, {checkpoint.name} ({note})", full)],
        eval_dir / "success_compare.png",
        title=f"Success frames, subject {args.test_subject} held out, {'the same ' if same else ''}"
              f"{full['frames_evaluated']} frames")
    _say("5 evaluate", f"FULL SIZE {full['grid']}^3 {checkpoint.name} ({note}) on {'the same ' if same else ''}"
                       f"{full['frames_evaluated']} frames: mean joint error {full['mean_error_mm']:.1f} mm; "
                       f"both success curves in {figure}")
    return full


def _curve(label: str, res: dict) -> tuple:
    return (f"{label}: mean {res['mean_error_mm']:.1f} mm", res["success_thresholds_mm"], res["success_fraction"])


def run(args) -> int:
    """The demo's six steps, each reusing what an earlier run left in ``--out``."""
    import torch

    torch.set_num_threads(max(1, torch.get_num_threads()))
    ckpt = full_size_checkpoint(args.checkpoint)  # before the first step, not in the fifth
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    progress = not args.no_progress
    data = synthesize(out / "msra", args, progress)
    store_dir = out / "store"
    store = preprocessed(data, store_dir, progress)
    rates = voxelizer_throughput(store)
    _say("3 voxelize", f"{GRID}^3 uint8 grids, frames/s: " + ", ".join(f"{k} {v:,.0f}" for k, v in rates.items()))
    weights = train_small(store_dir, out / f"train_grid{args.grid}", args, progress)
    res = evaluate_small(weights, store_dir, out / "eval", args)
    full = compare_full_size(ckpt, store_dir, res, args, out / "eval")
    predict_full_size(ckpt, store, data, out / "predict" / "joints.json", args.test_subject)
    write_summary(out / "demo.json", rates, res, full)
    _say("done", f"{time.perf_counter() - t_start:.0f} s; everything is under {out}/")
    return 0


def full_size_checkpoint(checkpoint) -> Path:
    """The checkpoint of steps 5 and 6: the shipped one checked against its sha256
    (:class:`fastv2c.nn.weights.DamagedWeights`), another one that must exist (FileNotFoundError)."""
    from fastv2c.nn.weights import shipped_weights

    path = Path(checkpoint)
    if path == DEFAULT_CHECKPOINT:
        return shipped_weights()[0]
    if not path.is_file():
        raise FileNotFoundError(f"full-size checkpoint {path} does not exist")
    return path


def synthesize(data: Path, args, progress: bool) -> Path:
    """Step 1: the small synthetic MSRA-format set (frames already there are kept)."""
    from fastv2c.synth import SynthOptions, generate

    summary = generate(data, SynthOptions(seed=args.seed, frames_per_sequence=args.frames), progress=progress)
    _say("1 synth", f"{data}: {summary['frames_written'] + summary['frames_skipped']} frames in MSRA format "
                    f"({summary['frames_written']} written now)")
    return data


def preprocessed(data: Path, store_dir: Path, progress: bool):
    """Step 2: the packed store of ``data`` (made once), opened."""
    from fastv2c.store import FrameStore, preprocess

    if not (store_dir / "manifest.json").is_file():
        preprocess(data, store_dir, progress=progress)
    store = FrameStore.open(store_dir)
    _say("2 preprocess", f"{store_dir}: {len(store)} frames, depth {store.depth.dtype}, refs: centre of mass")
    return store


def train_small(store_dir: Path, run_dir: Path, args, progress: bool) -> Path:
    """Step 4: the brief small-grid training (continued if a killed demo left a checkpoint); its weights."""
    from fastv2c.runtime.predictor import cpu_has_bf16
    from fastv2c.train.trainer import TrainConfig, train

    weights = run_dir / "model.safetensors"
    if weights.is_file():
        _say("4 train", f"reusing {weights} (SMALL GRID {args.grid}^3); delete it to train again")
        return weights
    cfg = TrainConfig(store=str(store_dir), test_subject=args.test_subject, out=str(run_dir), grid=args.grid,
                      batch_size=args.batch_size, epochs=1000, max_steps=args.steps, lr=1e-3, seed=args.seed,
                      eval_frames=64, log_every=20, checkpoint_every=max(args.steps // 2, 1), device="cpu",
                      # bf16 autocast + channels_last where this CPU has bf16 instructions (faster there:
                      # docs/benchmarks.md), float32 elsewhere
                      amp="bf16" if cpu_has_bf16() else "none", channels_last=cpu_has_bf16(), progress=progress)
    # The demo's own folder: a killed demo's run is continued, or its leftovers replaced.
    resumable = (run_dir / "checkpoint.pt").is_file()
    result = train(dataclasses.replace(cfg, resume=resumable), overwrite=not resumable)
    first, last = result.losses[0][1], float(np.mean([v for _, v in result.losses[-20:]]))
    _say("4 train", f"SMALL GRID {args.grid}^3, {result.steps} steps of {args.batch_size} "
                    f"({'bf16 autocast' if cfg.amp == 'bf16' else 'float32'}): loss {first:.4f} -> "
                    f"{last:.4f}; weights {result.weights}")
    return result.weights


def evaluate_small(weights: Path, store_dir: Path, eval_dir: Path, args) -> dict:
    """Step 5, first half: the small network on at most :data:`EVAL_FRAMES` held-out frames, with plots."""
    from fastv2c.eval.evaluate import evaluate_fold

    res = evaluate_fold(weights, store_dir, args.test_subject, out_dir=eval_dir, max_frames=EVAL_FRAMES,
                        progress=False)
    _say("5 evaluate", f"SMALL GRID {args.grid}^3, subject {args.test_subject} held out, {res['frames_evaluated']} frames: "
                       f"mean joint error {res['mean_error_mm']:.1f} mm; plots and JSON in {eval_dir}")
    return res


def predict_full_size(ckpt: Path, store, data: Path, out_json: Path, test_subject: int) -> None:
    """Step 6: ``fastv2c predict`` with the full-size checkpoint on four held-out frames' depth files."""
    from fastv2c.cli.predict import predict_files
    from fastv2c.runtime.estimator import HandPoseEstimator

    est = HandPoseEstimator.from_checkpoint(ckpt, device="cpu")
    test = np.flatnonzero(np.asarray(store.subject) == test_subject)
    picks = test[np.linspace(0, len(test) - 1, 4).astype(int)]
    files = [data / f"P{store.subject[i]}" / _gesture(store, i) / f"{int(store.frame[i]):06d}_depth.bin"
             for i in picks]
    pred = predict_files(est, files, out=out_json, plot=True, overwrite=True)
    errs = [float(np.linalg.norm(np.array(f["joints_mm"]) - store.joints[i], axis=-1).mean())
            for f, i in zip(pred["frames"], picks)]
    _say("6 predict", f"full size {est.grid.grid}^3 with {ckpt.name} (refs: {est.ref_source}): "
                      f"mean joint error on {len(files)} frames {np.mean(errs):.1f} mm; "
                      f"{out_json} and {len(pred.get('plots', []))} skeleton PNGs")


def write_summary(path: Path, rates: dict, res: dict, full: dict | None) -> None:
    """``demo.json``: the voxelizer rates and both evaluations' headline numbers."""
    keys = ("frames_evaluated", "mean_error_mm", "median_error_mm", "ref_source", "grid")
    path.write_text(json.dumps({"voxelizer_frames_per_s": rates,
                                "eval": {k: res[k] for k in keys if k in res},
                                "eval_full_size": {k: full[k] for k in keys if k in full} if full else None},
                               indent=1) + "\n")


def _gesture(store, i: int) -> str:
    from fastv2c.datasets import GESTURES
    return GESTURES[int(store.gesture[i])]
