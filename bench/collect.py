"""Copy the result files of GPU-suite phases into ``docs/results/<machine>/``, named as the report expects.

    python bench/collect.py /work/.device/1/torch.tgz /work/.device/2/more.tgz --machine h100
    python bench/collect.py /tmp/fastv2c-results/train-e2e --machine h100 --dry-run

Each argument is a phase's folder or its ``.tgz`` (from ``bench/gpu_suite.sh``). Benchmark JSONs keep
their names (``inference.json``, ``bench_train.json``, ...); a training run's ``eval-TAG/fold{K}.json``
becomes ``eval_fold{K}_TAG.json``, its ``fold{K}-train-TAG-metrics.jsonl`` becomes
``train_fold{K}_TAG_metrics.jsonl`` and its ``fold{K}-localize.log`` ``eval_fold{K}_TAG_localize.log``
(TAG with ``-`` as ``_``). A file that exists is replaced only
with ``--force``, so a partial re-run never silently overwrites a full result. Then run
``python bench/report.py``.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tarfile
import tempfile
from pathlib import Path

#: Benchmark outputs copied under their own names.
BENCH_FILES = ("inference.json", "inference_compile.json", "inference_front.json", "profile_forward.json", "bench_train.json",
               "bench_train_rows.json", "bench_e2e.json", "bench_voxelize_gpu.json", "bench_voxelize_cpu.json",
               "bench_preprocess.json", "bench_predict_crops.json")


def plan(phase_dir: Path) -> list[tuple[Path, str]]:
    """``(source, destination name)`` of every result file in one phase's folder."""
    out = [(phase_dir / name, name) for name in BENCH_FILES if (phase_dir / name).is_file()]
    for fold_json in sorted(phase_dir.glob("eval-*/fold*.json")):
        tag = fold_json.parent.name[len("eval-"):]
        k = re.fullmatch(r"fold(\d+)\.json", fold_json.name)
        if not k:
            continue
        slug = tag.replace("-", "_")
        out.append((fold_json, f"eval_fold{k.group(1)}_{slug}.json"))
        fold = k.group(1)
        # bench/gpu_train.sh names its files foldK-...; train-TAG-metrics.jsonl is its older, one-fold name
        for metrics in (phase_dir / f"fold{fold}-train-{tag}-metrics.jsonl", phase_dir / f"train-{tag}-metrics.jsonl"):
            if metrics.is_file():
                out.append((metrics, f"train_fold{fold}_{slug}_metrics.jsonl"))
                break
        localize = phase_dir / f"fold{fold}-localize.log"
        if localize.is_file():
            out.append((localize, f"eval_fold{fold}_{slug}_localize.log"))
    return out


def phase_dirs(path: Path, scratch: Path) -> list[Path]:
    """The phase folders in ``path``: itself, or what its ``.tgz`` holds (unpacked in a folder of its
    own under ``scratch``, so two archives of the same name never merge)."""
    if path.is_dir():
        return [path]
    if path.is_file() and path.name.endswith((".tgz", ".tar.gz")):
        dest = Path(tempfile.mkdtemp(prefix=path.name + "-", dir=scratch))
        with tarfile.open(path) as tar:
            tar.extractall(dest, filter="data")
        return sorted(p for p in dest.iterdir() if p.is_dir())
    raise FileNotFoundError(f"{path}: not a phase folder or a .tgz from bench/gpu_suite.sh")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("phases", nargs="+", type=Path, help="phase folders or .tgz files")
    ap.add_argument("--machine", required=True, help="folder name under docs/results (e.g. h100, h200)")
    ap.add_argument("--results", type=Path, default=Path(__file__).resolve().parent.parent / "docs" / "results")
    ap.add_argument("--force", action="store_true", help="replace files that exist")
    ap.add_argument("--dry-run", action="store_true", help="print what would be copied")
    args = ap.parse_args(argv)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", args.machine):
        ap.error(f"--machine must be a plain folder name, got {args.machine!r}")
    dest = args.results / args.machine
    with tempfile.TemporaryDirectory() as scratch:
        copies = []
        for p in args.phases:
            for d in phase_dirs(p, Path(scratch)):
                copies += plan(d)
        names = [name for _, name in copies]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:  # two phases wrote the same benchmark: say so rather than keep whichever came last
            print(f"error: {', '.join(twice)} come from more than one phase; collect them one at a time",
                  file=sys.stderr)
            return 2
        if not copies:
            print("nothing to collect (no known result files)", file=sys.stderr)
            return 1
        kept = 0
        for src, name in copies:
            target = dest / name
            if target.exists() and not args.force:
                print(f"kept     {target} (exists; --force replaces it)")
                kept += 1
                continue
            print(f"{'would copy' if args.dry_run else 'copied'}  {src} -> {target}")
            if not args.dry_run:
                dest.mkdir(parents=True, exist_ok=True)
                tmp = target.with_name(target.name + ".tmp")
                shutil.copyfile(src, tmp)
                tmp.replace(target)
    if not args.dry_run:
        print("now run: python bench/report.py")
    return 0


if __name__ == "__main__":
    sys.exit(main())
