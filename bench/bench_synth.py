"""Throughput of the synthetic MSRA generator at 1 worker and at all workers, side by side.

Writes real sequences (files included) into a temporary folder, measures frames/s, and
extrapolates the time of the full 76,392-frame set (``fastv2c synth OUT --full``).

    .venv/bin/python bench/bench_synth.py [--frames 40] [--subjects 1] [--full-frame] [--out DIR]

Besides wall time it reports the CPU time per frame (all processes), and from it the full
set's time on idle cores: on a machine shared with other jobs the wall time overstates it.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

from fastv2c.datasets import msra_format as mf
from fastv2c import synth
from fastv2c.checks import usable_cores
from fastv2c.files import write_json_atomic


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)  # pool workers, once they have exited
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _run(root: Path, options: synth.SynthOptions, workers: int, subjects, gestures) -> tuple[float, float]:
    if root.exists():
        shutil.rmtree(root)
    cpu, start = _cpu_seconds(), time.perf_counter()
    synth.generate(root, options, workers=workers, progress=False, subjects=subjects, gestures=gestures)
    return time.perf_counter() - start, _cpu_seconds() - cpu


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40, help="frames per sequence (default %(default)s)")
    parser.add_argument("--subjects", type=int, default=1, help="subjects per run, x 17 gestures (default %(default)s)")
    parser.add_argument("--full-frame", action="store_true", help="time 320x240 frames with background")
    parser.add_argument("--workers", type=int, default=None, help="the 'all' worker count (default: all cores)")
    parser.add_argument("--out", type=Path, default=None, help="write bench_synth.json into this folder")
    args = parser.parse_args(argv)

    cores = usable_cores()
    workers = args.workers or cores
    # Every gesture, so that each one's cost is sampled.
    subjects, gestures = list(mf.SUBJECTS[:max(1, min(args.subjects, 9))]), list(mf.GESTURES)
    n_seq = len(subjects) * len(gestures)
    frames = n_seq * args.frames
    options = synth.SynthOptions(seed=0, frames_per_sequence=args.frames, full_frame=args.full_frame)
    full_total = int(synth.full_sequence_lengths().sum())

    results = {}
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
        for label, w in (("1_worker", 1), (f"{workers}_workers", workers)):
            seconds, cpu = _run(Path(tmp) / label, options, w, subjects, gestures)
            size = sum(p.stat().st_size for p in (Path(tmp) / label).rglob("*_depth.bin"))
            results[label] = {"workers": w, "seconds": round(seconds, 3), "frames": frames,
                              "frames_per_s": round(frames / seconds, 1),
                              "ms_per_frame": round(1000 * seconds / frames, 2),
                              "bin_bytes_per_frame": round(size / frames),
                              "full_set_minutes": round(full_total * seconds / frames / 60, 2),
                              "cpu_ms_per_frame": round(1000 * cpu / frames, 2),
                              "full_set_minutes_idle_cores": round(full_total * cpu / frames / min(w, cores) / 60, 2)}
            print(f"{label:>10}: {frames} frames in {seconds:.2f} s = {frames / seconds:.1f} frames/s "
                  f"({1000 * seconds / frames:.2f} ms/frame wall, {1000 * cpu / frames:.2f} ms CPU); full "
                  f"{full_total}-frame set ~ {full_total * seconds / frames / 60:.1f} min at this load, "
                  f"~ {full_total * cpu / frames / min(w, cores) / 60:.1f} min on {min(w, cores)} idle core(s)")
    one, many = results["1_worker"], results[f"{workers}_workers"]
    speedup = many["frames_per_s"] / one["frames_per_s"]
    print(f"speed-up {workers} workers / 1 worker: {speedup:.2f}x  (load average now: "
          f"{os.getloadavg()[0]:.1f} on {cores} cores; other jobs on the machine skew these numbers)")
    report = {"benchmark": "synth", "full_frame": args.full_frame, "frames_per_sequence": args.frames,
              "sequences": n_seq, "cores": cores, "load_average_1min": round(os.getloadavg()[0], 2),
              "machine": platform.platform(), "python": platform.python_version(), "results": results,
              "speedup": round(speedup, 2), "full_set_frames": full_total}
    if args.out is not None:
        write_json_atomic(args.out / "bench_synth.json", report, indent=1, sort_keys=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
