"""``fastv2c localize STORE --test-subject K``: train LocalizationNet for a fold and store its refs."""

from __future__ import annotations

import argparse

from fastv2c.cli.progress import add_progress_flag
from fastv2c.cli.store_flags import add_no_verify_flag, with_unverifiable_hint
from fastv2c.nn.localization import CROP_SIZE
from fastv2c.train.localizer import apply_localizer, train_localizer


def add_arguments(parser) -> None:
    parser.add_argument("store", help="preprocessed store folder (fastv2c preprocess)")
    parser.add_argument("--test-subject", type=int, required=True, help="held-out group, not trained on: MSRA subject 0..8; 1 for NYU, ICVL, HANDS2017")
    parser.add_argument("--weights", default=None,
                        help="apply these trained localizer weights instead of training (must be for this fold; "
                             "default: train a new LocalizationNet)")
    parser.add_argument("--epochs", type=int, default=10, help="training epochs")
    parser.add_argument("--batch-size", type=int, default=64, help="frames per training step")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    parser.add_argument("--crop", type=int, default=CROP_SIZE, help="input crop side in pixels (multiple of 8)")
    parser.add_argument("--jitter-mm", type=float, default=10.0, help="training jitter of the centre per axis (mm)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initialisation, frame order and jitter")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if present, else cpu)")
    parser.add_argument("--cuda-graph", action=argparse.BooleanOptionalAction, default=True,
                        help="on CUDA, replay each training step from a CUDA graph (the same math, fewer launches; "
                             "default on; --no-cuda-graph runs every step eagerly)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the fold's refs (loc-foldK) and weights when the store holds them already")
    add_no_verify_flag(parser)
    add_progress_flag(parser)


def run(args) -> int:
    with with_unverifiable_hint():
        if args.weights is not None:
            result = apply_localizer(args.store, args.weights, test_subject=args.test_subject, device=args.device,
                                     verify=not args.no_verify, overwrite=args.overwrite)
        else:
            result = train_localizer(args.store, args.test_subject, crop=args.crop, epochs=args.epochs,
                                     batch_size=args.batch_size, lr=args.lr, jitter_mm=args.jitter_mm,
                                     seed=args.seed, device=args.device, progress=not args.no_progress,
                                     verify=not args.no_verify, cuda_graph=args.cuda_graph,
                                     overwrite=args.overwrite)
    print(f"reference source {result.source!r} written to {args.store} (all {len(result.refs)} frames)")
    for split in ("train", "test"):
        print(f"  {split}: mean |ref - joint-box centre| centre of mass {result.com_error_mm[split]:.2f} mm -> "
              f"LocalizationNet {result.loc_error_mm[split]:.2f} mm")
    if result.seconds:
        print("  seconds: " + ", ".join(f"{part} {s:.1f}" for part, s in result.seconds.items()))
    if result.weights_path:
        print(f"  weights: {result.weights_path}")
    return 0
