"""``fastv2c evaluate``: the command line of :mod:`fastv2c.eval`."""

from __future__ import annotations
import sys
from pathlib import Path

from fastv2c.cli.auc import add_max_mm_flag
from fastv2c.cli.job_hints import with_job_hints
from fastv2c.cli.progress import add_progress_flag
from fastv2c.cli.store_flags import add_no_verify_flag, with_unverifiable_hint
from fastv2c.eval.evaluate import evaluate_fold
from fastv2c.eval.folds import MissingLocalizer, evaluate_all_folds, format_table

#: The flag of each setting a resumed --all-folds run compares, and of each argument the library may refuse.
FLAGS = {"checkpoint": "CHECKPOINT", "pattern": "with --all-folds, CHECKPOINT", "store": "STORE", "refs": "--refs",
         "localize": "--localize", "max_frames": "--max-frames", "fast": "--fast",
         "allow_fold_mismatch": "--allow-fold-mismatch", "auc_max_mm": "--max-mm", "out_dir": "--out"}


def add_arguments(parser) -> None:
    parser.add_argument("checkpoint", help="trained model (.pt/.safetensors); with --all-folds a pattern with {k}")
    parser.add_argument("store", help="preprocessed store folder")
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--test-subject", type=int, help="held-out group: MSRA subject 0..8; 1 for NYU, ICVL, HANDS2017")
    group.add_argument("--all-folds", action="store_true", help="all 9 leave-one-subject-out folds, resumable")
    parser.add_argument("--out", default="runs/eval", help="output folder (default runs/eval)")
    parser.add_argument("--refs", default=None, help="reference source (default: the one the network trained with)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if present, else cpu)")
    parser.add_argument("--backend", default=None, choices=("cpp", "numpy", "warp"),
                        help="voxelizer (default: warp on CUDA, else cpp when built, else numpy)")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="frames per forward (default 32; 64 with --fast on CUDA, the batch its speed was "
                             "measured at)")
    parser.add_argument("--fast", action="store_true",
                        help="fastest inference path (CUDA: bf16, gather stem, compiled tail; errors move by "
                             "a fraction of a mm); default: the model in float32")
    parser.add_argument("--max-frames", type=int, default=None,
                        help="evaluate at most N held-out frames (evenly spread; default: all)")
    parser.add_argument("--results-out", default=None, metavar="FILE",
                        help="one fold only: also write the predictions in the field's results format (one line "
                             "of u v d per frame, the data set's camera) to FILE, and the ground truth to FILE "
                             "with _gt before its suffix (results.txt -> results_gt.txt), for `fastv2c score` "
                             "(default: not written)")
    parser.add_argument("--allow-fold-mismatch", action="store_true",
                        help="evaluate a network on a subject it was trained on")
    parser.add_argument("--train", action="store_true", help="with --all-folds: train folds whose checkpoint is missing")
    parser.add_argument("--train-args", default="", help="extra `fastv2c train` options for --train, one string (default: none)")
    parser.add_argument("--localize", action="store_true",
                        help="with --train: train LocalizationNet per fold and train/test with its refs")
    parser.add_argument("--localize-epochs", type=int, default=10, help="LocalizationNet training epochs of --localize")
    parser.add_argument("--skeletons", type=int, default=3, metavar="N",
                        help="skeleton plots of N evaluated frames per fold, best to worst by maximum joint error "
                             "(3: the best, the median and the worst), prediction over ground truth; 0 for none "
                             "(default 3)")
    add_max_mm_flag(parser)
    add_no_verify_flag(parser)
    add_progress_flag(parser)


def _train_config(args):
    """The recipe of ``--train``: ``fastv2c train``'s own flags, parsed from ``--train-args``."""
    import argparse
    import shlex

    from fastv2c.cli import train as train_cli
    parser = argparse.ArgumentParser(prog="fastv2c evaluate --train-args", allow_abbrev=False)
    train_cli.add_arguments(parser)
    extra = shlex.split(args.train_args)
    if args.device and "--device" not in extra:
        extra += ["--device", str(args.device)]
    return train_cli.config_from_args(parser.parse_args([str(args.store), "--test-subject", "0"] + extra))


def run(args) -> int:
    from fastv2c.datasets import ModelDataMismatch
    from fastv2c.eval.evaluate import RefSourceMissing

    try:
        with with_unverifiable_hint():
            return _evaluate(args)
    except ModelDataMismatch as exc:  # the library names both sides; what to do about it is the CLI's
        k = exc.dataset.default_test_group
        raise ValueError(f"{exc}. Evaluate it on a store of {exc.trained.title}, or train a network for this "
                         f"store with `fastv2c train {args.store} --test-subject {k}`") from None
    except RefSourceMissing as exc:  # the commands that add the source, or the flag that picks another
        hint = missing_refs_hint(exc.store_path, exc.source, exc.checkpoint, chosen=exc.chosen)
        raise ValueError(f"{exc.problem}. {hint}" if hint else str(exc)) from None


def missing_refs_hint(store_path: Path, source: str, checkpoint: Path, *, chosen: bool = False) -> str | None:
    """What to run when ``store_path`` lacks the reference source ``source``; None if it has it.

    LocalizationNet sources (``loc-fold{k}``) are made by ``fastv2c localize``: from saved weights
    when a ``loc-fold{k}.safetensors`` lies beside the checkpoint or in the store, else by training;
    the store's own sources are offered through ``--refs`` either way.
    """
    from fastv2c.eval.evaluate import N_FOLDS, store_ref_sources

    have = store_ref_sources(store_path)
    if have is None or source in have:
        return None
    from fastv2c.nn.localization import ref_source_name
    steps = []
    folds = [k for k in range(N_FOLDS) if ref_source_name(k) == source]
    if folds:
        k = folds[0]
        found = [p for p in (Path(checkpoint).parent / f"{source}.safetensors", Path(store_path) / f"{source}.safetensors")
                 if p.is_file()]
        if found:
            steps.append(f"add them from the saved LocalizationNet with `fastv2c localize {store_path} "
                         f"--test-subject {k} --weights {found[0]}`")
        else:
            steps.append(f"train LocalizationNet for them with `fastv2c localize {store_path} --test-subject {k}`")
    elif source == "centers" or source.startswith("centers_fold"):
        steps.append(f"rebuild the store with `fastv2c preprocess DATA {store_path} --centers PATH --overwrite`")
    trained = "" if chosen else f" (the network trained with {source!r} refs, so expect larger errors)"
    steps.append(f"evaluate with one the store has: {' or '.join(f'--refs {s}' for s in have)}{trained}")
    return "To evaluate, " + "; or ".join(steps)


def _evaluate(args) -> int:
    if args.all_folds and args.results_out is not None:
        raise ValueError("--results-out writes one fold's results file: use it with --test-subject, not --all-folds")
    import torch
    on_cuda = str(args.device).startswith("cuda") or (args.device is None and torch.cuda.is_available())
    batch_size = args.batch_size if args.batch_size is not None else (64 if args.fast and on_cuda else 32)
    common = dict(out_dir=args.out, refs=args.refs, device=args.device, backend=args.backend,
                  batch_size=batch_size, max_frames=args.max_frames,
                  allow_fold_mismatch=args.allow_fold_mismatch, progress=not args.no_progress, fast=args.fast,
                  auc_max_mm=args.max_mm, skeletons=args.skeletons, verify=not args.no_verify)
    if args.all_folds:
        template = _train_config(args) if args.train else None
        if template is not None and args.no_verify:
            template.verify = False
        with with_job_hints("evaluate", FLAGS, "--out", restart="evaluate into another --out"):
            summary = _all_folds(args, template, common)
        print(summary["table"])
        print(f"results: {Path(args.out) / 'all_folds.json'}")
        if summary["missing_folds"]:
            print(f"missing folds (no checkpoint): {summary['missing_folds']}; pass --train to train them",
                  file=sys.stderr)
            return 1
        return 0
    r = evaluate_fold(args.checkpoint, args.store, args.test_subject, results_out=args.results_out, **common)
    print(format_table([r]))
    note = " (a subset)" if r["subset"] else ""
    print(f"subject {r['test_subject']}: {r['frames_evaluated']} frames{note}, mean joint error "
          f"{r['mean_error_mm']:.2f} mm, reference points from {r['ref_source']!r}, grid {r['grid']}, "
          f"{r['ms_per_frame']:.2f} ms/frame on {r['device']}")
    for name, path in r["files"].items():
        print(f"  {name}: {path}")
    print(f"  results: {Path(args.out) / ('fold%d.json' % r['test_subject'])}")
    return 0


def _all_folds(args, template, common: dict) -> dict:
    """``--all-folds``: :func:`~fastv2c.eval.folds.evaluate_all_folds`, its missing localizer worded in flags."""
    try:
        return evaluate_all_folds(args.checkpoint, args.store, train_config=template, localize=args.localize,
                                  localize_epochs=args.localize_epochs, **common)
    except MissingLocalizer as exc:
        raise MissingLocalizer(f"{exc}; pass --train to train the fold, or --refs com") from None
