"""``fastv2c synth OUT_DIR [--format msra|nyu|icvl|hands2017]``: write a synthetic data set in a data set's layout."""

from __future__ import annotations

import argparse
import json
import time

from fastv2c.cli.job_hints import with_job_hints
from fastv2c.cli.progress import add_progress_flag
from fastv2c import synth

#: The flag of each setting a resumed run compares, and of each argument the library may refuse.
FLAGS = {"format": "--format", "seed": "--seed", "frames_per_sequence": "--frames (or --full)",
         "full_frame": "--full-frame", "noise_mm": "--noise-mm", "subjects": "--subjects", "gestures": "--gestures",
         "out_dir": "OUT_DIR"}


def _at_least(minimum: float, cast):
    """An argparse type: ``cast(text)``, refused (with the command's usage) below ``minimum`` or NaN."""
    def parse(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not value >= minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {text}")
        return value
    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="folder to write the tree into (resumable)")
    parser.add_argument("--format", default="msra", choices=synth.FORMATS,
                        help="on-disk layout, camera and joints (default msra: P0..P8/<gesture>/; nyu, icvl and "
                             "hands2017 write whole frames as PNGs with that data set's label files)")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--frames", type=_at_least(1, int), default=synth.DEFAULT_FRAMES_PER_SEQUENCE, metavar="N",
                      help="frames per sequence (default %(default)s: 9 x 17 x N frames in all)")
    size.add_argument("--full", action="store_true",
                      help="the real set's sizes: 76,392 frames, docs/design.md §4's per-subject counts, ~500 a gesture")
    parser.add_argument("--full-frame", action="store_true",
                        help="write whole 320x240 images with forearm and background instead of hand crops")
    parser.add_argument("--seed", type=int, default=0, help="data set seed (default %(default)s)")
    parser.add_argument("--noise-mm", type=_at_least(0, float), default=synth.SynthOptions.noise_mm,
                        help="depth noise (mm) at 320 mm (default %(default)s)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    parser.add_argument("--subjects", nargs="+", default=None, metavar="P",
                        help="only these subjects, by name or index (e.g. P0 P3, or 0 3; default: all)")
    parser.add_argument("--gestures", nargs="+", default=None, metavar="G",
                        help="only these gestures (e.g. 1 TIP; default: all)")
    add_progress_flag(parser)


def run(args: argparse.Namespace) -> int:
    if args.full_frame and args.format != "msra":
        raise ValueError(f"--full-frame is implied by --format {args.format} (whole frames are its layout)")
    options = synth.SynthOptions(seed=args.seed, frames_per_sequence=None if args.full else args.frames,
                                 full_frame=bool(args.full_frame), noise_mm=float(args.noise_mm))
    start = time.perf_counter()
    with with_job_hints("synth", FLAGS, "OUT_DIR", restart="use another OUT_DIR", resume="finish"):
        if args.format == "msra":
            summary = synth.generate(args.out_dir, options, workers=args.workers, progress=not args.no_progress,
                                     subjects=args.subjects, gestures=args.gestures)
        else:
            summary = synth.generate_layout(args.out_dir, args.format, options, workers=args.workers,
                                            progress=not args.no_progress, subjects=args.subjects,
                                            gestures=args.gestures)
    summary["seconds"] = round(time.perf_counter() - start, 2)
    print(json.dumps(summary))
    return 0
