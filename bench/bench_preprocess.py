"""Benchmark `fastv2c preprocess` against the obvious NumPy loader, side by side in one run.

Prints (and writes to ``--out DIR/bench_preprocess.json``):

1. preprocessing time of the tree, and extrapolated to the full 76,391-frame set, against a
   plain loader in the same run (``np.fromfile`` each .bin, centre of mass in NumPy, one
   process); the ratio. The page cache of the .bin files is dropped before each of the two.
2. store size / raw .bin size (target <= 0.55).
3. reading one random frame from the store on disk, page cache dropped (target <= 1 ms).

Data: ``--data DIR`` (an MSRA-format tree: the real set or ``fastv2c synth OUT --full``); without
it, a synthetic tree of ``--frames`` frames is generated under ``--work``. ``--frames N`` runs on
the first N/153 frames of every sequence (a tree of symlinks) and extrapolates.

    .venv/bin/python bench/bench_preprocess.py --frames 4590 --out bench/results
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fastv2c.datasets import GESTURES, SUBJECTS, msra, read_joint_txt
from fastv2c.checks import usable_cores
from fastv2c.store import FrameStore, preprocess
from fastv2c.voxel.reference import reference_point
from fastv2c.spec import MSRA_INTRINSICS

FULL_FRAMES = 76_391
SEQUENCES = len(SUBJECTS) * len(GESTURES)


def drop_cache(files) -> str:
    """Evict files from the page cache: drop_caches when allowed, else posix_fadvise(DONTNEED)."""
    os.sync()
    try:
        with open("/proc/sys/vm/drop_caches", "w") as f:
            f.write("3\n")
        return "drop_caches"
    except OSError:
        pass
    for path in files:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
    return "posix_fadvise"


def subset_tree(src: Path, dst: Path, per_seq: int) -> int:
    """A tree whose sequences hold the first ``per_seq`` frames of ``src``'s (symlinked .bin files)."""
    total = 0
    for seq in msra.sequences(src):
        joints = read_joint_txt(seq.path / "joint.txt")
        k = min(per_seq, joints.shape[0])
        folder = dst / SUBJECTS[seq.subject] / GESTURES[seq.gesture]
        folder.mkdir(parents=True)
        lines = (seq.path / "joint.txt").read_text().splitlines()
        (folder / "joint.txt").write_text("\n".join([str(k)] + lines[1:k + 1]) + "\n")
        for i in range(k):
            os.symlink((seq.path / f"{i:06d}_depth.bin").resolve(), folder / f"{i:06d}_depth.bin")
        total += k
    return total


def naive_load(root: Path):
    """The obvious loader: np.fromfile every .bin, centre of mass in NumPy, one process."""
    cx, cy, fx, fy = MSRA_INTRINSICS.cx, MSRA_INTRINSICS.cy, MSRA_INTRINSICS.fx, MSRA_INTRINSICS.fy
    crops, refs, joints = [], [], []
    for subject in SUBJECTS:
        for gesture in GESTURES:
            folder = root / subject / gesture
            j = read_joint_txt(folder / "joint.txt")
            joints.append(j)
            for i in range(j.shape[0]):
                with open(folder / f"{i:06d}_depth.bin", "rb") as f:
                    header = np.fromfile(f, dtype="<u4", count=6)
                    depth = np.fromfile(f, dtype="<f4")
                _, _, left, top, right, bottom = (int(x) for x in header)
                crop = depth.reshape(bottom - top, right - left)
                v, u = np.nonzero(crop)
                d = crop[v, u].astype(np.float64)
                pts = np.stack([(u + left - cx) * d / fx, (cy - (v + top)) * d / fy, d], axis=1)
                refs.append(reference_point(pts))
                crops.append(crop)
    return crops, np.array(refs), np.concatenate(joints)


def random_reads(store_path: Path, count: int, seed: int = 0) -> dict:
    """Cold (page cache dropped) and warm times of reading one random frame from the store."""
    store = FrameStore.open(store_path)
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(store), size=min(count, len(store)), replace=False)
    how = drop_cache([store_path / name for name in os.listdir(store_path) if name.endswith(".npy")])
    store = FrameStore.open(store_path)  # fresh maps after the drop
    cold = []
    for i in picks:
        t = time.perf_counter()
        crop = store.crop(int(i))
        float(crop.sum())  # touch every pixel: the read really happens
        cold.append(time.perf_counter() - t)
    warm = []
    for i in picks:
        t = time.perf_counter()
        float(store.crop(int(i)).sum())
        warm.append(time.perf_counter() - t)
    ms = lambda xs, q: float(np.percentile(np.array(xs) * 1e3, q))
    return {"frames": len(picks), "cache_drop": how, "cold_median_ms": ms(cold, 50), "cold_p95_ms": ms(cold, 95),
            "warm_median_ms": ms(warm, 50)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="MSRA-format tree (default: generate one)")
    parser.add_argument("--frames", type=int, default=None, help="run on about N frames and extrapolate")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temp folder)")
    parser.add_argument("--workers", type=int, default=None, help="preprocess workers (default: all cores)")
    parser.add_argument("--reads", type=int, default=300, help="random frames to read")
    parser.add_argument("--skip-naive", action="store_true", help="leave out the NumPy loader (no ratio)")
    parser.add_argument("--out", type=Path, default=None, help="write bench_preprocess.json here")
    args = parser.parse_args(argv)

    work = args.work or Path(tempfile.mkdtemp(prefix="bench_preprocess_"))
    work.mkdir(parents=True, exist_ok=True)
    data = args.data
    if data is None:
        from fastv2c.synth import SynthOptions, generate
        per_seq = max(1, -(-(args.frames or 1530) // SEQUENCES))
        data = work / f"synth_{per_seq}"
        print(f"generating a synthetic tree of {per_seq} frames a sequence in {data}", file=sys.stderr)
        generate(data, SynthOptions(frames_per_sequence=per_seq))
    tree = data
    if args.frames is not None:
        per_seq = max(1, -(-args.frames // SEQUENCES))
        tree = work / f"subset_{per_seq}"
        if tree.exists():
            shutil.rmtree(tree)
        subset_tree(data, tree, per_seq)
    bins = [p for p in tree.rglob("*_depth.bin")]
    raw_bytes = sum(p.stat().st_size for p in bins)
    n = len(bins)
    result = {"frames": n, "raw_bin_bytes": raw_bytes, "cpu_cores": usable_cores(),
              "load_average_start": os.getloadavg()}

    store_path = work / "store"
    for p in (store_path, store_path.with_name("store.partial"), work / "store_one"):
        if p.exists():
            shutil.rmtree(p)
    result["cache_drop"] = drop_cache([p.resolve() for p in bins])
    t = time.perf_counter()
    preprocess(tree, store_path, workers=args.workers, progress=False)
    fast = time.perf_counter() - t
    result["preprocess_s"] = fast
    result["preprocess_full_set_linear_s"] = fast / n * FULL_FRAMES
    # Fixed costs (worker start-up, imports after the cache drop, assembly) from a 1-frame-a-sequence
    # run, so a small --frames does not inflate the per-frame rate.
    one = work / "one_per_sequence"
    if one.exists():
        shutil.rmtree(one)
    n_one = subset_tree(tree, one, 1)
    shutil.rmtree(work / "store_one", ignore_errors=True)
    drop_cache([p.resolve() for p in one.rglob("*_depth.bin")])
    t = time.perf_counter()
    preprocess(one, work / "store_one", workers=args.workers, progress=False)
    fixed = max(0.0, time.perf_counter() - t)
    per_frame = max(0.0, (fast - fixed) / max(1, n - n_one))
    result["fixed_s"] = fixed
    result["preprocess_full_set_s"] = fixed + per_frame * FULL_FRAMES
    if not args.skip_naive:
        drop_cache([p.resolve() for p in bins])
        t = time.perf_counter()
        _, naive_refs, _ = naive_load(tree)
        naive = time.perf_counter() - t
        result["naive_s"] = naive
        result["naive_full_set_s"] = naive / n * FULL_FRAMES
        result["speedup"] = naive / fast
        store = FrameStore.open(store_path)
        result["max_ref_difference_mm"] = float(np.abs(naive_refs - store.refs).max())
    store_bytes = sum(p.stat().st_size for p in store_path.iterdir())
    result["store_bytes"] = store_bytes
    result["store_over_raw"] = store_bytes / raw_bytes
    result["random_read"] = random_reads(store_path, args.reads)
    result["load_average_end"] = os.getloadavg()

    print(f"frames: {n} ({raw_bytes / 1e6:.0f} MB of .bin), {result['cpu_cores']} cores, "
          f"load average at start {result['load_average_start'][0]:.1f} (other work on the machine slows both)")
    print(f"preprocess: {fast:.2f} s -> {result['preprocess_full_set_s']:.1f} s for {FULL_FRAMES} frames (target <= 60; "
          f"fixed {fixed:.2f} s + per frame; plain linear: {result['preprocess_full_set_linear_s']:.1f} s)")
    if "naive_s" in result:
        print(f"NumPy loader: {result['naive_s']:.2f} s -> {result['naive_full_set_s']:.1f} s for {FULL_FRAMES} frames; "
              f"preprocess is {result['speedup']:.1f}x faster (refs agree to {result['max_ref_difference_mm']:.2g} mm)")
    print(f"store size / raw .bin size: {result['store_over_raw']:.3f} (target <= 0.55)")
    rr = result["random_read"]
    print(f"random frame read, cache dropped ({rr['cache_drop']}): median {rr['cold_median_ms']:.3f} ms, "
          f"p95 {rr['cold_p95_ms']:.3f} ms (target <= 1 ms); warm median {rr['warm_median_ms']:.4f} ms")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_preprocess.json").write_text(json.dumps(result, indent=1) + "\n")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
