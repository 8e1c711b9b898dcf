"""Preprocessing speed and store size of each data set's layout, side by side with MSRA in one run.

For each of MSRA, NYU, ICVL and HANDS2017 a synthetic tree of the same generator sequences is
written in that layout (``fastv2c synth --format``), then ``fastv2c preprocess --dataset`` packs it
with the C++ back end on every core, page cache dropped first. Printed and written to
``--out DIR/bench_datasets.json``: frames/s of each layout and its ratio to MSRA's in this run, the
time extrapolated to the real data set's size, and store bytes / raw file bytes.

MSRA's files are hand crops; NYU's, ICVL's and HANDS2017's are whole frames (640 x 480, 320 x 240,
640 x 480) that preprocess cuts down to the hand, so they cost more per frame.

    .venv/bin/python bench/bench_datasets.py --frames-per-sequence 10 --out docs/results/cpu-2core
"""

from __future__ import annotations

import argparse
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

from fastv2c import synth
from fastv2c.checks import usable_cores
from fastv2c.store import FrameStore, preprocess
from fastv2c.files import write_json_atomic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_preprocess import drop_cache  # noqa: E402

#: The real data sets' sizes (frames preprocessed): docs/design.md §4 and the data sets' own counts.
REAL_FRAMES = {"msra": 76_391, "nyu": 72_757 + 8_252, "icvl": 22_000 + 1_596, "hands2017": 957_032}


def tree_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and p.name != synth.MANIFEST and ".synth" not in p.parts]


def store_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.glob("*.npy"))


def run_one(fmt: str, work: Path, options: synth.SynthOptions, workers: int | None) -> dict:
    tree, store = work / fmt, work / f"{fmt}_store"
    t0 = time.perf_counter()
    if fmt == "msra":
        synth.generate(tree, options, workers=workers, progress=False)
    else:
        synth.generate_layout(tree, fmt, options, workers=workers, progress=False)
    generate_s = time.perf_counter() - t0
    files = tree_files(tree)
    raw = sum(p.stat().st_size for p in files)
    cache = drop_cache(files)
    if store.exists():
        shutil.rmtree(store)
    t0 = time.perf_counter()
    preprocess(tree, store, dataset=fmt, backend="cpp", workers=workers, progress=False)
    seconds = time.perf_counter() - t0
    with FrameStore.open(store) as s:
        frames, pixels = len(s), int(s.offsets[-1])
    return {"format": fmt, "frames": frames, "generate_s": round(generate_s, 2), "preprocess_s": round(seconds, 3),
            "frames_per_s": frames / seconds, "raw_bytes": raw, "store_bytes": store_bytes(store),
            "store_over_raw": store_bytes(store) / raw, "pixels_per_frame": pixels / max(frames, 1),
            "cache_drop": cache, "real_frames": REAL_FRAMES[fmt],
            "extrapolated_real_s": REAL_FRAMES[fmt] / (frames / seconds)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames-per-sequence", type=int, default=10,
                    help="frames of each of the 153 generator sequences (default 10: 1,530 a layout; 66 for 10K)")
    ap.add_argument("--formats", nargs="+", default=list(synth.FORMATS), choices=synth.FORMATS)
    ap.add_argument("--workers", type=int, default=None, help="processes (default: the commands' defaults)")
    ap.add_argument("--work", default=None, help="scratch folder (default: a temp folder, removed at the end)")
    ap.add_argument("--out", default=None, help="write bench_datasets.json into this folder")
    args = ap.parse_args(argv)
    if "msra" not in args.formats:
        args.formats = ["msra"] + args.formats  # the baseline of the ratios
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="fastv2c-bench-datasets-"))
    options = synth.SynthOptions(frames_per_sequence=args.frames_per_sequence)
    try:
        rows = [run_one(fmt, work, options, args.workers) for fmt in args.formats]
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    base = next(r for r in rows if r["format"] == "msra")
    print(f"{'layout':<10} {'frames':>7} {'frames/s':>9} {'vs MSRA':>8} {'px/frame':>9} {'store/raw':>10} "
          f"{'real set':>10} {'extrapolated':>13}")
    for r in rows:
        r["vs_msra"] = r["frames_per_s"] / base["frames_per_s"]
        print(f"{r['format']:<10} {r['frames']:>7} {r['frames_per_s']:>9.1f} {r['vs_msra']:>7.2f}x "
              f"{r['pixels_per_frame']:>9.0f} {r['store_over_raw']:>10.3f} {r['real_frames']:>10,} "
              f"{r['extrapolated_real_s'] / 60:>10.1f} min")
    result = {"benchmark": "bench_datasets", "cpu": platform.processor() or platform.machine(),
              "cores": usable_cores(),
              "frames_per_sequence": args.frames_per_sequence, "rows": rows,
              "note": "synthetic trees of the same generator sequences in each layout; preprocess with the C++ "
                      "back end, page cache dropped first; extrapolated_real_s = the real set's frames / frames_per_s"}
    if args.out:
        path = write_json_atomic(Path(args.out) / "bench_datasets.json", result)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
