"""The int8 engine's accuracy on held-out store frames, against float32, side by side.

Renders a version-2 synthetic MSRA set, packs it into a store, and runs every frame of the subject the
shipped model never trained on (subject 3, its test fold) through the live loop's estimator
(:class:`fastv2c.RealtimeEstimator`, the frame's stored crop as the segmented hand) once per
engine: float32 torch (the reference), ``openvino-sparse`` and ``openvino-sparse-int8``. Prints and
writes each engine's mean joint error against the ground truth and its mean and largest difference
from float32, with the CPU's model and instruction sets.

    python bench/bench_int8_store.py --frames 12 --out docs/results/cpu-2core
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_live import cpu_description  # noqa: E402

from fastv2c.files import write_json_atomic  # noqa: E402
from fastv2c.runtime import cpu_engines  # noqa: E402

ENGINES = ("torch", "openvino-sparse", "openvino-sparse-int8")
TEST_SUBJECT = 3  # the shipped weights' held-out subject


def make_store(work: Path, frames: int) -> Path:
    """``frames`` frames of each sequence (9 subjects x 17 gestures: a store needs every subject),
    rendered and preprocessed."""
    run = [sys.executable, "-m", "fastv2c"]
    subprocess.run([*run, "synth", str(work / "msra"), "--frames", str(frames), "--no-progress"], check=True,
                   stdout=subprocess.DEVNULL)
    subprocess.run([*run, "preprocess", str(work / "msra"), str(work / "store"), "--no-progress"], check=True,
                   stdout=subprocess.DEVNULL)
    return work / "store"


def predict_all(engine: str, crops) -> tuple[np.ndarray, float]:
    """Joints ``(N, 21, 3)`` mm of every crop through ``engine``, and the seconds it took to build it."""
    from fastv2c import RealtimeEstimator
    t0 = time.perf_counter()
    est = RealtimeEstimator.from_pretrained(device="cpu", network=engine)
    built = time.perf_counter() - t0
    return np.stack([est.predict(None, segmented=crops[i]) for i in range(len(crops))]), built


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=12, help="frames of each gesture (17 gestures)")
    parser.add_argument("--engines", nargs="+", default=list(ENGINES), choices=ENGINES)
    parser.add_argument("--out", type=Path, help="folder for bench_int8_store.json")
    args = parser.parse_args(argv)
    missing = [e for e in args.engines if e != "torch" and not cpu_engines.installed(e)]
    if missing:
        raise SystemExit(f"not installed: {missing} (pip install 'fastv2c[int8]')")
    from fastv2c.store import FrameStore
    with tempfile.TemporaryDirectory() as tmp:
        store = FrameStore.open(make_store(Path(tmp), args.frames))
        held_out = np.flatnonzero(np.asarray(store.subject) == TEST_SUBJECT)
        crops, truth = store.crops(held_out), np.asarray(store.joints[held_out], np.float64)
        joints, built = {}, {}
        for engine in args.engines:
            joints[engine], built[engine] = predict_all(engine, crops)
    reference = joints[args.engines[0]]
    rows = {}
    for engine, pred in joints.items():
        err = np.linalg.norm(pred - truth, axis=-1)
        diff = np.linalg.norm(pred - reference, axis=-1)
        rows[engine] = {"mean_error_mm": float(err.mean()), "mean_vs_reference_mm": float(err.mean() -
                        np.linalg.norm(reference - truth, axis=-1).mean()), "largest_joint_difference_mm":
                        float(diff.max()), "mean_joint_difference_mm": float(diff.mean()), "build_s": built[engine]}
        print(f"{engine:22s} mean error {err.mean():7.3f} mm   vs {args.engines[0]} {rows[engine]['mean_vs_reference_mm']:+.3f} mm"
              f"   joints differ {diff.mean():.3f} mm mean, {diff.max():.3f} mm largest   (built in {built[engine]:.0f} s)")
    result = {"frames": int(truth.shape[0]), "test_subject": TEST_SUBJECT, "reference": args.engines[0],
              "cpu": cpu_description(), "engines": rows,
              "command": "python bench/bench_int8_store.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(args.out / "bench_int8_store.json", result, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
