"""``fastv2c voxelize STORE OUT``: the command line of :func:`fastv2c.store.voxelize_store`."""

from __future__ import annotations
import argparse
import sys
import time
from fastv2c.spec import MARGIN, GRID, VoxelGrid
from fastv2c.cli.job_hints import with_job_hints
from fastv2c.cli.progress import add_progress_flag
from fastv2c.store import VOXEL_FORMATS, FrameStore, voxelize_store



#: The flag of each setting a resumed run compares, and of each argument the library may refuse.
FLAGS = {"kind": "--format", "store": "STORE", "store_created": "STORE", "frames": "STORE", "ref_source": "--refs",
         "refs": "--refs", "grid.grid": "--grid", "grid.margin": "--margin", "grid": "STORE", "augment": "--augment",
         "seed": "--seed", "epoch": "--epoch", "chunk": "--chunk"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("store", metavar="STORE", help="store made by `fastv2c preprocess`")
    parser.add_argument("out", metavar="OUT", help="output folder (built in OUT.partial, then renamed)")
    parser.add_argument("--format", choices=VOXEL_FORMATS, default="compact",
                        help="compact: ragged int32 voxel indices + int64 offsets; dense: uint8 (N,1,G,G,G) .npy")
    parser.add_argument("--augment", action="store_true", help="apply the paper's augmentation of (seed, epoch, frame)")
    parser.add_argument("--seed", type=int, default=0, help="augmentation seed (with --augment)")
    parser.add_argument("--epoch", type=int, default=0,
                        help="augmentation epoch (with --augment): each epoch draws other parameters")
    parser.add_argument("--refs", default="com", help="reference source of the store (default: com)")
    parser.add_argument("--grid", type=int, default=GRID, help=f"grid side G (default {GRID})")
    parser.add_argument("--margin", type=int, default=MARGIN, help=f"crop margin (default {MARGIN})")
    parser.add_argument("--chunk", type=int, default=512, help="frames per resumable chunk")
    parser.add_argument("--threads", type=int, default=None, help="C++ threads (default: all cores)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    parser.add_argument("--max-chunks", type=int, default=None, help="stop after this many chunks (rerun resumes; default: all)")
    add_progress_flag(parser)


def run(args) -> int:
    start = time.perf_counter()
    try:
        store = FrameStore.open(args.store, refs=args.refs)
        grid = VoxelGrid(cube_mm=store.cube_mm, grid=args.grid, margin=args.margin)
        with with_job_hints("voxelize", FLAGS, "OUT"):
            out = voxelize_store(store, args.out, fmt=args.format, grid=grid, augment=args.augment, seed=args.seed,
                                 epoch=args.epoch, chunk=args.chunk, threads=args.threads, overwrite=args.overwrite,
                                 max_chunks=args.max_chunks, progress=not args.no_progress)
    except (FileNotFoundError, FileExistsError, ValueError, TypeError) as exc:
        print(f"fastv2c voxelize: error: {exc}", file=sys.stderr)
        return 2
    if out is None:
        print(f"stopped after --max-chunks {args.max_chunks}; rerun to continue", file=sys.stderr)
        return 3
    print(f"wrote {out} ({args.format}, {len(store)} frames, {time.perf_counter() - start:.1f} s)")
    return 0
