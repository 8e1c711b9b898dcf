"""Training-step throughput: the real data path against the same step fed a pre-made input.

Rows, all in one run on one device, each the ``--fast`` training step (Adam, MSE, bf16 autocast and
channels_last_3d on CUDA) of :class:`fastv2c.train.trainer.Trainer`:

* ``pipeline``: store -> loader workers (gather compact depth crops, augmentation rows, targets;
  pinned memory) -> non-blocking copy -> voxelization with augmentation on the device (Warp on
  CUDA) -> model -> optimizer: ``fastv2c train --fast`` without compile and the gather block.
* ``cpu_voxels``: the same, but dense grids made by the C++ voxelizer in the loader workers and
  copied to the device (the data path without GPU voxelization).
* ``premade``: the same step fed an input grid and targets already on the device (the ceiling).
* ``premade_fp32``: ``premade`` in fp32 without channels_last (the paper's precision).
* ``premade_cpu_bf16``, ``premade_cpu_bf16_gather_block`` (a CPU with bf16 instructions only): bf16
  autocast + channels_last, without and with the gather block (what ``--fast`` runs on such a CPU).
* ``premade_gather_block``: the first block on the tiles near the hand (``FastV2CNet(gather_block=True)``);
  with ``--compiled`` the ``premade_compiled*`` rows, and ``pipeline_compiled`` /
  ``pipeline_compiled_gather_block``, the real data path into the compiled step;
  ``*_autotune``: the same with ``cudnn.benchmark``; ``*_matmul``: the gather block's conv1 as a
  matmul (``TrainConfig(gather_first="matmul")``); ``*_gather_fixed*``: the block on a fixed tile
  capacity, traced with the network (``--gather-tiles fixed``), sized from the loader's tile counts
  (``*_sync``: counted on the device, one host sync a step; ``*_graphs``: the forward and backward
  replayed from CUDA graphs, ``--compile-mode reduce-overhead``; ``*_front``: the first residual block
  and its pool on their tiles too, ``--gather-front``). ``fastv2c train --fast`` on a GPU runs
  ``pipeline_compiled_gather_fixed_matmul``.

``pipeline / premade`` is the ratio that says how much the data path costs. Also eager fp32
inference per frame at batch 1, 4, 64, 256 with the input on the device.

    python bench/bench_train.py --out DIR                   # GPU machine (makes a synthetic store first)
    python bench/bench_train.py --quick --out /tmp/bt       # smoke run on this CPU (grid 16)
    python bench/bench_train.py --out DIR --rows premade_compiled_gather_block   # named rows only,
                                                            # into DIR/bench_train_rows.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fastv2c.checks import usable_cores  # noqa: E402
from fastv2c.store import FrameStore, make_loader  # noqa: E402
from fastv2c.nn.model import FastV2CNet  # noqa: E402
from fastv2c.runtime.predictor import cpu_has_bf16, cudnn_autotune  # noqa: E402
from fastv2c.train.config import TrainConfig, fast_profile  # noqa: E402
from fastv2c.train.distributed import DistInfo  # noqa: E402
from fastv2c.train.trainer import Trainer, open_data  # noqa: E402


def peak_memory_mb(device: torch.device, reset: bool = False) -> float | None:
    """The device's peak allocated memory (MiB) since the last reset (``None`` off CUDA)."""
    if device.type != "cuda":
        return None
    peak = torch.cuda.max_memory_allocated(device) / 2 ** 20
    if reset:
        torch.cuda.reset_peak_memory_stats(device)
    return peak


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def make_store(work: Path, frames_per_sequence: int, workers: int) -> Path:
    """A synthetic store under ``work`` (reused when it is already there)."""
    from fastv2c.store import preprocess
    from fastv2c.synth import SynthOptions, generate
    store = work / f"store_f{frames_per_sequence}"
    if (store / "manifest.json").is_file():
        return store
    print(f"making a synthetic store ({153 * frames_per_sequence} frames) in {work} ...", flush=True)
    generate(work / f"msra_f{frames_per_sequence}", SynthOptions(seed=0, frames_per_sequence=frames_per_sequence),
             workers=workers, progress=False)
    return Path(preprocess(work / f"msra_f{frames_per_sequence}", store, workers=workers, progress=False))


def trainer_for(args, store: FrameStore, out: Path, voxelize: str, amp: str, channels_last: bool,
                compile: bool = False, gather_block: bool = False, first: str = "conv",
                gather_tiles: str = "listed", compile_mode: str = "default", gather_front: bool = False,
                batch: int | None = None) -> Trainer:
    device = torch.device(args.device)
    settings = fast_profile(1, batch or args.batch, device=args.device, grid=args.grid)
    settings.update(amp=amp, channels_last=channels_last, voxelize=voxelize, num_workers=args.workers,
                    pin_memory=device.type == "cuda", warmup_steps=0, compile=compile, gather_block=gather_block,
                    gather_tiles=gather_tiles, gather_first=first, compile_mode=compile_mode, gather_front=gather_front)
    cfg = TrainConfig(store=str(store.path), test_subject=0, out=str(out), grid=args.grid, device=args.device,
                      progress=False, eval_frames=0, verify=False, **settings)
    # The batches `fastv2c train` makes (loader grids as uint8: float32 ones cost the loader twins half their rate).
    _, batches, _, _ = open_data(cfg, DistInfo(rank=0, world_size=1, local_rank=0, device=device))
    return Trainer(cfg, batches, None, intrinsics=store.intrinsics, cube_mm=store.cube_mm, make_loader=make_loader)


def time_loader_steps(trainer: Trainer, warmup: int, steps: int) -> dict:
    """Frames/s of ``steps`` training steps fed by the trainer's own loader, after ``warmup`` steps
    (at least two per loader worker: until every worker has started and delivered, the step waits on
    the loader's start-up, not on its steady rate)."""
    device = trainer.device
    batches = trainer.train_batches
    warmup = max(warmup, 2 * trainer.cfg.num_workers)
    need = warmup + steps
    if len(batches) < need:
        raise SystemExit(f"the store gives {len(batches)} batches of {trainer.cfg.batch_size}, need {need}; "
                         "use a larger --frames-per-sequence or fewer --steps")
    batches.set_epoch(0)
    loader = make_loader(batches, trainer.cfg.num_workers, trainer.cfg.pin_memory)
    it = iter(loader)
    frames = 0
    for k in range(need):
        if k == warmup:
            sync(device)
            peak_memory_mb(device, reset=True)
            t0 = time.perf_counter()
        batch = next(it)
        loss, _ = trainer.train_step(batch)
        if k >= warmup:
            frames += int(batch["target"].shape[0])
    float(loss)  # waits for the last step
    sync(device)
    dt = time.perf_counter() - t0
    del it, loader
    return {"frames_per_s": frames / dt, "ms_per_step": 1e3 * dt / steps, "steps": steps, "loss": float(loss),
            "peak_memory_mb": peak_memory_mb(device)}


def time_premade_steps(trainer: Trainer, warmup: int, steps: int, profile: Path | None = None,
                       count_on_device: bool = False) -> dict:
    """The same step with the voxel grid and targets already on the device (several sets, rotated),
    and the loader's tile counts when its batches carry them (``count_on_device``: left out, so a
    fixed-capacity block counts its tiles on the device, one host sync a step).

    With ``profile`` (a file name), a few more steps run under ``torch.profiler`` after the timed ones and
    the kernel table (by self device time) and the step's named ranges are written there."""
    device = trainer.device
    batches = trainer.train_batches
    batches.set_epoch(0)
    sets = []
    for k, batch in zip(range(4), batches):
        x = trainer.inputs(batch).detach().clone()
        counts = {} if count_on_device else {k: batch[k] for k in ("near_tiles", "near_front_tiles") if k in batch}
        sets.append({"voxels": x, "target": batch["target"].to(device), **counts})
    voxelizer, trainer.voxelizer = trainer.voxelizer, None
    try:
        for k in range(warmup + steps):
            if k == warmup:
                sync(device)
                peak_memory_mb(device, reset=True)
                t0 = time.perf_counter()
            loss, _ = trainer.train_step(sets[k % len(sets)])
        float(loss)
        sync(device)
        dt = time.perf_counter() - t0
        peak = peak_memory_mb(device)
        if profile is not None:
            profile_steps(trainer, sets, profile)
    finally:
        trainer.voxelizer = voxelizer
    frames = steps * int(sets[0]["target"].shape[0])
    return {"frames_per_s": frames / dt, "ms_per_step": 1e3 * dt / steps, "steps": steps, "loss": float(loss),
            "peak_memory_mb": peak}


def profile_steps(trainer: Trainer, sets: list, path: Path, steps: int = 6) -> None:
    """``steps`` training steps under torch.profiler: the table of kernels and ranges, per step."""
    from torch.profiler import ProfilerActivity, profile
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if trainer.device.type == "cuda" else [])
    sync(trainer.device)
    with profile(activities=activities) as prof:
        for k in range(steps):
            loss, _ = trainer.train_step(sets[k % len(sets)])
        float(loss)
        sync(trainer.device)
    key = "self_cuda_time_total" if trainer.device.type == "cuda" else "self_cpu_time_total"
    table = prof.key_averages().table(sort_by=key, row_limit=45, max_name_column_width=90)
    ranges = [e for e in prof.key_averages() if e.key.startswith("fastv2c.")]
    lines = [f"{steps} steps; per step: " + ", ".join(
        f"{e.key} cpu {e.cpu_time_total / steps / 1e3:.2f} ms device {getattr(e, 'device_time_total', 0) / steps / 1e3:.2f} ms"
        for e in ranges)]
    path.write_text("\n".join(lines) + "\n\n" + table + "\n")
    print(lines[0], flush=True)


@torch.no_grad()
def time_inference(grid: int, device: torch.device, batch_sizes, repeats: int) -> list[dict]:
    """Eager fp32 forward time per frame with the input on the device."""
    torch.manual_seed(0)
    model = FastV2CNet(grid).to(device).eval()
    rows = []
    for b in batch_sizes:
        x = (torch.rand(b, 1, grid, grid, grid, device=device) > 0.97).float()
        try:
            for _ in range(2):
                model(x)
            sync(device)
            t0 = time.perf_counter()
            for _ in range(repeats):
                model(x)
            sync(device)
        except torch.OutOfMemoryError:
            rows.append({"batch": b, "error": "out of memory"})
            continue
        dt = (time.perf_counter() - t0) / repeats
        rows.append({"batch": b, "ms_per_frame": 1e3 * dt / b, "frames_per_s": b / dt})
        del x
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="folder for bench_train.json")
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke run (grid 16, batch 4, few steps)")
    p.add_argument("--store", default=None, help="existing store (default: make a synthetic one under --work)")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "fastv2c_bench_train"))
    p.add_argument("--frames-per-sequence", type=int, default=None, help="synthetic store size (153 x this)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--grid", type=int, default=None)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--workers", type=int, default=None, help="loader worker processes")
    p.add_argument("--no-inference", action="store_true")
    p.add_argument("--compiled", action="store_true", help="also time the step with --compile (torch.compile)")
    p.add_argument("--voxelize", choices=("step", "loader", "compact"), default="step",
                   help="the pre-made rows' data path: voxels in the step (Warp on CUDA), C++ voxels in the "
                        "loader workers (what `fastv2c train --voxelize loader` runs) or their occupied voxels "
                        "listed there and set in a grid on the device (`--voxelize compact`)")
    p.add_argument("--profile", action="store_true",
                   help="after each pre-made row, profile a few steps into DIR/profile_<row>.txt")
    p.add_argument("--rows", default=None,
                   help="comma-separated pre-made row names to run (e.g. premade_compiled_gather_block); the "
                        "compiled rows time their real-data-path twin too; default: all")
    args = p.parse_args(argv)
    q = args.quick
    args.grid = args.grid or (16 if q else 88)
    args.batch = args.batch or (4 if q else 64)
    args.steps = args.steps or (6 if q else 30)
    args.warmup = args.warmup if args.warmup is not None else (2 if q else 5)
    args.workers = args.workers if args.workers is not None else (1 if q else min(8, max(1, usable_cores() - 2)))
    fps = args.frames_per_sequence or (1 if q else 20)
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(max(1, min(torch.get_num_threads(), 2 if q else torch.get_num_threads())))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    store_path = Path(args.store) if args.store else make_store(work, fps, max(1, args.workers))
    store = FrameStore.open(store_path)

    on_cuda = device.type == "cuda"
    amp = "bf16" if on_cuda else "none"
    card = torch.cuda.get_device_name(device) if on_cuda else (platform.processor() or "cpu")
    print(f"device {device} ({card}), grid {args.grid}, batch {args.batch}, {args.steps} timed steps after "
          f"{args.warmup}, {args.workers} loader workers, store {store_path} ({len(store)} frames)", flush=True)
    rows = {}
    runs = tempfile.mkdtemp(prefix="bench_train_", dir=work)
    only = set(args.rows.split(",")) if args.rows else None
    known = {"premade_fp32", "premade_gather_block", "premade_compiled", "premade_compiled_gather_block",
             "premade_compiled_gather_block_autotune", "premade_compiled_gather_block_matmul",
             "premade_compiled_gather_fixed", "premade_compiled_gather_fixed_matmul",
             "premade_compiled_gather_fixed_matmul_sync", "premade_compiled_gather_fixed_matmul_graphs",
             "premade_compiled_gather_fixed_matmul_front", "premade_compiled_gather_fixed_matmul_b2x",
             "premade_cpu_bf16", "premade_cpu_bf16_gather_block"}
    if only and only - known:
        p.error(f"--rows: unknown row(s) {sorted(only - known)}; choose from {sorted(known)}")
    if only and any(r.startswith("premade_cpu_bf16") for r in only) and (
            torch.device(args.device).type != "cpu" or not cpu_has_bf16()):
        p.error("--rows: the premade_cpu_bf16 rows run only on a CPU with bf16 instructions")
    if only and any("compiled" in r for r in only):
        args.compiled = True
    def show(name: str) -> None:
        r = rows[name]
        print(f"  {name:13s} " + (f"FAILED: {r['error']}" if "error" in r else
                                  f"{r['frames_per_s']:9.1f} frames/s  {r['ms_per_step']:8.1f} ms/step"), flush=True)

    specs = [] if only else [("pipeline", "step", amp, on_cuda), ("cpu_voxels", "loader", amp, on_cuda)]
    for name, vox, a, cl in specs:
        trainer = trainer_for(args, store, Path(runs) / name, vox, a, cl)
        rows[name] = time_loader_steps(trainer, args.warmup, args.steps)
        rows[name]["voxelizer"] = trainer.voxelizer.backend if trainer.voxelizer else "cpp (loader workers)"
        show(name)
        if name == "pipeline":
            rows["premade"] = time_premade_steps(trainer, args.warmup, args.steps)
            show("premade")
        del trainer

    def save(ratios: dict | None = None, inference: list | None = None) -> None:
        """The JSON so far (after every row: a run cut short at its time limit keeps what it measured)."""
        result = {"bench": "train", "device": str(device), "card": card, "torch": torch.__version__,
                  "cpu_threads": torch.get_num_threads(), "grid": args.grid, "batch": args.batch, "steps": args.steps,
                  "warmup": args.warmup, "loader_workers": args.workers, "store": str(store_path), "frames": len(store),
                  "amp": amp, "channels_last": on_cuda, "rows": rows, "ratios": ratios or {},
                  "inference_fp32_eager": inference or [], "quick": q, "time": time.time()}
        path = out / ("bench_train_rows.json" if only else "bench_train.json")  # a partial run never
        tmp = path.with_suffix(".json.tmp")                                      # replaces the full one
        tmp.write_text(json.dumps(result, indent=2))
        os.replace(tmp, path)

    def premade_row(name: str, folder: str, amp_mode: str, channels_last: bool, warmup: int,
                    autotune: bool = False, **options) -> None:
        """One pre-made-input row; a failing variant is recorded, not fatal (the others' rows stay).
        ``autotune``: the row runs with ``cudnn.benchmark`` (cuDNN times its algorithms per shape)."""
        if only and name not in only:
            return
        with cudnn_autotune(autotune):
            timed_row(name, folder, amp_mode, channels_last, warmup, **options)

    def timed_row(name: str, folder: str, amp_mode: str, channels_last: bool, warmup: int,
                  count_on_device: bool = False, **options) -> None:
        twin = "pipeline" + name[len("premade"):]  # the same step fed by the real data path
        t0 = time.perf_counter()
        try:
            trainer = trainer_for(args, store, Path(runs) / folder, args.voxelize, amp_mode, channels_last, **options)
            rows[name] = time_premade_steps(trainer, warmup, args.steps,
                                            out / f"profile_{name}.txt" if args.profile else None, count_on_device)
            rows[name].update(amp=amp_mode, channels_last=channels_last)  # rows may differ from the header's
            if options.get("compile"):
                rows[name]["wall_s_incl_compile"] = time.perf_counter() - t0
            if options.get("compile") and not count_on_device:  # (the loader would bring its counts)
                # The real data path into the compiled step (what `fastv2c train --fast` runs on a GPU,
                # with or without --gather-block).
                rows[twin] = time_loader_steps(trainer, args.warmup, args.steps)
            del trainer
        except Exception as exc:
            rows[name] = dict(error=f"{type(exc).__name__}: {exc}")
        show(name)
        if twin in rows:
            show(twin)
        save()

    premade_row("premade_fp32", "fp32", "none", False, args.warmup)
    # The whole first block on the tiles near the hand (fastv2c.nn.gather).
    premade_row("premade_gather_block", "gather_block", amp, on_cuda, args.warmup, gather_block=True)
    if not on_cuda and cpu_has_bf16():  # bf16 autocast + channels_last on a CPU with bf16 instructions
        premade_row("premade_cpu_bf16", "cpu_bf16", "bf16", True, args.warmup)
        premade_row("premade_cpu_bf16_gather_block", "cpu_bf16_gather", "bf16", True, args.warmup, gather_block=True)
    if args.compiled:  # the fast step through torch.compile (warm-up steps include the compile)
        warm = max(args.warmup, 3)
        premade_row("premade_compiled", "compiled", amp, on_cuda, warm, compile=True)
        premade_row("premade_compiled_gather_block", "compiled_gather", amp, on_cuda, warm, compile=True,
                    gather_block=True)
        premade_row("premade_compiled_gather_block_autotune", "compiled_gather_autotune", amp, on_cuda, warm,
                    autotune=True, compile=True, gather_block=True)
        premade_row("premade_compiled_gather_block_matmul", "compiled_gather_matmul", amp, on_cuda, warm,
                    compile=True, gather_block=True, first="matmul")
        # The block on a fixed tile capacity, compiled with the network (one small host sync a step).
        premade_row("premade_compiled_gather_fixed", "compiled_gather_fixed", amp, on_cuda, warm,
                    compile=True, gather_block=True, gather_tiles="fixed")
        premade_row("premade_compiled_gather_fixed_matmul", "compiled_gather_fixed_matmul", amp, on_cuda, warm,
                    compile=True, gather_block=True, gather_tiles="fixed", first="matmul")
        # The same, its tiles counted on the device each step (a host sync) instead of by the loader.
        premade_row("premade_compiled_gather_fixed_matmul_sync", "compiled_gather_fixed_matmul_sync", amp, on_cuda,
                    warm, count_on_device=True, compile=True, gather_block=True, gather_tiles="fixed", first="matmul")
        # The same with the first residual block and its pool on their tiles too (`--gather-front`).
        premade_row("premade_compiled_gather_fixed_matmul_front", "compiled_gather_fixed_matmul_front", amp, on_cuda,
                    warm, compile=True, gather_block=True, gather_tiles="fixed", first="matmul", gather_front=True)
        # The same step at twice the batch (`--batch-size 128` with `--fast`): fewer, larger steps an epoch.
        premade_row("premade_compiled_gather_fixed_matmul_b2x", "compiled_gather_fixed_matmul_b2x", amp, on_cuda,
                    warm, compile=True, gather_block=True, gather_tiles="fixed", first="matmul", batch=2 * args.batch)
        # The same step with its forward and backward replayed from CUDA graphs (`--compile-mode reduce-overhead`).
        premade_row("premade_compiled_gather_fixed_matmul_graphs", "compiled_gather_fixed_matmul_graphs", amp, on_cuda,
                    warm, compile=True, compile_mode="reduce-overhead", gather_block=True, gather_tiles="fixed",
                    first="matmul")

    def fps(name: str):
        return rows.get(name, {}).get("frames_per_s")

    ratios = {}
    for num, den in (("pipeline", "premade"), ("cpu_voxels", "premade"), ("premade", "premade_fp32"),
                     ("premade_gather_block", "premade"), ("premade_compiled", "premade"),
                     ("pipeline_compiled", "premade_compiled"), ("premade_compiled_gather_block", "premade"),
                     ("pipeline_compiled_gather_block", "premade_compiled_gather_block"),
                     ("premade_compiled_gather_block_autotune", "premade_compiled_gather_block"),
                     ("premade_compiled_gather_block_matmul", "premade_compiled_gather_block"),
                     ("premade_compiled_gather_fixed", "premade_compiled_gather_block"),
                     ("pipeline_compiled_gather_fixed", "premade_compiled_gather_fixed"),
                     ("premade_compiled_gather_fixed_matmul", "premade_compiled_gather_block"),
                     ("premade_compiled_gather_fixed_matmul", "premade_compiled_gather_fixed"),
                     ("pipeline_compiled_gather_fixed_matmul", "premade_compiled_gather_fixed_matmul"),
                     ("premade_compiled_gather_fixed_matmul", "premade_compiled_gather_fixed_matmul_sync"),
                     ("premade_compiled_gather_fixed_matmul_graphs", "premade_compiled_gather_fixed_matmul"),
                     ("pipeline_compiled_gather_fixed_matmul_graphs", "pipeline_compiled_gather_fixed_matmul"),
                     ("pipeline_compiled_gather_fixed_matmul_graphs", "premade_compiled_gather_fixed_matmul"),
                     ("premade_compiled_gather_fixed_matmul_front", "premade_compiled_gather_fixed_matmul"),
                     ("pipeline_compiled_gather_fixed_matmul_front", "pipeline_compiled_gather_fixed_matmul"),
                     ("pipeline_compiled_gather_fixed_matmul_front", "premade_compiled_gather_fixed_matmul_front"),
                     ("premade_compiled_gather_fixed_matmul_b2x", "premade_compiled_gather_fixed_matmul"),
                     ("pipeline_compiled_gather_fixed_matmul_b2x", "pipeline_compiled_gather_fixed_matmul"),
                     ("pipeline_compiled_gather_fixed_matmul_b2x", "premade_compiled_gather_fixed_matmul_b2x")):
        if fps(num) and fps(den):
            ratios[f"{num}_over_{den}"] = fps(num) / fps(den)
    if not fps("premade") and fps("premade_fp32"):  # a --rows run: the fp32 step is the denominator
        for num in ("premade_gather_block", "premade_cpu_bf16", "premade_cpu_bf16_gather_block"):
            if fps(num):
                ratios[f"{num}_over_premade_fp32"] = fps(num) / fps("premade_fp32")
    for k, v in ratios.items():
        print(f"  {k}: {v:.3f}")
    inference = []
    if not args.no_inference:
        sizes = (1, 4) if q else (1, 4, 64, 256)
        inference = time_inference(args.grid, device, sizes, 3 if q else 10)
        for r in inference:
            print(f"  inference fp32 eager batch {r['batch']:4d}: " +
                  (r["error"] if "error" in r else f"{r['ms_per_frame']:.3f} ms/frame"))
    save(ratios, inference)
    print(f"wrote {out / ('bench_train_rows.json' if only else 'bench_train.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
