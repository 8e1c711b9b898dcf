"""``fastv2c evaluate CHECKPOINT STORE --test-subject K``: accuracy of one fold, or all nine.

One fold: every held-out frame of subject K is predicted (the last partial batch included:
the public code dropped it) with identity augmentation, from the reference points of the
source the network was trained with (its config's ``ref_source``), and mapped back to world mm
by the exact inverse transform. Written to ``--out`` (default ``runs/eval``), each atomically:

* ``fold{K}.json``: mean / median joint error, per-joint error, success-frame curve, timing;
* ``fold{K}_per_joint.png`` (the paper's Fig. 4) and ``fold{K}_success.png`` (Fig. 5);
* ``fold{K}_joints.npy``: the predictions ``(N, 21, 3)`` float32 mm, in store order.

``--all-folds``: the 9-fold leave-one-subject-out protocol, one fold at a time. CHECKPOINT is a
pattern with ``{k}`` (e.g. ``runs/fold{k}/model.safetensors``). A fold whose ``fold{k}.json``
exists is not run again, so a killed run resumes. With ``--train``, a fold whose checkpoint is
missing is first trained (``fastv2c train`` with ``--train-args``), after LocalizationNet when
``--localize`` is given. The table of Section 5 (per fold and mean) is printed and saved as
``all_folds.json``.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from . import metrics, plots

N_FOLDS = 9
#: Thresholds (mm) of the success curve reported in the table.
TABLE_THRESHOLDS = (20, 40, 80)


def write_json_atomic(path: Path, obj) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def save_npy_atomic(path: Path, array: np.ndarray) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


def _pick(indices: np.ndarray, max_frames: int | None) -> np.ndarray:
    """All indices, or ``max_frames`` of them evenly spread over the fold (in store order)."""
    if max_frames is None or max_frames >= indices.size:
        return indices
    if max_frames < 1:
        raise ValueError(f"max_frames must be a positive integer or None, got {max_frames!r}")
    return indices[np.linspace(0, indices.size - 1, max_frames).round().astype(np.int64)]


def evaluate_fold(checkpoint, store, test_subject: int, *, out_dir="runs/eval", refs: str | None = None,
                  device=None, backend: str | None = None, batch_size: int = 32, max_frames: int | None = None,
                  allow_fold_mismatch: bool = False, progress: bool = True, fast: bool = False) -> dict:
    """Evaluate ``checkpoint`` on subject ``test_subject`` of ``store``; writes the files above, returns the results.

    Args:
        checkpoint: ``.pt`` or ``.safetensors`` from ``fastv2c train``.
        store: store folder (or an open :class:`~fastv2c.data.store.FrameStore`; it is reopened with
            the right reference source).
        refs: reference source to use; default the network's training source (``config["ref_source"]``).
        max_frames: evaluate at most this many held-out frames, evenly spread (default: all of them).
        allow_fold_mismatch: evaluate even when the network was trained with another subject held out
            (then the "held-out" frames were training data; the JSON says so).
        fast: the fastest inference path (:meth:`fastv2c.inference.FastPredictor.fastest`; bf16 on CUDA
            and on CPUs with bf16 instructions, so the errors move by a fraction of a mm); the JSON records it as ``"fast"``, and the
            predictor's first call (compilation) as ``"warmup_s"``, outside ``seconds``.
    """
    import torch

    from .checkpoint import load_model
    from .data.store import FrameStore
    from .estimator import grid_from_config, intrinsics_from_config, predict_crops

    checkpoint = Path(checkpoint)
    model, config = load_model(checkpoint, device="cpu")
    trained_on = config.get("test_subject")
    if trained_on is not None and int(trained_on) != int(test_subject) and not allow_fold_mismatch:
        raise ValueError(f"{checkpoint} was trained with subject {trained_on} held out, so subject {test_subject}'s "
                         f"frames were training data; evaluate it with --test-subject {trained_on} "
                         "(or pass --allow-fold-mismatch to do it anyway)")
    source = refs or str(config.get("ref_source", "com"))
    store_path = Path(getattr(store, "path", store))
    store = FrameStore.open(store_path, refs=source)
    grid, intrinsics = grid_from_config(config), intrinsics_from_config(config)
    if abs(float(store.cube_mm) - grid.cube_mm) > 1e-9:
        raise ValueError(f"store {store_path} uses a {store.cube_mm} mm cube but {checkpoint} was trained with {grid.cube_mm} mm")
    _, test_idx = store.split(test_subject)
    test_idx = np.asarray(test_idx, dtype=np.int64)
    if test_idx.size == 0:
        raise ValueError(f"store {store_path} has no frames of subject {test_subject}")
    valid = store.valid()[test_idx]
    invalid = int((~valid).sum())
    if invalid:
        # A NaN reference point means the source could not place the cube: say so, never drop silently.
        print(f"warning: {invalid} of {test_idx.size} frames of subject {test_subject} have no reference point "
              f"in source {source!r} and cannot be evaluated", file=sys.stderr)
    chosen = _pick(test_idx[valid], max_frames)
    dev = torch.device(device if device else ("cuda" if torch.cuda.is_available() else "cpu"))
    pred = np.empty((chosen.size, 21, 3), dtype=np.float64)
    gt = np.asarray(store.joints[chosen], dtype=np.float64)
    predictor, warmup_s = None, 0.0
    if fast:  # built once; its first call (cuDNN autotuning, compilation) is kept out of the timing
        from .inference import FastPredictor
        t0 = time.perf_counter()
        predictor = FastPredictor.fastest(model.to(dev), dev)
        predictor(torch.zeros((max(1, min(batch_size, chosen.size)), 1, grid.grid, grid.grid, grid.grid), device=dev))
        warmup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    chunk = 1024  # gather in chunks so memory stays flat on the full data set
    for s in range(0, chosen.size, chunk):
        b = store.gather(chosen[s:s + chunk])
        pred[s:s + chunk] = predict_crops(model, b["depth"], b["boxes"], b["offsets"], b["refs"], grid=grid,
                                          intrinsics=intrinsics, device=dev, backend=backend,
                                          batch_size=batch_size, progress=progress, predictor=predictor)
    seconds = time.perf_counter() - t0
    result = metrics.summary(pred, gt)
    errors = metrics.joint_errors(pred, gt)
    result.update({
        "checkpoint": str(checkpoint), "store": str(store_path), "test_subject": int(test_subject),
        "trained_test_subject": None if trained_on is None else int(trained_on),
        "ref_source": source, "ref_source_note": store.manifest["ref_sources"].get(source, {}).get("note", ""),
        "grid": grid.grid, "cube_mm": grid.cube_mm, "head": config.get("head"),
        "frames_in_fold": int(test_idx.size), "frames_invalid_refs": invalid,
        "frames_evaluated": int(chosen.size), "subset": bool(chosen.size < test_idx[valid].size),
        "max_joint_error_mm_mean": float(errors.max(axis=1).mean()),
        "seconds": seconds, "ms_per_frame": 1000.0 * seconds / max(chosen.size, 1), "device": str(dev),
        "fast": bool(fast), "warmup_s": warmup_s,
        "success_at_mm": {str(d): float(np.mean(errors.max(axis=1) < d)) for d in TABLE_THRESHOLDS},
    })
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    k = int(test_subject)
    label = f"subject {k}, {chosen.size} frames, refs {source}, grid {grid.grid}"
    plots.plot_per_joint_error(np.array(list(result["per_joint_error_mm"].values())), out / f"fold{k}_per_joint.png",
                               title=f"Mean error per joint ({label})")
    plots.plot_success_curve(np.array(result["success_thresholds_mm"]), np.array(result["success_fraction"]),
                             out / f"fold{k}_success.png", title=f"Success frames ({label})",
                             label=f"mean {result['mean_error_mm']:.1f} mm")
    save_npy_atomic(out / f"fold{k}_joints.npy", pred.astype(np.float32))
    result["files"] = {name: str(out / f"fold{k}{suffix}") for name, suffix in
                       (("per_joint_png", "_per_joint.png"), ("success_png", "_success.png"), ("joints_npy", "_joints.npy"))}
    write_json_atomic(out / f"fold{k}.json", result)  # last: its presence marks the fold as done
    return result


# ---- the 9-fold protocol ----

def fold_checkpoint(pattern: str, k: int) -> Path:
    if "{k}" not in pattern:
        raise ValueError(f"with --all-folds, CHECKPOINT must be a pattern containing {{k}} "
                         f"(e.g. runs/fold{{k}}/model.safetensors), got {pattern!r}")
    return Path(pattern.replace("{k}", str(k)))


def train_fold(store, k: int, checkpoint: Path, train_args: str = "", localize: bool = False,
               localize_epochs: int = 10, device=None) -> None:
    """Train fold ``k`` into ``checkpoint``'s folder with ``fastv2c train`` (resuming a killed run)."""
    import argparse

    from . import train as train_mod
    from .data.store import FrameStore

    extra = shlex.split(train_args)
    if localize:
        source = f"loc-fold{k}"
        if source not in FrameStore.open(store).ref_sources:
            from .localization import train_localizer
            train_localizer(store, k, epochs=localize_epochs, device=device,
                            weights_path=checkpoint.parent / f"{source}.safetensors")
        extra += ["--refs", source]
    parser = argparse.ArgumentParser(prog="fastv2c train")
    train_mod.add_arguments(parser)
    argv = [str(store), "--test-subject", str(k), "--out", str(checkpoint.parent)] + extra
    if (checkpoint.parent / "checkpoint.pt").is_file():
        argv.append("--resume")
    if device and "--device" not in extra:
        argv += ["--device", str(device)]
    cfg = train_mod.config_from_args(parser.parse_args(argv))
    result = train_mod.train(cfg)
    if Path(result.weights) != checkpoint and not checkpoint.is_file():
        raise FileNotFoundError(f"training fold {k} wrote {result.weights}, not the expected {checkpoint}")


def format_table(rows: list[dict]) -> str:
    """The per-fold table (paper Section 5) with a mean row; ``rows`` are fold results."""
    head = (f"{'fold':>4}  {'test':>4}  {'frames':>7}  {'mean mm':>8}  {'median':>7}  "
            + "  ".join(f"{'<' + str(d) + 'mm':>6}" for d in TABLE_THRESHOLDS) + f"  {'ms/frame':>8}  refs")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['test_subject']:>4}  P{r['test_subject']:<3}  {r['frames_evaluated']:>7}  "
                     f"{r['mean_error_mm']:>8.2f}  {r['median_error_mm']:>7.2f}  "
                     + "  ".join(f"{100 * r['success_at_mm'][str(d)]:>5.1f}%" for d in TABLE_THRESHOLDS)
                     + f"  {r['ms_per_frame']:>8.2f}  {r['ref_source']}")
    if rows:
        frames = sum(r["frames_evaluated"] for r in rows)
        fold_mean = float(np.mean([r["mean_error_mm"] for r in rows]))
        frame_mean = sum(r["mean_error_mm"] * r["frames_evaluated"] for r in rows) / frames
        succ = {d: sum(r["success_at_mm"][str(d)] * r["frames_evaluated"] for r in rows) / frames for d in TABLE_THRESHOLDS}
        lines.append("-" * len(head))
        lines.append(f"{'mean':>4}  {len(rows):>3}f  {frames:>7}  {fold_mean:>8.2f}  {'':>7}  "
                     + "  ".join(f"{100 * succ[d]:>5.1f}%" for d in TABLE_THRESHOLDS)
                     + f"  {'':>8}  (mean of fold means; over all frames {frame_mean:.2f} mm)")
    return "\n".join(lines)


def evaluate_all_folds(pattern: str, store, *, out_dir="runs/eval", folds=range(N_FOLDS), train: bool = False,
                       train_args: str = "", localize: bool = False, localize_epochs: int = 10,
                       **fold_kwargs) -> dict:
    """Run the leave-one-subject-out protocol fold by fold, skipping folds already done; returns the summary."""
    out = Path(out_dir)
    rows, missing = [], []
    for k in folds:
        done = out / f"fold{k}.json"
        if done.is_file():
            print(f"fold {k}: already evaluated ({done}), not run again")
            rows.append(json.loads(done.read_text(encoding="utf-8")))
            continue
        ckpt = fold_checkpoint(pattern, k)
        if not ckpt.is_file():
            if not train:
                print(f"fold {k}: no checkpoint {ckpt} (pass --train to train it)", file=sys.stderr)
                missing.append(k)
                continue
            print(f"fold {k}: training into {ckpt.parent}")
            train_fold(store, k, ckpt, train_args, localize, localize_epochs, fold_kwargs.get("device"))
        print(f"fold {k}: evaluating {ckpt}")
        rows.append(evaluate_fold(ckpt, store, k, out_dir=out, **fold_kwargs))
    summary = {"folds": [r["test_subject"] for r in rows], "missing_folds": missing,
               "mean_error_mm_per_fold": {str(r["test_subject"]): r["mean_error_mm"] for r in rows},
               "mean_error_mm": float(np.mean([r["mean_error_mm"] for r in rows])) if rows else None,
               "table": format_table(rows)}
    write_json_atomic(out / "all_folds.json", summary)
    return summary


# ---- command line ----

def add_arguments(parser) -> None:
    parser.add_argument("checkpoint", help="trained model (.pt/.safetensors); with --all-folds a pattern with {k}")
    parser.add_argument("store", help="preprocessed store folder")
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--test-subject", type=int, help="held-out subject 0..8")
    group.add_argument("--all-folds", action="store_true", help="all 9 leave-one-subject-out folds, resumable")
    parser.add_argument("--out", default="runs/eval", help="output folder (default runs/eval)")
    parser.add_argument("--refs", default=None, help="reference source (default: the one the network trained with)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if present, else cpu)")
    parser.add_argument("--backend", default=None, choices=("cpp", "numpy", "warp"), help="voxelizer")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="frames per forward (default 32; 64 with --fast on CUDA, the batch its speed was "
                             "measured at)")
    parser.add_argument("--fast", action="store_true",
                        help="fastest inference path (CUDA: bf16, gather stem, compiled tail; errors move by "
                             "a fraction of a mm); default: the model in float32")
    parser.add_argument("--max-frames", type=int, default=None, help="evaluate at most N held-out frames (evenly spread)")
    parser.add_argument("--allow-fold-mismatch", action="store_true",
                        help="evaluate a network on a subject it was trained on")
    parser.add_argument("--train", action="store_true", help="with --all-folds: train folds whose checkpoint is missing")
    parser.add_argument("--train-args", default="", help="extra `fastv2c train` options for --train, one string")
    parser.add_argument("--localize", action="store_true",
                        help="with --train: train LocalizationNet per fold and train/test with its refs")
    parser.add_argument("--localize-epochs", type=int, default=10)
    parser.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    import torch
    on_cuda = str(args.device).startswith("cuda") or (args.device is None and torch.cuda.is_available())
    batch_size = args.batch_size if args.batch_size is not None else (64 if args.fast and on_cuda else 32)
    common = dict(out_dir=args.out, refs=args.refs, device=args.device, backend=args.backend,
                  batch_size=batch_size, max_frames=args.max_frames,
                  allow_fold_mismatch=args.allow_fold_mismatch, progress=not args.no_progress, fast=args.fast)
    if args.all_folds:
        summary = evaluate_all_folds(args.checkpoint, args.store, train=args.train, train_args=args.train_args,
                                     localize=args.localize, localize_epochs=args.localize_epochs, **common)
        print(summary["table"])
        print(f"results: {Path(args.out) / 'all_folds.json'}")
        if summary["missing_folds"]:
            print(f"missing folds (no checkpoint): {summary['missing_folds']}", file=sys.stderr)
            return 1
        return 0
    r = evaluate_fold(args.checkpoint, args.store, args.test_subject, **common)
    print(format_table([r]))
    note = " (a subset)" if r["subset"] else ""
    print(f"subject {r['test_subject']}: {r['frames_evaluated']} frames{note}, mean joint error "
          f"{r['mean_error_mm']:.2f} mm, reference points from {r['ref_source']!r}, grid {r['grid']}, "
          f"{r['ms_per_frame']:.2f} ms/frame on {r['device']}")
    for name, path in r["files"].items():
        print(f"  {name}: {path}")
    print(f"  results: {Path(args.out) / ('fold%d.json' % r['test_subject'])}")
    return 0
