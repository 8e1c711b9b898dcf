"""CPU voxelization, per frame, side by side in one run, into uint8 88^3 grids.

    (a) the V2V-PoseNet way in NumPy: full 320x240 image -> points -> chain of steps -> floor -> assign
    (b) the best vectorised NumPy we could write: the whole batch in a handful of array ops
    (c) numba, the same fused loop as ours (@njit, warmed up first)
    (d) our C++ fused path through the public function, 1 thread and all threads
        (and the bare native call, without the Python argument checks); on all threads also
        ``fastv2c.voxelize_depth`` with the arrays and with the CropBatch (built once, outside the timing)
    (e) the floor: out.fill(0) on the same out buffer, and on all threads (_core.zero_fill: each
        thread memsets an equal slice of out, through the same pool as (d)), the floor of (d)'s all-thread row

Frames come from the synthetic generator (bench/frames.py generator_batch: fastv2c.synth crops,
64 distinct, tiled) or, with ``--workload blobs``, from fastv2c.testing.msra_like_batch (the lumpy
ellipses of earlier results). Batches of 64 (out = 43 MB, memory bound) and 8 (in cache). Every
method's grid is checked against the NumPy reference first. The workload and its pixel counts are
printed with each batch and recorded in the JSON.

    .venv/bin/python bench/bench_voxelize_cpu.py [--quick] [--workload generator|blobs] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

import fastv2c
from fastv2c.voxel import _core
from fastv2c.voxel import cpp as _cpp
from fastv2c.voxel import reference
from fastv2c.checks import check_threads
from fastv2c.voxel.compact import compact_nbytes
from fastv2c.spec import (DEFAULT_GRID, MSRA_INTRINSICS, affine_maps, augmentation_params, pack_affine)
from fastv2c.files import write_json_atomic
from frames import add_workload_argument, make_workload, summary_line

G, C, M = DEFAULT_GRID.grid, DEFAULT_GRID.cube_mm, DEFAULT_GRID.margin
INTR = MSRA_INTRINSICS


# ---- (a) the V2V-PoseNet way: a full image, one step at a time ----------------------------------

def full_images(batch):
    """Each crop pasted into a zero 320x240 image, as V2V-PoseNet's loader sees a frame."""
    images = np.zeros((batch.n, INTR.height, INTR.width), np.float32)
    for i in range(batch.n):
        l, t, r, b = batch.boxes[i]
        images[i, t:b, l:r] = batch.crop(i)
    return images


def v2v_numpy(images, refs, aug, out):
    rows, cols = np.mgrid[0:INTR.height, 0:INTR.width]
    flat = out.reshape(out.shape[0], -1)
    q = (G + 2 * M) / 2
    for i in range(images.shape[0]):
        d = images[i]
        keep = d > 0
        z = d[keep]
        x = (cols[keep] - INTR.cx) * z / INTR.fx
        y = (INTR.cy - rows[keep]) * z / INTR.fy
        p = np.stack([x, y, z], axis=1)
        c = (p - refs[i]) / (C / 2)
        v = (c + 1) * G / 2 + M
        s, th = aug[i, 0], aug[i, 1]
        rot = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        v = (s * (v - q)) @ rot.T + q
        w = np.floor(v + aug[i, 2:5] - M).astype(np.int64)
        ok = np.all((w >= 0) & (w < G), axis=1)
        w = w[ok]
        grid = np.zeros((G, G, G), np.uint8)
        grid[w[:, 2], w[:, 1], w[:, 0]] = 1
        flat[i] = grid.reshape(-1)
    return out


# ---- (b) the best NumPy we found: per frame, float32 in the spec's order, in-place ops ------------

def numpy_vectorised(batch, A, b, out):
    """Per-frame nonzero + in-place float32 math (faster than one whole-batch pass, whose int
    division to recover (row, col) costs more than the per-frame call overhead)."""
    cx, cy, ifx, ify = INTR.pixel_constants()
    flat = out.reshape(batch.n, -1)
    flat.fill(0)
    gf = np.float32(G)
    for i in range(batch.n):
        left, top, right, bottom = batch.boxes[i]
        crop = batch.depth[batch.offsets[i]:batch.offsets[i + 1]].reshape(bottom - top, right - left)
        rows, cols = np.nonzero(crop)
        z = crop[rows, cols]
        colx = (np.arange(left, right, dtype=np.float32) - cx) * ifx   # per column, as the kernels
        rowy = (cy - np.arange(top, bottom, dtype=np.float32)) * ify   # per row
        x = colx[cols] * z
        y = rowy[rows] * z
        a, t = A[i], b[i]
        w0 = a[0, 0] * x; w0 += a[0, 1] * y; w0 += a[0, 2] * z; w0 += t[0]
        w1 = a[1, 0] * x; w1 += a[1, 1] * y; w1 += a[1, 2] * z; w1 += t[1]
        w2 = a[2, 0] * x; w2 += a[2, 1] * y; w2 += a[2, 2] * z; w2 += t[2]
        ok = (w0 >= 0) & (w0 < gf) & (w1 >= 0) & (w1 < gf) & (w2 >= 0) & (w2 < gf)
        idx = (w2[ok].astype(np.int32) * G + w1[ok].astype(np.int32)) * G + w0[ok].astype(np.int32)
        flat[i, idx] = 1
    return out


# ---- (c) numba: the same fused loop as the C++ core -----------------------------------------------

def make_numba():
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(cache=False, nogil=True)
    def kernel(depth, boxes, offsets, affine, g, cx, cy, ifx, ify, out):
        n = boxes.shape[0]
        gf = np.float32(g)
        zero = np.float32(0.0)
        for i in range(n):
            frame = out[i]
            frame[:] = 0
            left, top, right, bottom = boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3]
            w = right - left
            m = affine[i]
            base = offsets[i]
            for r in range(bottom - top):
                rowy = (cy - np.float32(top + r)) * ify
                for c in range(w):
                    d = np.float32(depth[base + r * w + c])
                    if d > zero:
                        x = ((np.float32(left + c) - cx) * ifx) * d
                        y = rowy * d
                        w0 = ((m[0] * x + m[1] * y) + m[2] * d) + m[3]
                        w1 = ((m[4] * x + m[5] * y) + m[6] * d) + m[7]
                        w2 = ((m[8] * x + m[9] * y) + m[10] * d) + m[11]
                        if w0 >= zero and w0 < gf and w1 >= zero and w1 < gf and w2 >= zero and w2 < gf:
                            frame[(int(w2) * g + int(w1)) * g + int(w0)] = 1
        return out

    return kernel


# ---- harness --------------------------------------------------------------------------------------

def time_methods(methods, reps):
    """Round-robin over methods, `reps` rounds, each run twice and timed the second time: (median, min) seconds.

    The min is the better estimate on a machine others are loading; both are reported."""
    times = {name: [] for name in methods}
    for _ in range(reps):
        for name, fn in methods.items():
            fn()  # untimed: each method is timed in its own steady state, not after another's cache traffic
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return ({name: float(np.median(ts)) for name, ts in times.items()},
            {name: float(np.min(ts)) for name, ts in times.items()})


def run_case(n, reps, numba_kernel, threads_all, workload="generator"):
    batch, summary = make_workload(workload, n, blob_seed=2024)
    aug = augmentation_params(0, 0, np.arange(n))
    A, b = affine_maps(batch.refs, aug, DEFAULT_GRID)
    packed = pack_affine(A, b)
    camera = tuple(float(c) for c in INTR.pixel_constants())
    images = full_images(batch)
    out = np.zeros((n, 1, G, G, G), np.uint8)
    want = reference.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug)
    cx, cy, ifx, ify = INTR.pixel_constants()

    methods = {
        "a_v2v_numpy": lambda: v2v_numpy(images, batch.refs, aug, out),
        "b_numpy_vectorised": lambda: numpy_vectorised(batch, A, b, out),
        "d_cpp_1t": lambda: _cpp.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, out, threads=1),
        "d_cpp_all": lambda: _cpp.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, out,
                                                 threads=threads_all),
        "d_api_arrays_all": lambda: fastv2c.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug,
                                                           out, threads=threads_all),
        "d_api_batch_all": lambda: fastv2c.voxelize_depth(batch, batch.refs, aug, out, threads=threads_all),
        "d_cpp_core_1t": lambda: _core.voxelize(batch.depth, batch.boxes, batch.offsets, packed, out, G, camera, 1),
        "d_cpp_core_all": lambda: _core.voxelize(batch.depth, batch.boxes, batch.offsets, packed, out, G, camera,
                                                 threads_all),
        "e_fill_floor": lambda: out.fill(0),
        "e_fill_floor_all": lambda: _core.zero_fill(out, threads_all),
    }
    try:  # Warp's CPU device (one thread): the CI back end of the GPU kernels
        from fastv2c.voxel import warp as _warp
        _warp.kernels()
        methods["f_warp_cpu"] = lambda: _warp.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs,
                                                             aug, out=out)
    except ImportError:
        pass
    if numba_kernel is not None:
        flat_out = out.reshape(n, -1)
        methods["c_numba"] = lambda: numba_kernel(batch.depth, batch.boxes, batch.offsets, packed, G, cx, cy, ifx, ify,
                                                  flat_out)
    # Correctness first (also warms numba up). V2V's float64 chain is not the spec's float32 order:
    # report its disagreement instead of asserting equality.
    exact = {}
    for name, fn in methods.items():
        fn()
        if name.startswith("e_fill_floor"):
            continue
        exact[name] = int(np.count_nonzero(out != want))
    for name, diff in exact.items():
        if name != "a_v2v_numpy" and diff:
            raise AssertionError(f"{name} differs from the reference in {diff} voxels")

    median, best = time_methods(methods, reps)
    per_frame = lambda d: {k: v / n * 1e6 for k, v in d.items()}  # noqa: E731
    idx, off = _cpp.occupied_indices(batch.depth, batch.boxes, batch.offsets, batch.refs, aug)
    return per_frame(median), per_frame(best), exact, compact_nbytes(idx, off), summary


def ratios(t):
    r = {
        "cpp_1t_over_floor": t["d_cpp_1t"] / t["e_fill_floor"],
        "cpp_core_1t_over_floor": t["d_cpp_core_1t"] / t["e_fill_floor"],
        "v2v_over_cpp_1t": t["a_v2v_numpy"] / t["d_cpp_1t"],
        "numpy_vec_over_cpp_1t": t["b_numpy_vectorised"] / t["d_cpp_1t"],
        "cpp_1t_over_all": t["d_cpp_1t"] / t["d_cpp_all"],
        "cpp_core_1t_over_all": t["d_cpp_core_1t"] / t["d_cpp_core_all"],
        "cpp_all_over_floor_all": t["d_cpp_all"] / t["e_fill_floor_all"],
        "cpp_core_all_over_floor_all": t["d_cpp_core_all"] / t["e_fill_floor_all"],
    }
    if "f_warp_cpu" in t:
        r["warp_cpu_over_cpp_1t"] = t["f_warp_cpu"] / t["d_cpp_1t"]
    if "c_numba" in t:
        r["numba_over_cpp_1t"] = t["c_numba"] / t["d_cpp_1t"]
        r["numba_over_cpp_core_1t"] = t["c_numba"] / t["d_cpp_core_1t"]
    return r


def cpu_model() -> str:
    """The CPU's "model name" from /proc/cpuinfo (Linux), else platform.processor(): results are per CPU model."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def targets(cases: dict) -> dict:
    """The CPU voxelizer's targets, from the medians of this run: each (value, bound, met)."""
    r64, r8 = cases["batch64"]["ratios_median"], cases["batch8"]["ratios_median"]
    t8 = cases["batch8"]["us_per_frame_median"]
    rows = {"one thread / out.fill(0), batch 64": (r64["cpp_1t_over_floor"], 1.5, "<="),
            "all threads / all-thread fill floor, batch 64": (r64["cpp_all_over_floor_all"], 1.3, "<="),
            "one thread / all threads (speed-up), batch 8": (r8["cpp_1t_over_all"], 1.8, ">="),
            "public call, all threads, batch 8 (us/frame)": (t8["d_cpp_all"], 45.0, "<=")}
    return {k: {"value": v, "bound": f"{op} {b}", "met": bool(v <= b if op == "<=" else v >= b)}
            for k, (v, b, op) in rows.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    parser.add_argument("--out", type=Path, default=None, help="directory for bench_voxelize_cpu.json")
    add_workload_argument(parser)
    args = parser.parse_args(argv)
    reps = 3 if args.quick else 15
    threads_all = check_threads(None)
    kernel = make_numba()
    results = {"machine": {"cpu": platform.processor() or platform.machine(), "cpu_model": cpu_model(),
                           "threads_all": threads_all, "loadavg": os.getloadavg()},
               "workload": args.workload, "cases": {}}
    for n in (64, 8):
        t, tmin, exact, nbytes, summary = run_case(n, reps if n == 64 else reps * 4, kernel, threads_all,
                                                   args.workload)
        r, rmin = ratios(t), ratios(tmin)
        results["cases"][f"batch{n}"] = {"us_per_frame_median": t, "us_per_frame_min": tmin, "ratios_median": r,
                                         "ratios_min": rmin, "voxels_differing_from_reference": exact,
                                         "compact_bytes_per_frame": nbytes, "dense_bytes_per_frame": G ** 3,
                                         "workload": summary}
        print(f"\nbatch {n}  (us per frame: median, min; threads_all = {threads_all})")
        print(f"  {summary_line(summary)}")
        for k in sorted(t):
            print(f"  {k:22s} {t[k]:10.1f} {tmin[k]:10.1f}")
        for k in r:
            print(f"  {k:26s} {r[k]:8.2f}x {rmin[k]:8.2f}x")
        print(f"  compact bytes/frame      {nbytes:10.0f}  (dense {G ** 3})")
        print(f"  V2V float64 chain: {exact['a_v2v_numpy']} voxels differ from the float32 spec")
    results["targets"] = targets(results["cases"])
    print(f"\n{results['machine']['cpu_model']}: targets (medians)")
    for k, v in results["targets"].items():
        print(f"  {k:48s} {v['value']:8.2f}  {v['bound']:8s} {'met' if v['met'] else 'NOT met'}")
    results["machine"]["loadavg_end"] = os.getloadavg()
    if args.out is not None:
        write_json_atomic(args.out / "bench_voxelize_cpu.json", results, sort_keys=False)
    return results


if __name__ == "__main__":
    main()
