"""The Warp sparse stem (the experiment in sparse_stem.py) against the dense first block and the
package's gather stem, on a GPU.

Moved here from ``bench/bench_inference.py`` and ``bench/profile_forward.py`` when the Warp stem left
the package; the rows keep their old names, so they compare with the earlier figures in
docs/benchmarks.md. In one run, on one card:

1. the first block alone at ``--stem-batch`` frames: the dense block (cuDNN, channels_last_3d, bf16)
   against the Warp stem in each kernel layout (``voxel``, ``compact``, ``simple``; float32 input, and
   ``compact`` on uint8 input) and the gather stem (tile 2, matmul), us per frame, each checked
   against the dense block in float32 first;
2. the whole network per batch (``bench_inference.py``'s rows and timing): ``eager fp32`` (the
   baseline of ``x eager``), the dense fast path with a CUDA graph, ``+ gather stem (torch)``,
   ``+ sparse stem (Warp)`` and ``+ sparse stem + CUDA graph``; at batch 64 (unless
   ``--no-compile``) ``warp stem + torch.compile max-autotune tail`` beside
   ``gather stem (matmul) + torch.compile max-autotune tail``.

Needs a CUDA device and warp-lang (``pip install warp-lang``); the C++ voxelizer is used for the
inputs where it is built (else NumPy). Writes ``inference_warp_stem.json`` (the schema of
``inference.json`` plus a ``stem`` table, so ``bench/report.py`` renders it as an inference file).

    python bench/experiments/warp_stem/bench_warp_stem.py --out DIR            # on the GPU machine
    python bench/experiments/warp_stem/bench_warp_stem.py --batches 64 --repeats 10 --no-compile
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.dirname(os.path.dirname(HERE))
sys.path[:0] = [p for p in (HERE, BENCH, os.path.dirname(BENCH)) if p not in sys.path]

from bench_inference import card_name, peak_for, real_inputs, time_per_batch  # noqa: E402
from fastv2c.nn.folding import fold_batchnorm  # noqa: E402
from fastv2c.nn.gather import GatherStem  # noqa: E402
from fastv2c.nn.model import FastV2CNet  # noqa: E402
from fastv2c.runtime.predictor import FastPredictor, cudnn_autotune, flops_per_frame  # noqa: E402
from sparse_stem import SparseStem, SparseStemNet  # noqa: E402


class WarpStemPredictor(FastPredictor):
    """:class:`~fastv2c.runtime.predictor.FastPredictor` (folded BN, dtype, channels_last_3d, cuDNN
    autotuning, ``torch.compile``, CUDA graphs) around :class:`sparse_stem.SparseStemNet`: the network's
    stem as the Warp kernels, float32, the trunk and head as ``dtype`` says. As the package's gather
    stem does, the input goes to the stem as it comes (uint8 or float32), not cast to ``dtype``; with
    ``compile_mode`` the whole network is compiled, the Warp stem (``torch.compiler.disable``) eagerly.
    """

    def __init__(self, model: torch.nn.Module, mode: str = "voxel", **options):
        super().__init__(SparseStemNet(fold_batchnorm(model), mode=mode), fold_bn=False, **options)

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:  # FastPredictor's input step, as for the gather stem
        x = x.to(self.device, non_blocking=True)
        return (x if x.dtype in (torch.uint8, torch.float32) else x.float()).contiguous()


def warp_version() -> str | None:
    try:
        import warp
        return warp.__version__
    except ImportError:
        return None


def stem_table(model: FastV2CNet, x0: torch.Tensor, repeats: int) -> dict:
    """The first block alone: dense against the Warp stem's layouts and the gather stem, us per frame."""
    dev, n, grid = x0.device, x0.shape[0], model.grid
    folded = fold_batchnorm(model)  # float32 on the host: every stem below copies its convs from it
    dense = copy.deepcopy(folded.stem).to(dev, torch.bfloat16, memory_format=torch.channels_last_3d)
    xd = x0.to(torch.bfloat16).contiguous(memory_format=torch.channels_last_3d)
    xf = x0.float().contiguous()
    xu = (x0 != 0).to(torch.uint8).contiguous()
    with torch.inference_mode(), torch.backends.cudnn.flags(enabled=True, allow_tf32=False):
        want = copy.deepcopy(folded.stem).to(dev)(xf)  # the reference: the dense block in float32 (no TF32)
    warmup = max(2, repeats // 5)

    def timed(fn) -> float:
        with cudnn_autotune(True), torch.inference_mode():
            return time_per_batch(lambda _: fn(), [None], dev, warmup, repeats)

    ways = {mode: (SparseStem.from_block(folded.stem, grid, mode=mode), xf) for mode in SparseStem.MODES}
    ways["compact, uint8 input"] = (SparseStem.from_block(folded.stem, grid, mode="compact"), xu)
    gather = GatherStem.from_block(folded.stem, grid, tile=2, first="matmul").to(
        dev, torch.bfloat16, memory_format=torch.channels_last_3d)
    ways["gather tile 2 matmul"] = (gather, xu)
    sparse, errors, max_diff = {}, {}, {}
    dense_s = timed(lambda: dense(xd))
    for name, (stem, x) in ways.items():
        try:
            with torch.inference_mode():
                max_diff[name] = float((stem(x).float() - want).abs().max())
            sparse[name] = timed(lambda: stem(x)) / n * 1e6
        except Exception as exc:  # one failing way must not lose the others' figures
            errors[name] = f"{type(exc).__name__}: {exc}"
            print(f"== stem {name} FAILED: {errors[name]}", flush=True)
            continue
        print(f"== stem {name:24s} {sparse[name]:8.1f} us/frame  x{dense_s / n * 1e6 / sparse[name]:5.2f} over dense"
              f"  (max |diff| vs float32 dense {max_diff[name]:.1e})", flush=True)
    print(f"== stem dense (cuDNN, channels_last, bf16) {dense_s / n * 1e6:8.1f} us/frame; "
          f"{100 * float((x0 != 0).float().mean()):.2f}% of voxels occupied", flush=True)
    out = dict(batch=n, dense_us_per_frame=dense_s / n * 1e6, occupied_fraction=float((x0 != 0).float().mean()),
               sparse_us_per_frame=sparse, max_abs_diff_vs_dense_fp32=max_diff)
    if errors:
        out["errors"] = errors
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] + " " + __doc__.splitlines()[1].strip())
    ap.add_argument("--out", default=None, help="folder for inference_warp_stem.json")
    ap.add_argument("--device", default="cuda", help="a CUDA device (default cuda)")
    ap.add_argument("--batches", default="1,64", help="comma-separated batch sizes of the whole-network rows")
    ap.add_argument("--stem-batch", type=int, default=64, help="frames of the first-block table (0: skip it)")
    ap.add_argument("--grid", type=int, default=88)
    ap.add_argument("--repeats", type=int, default=50, help="timed calls per row (median), after a fifth as many warm-ups")
    ap.add_argument("--no-compile", action="store_true", help="skip the batch-64 torch.compile rows")
    args = ap.parse_args()
    device = torch.device(args.device)
    if device.type != "cuda" or not torch.cuda.is_available():
        print(f"bench_warp_stem: needs a CUDA device (got --device {args.device}, "
              f"torch.cuda.is_available() = {torch.cuda.is_available()})", file=sys.stderr)
        return 2
    if warp_version() is None:
        print("bench_warp_stem: needs NVIDIA Warp (pip install warp-lang)", file=sys.stderr)
        return 2
    batches = [int(b) for b in args.batches.split(",") if b]
    warmup, repeats = max(2, args.repeats // 5), args.repeats
    torch.manual_seed(0)
    model = FastV2CNet(grid=args.grid).eval()
    flops = flops_per_frame(model)
    card = card_name(device)
    fast = dict(dtype=torch.bfloat16, channels_last=True, cudnn_benchmark=True)
    rows = []
    result = dict(card=card, device=str(device), torch=torch.__version__, cuda=torch.version.cuda, warp=warp_version(),
                  cudnn_tf32=torch.backends.cudnn.allow_tf32, grid=args.grid, flops_per_frame=flops, repeats=repeats,
                  rows=rows)

    def save() -> None:  # after every row: a run cut short at its time limit keeps what it measured
        if not args.out:
            return
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, "inference_warp_stem.json")
        with open(path + ".tmp", "w") as f:
            json.dump(result, f, indent=1)
        os.replace(path + ".tmp", path)

    print(f"{card}, torch {torch.__version__}, CUDA {torch.version.cuda}, warp {warp_version()}, grid {args.grid}",
          flush=True)
    if args.stem_batch:
        try:
            result["stem"] = stem_table(model, real_inputs(args.stem_batch, args.grid, 1, device)[0], repeats)
        except Exception as exc:
            result["stem"] = dict(error=f"{type(exc).__name__}: {exc}")
            print(f"== stem table FAILED: {result['stem']['error']}", flush=True)
        save()

    # (row name, predictor class, its options); FastPredictor rows are the package's paths, for reference.
    steps = [("eager fp32", FastPredictor, dict(fold_bn=False)),
             ("+ CUDA graph", FastPredictor, dict(fast, cuda_graph=True)),
             ("+ gather stem (torch)", FastPredictor, dict(fast, gather_stem=True)),
             ("+ sparse stem (Warp)", WarpStemPredictor, dict(fast)),
             ("+ sparse stem + CUDA graph", WarpStemPredictor, dict(fast, cuda_graph=True))]
    for batch in batches:
        inputs = real_inputs(batch, args.grid, 3, device)
        variants = list(steps)
        if batch == 64 and not args.no_compile:
            variants += [("gather stem (matmul) + torch.compile max-autotune tail", FastPredictor,
                          dict(fast, gather_stem=True, first="matmul", compile_mode="max-autotune")),
                         ("warp stem + torch.compile max-autotune tail", WarpStemPredictor,
                          dict(fast, compile_mode="max-autotune"))]
        base = None
        for name, cls, opts in variants:
            try:
                pred = cls(model, device=device, **opts)
                t0 = time.perf_counter()
                pred(inputs[0])
                torch.cuda.synchronize()
                first_call = time.perf_counter() - t0
                sec = time_per_batch(pred, inputs, device, warmup, repeats)
            except Exception as exc:  # one failing variant must not lose the others' rows
                print(f"batch {batch:4d}  {name:28s} FAILED: {type(exc).__name__}: {exc}", flush=True)
                rows.append(dict(batch=batch, variant=name, error=f"{type(exc).__name__}: {exc}"))
                save()
                continue
            base = sec if base is None else base
            precision = "bf16" if opts.get("dtype") == torch.bfloat16 else (
                "tf32" if torch.backends.cudnn.allow_tf32 else "fp32")
            tflops = flops * batch / sec / 1e12
            peak = peak_for(card, precision)
            row = dict(batch=batch, variant=name, precision=precision, ms_per_batch=sec * 1e3,
                       ms_per_frame=sec * 1e3 / batch, speedup_vs_eager=base / sec, tflops=tflops,
                       peak_fraction=(tflops / peak) if peak else None)
            if "compile" in name:
                row["compile_s"] = first_call
            rows.append(row)
            save()
            print(f"batch {batch:4d}  {name:28s} {row['ms_per_frame']:9.4f} ms/frame  x{row['speedup_vs_eager']:5.2f}"
                  f"  {tflops:7.1f} TFLOP/s" + (f"  (compile {first_call:.0f} s)" if "compile" in name else ""),
                  flush=True)
            del pred
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
