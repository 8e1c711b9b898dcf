"""``fastv2c preprocess DATA_DIR STORE [--dataset msra|nyu|icvl|hands2017]``: the command line of
:func:`fastv2c.store.preprocess`."""

from __future__ import annotations
import argparse
import json
import sys
import time
from pathlib import Path
from fastv2c.cli import command_options
from fastv2c.cli.flag_hints import in_flags
from fastv2c.cli.job_hints import with_job_hints
from fastv2c.cli.progress import add_progress_flag
from fastv2c.datasets import DATASETS, SkippableError
from fastv2c.store import MANIFEST, partial_path, preprocess


#: Added to the first bad-frame error: the flag that would have left the frame out.
SKIP_BAD_HINT = ("; rerun with --skip-bad to log and leave out bad frames instead of stopping (the store's "
                 "manifest lists them; the sequences already done are kept)")

#: The flag of each setting a resumed run compares, and of each argument the library may refuse.
FLAGS = {"source": "DATA_DIR", "dataset": "--dataset", "intrinsics": "--dataset", "cube_mm": "--dataset",
         "segment": "--segment", "centers": "--centers", "skip_bad": "--skip-bad", "ref_backend": "--backend",
         "icvl_rotated": "--icvl-rotated"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data_dir", metavar="DATA_DIR",
                        help="the data set's tree: MSRA P0..P8/<gesture>/; NYU train/ test/; ICVL Training/ Testing/; "
                             "HANDS2017 Training_Annotation.txt + images/")
    parser.add_argument("--dataset", default="msra", choices=sorted(DATASETS),
                        help="layout, camera and joints of DATA_DIR (default msra; see fastv2c.datasets)")
    parser.add_argument("store", metavar="STORE", help="output store folder (built in STORE.partial, then renamed)")
    parser.add_argument("--centers", metavar="PATH", default=None,
                        help="V2V-PoseNet-style center files: a folder with center_test_{k}_refined.txt "
                             "(and optionally center_train_{k}_refined.txt), or one file with a line per frame (default: none; the "
                             "store's reference points are the centre of mass)")
    parser.add_argument("--skip-bad", action="store_true", help="log and skip bad frames instead of stopping")
    parser.add_argument("--icvl-rotated", action="store_true",
                        help="ICVL: also the rotated training copies (331,006 lines), as V2V-PoseNet and A2J train on")
    parser.add_argument("--segment", action="store_true",
                        help="segment the hand out of each frame first (full 320x240 frames with background)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: two per core)")
    parser.add_argument("--backend", choices=("auto", "cpp", "numpy"), default="auto",
                        help="reference-point back end (default: auto, cpp when built)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing store")
    parser.add_argument("--max-sequences", type=int, default=None,
                        help="stop after this many sequences (the partial store resumes on the next run; default: all)")
    add_progress_flag(parser)


def run(args) -> int:
    start = time.perf_counter()
    try:
        with with_job_hints("preprocess", FLAGS, "STORE"):
            out = preprocess(args.data_dir, args.store, centers=args.centers, skip_bad=args.skip_bad,
                             workers=args.workers, backend=args.backend, overwrite=args.overwrite,
                             max_sequences=args.max_sequences, progress=not args.no_progress, segment=args.segment,
                             dataset=args.dataset, icvl_rotated=args.icvl_rotated)
    except (FileNotFoundError, FileExistsError, ValueError, TypeError, ImportError) as exc:
        hint = SKIP_BAD_HINT if isinstance(exc, SkippableError) else ""
        print(f"fastv2c preprocess: error: {in_flags(exc, 'preprocess', command_options)}{hint}", file=sys.stderr)
        return 2
    if out is None:
        print(f"stopped after --max-sequences {args.max_sequences}; rerun to continue "
              f"({partial_path(args.store)})", file=sys.stderr)
        return 3
    manifest = json.loads((Path(out) / MANIFEST).read_text(encoding="utf-8"))
    print(f"wrote {out}: {manifest['frames']} frames, {manifest['pixels']} pixels ({manifest['depth_dtype']}), "
          f"{manifest['skipped']} skipped, {time.perf_counter() - start:.1f} s")
    return 0
