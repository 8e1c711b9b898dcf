"""Depth crops -> augmented (N, 1, 88, 88, 88) grid on the GPU: Warp against torch, C++ + copy, and the floor.

Rows, for batches of 64 and 256 frames uploaded once as flat depth crops, and for the
float32, bfloat16 and uint8 grids (all measured side by side in one run). Frames: crops from the
synthetic generator (bench/frames.py generator_batch: fastv2c.synth, 64 distinct, tiled), or
with ``--workload blobs`` the MSRA-like blobs of fastv2c.testing.msra_like_batch (earlier results);
the workload and its pixel counts are printed and recorded in the JSON.

(d) floor        ``out.zero_()`` on the same output tensor: the grid write alone
(c) warp kernel  zero + the fused Warp kernel on device tensors (maps precomputed on the device)
(c) warp api     ``fastv2c.voxel.warp.voxelize_depth(..., check_values=False)``: host maps, checks, launch
    warp checked the same with ``check_values=True`` (host checks + the NaN flag read back: a sync)
(a) torch        the same arithmetic in torch ops: per-pixel frame ids, ``index_put_`` into the grid
(a) torch.compile  (a) through inductor (GPU only; ``--no-compile`` skips it)
(b) cpp e2e      C++ ``occupied_indices`` on the host CPUs + pinned host-to-device copy + GPU scatter
                 (the bench's ``index_put_``); ``cpp_e2e_compact`` the same with
                 ``fastv2c.voxel.compact.scatter_occupancy``, which also validates the indices on the host

Each is checked against the NumPy reference (voxel differences reported). Also one FastV2CNet
training step (forward, backward, Adam) per frame, when :mod:`fastv2c.nn.model` exists.

    python bench/bench_voxelize_gpu.py --out DIR                  # on the GPU machine
    python bench/bench_voxelize_gpu.py --quick --out /tmp/bvg     # smoke run on a CPU

Times: median over repetitions after warm-up; CUDA events where the work is on the GPU alone,
wall clock with synchronize where the host takes part.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fastv2c.voxel import reference  # noqa: E402
from fastv2c.voxel import warp as _warp  # noqa: E402
from fastv2c.spec import MSRA_INTRINSICS, VoxelGrid, affine_maps, augmentation_params, pack_affine  # noqa: E402
from fastv2c.files import write_json_atomic  # noqa: E402
from frames import add_workload_argument, make_workload, summary_line  # noqa: E402  (bench/frames.py)

DTYPES = {"float32": torch.float32, "bf16": torch.bfloat16, "uint8": torch.uint8}


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timeit(fn, device, reps: int, warmup: int, host: bool = False) -> float:
    """Median seconds per call of ``fn``; CUDA events unless ``host`` (then wall clock + sync)."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(reps):
        if device.type == "cuda" and not host:
            start, stop = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            stop.record()
            stop.synchronize()
            times.append(start.elapsed_time(stop) / 1e3)
        else:
            t0 = time.perf_counter()
            fn()
            sync(device)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


# ------------------------------------------------------------------------------ (a) torch only

def torch_voxelize(depth, offsets, boxes, affine, cam, grid: int, buf, one):
    """The spec in torch ops. ``buf`` is the flat grid plus one dump cell for pixels that land outside,
    so no boolean mask (which would sync for its size) is needed."""
    n = boxes.shape[0]
    p = depth.shape[0]
    sizes = offsets[1:] - offsets[:-1]
    frame = torch.repeat_interleave(torch.arange(n, device=depth.device), sizes, output_size=p)
    local = torch.arange(p, device=depth.device) - offsets[frame]
    left, top = boxes[frame, 0], boxes[frame, 1]
    width = (boxes[:, 2] - boxes[:, 0])[frame]
    row = torch.div(local, width, rounding_mode="floor")
    u = (local - row * width + left).to(torch.float32)
    v = (row + top).to(torch.float32)
    cx, cy, ifx, ify = cam
    x = ((u - cx) * ifx) * depth
    y = ((cy - v) * ify) * depth
    z = depth
    a = affine[frame]  # (P, 12)
    wx = torch.floor(((a[:, 0] * x + a[:, 1] * y) + a[:, 2] * z) + a[:, 3])
    wy = torch.floor(((a[:, 4] * x + a[:, 5] * y) + a[:, 6] * z) + a[:, 7])
    wz = torch.floor(((a[:, 8] * x + a[:, 9] * y) + a[:, 10] * z) + a[:, 11])
    inside = (depth > 0) & (wx >= 0) & (wx < grid) & (wy >= 0) & (wy < grid) & (wz >= 0) & (wz < grid)
    lin = ((frame * grid + wz.long()) * grid + wy.long()) * grid + wx.long()
    lin = torch.where(inside, lin, torch.full_like(lin, buf.numel() - 1))
    buf.zero_()
    buf.index_put_((lin,), one)
    return buf


# -------------------------------------------------------------------------- (b) C++ + copy + scatter

def scatter_compact(indices, index_offsets, out):
    """Compact per-frame linear indices -> dense grid on the GPU (index_put_ of ones)."""
    n = out.shape[0]
    cells = out[0].numel()
    frame = torch.repeat_interleave(torch.arange(n, device=out.device), index_offsets[1:] - index_offsets[:-1],
                                    output_size=indices.shape[0])
    out.zero_()
    out.view(-1).index_put_((frame * cells + indices.long(),), torch.ones((), dtype=out.dtype, device=out.device))
    return out


def compact_scatter():
    """fastv2c.voxel.compact.scatter_occupancy (it validates the indices on the host first), or None."""
    try:
        from fastv2c.voxel.compact import scatter_occupancy
    except ImportError:
        return None
    return scatter_occupancy


# --------------------------------------------------------------------------------------- main

def training_step_per_frame(device, batch: int, reps: int, warmup: int):
    try:
        from fastv2c.nn.model import FastV2CNet
    except ImportError as exc:
        return {"skipped": f"fastv2c.nn.model unavailable: {exc}"}
    torch.manual_seed(0)
    model = FastV2CNet(grid=88).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)
    x = (torch.rand((batch, 1, 88, 88, 88), device=device) < 0.02).float()
    y = torch.zeros((batch, model.joints, 3), device=device)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(model(x), y)
        loss.backward()
        opt.step()
    t = timeit(step, device, reps, warmup, host=True)
    return {"batch": batch, "step_s": t, "per_frame_s": t / batch}


def card(device) -> str:
    return torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or "cpu")


def run_batch(n: int, device, reps: int, warmup: int, compile_torch: bool, scatter, grid: VoxelGrid,
              workload: str = "generator") -> dict:
    g = grid.grid
    frames, summary = make_workload(workload, n, blob_seed=100 + n)
    aug = augmentation_params(0, 0, np.arange(n))
    cam = tuple(float(c) for c in MSRA_INTRINSICS.pixel_constants())
    depth = torch.from_numpy(frames.depth).to(device)
    offsets32 = torch.from_numpy(frames.offsets.astype(np.int32)).to(device)
    offsets64 = torch.from_numpy(frames.offsets).to(device)
    boxes32 = torch.from_numpy(frames.boxes.astype(np.int32)).to(device)
    boxes64 = torch.from_numpy(frames.boxes).to(device)
    affine = torch.from_numpy(pack_affine(*affine_maps(frames.refs, aug, grid))).to(device)
    expected = reference.voxelize_depth(frames.depth, frames.boxes, frames.offsets, frames.refs, aug, grid=grid)
    flag = torch.full((1,), 2**31 - 1, dtype=torch.int32, device=device)
    occupied = int(expected.sum())
    result = {"frames": n, "pixels": int(frames.depth.size), "occupied_voxels": occupied, "workload": summary,
              "rows": {}}
    hw = (int((frames.boxes[:, 3] - frames.boxes[:, 1]).max()), int((frames.boxes[:, 2] - frames.boxes[:, 0]).max()))
    padded = torch.zeros((n, *hw))
    for i in range(n):
        crop = torch.from_numpy(frames.crop(i))
        padded[i, :crop.shape[0], :crop.shape[1]] = crop
    padded = padded.to(device)

    def refpoints():
        return _warp.reference_points(depth, frames.boxes, frames.offsets, check_values=False)
    got = refpoints().cpu().numpy()
    err = float(np.abs(got - reference.reference_points(frames.depth, frames.boxes, frames.offsets)).max())
    t = timeit(refpoints, device, reps, warmup, host=True)
    result["reference_points"] = {"s": t, "per_frame_us": t / n * 1e6, "max_err_mm": err}

    def diff(out) -> int:
        return int((out.reshape(n, -1).float().cpu().numpy() != expected.reshape(n, -1)).sum())

    cpp = None
    try:
        from fastv2c.voxel import occupied_indices
        occupied_indices(frames.depth[:0], frames.boxes[:0], frames.offsets[:1], frames.refs[:0], aug[:0], grid=grid,
                         backend="cpp")
        cpp = occupied_indices
    except Exception as exc:  # the C++ core may not be built on this machine
        result["cpp_unavailable"] = repr(exc)

    for name, dtype in DTYPES.items():
        rows = result["rows"][name] = {}
        out = torch.empty((n, 1, g, g, g), dtype=dtype, device=device)
        one = torch.ones((), dtype=dtype, device=device)

        rows["floor_zero"] = {"s": timeit(out.zero_, device, reps, warmup)}

        def warp_kernel():
            _warp.launch_ragged(depth, offsets32, boxes32, affine, out, g, cam, flag)
            return out
        rows["warp_kernel"] = {"s": timeit(warp_kernel, device, reps, warmup), "diff": diff(warp_kernel())}

        def warp_padded():
            _warp.launch_padded(padded, boxes32, affine, out, g, cam, flag)
            return out
        rows["warp_padded"] = {"s": timeit(warp_padded, device, reps, warmup), "diff": diff(warp_padded())}

        def warp_api(check=False):
            return _warp.voxelize_depth(depth, frames.boxes, frames.offsets, frames.refs, aug, out, grid=grid,
                                        check_values=check)
        rows["warp_api"] = {"s": timeit(warp_api, device, reps, warmup, host=True), "diff": diff(warp_api())}
        rows["warp_checked"] = {"s": timeit(lambda: warp_api(True), device, reps, warmup, host=True)}

        buf = torch.empty(n * g ** 3 + 1, dtype=dtype, device=device)

        def torch_eager():
            return torch_voxelize(depth, offsets64, boxes64, affine, cam, g, buf, one)
        rows["torch"] = {"s": timeit(torch_eager, device, reps, warmup), "diff": diff(torch_eager()[:-1])}
        if compile_torch:
            try:
                compiled = torch.compile(torch_voxelize, dynamic=False)
                t0 = time.perf_counter()
                compiled(depth, offsets64, boxes64, affine, cam, g, buf, one)
                sync(device)
                first = time.perf_counter() - t0

                def torch_compiled():
                    return compiled(depth, offsets64, boxes64, affine, cam, g, buf, one)
                rows["torch_compile"] = {"s": timeit(torch_compiled, device, reps, warmup),
                                         "diff": diff(torch_compiled()[:-1]), "compile_s": first}
            except Exception as exc:
                rows["torch_compile"] = {"error": repr(exc)[:300]}

        if cpp is not None:
            pinned = device.type == "cuda"

            def cpp_host():
                return cpp(frames.depth, frames.boxes, frames.offsets, frames.refs, aug, grid=grid, backend="cpp")

            def cpp_e2e(scatter_fn=scatter_compact):
                idx, offs = cpp_host()
                idx_t, offs_t = torch.from_numpy(idx), torch.from_numpy(offs)
                if pinned:
                    idx_t, offs_t = idx_t.pin_memory(), offs_t.pin_memory()
                idx_d = idx_t.to(device, non_blocking=True)
                offs_d = offs_t.to(device, non_blocking=True)
                return scatter_fn(idx_d, offs_d, out)
            rows["cpp_e2e"] = {"s": timeit(cpp_e2e, device, reps, warmup, host=True), "diff": diff(cpp_e2e())}
            if scatter is not None:
                rows["cpp_e2e_compact"] = {"s": timeit(lambda: cpp_e2e(scatter), device, reps, warmup, host=True),
                                           "diff": diff(cpp_e2e(scatter))}
            rows["cpp_host_only"] = {"s": timeit(cpp_host, device, reps, warmup, host=True)}

        base = rows["warp_kernel"]["s"]
        for key, row in rows.items():
            if "s" in row:
                row["per_frame_us"] = row["s"] / n * 1e6
                row["vs_warp_kernel"] = row["s"] / base
        rows["warp_kernel"]["vs_floor"] = base / rows["floor_zero"]["s"]
        del out, buf
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="folder for bench_voxelize_gpu.json")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--train-batch", type=int, default=32)
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile row")
    ap.add_argument("--quick", action="store_true", help="tiny smoke run (batch 4, 2 reps)")
    add_workload_argument(ap)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if args.quick:
        args.batches, args.reps, args.warmup, args.train_batch = [4], 2, 1, 1
    compile_torch = device.type == "cuda" and not args.no_compile
    grid = VoxelGrid()

    t0 = time.perf_counter()
    _warp.kernels()
    depth0 = torch.full((4,), 300.0, device=device)
    _warp.voxelize_depth(depth0, [[0, 0, 2, 2]], [0, 4], [[0.0, 0.0, 300.0]], grid=grid)  # compile or load
    sync(device)
    first_call = time.perf_counter() - t0

    import warp as wp
    scatter = compact_scatter()
    scatter_name = ("bench index_put_ scatter (cpp_e2e); fastv2c.voxel.compact.scatter_occupancy (cpp_e2e_compact)"
                    if scatter else "bench index_put_ scatter only (fastv2c.voxel.compact missing)")
    report = {
        "device": str(device), "card": card(device), "torch": torch.__version__, "cuda": torch.version.cuda,
        "warp": wp.__version__, "python": platform.python_version(), "cpu_count": os.cpu_count(),
        "first_warp_call_s": first_call, "warp_cache": str(_warp.cache_dir()), "scatter": scatter_name,
        "reps": args.reps, "warmup": args.warmup, "workload": args.workload, "batches": {},
    }
    print(f"{report['card']} | torch {torch.__version__} cuda {torch.version.cuda} | warp {wp.__version__} | "
          f"first Warp call {first_call:.2f} s | scatter: {scatter_name} | workload {args.workload}")
    for n in args.batches:
        res = report["batches"][str(n)] = run_batch(n, device, args.reps, args.warmup, compile_torch, scatter, grid,
                                                    args.workload)
        print(f"\nbatch {n}: {summary_line(res['workload'])}")
        for dname, rows in res["rows"].items():
            print(f"\nbatch {n}, {dname} grid ({res['occupied_voxels']} occupied voxels)")
            print(f"  {'row':<15}{'ms':>10}{'us/frame':>11}{'x warp':>9}{'diff':>8}")
            for key, row in rows.items():
                if "s" not in row:
                    print(f"  {key:<15} {row}")
                    continue
                print(f"  {key:<15}{row['s'] * 1e3:>10.3f}{row['per_frame_us']:>11.2f}{row['vs_warp_kernel']:>9.2f}"
                      f"{row.get('diff', ''):>8}")
            print(f"  warp kernel / floor = {rows['warp_kernel']['vs_floor']:.2f}")
        rp = res["reference_points"]
        print(f"  reference points (warp): {rp['s'] * 1e3:.3f} ms, max error {rp['max_err_mm']:.2e} mm")
    train = report["training_step"] = training_step_per_frame(device, args.train_batch, max(3, args.reps // 5),
                                                              args.warmup)
    if "per_frame_s" in train:
        big = report["batches"][str(args.batches[-1])]["rows"]["float32"]["warp_kernel"]["per_frame_us"] / 1e6
        train["voxelize_over_step"] = big / train["per_frame_s"]
        print(f"\ntraining step: {train['per_frame_s'] * 1e3:.3f} ms/frame (batch {train['batch']}); "
              f"Warp float32 voxelization / step = {train['voxelize_over_step']:.2e}")
    else:
        print(f"\ntraining step: {train}")
    out_dir = Path(args.out)
    write_json_atomic(out_dir / "bench_voxelize_gpu.json", report, sort_keys=False)
    print(f"\nwrote {out_dir / 'bench_voxelize_gpu.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
