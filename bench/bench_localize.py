"""LocalizationNet's training for one fold, phase by phase: what `fastv2c localize` spends its time on.

Times, on one device, ``fastv2c.train.localizer``'s steps for fold ``--fold`` of a store: opening it
(checksums verified), gathering the training frames, ``fit_localizer`` (``--epochs``, per-epoch crops
and steps) and refining every frame's reference point, then the mean distance of the refined points
from the joint-box centre per split. With ``--baseline DIR`` (an older commit's ``fastv2c/train/localizer.py`` and
``fastv2c/nn/localization.py`` copied into DIR, e.g. with ``git show COMMIT:PATH``) the same phases
run with those modules first, in the same process, so the two are measured side by side. Nothing is
written to the store.

    python bench/bench_localize.py --store STORE --fold 8 --out DIR [--baseline DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fastv2c.train import localizer as current  # noqa: E402


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def load_baseline(folder: str):
    """``localizer.py`` of ``folder`` as a module, its LocalizationNet helpers from ``localization.py`` there
    (both files of the older commit, so its crops and refinement are that commit's too)."""
    modules = {}
    for name, source in (("baseline_localization", "localization.py"), ("baseline_localizer", "localizer.py")):
        text = (Path(folder) / source).read_text().replace("from fastv2c.nn.localization import",
                                                            "from baseline_localization import")
        module = type(sys)(name)
        module.__file__ = str(Path(folder) / source)
        sys.modules[name] = module
        exec(compile(text, module.__file__, "exec"), module.__dict__)
        modules[name] = module
    return modules["baseline_localizer"]


def time_phases(module, store_path: str, fold: int, epochs: int, device: str, **fit_options) -> dict:
    """The phases of ``module.train_localizer`` (without saving), each timed on its own."""
    times = {}
    t = time.perf_counter()
    store = module._open_com_store(store_path, True)
    times["open_verify_s"] = time.perf_counter() - t
    train_idx, _ = store.split(fold)
    t = time.perf_counter()
    batch = store.gather(np.asarray(train_idx))
    times["gather_s"] = time.perf_counter() - t
    t = time.perf_counter()
    model, losses = module.fit_localizer(batch["depth"], batch["boxes"], batch["offsets"], batch["refs"],
                                         batch["joints"], epochs=epochs, cube_mm=float(store.cube_mm),
                                         intrinsics=store.intrinsics, device=device, progress=False, **fit_options)
    sync()
    times["fit_s"] = time.perf_counter() - t
    t = time.perf_counter()
    result = module._refine_store(model, store, fold, device=device, losses=losses)
    sync()
    times["refine_s"] = time.perf_counter() - t
    times["total_s"] = sum(times.values())
    return {**times, "train_frames": int(len(train_idx)), "frames": int(len(store)), "epochs": epochs,
            "losses": [float(v) for v in losses], "loc_error_mm": result.loc_error_mm,
            "com_error_mm": result.com_error_mm}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--fold", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--baseline", default=None,
                    help="a folder holding an older commit's fastv2c/train/localizer.py and fastv2c/nn/localization.py, "
                         "timed first")
    ap.add_argument("--cuda-graph", action="store_true",
                    help="also time the current code with its training step replayed from a CUDA graph (the "
                         "default of fastv2c localize); without it only the eager step is timed")
    ap.add_argument("--out", default=None, help="folder for bench_localize.json")
    args = ap.parse_args(argv)
    card = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    runs = {}
    # "current" is the eager step (the library's default replays it from a CUDA graph).
    eager = {"cuda_graph": False}
    variants = ([("baseline", load_baseline(args.baseline), {})] if args.baseline else []) + [("current", current, eager)]
    if args.cuda_graph:
        variants.append(("current_cuda_graph", current, {"cuda_graph": True}))
    for name, module, options in variants:
        runs[name] = time_phases(module, args.store, args.fold, args.epochs, args.device, **options)
        r = runs[name]
        print(f"{name:18s} " + "  ".join(f"{k} {r[k]:.1f}" for k in
                                         ("open_verify_s", "gather_s", "fit_s", "refine_s", "total_s"))
              + f"  test {r['loc_error_mm']['test']:.2f} mm, train {r['loc_error_mm']['train']:.2f} mm", flush=True)
    if "baseline" in runs:
        print(f"fit speed-up {runs['baseline']['fit_s'] / runs['current']['fit_s']:.2f}x, "
              f"total {runs['baseline']['total_s'] / runs['current']['total_s']:.2f}x")
    if "current_cuda_graph" in runs:
        print(f"fit with the CUDA graph: {runs['current']['fit_s'] / runs['current_cuda_graph']['fit_s']:.2f}x")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        result = {"bench": "localize", "card": card, "torch": torch.__version__, "store": args.store,
                  "fold": args.fold, "baseline": Path(args.baseline).name if args.baseline else None, "runs": runs, "time": time.time()}
        (out / "bench_localize.json").write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
