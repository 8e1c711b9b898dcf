"""``fastv2c export-centers STORE --refs SOURCE OUT/``: a store's reference points as V2V-PoseNet center files.

The command line of :func:`fastv2c.store.centers.write_center_dir`: MSRA stores get
``center_{train,test}_{k}_refined.txt`` for every subject k, other data sets
``center_{train,test}_refined.txt``. ``fastv2c preprocess --centers OUT/`` reads the MSRA files back.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("store", metavar="STORE", help="store made by `fastv2c preprocess`")
    parser.add_argument("out", metavar="OUT", help="folder for the center files (created when missing)")
    parser.add_argument("--refs", metavar="SOURCE", required=True,
                        help="the store's reference source to write (com, centers, loc-fold3, ...)")
    parser.add_argument("--overwrite", action="store_true", help="replace center files OUT already holds")
    parser.add_argument("--allow-gaps", action="store_true",
                        help="MSRA stores built with --skip-bad: write 'invalid' for the frames they left out "
                             "(placed by the frame counts of the tree the store was built from)")


def run(args) -> int:
    from fastv2c.store import FrameStore, centers, write_center_dir

    with FrameStore.open(args.store, refs=args.refs) as store:
        paths = write_center_dir(store, args.refs, args.out, overwrite=args.overwrite, allow_gaps=args.allow_gaps)
        n = len(store)
    for path in paths:
        data = path.read_bytes()
        lines, invalid = data.count(b"\n"), data.count(centers.INVALID.encode())
        print(f"wrote {path}: {lines} lines" + (f", {invalid} invalid" if invalid else ""))
    print(f"{len(paths)} center files from reference source {args.refs!r} of {args.store} ({n} frames) in {args.out}")
    return 0
