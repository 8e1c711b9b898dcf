"""Regenerate the generated parts of docs/benchmarks.md (and docs/benchmarks.png) from the result files.

    python bench/report.py [--results docs/results] [--doc docs/benchmarks.md]

Each benchmark writes a JSON (``--out DIR``); copies live in ``docs/results/<machine>/`` (on a GPU box,
``bench/collect.py`` puts them there). ``docs/results/<machine>/sources.json`` says where each file came
from: the machine (a GPU card by name; a CPU by model, and whether it has bf16 instructions) and, per
file, the date, the command and the synthetic generator version of its data. A file with no entry (or
whose entry's ``sha256`` no longer matches it) is shown with the machine folder's description, its
training log's date or its file date, and the script that writes it; ``sha256sum FILE | cut -c1-16``
gives the prefix an entry records. Figures that were printed but never kept as a file are listed under
``recorded`` in the same sources.json, with their date, machine and command.

The doc's generated parts sit between ``<!-- generated:NAME:begin -->`` and ``<!-- generated:NAME:end -->``
markers (NAME one of ``BLOCKS``); everything outside them is hand-written and left as it is. The
``headline`` block is the one table of headline figures; ``folds`` is the 9-fold protocol on generator
version 2, one row per ``docs/results/<machine>/folds-v2/fold<K>.json`` (adding a fold is adding its
file and rerunning this script); the others hold every result of one group, machine by machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import re
import statistics
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

log = logging.getLogger("report")

#: The generated blocks, in the order the doc has them.
BLOCKS = ("headline", "machines", "voxelizers", "inference", "training", "data", "live", "accuracy", "folds",
          "accuracy-v1")
#: The groups of results; ``accuracy`` is split by generator version into two blocks.
GROUPS = ("voxelizers", "inference", "training", "data", "live", "accuracy")
FOLDS_DIR = "folds-v2"
PROTOCOL_FOLDS = range(9)  # MSRA's nine subjects, one held out per fold
SOURCES = "sources.json"


def begin(name: str) -> str:
    return f"<!-- generated:{name}:begin -->"


def end(name: str) -> str:
    return f"<!-- generated:{name}:end -->"


# --- formatting -------------------------------------------------------------------------------------

def _fmt(x, digits=3):
    if x is None:
        return "-"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, float):
        if math.isnan(x):
            return "-"
        return f"{x:.{digits}g}" if abs(x) < 1e3 else f"{x:,.0f}"
    return str(x)


def table(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(_fmt(c).replace("|", "/") for c in r) + " |" for r in rows]
    return "\n".join(out)


# --- where each result came from --------------------------------------------------------------------

@dataclass(frozen=True)
class Source:
    """One result file (or one recorded figure) and where it came from."""

    rel: str             # path under the results folder, "h100/inference.json" (recorded: "h100#id")
    path: Path | None    # the file; None for a recorded figure
    folder: str          # the machine folder, "h100"
    machine: str         # the machine in words: the card, or the CPU model and its bf16 support
    card: str | None     # "H100"/"H200" for GPU figures, None for CPU figures
    date: str            # YYYY-MM-DD
    date_from: str       # "sources.json", "training log" or "file date"
    command: str
    generator: int | None  # synthetic generator version of the data measured (None: not generator data)
    group: str
    note: str = ""
    render: bool = True
    why: str = ""
    entry: dict | None = None  # the recorded figure's own fields
    command_template: str = ""  # a folder entry's command before its {K} became the fold number
    own_machine: bool = True    # measured on the folder's machine (not, say, a GPU box's CPU cores)

    def stamp(self) -> str:
        """The one line every figure carries: date, machine, generator version, command."""
        gen = f" · generator version {self.generator}" if self.generator else ""
        when = self.date + (" (file date)" if self.date_from == "file date" else "")
        return f"{when} · {self.machine}{gen} · `{self.command}`"


#: (file name start, group): a result's group when its sources.json entry names none.
GROUP_OF = (("bench_voxelize", "voxelizers"), ("inference", "inference"), ("profile_forward", "inference"),
            ("bench_e2e", "inference"), ("bench_gather", "inference"), ("bench_train", "training"),
            ("train_", "training"), ("torchrun", "training"), ("bench_preprocess", "data"),
            ("bench_datasets", "data"), ("bench_synth", "data"), ("bench_realism", "data"), ("bench_live", "live"),
            ("eval_", "accuracy"), ("bench_heads", "accuracy"))

#: (file name start, what writes it): the command shown for a file that has no sources.json entry.
WRITER_OF = (("inference", "bench/bench_inference.py"), ("eval_", "fastv2c evaluate"), ("fold", "fastv2c evaluate"),
             ("train_", "fastv2c train"), *sorted(((p.stem, f"bench/{p.name}") for p in
                                                   Path(__file__).resolve().parent.glob("*.py")),
                                                  key=lambda kv: -len(kv[0])))


def group_of(name: str, in_folds: bool) -> str:
    """A result's group from its file name (results of unknown benchmarks go with the data path)."""
    if in_folds:
        return "training" if name.endswith(".jsonl") else "folds"
    for start, group in GROUP_OF:
        if name.startswith(start):
            return group
    return "data"


def writer_of(name: str) -> str:
    """What writes a file of this name, for a file that no sources.json entry describes."""
    for start, writer in WRITER_OF:
        if name.startswith(start):
            return f"{writer} (options not recorded)"
    return "(command not recorded)"


def load_sources(folder: Path) -> dict:
    """A machine folder's sources.json (an empty description when it has none)."""
    path = folder / SOURCES
    if not path.is_file():
        return {"machine": {}, "files": {}, "recorded": []}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("files", {}), dict):
        raise ValueError(f"{path}: expected an object with 'machine', 'files' and 'recorded'")
    return {"machine": data.get("machine", {}), "files": data.get("files", {}), "recorded": data.get("recorded", [])}


def sha256_prefix(path: Path, n: int = 16) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:n]


def entry_for(sources: dict, rel: str, path: Path) -> dict:
    """The file's own entry (if its sha256 still matches), else the entry of the nearest folder above it."""
    entry = sources["files"].get(rel)
    if entry is not None:
        want = entry.get("sha256")
        if want is None or sha256_prefix(path, len(want)) == want:
            return entry
        log.warning("%s: its sources.json entry describes another version of the file (sha256 %s); "
                    "shown without it", path, want)
    parts = rel.split("/")[:-1]
    while parts:
        folder_entry = sources["files"].get("/".join(parts) + "/")
        if folder_entry is not None:
            return folder_entry
        parts.pop()
    return {}


def log_start_date(jsonl: Path) -> str | None:
    """The UTC date of a training metrics log's start event."""
    for line in jsonl.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("event") == "start" and "time" in rec:
            return datetime.fromtimestamp(rec["time"], timezone.utc).date().isoformat()
    return None


def training_log_of(path: Path) -> Path | None:
    """The training metrics log that belongs to an evaluation JSON (``foldK.json``: ``foldK_train_metrics.jsonl``;
    ``eval_foldK_TAG.json``: ``train_foldK_TAG_metrics.jsonl``), or the log itself."""
    if path.suffix == ".jsonl":
        return path
    for name in (f"{path.stem}_train_metrics.jsonl", path.name.replace("eval_", "train_", 1)[:-5] + "_metrics.jsonl"):
        if (path.parent / name).is_file():
            return path.parent / name
    return None


def check_date(date, where: str) -> str:
    if not isinstance(date, str) or not re.fullmatch(r"\d{4}-\d\d-\d\d", date):
        raise ValueError(f"{where}: date must be YYYY-MM-DD, got {date!r}")
    return date


def date_of(path: Path, entry: dict) -> tuple[str, str]:
    if entry.get("date"):
        return check_date(entry["date"], f"{path.parent / SOURCES} entry for {path.name}"), SOURCES
    trained = training_log_of(path)
    day = log_start_date(trained) if trained else None
    if day:
        return day, "training log"
    return datetime.fromtimestamp(path.stat().st_mtime, timezone.utc).date().isoformat(), "file date"


def machine_of(sources: dict, folder: str, entry: dict) -> tuple[str, str | None]:
    """The machine in words, and the card for a GPU figure (an entry naming its own machine, such as a GPU
    box's CPU cores, is a CPU figure)."""
    m = sources["machine"]
    if entry.get("machine"):
        return entry["machine"], None
    return m.get("label") or folder, m.get("card") if m.get("kind") == "gpu" else None


def source_of(results: Path, path: Path, sources: dict) -> Source:
    folder = path.relative_to(results).parts[0]
    rel_in = path.relative_to(results / folder).as_posix()
    entry = entry_for(sources, rel_in, path)
    date, date_from = date_of(path, entry)
    machine, card = machine_of(sources, folder, entry)
    in_folds = path.parent.name == FOLDS_DIR
    template = entry.get("command") or writer_of(path.name)
    k = re.fullmatch(r"fold(\d+)(?:_.*)?", path.stem)
    command = template.replace("{K}", k.group(1)) if k else template
    return Source(rel=f"{folder}/{rel_in}", path=path, folder=folder, machine=machine, card=card, date=date,
                  date_from=date_from, command=command, generator=entry.get("generator"), command_template=template,
                  group=entry.get("group") or group_of(path.name, in_folds), note=entry.get("note", ""),
                  render=entry.get("render", True), why=entry.get("why", ""), own_machine=not entry.get("machine"))


def recorded_of(folder: str, sources: dict) -> list[Source]:
    out = []
    for i, rec in enumerate(sources["recorded"]):
        missing = [k for k in ("id", "group", "what", "figure", "date", "command") if not rec.get(k)]
        if missing:
            raise ValueError(f"docs/results/{folder}/{SOURCES}: recorded figure {i} lacks {', '.join(missing)}")
        check_date(rec["date"], f"docs/results/{folder}/{SOURCES}, recorded figure {rec['id']!r}")
        machine = rec.get("machine") or sources["machine"].get("label") or folder
        card = sources["machine"].get("card") if not rec.get("machine") else None
        out.append(Source(rel=f"{folder}#{rec['id']}", path=None, folder=folder, machine=machine, card=card,
                          date=rec["date"], date_from=SOURCES, command=rec["command"],
                          generator=rec.get("generator"), group=rec["group"], note=rec.get("source", ""),
                          entry=rec, own_machine=not rec.get("machine")))
    return out


def machine_folders(results: Path) -> list[Path]:
    """GPU cards first, then CPUs; by name within each."""
    folders = [p for p in results.iterdir() if p.is_dir()]
    return sorted(folders, key=lambda p: (load_sources(p)["machine"].get("kind") != "gpu", p.name))


def discover(results: Path) -> list[Source]:
    """Every result file (``*.json``, ``*.jsonl``) under the machine folders, and every recorded figure."""
    found = []
    for folder in machine_folders(results):
        sources = load_sources(folder)
        for path in sorted(folder.rglob("*.json*")):
            if path.suffix in (".json", ".jsonl") and path.name != SOURCES:
                found.append(source_of(results, path, sources))
        found += recorded_of(folder.name, sources)
    return found


def load(src: Source):
    """The file's JSON (a list of records for ``.jsonl``); a file that is not JSON is an error naming it."""
    try:
        if src.path.suffix == ".jsonl":
            return [json.loads(line) for line in src.path.read_text().splitlines() if line.strip()]
        return json.loads(src.path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{src.path}: not valid JSON ({e})") from None


# --- one result file -> Markdown ---------------------------------------------------------------------

def render_inference(d: dict) -> str:
    rows = [(r["batch"], r["variant"], r["precision"], r["ms_per_frame"], r["speedup_vs_eager"], r["tflops"],
             None if r.get("peak_fraction") is None else 100 * r["peak_fraction"], r.get("compile_s"))
            for r in d["rows"] if "error" not in r]
    rows += [(r["batch"], r["variant"], "failed: " + r["error"][:80], None, None, None, None, None)
             for r in d["rows"] if "error" in r]
    on_gpu = str(d.get("device", "")).startswith("cuda")
    head = (f"FastV2CNet forward, grid {d['grid']}, {d['flops_per_frame'] / 1e9:.1f} GFLOP/frame; {d['card']}, "
            f"torch {d['torch']}" + (f", CUDA {d['cuda']}" if on_gpu else "")
            + (f", warp {d['warp']}" if d.get("warp") else "") + f"; median of {d['repeats']} after warm-up"
            + (f" (CUDA events). 'fp32' rows use cuDNN's TF32 convolutions (PyTorch default, "
               f"allow_tf32={d['cudnn_tf32']})." if on_gpu else "."))
    stem = d.get("stem")  # the first block alone (bench/experiments/warp_stem/bench_warp_stem.py writes one)
    return head + "\n\n" + table(["batch", "variant", "precision", "ms/frame", "x eager", "TFLOP/s", "% peak",
                                  "compile s"], rows) + \
        ("\n\n" + render_stem(stem, "The first block (conv-BN-ReLU x2, max-pool)") if stem else "")


def render_voxelize_gpu(d: dict) -> str:
    parts = [f"Depth crops -> augmented occupancy grids on {d['card']} (torch {d['torch']}, CUDA {d['cuda']}, "
             f"warp {d['warp']}); median of {d['reps']} after {d['warmup']} warm-up; 'diff' = voxels differing "
             f"from the NumPy reference. First Warp call (module load/compile): {_fmt(d.get('first_warp_call_s'))} s."]
    for batch, b in d["batches"].items():
        for dtype, rows in b["rows"].items():
            body = [(name, r["per_frame_us"], r.get("vs_warp_kernel"), r.get("vs_floor"), r.get("diff"))
                    for name, r in rows.items()]
            parts.append(f"**batch {batch}, {dtype}** ({b['pixels']:,} pixels, {b['occupied_voxels']:,} occupied voxels)\n\n"
                         + table(["method", "us/frame", "time / warp kernel", "time / floor", "diff"], body))
        if "reference_points" in b:
            rp = b["reference_points"]
            parts.append(f"Reference points (Warp, batch {batch}): {_fmt(rp.get('per_frame_us'))} us/frame, "
                         f"max error {_fmt(rp.get('max_err_mm'))} mm vs NumPy.")
    ts = d.get("training_step")
    if ts:
        parts.append(f"One FastV2CNet training step at batch {ts['batch']}: {_fmt(ts['per_frame_s'] * 1e3)} ms/frame; "
                     f"voxelization / training step = {_fmt(ts['voxelize_over_step'])}.")
    return "\n\n".join(parts)


def render_voxelize_cpu(d: dict) -> str:
    m = d["machine"]
    workload = d.get("workload", "blobs")  # results from before bench/frames.py timed generator frames
    what = "synthetic generator frames" if workload == "generator" else "MSRA-like blob frames"
    parts = [f"CPU voxelizer, 88^3 uint8, {what}; {m.get('threads_all')} threads available"
             + (f", CPU model {m['cpu_model']!r}" if m.get("cpu_model") else "")
             + f", load average at start {_fmt_load(m.get('loadavg'))}. us per frame (median, min); ratios from the medians."]
    for case, c in d["cases"].items():
        rows = [(k, c["us_per_frame_median"][k], c["us_per_frame_min"][k],
                 c.get("voxels_differing_from_reference", {}).get(k)) for k in sorted(c["us_per_frame_median"])]
        ratios = ", ".join(f"{k} {v:.2f}" for k, v in c["ratios_median"].items())
        parts.append(f"**{case}**\n\n" + table(["method", "median us/frame", "min us/frame", "voxels differing"], rows)
                     + f"\n\nRatios: {ratios}. Compact form: {c['compact_bytes_per_frame']:,.0f} bytes/frame "
                       f"(dense {c['dense_bytes_per_frame']:,}).")
    targets = d.get("targets")
    if targets:
        parts.append("Targets:\n\n" + table(["ratio", "measured", "bound", "met"],
                                            [(k, t["value"], t["bound"], "yes" if t["met"] else "no")
                                             for k, t in targets.items()]))
    return "\n\n".join(parts)


def _fmt_load(load) -> str:
    return "-" if not load else " / ".join(f"{x:.2f}" for x in load)


def render_evaluation(d: dict) -> str:
    """``fastv2c evaluate``'s fold JSON: the headline figures and the per-joint errors."""
    head = (f"Subject {d['test_subject']} held out, {d['frames_evaluated']:,} of {d['frames_in_fold']:,} frames, "
            f"{d['head']} head, grid {d['grid']}, reference points {d['ref_source']!r}: mean joint error "
            f"**{d['mean_error_mm']:.2f} mm** (median {d['median_error_mm']:.2f}); mean of the per-frame maximum "
            f"{d['max_joint_error_mm_mean']:.2f} mm; frames with every joint within 20 / 40 / 80 mm: "
            + " / ".join(f"{100 * v:.1f}%" for v in d["success_at_mm"].values())
            + (f"; AUC {d['auc']:.3f}" if isinstance(d.get("auc"), (int, float)) else "")
            + f". Evaluation ran at {d['ms_per_frame']:.2f} ms/frame on {d['device']}.")
    rows = [(name, err) for name, err in d["per_joint_error_mm"].items()]
    return head + "\n\n" + table(["joint", "mean error mm"], rows)


def render_profile_forward(d: dict) -> str:
    """``profile_forward.py``: us/frame per layer (rows) and configuration (columns).

    Files written before the Warp stem and the gather trunk left the package also hold their rows
    (``stem``'s ``voxel``/``compact``/``simple`` modes, a ``trunk`` table); newer ones have neither,
    and each table is rendered only from what its file holds.
    """
    res = {k: v for k, v in d["results"].items() if "layers" in v}
    stem, trunk = d["results"].get("stem"), d["results"].get("trunk")
    extra = "".join("\n\n" + render_stem(s, what) for s, what in
                    ((stem, "The first block (conv-BN-ReLU x2, max-pool)"),
                     (trunk, "The first block, the residual block 16 -> 32 and its max-pool")) if s)
    if not res:
        return extra.strip() or render_generic(d)
    cfgs = list(res)
    fast = min(cfgs, key=lambda c: res[c]["total_ms_per_frame"])
    rows = []
    for i, lay in enumerate(res[fast]["layers"]):
        us = [1e3 * res[c]["layers"][i]["ms_per_frame"] for c in cfgs]
        ms, gmac = lay["ms_per_frame"], lay["gmac_per_frame"]
        rows.append([lay["layer"], "x".join(map(str, lay["out_shape"])), *us, gmac or None,
                     2 * gmac / ms if gmac and ms else None])
    gmac = sum(r["gmac_per_frame"] for r in res[fast]["layers"])
    rows.append(["sum of layers", "", *(1e3 * sum(r["ms_per_frame"] for r in res[c]["layers"]) for c in cfgs),
                 None, None])
    rows.append(["**whole forward**", "", *(1e3 * res[c]["total_ms_per_frame"] for c in cfgs), gmac,
                 2 * gmac / res[fast]["total_ms_per_frame"]])
    head = (f"FastV2CNet inference forward (BatchNorm folded, bf16) layer by layer on {d['card']}, torch {d['torch']}, "
            f"batch {d['batch']}, grid {d['grid']}; us per frame, median of 20 (CUDA events), each layer on its "
            f"recorded input. GMAC and TFLOP/s for the fastest configuration, `{fast}`.")
    kern = d.get("kernels", "")
    tail = (f"\n\nTop CUDA kernels of one whole forward (`{fast}`, batch {d['batch']}):\n\n```\n{kern.strip()}\n```"
            if kern and len(kern) <= 1500 else
            f"\n\nThe torch.profiler kernel table ({len(kern):,} characters) is omitted here; it is in the JSON."
            if kern else "")
    return head + "\n\n" + table(["layer", "out shape", *cfgs, "GMAC/frame", "TFLOP/s"],
                                  rows) + tail + extra


def render_stem(stem: dict, what: str) -> str:
    """``profile_forward.py``'s comparison of dense layers against the sparse ways to compute them."""
    if "error" in stem:
        return f"{what}: failed ({stem['error']})."
    rows = [["dense (cuDNN, channels_last, bf16)", stem["dense_us_per_frame"], 1.0]]
    rows += [[f"sparse stem, {mode}" if "trunk" not in mode else mode, us, stem["dense_us_per_frame"] / us]
             for mode, us in stem["sparse_us_per_frame"].items()]
    rows += [[f"{mode}: failed ({why})", None, None] for mode, why in stem.get("errors", {}).items()]
    return (f"{what} alone, us per frame; {100 * stem['occupied_fraction']:.2f}% of input voxels occupied.\n\n" +
            table(["layers", "us/frame", "speed-up over dense"], rows))


def render_e2e(d: dict) -> str:
    """``bench_e2e.py``: full depth frame on the host -> joints in mm on the host, per method and per stage."""
    head = (f"End to end, full frame in host memory -> 21 joints in mm on the host, {d['frames']:,} frames on "
            f"{d['card']} (torch {d['torch']}, CUDA {d.get('cuda')}, warp {d.get('warp')}); grid {d['grid']}, "
            f"{d['dtype']}, CUDA graphs {d['cuda_graphs']}, voxelizer {d['voxelizer']}, "
            f"{'LocalizationNet' if d['localizer'] else 'centre of mass only (no LocalizationNet)'}, weights {'from ' + Path(d['checkpoint']).name if d.get('checkpoint') else 'random'}.")
    rows = [("RealtimeEstimator.predict", d["realtime"]["median_ms"], d["realtime"]["p99_ms"]),
            (f"HandPoseEstimator.predict ({d['general'].get('backend')})", d["general"]["median_ms"],
             d["general"]["p99_ms"])]
    rows += [(f"stage: {k}", s["median_ms"], s["p99_ms"]) for k, s in d["stages"].items()]
    paper = "; ".join(f"{k} {_fmt(v)} ms" for k, v in d.get("paper_ms", {}).items())
    notes = [f"Target <= {_fmt(d.get('target_ms', 3.0))} ms; realtime median "
             f"{_fmt(d['realtime']['median_ms'])} ms, {_fmt(d['speedup_median'])}x the general path"
             + (f"; for comparison: {paper}" if paper else "") + ".",
             f"Stages are timed in a separate pass with CUDA events between device stages (which cost a little); "
             f"max |realtime - general| {_fmt(d.get('max_abs_diff_mm_vs_general'))} mm; set-up "
             f"{_fmt(d.get('setup_s'))} s."]
    notes += [f"{k}: {v}" for k, v in d.items() if any(w in k for w in ("caveat", "note", "warning"))]
    if d.get("quick"):
        notes.append("**quick smoke run** (not a measurement).")
    return head + "\n\n" + table(["method / stage", "median ms", "p99 ms"], rows) + "\n\n" + " ".join(notes)


def render_e2e_variants(d: dict) -> str:
    """``bench_e2e_variants.py``: set-ups of the one-frame path side by side, taking turns in one process."""
    head = (f"One frame host to host, set-ups side by side in one process (turns of {d['block']} frames, "
            f"{d['rounds']} turns each; {d['frames']:,} distinct frames) on {d['card']} (torch {d['torch']}, CUDA "
            f"{d.get('cuda')}, warp {d.get('warp')}); grid {d['grid']}, "
            f"{'LocalizationNet' if d['localizer'] else 'centre of mass only'}, weights "
            f"{'from ' + Path(d['checkpoint']).name if d.get('checkpoint') else 'random'}.")
    names = list(d["variants"])
    stages = list(next(iter(d["variants"].values()))["stage_median_ms"])
    rows = [[name, ", ".join(f"{k}={v}" for k, v in v["kwargs"].items()) or "(defaults)", v["realtime"]["median_ms"],
             v["realtime"]["p99_ms"], v["median_ratio_to_first"], v["max_abs_diff_mm_vs_first"],
             *(v["stage_median_ms"][k] for k in stages)] for name, v in d["variants"].items()]
    note = (f"Ratio: median over the first row's ({names[0]}); |diff|: the largest joint difference from it (mm). "
            "Stage medians from a separate timed pass (CUDA events between the device stages).")
    if d.get("quick"):
        note += " **quick smoke run** (not a measurement)."
    return head + "\n\n" + table(["variant", "arguments", "median ms", "p99 ms", "ratio", "|diff| mm",
                                   *(f"{k} ms" for k in stages)], rows) + "\n\n" + note


def render_train(d: dict) -> str:
    """``bench_train.py``: training-step throughput with the real data path against pre-made inputs."""
    head = (f"Training step (`--fast`: Adam, MSE, amp {d['amp']}, channels_last {d['channels_last']} unless a row says otherwise) on {d['card']}, "
            f"torch {d['torch']}; batch {d['batch']}, grid {d['grid']}, {d['loader_workers']} loader workers, "
            f"{d['steps']} timed steps after {d['warmup']}, store of {d['frames']:,} frames"
            + (" (**quick smoke run**)" if d.get("quick") else "") + ".")

    def precision(r):  # per row where the row says (rows of one run may differ), else the header's
        if "amp" not in r:
            return None
        return f"{r['amp']}{', channels_last' if r.get('channels_last') else ''}"
    rows = [(k, r.get("frames_per_s"), r.get("ms_per_step"), precision(r), r.get("voxelizer"),
             r.get("loss", r.get("error"))) for k, r in d["rows"].items()]
    columns = ["variant", "frames/s", "ms/step", "amp (row)", "voxelizer", "loss"]
    if any(r.get("peak_memory_mb") is not None for r in d["rows"].values()):  # later runs record it
        rows = [row + (r.get("peak_memory_mb"),) for row, r in zip(rows, d["rows"].values())]
        columns.append("peak MiB")
    ratios = ", ".join(f"{k.replace('_over_', ' / ')} {v:.3f}" for k, v in d["ratios"].items())
    out = head + "\n\n" + table(columns, rows)
    out += f"\n\nRatios: {ratios}." if ratios else ""
    inf = d.get("inference_fp32_eager") or []
    if inf:
        out += "\n\nEager fp32 inference, input on the device:\n\n" + table(
            ["batch", "ms/frame", "frames/s"], [(r["batch"], r.get("ms_per_frame", r.get("error")),
                                                r.get("frames_per_s")) for r in inf])
    return out


def render_gather(d: dict) -> str:
    """``bench_gather.py``: the first block dense against the gather stem (inference) and block (training)."""
    ms, ratio, diff = d["ms_per_frame"], d["ratios"], d["max_abs_diff"]
    rows = [("inference: dense first block", ms["inference_dense"], None, None),
            ("inference: gather stem", ms["inference_gather_stem"], ratio["inference_dense_over_gather_stem"],
             diff["inference"]),
            ("training (forward + backward): dense first block", ms["training_dense"], None, None),
            ("training: gather block", ms["training_gather_block"], ratio["training_dense_over_gather_block"],
             diff["training"])]
    if "training_gather_block_matmul" in ms:  # later runs: conv1 on the tiles as a matmul too
        rows.append(("training: gather block, conv1 as a matmul", ms["training_gather_block_matmul"],
                     ms["training_dense"] / ms["training_gather_block_matmul"], None))
    return (f"The first block (conv-BN-ReLU x2, max-pool) on {d['frames']} frames at {d['grid']}^3, float32, "
            f"{d.get('threads')} threads, torch {d['torch']}; median of {d['repeats']} warm calls.\n\n"
            + table(["what", "ms/frame", "dense / gather", "max abs difference"], rows))


def render_preprocess(d: dict) -> str:
    """``bench_preprocess.py``: the whole set through ``fastv2c preprocess`` against the pure NumPy loader."""
    rr = d["random_read"]
    rows = [("frames", f"{d['frames']:,}"), ("raw `.bin` MB", d["raw_bin_bytes"] / 1e6),
            ("`fastv2c preprocess` s", d["preprocess_full_set_s"]), ("pure NumPy loader s", d["naive_full_set_s"]),
            ("speed-up", d["speedup"]), ("max reference-point difference mm", d["max_ref_difference_mm"]),
            ("store / raw size", d["store_over_raw"]),
            (f"random frame read, page cache dropped ({rr['frames']} reads): median / p95 ms",
             f"{_fmt(rr['cold_median_ms'])} / {_fmt(rr['cold_p95_ms'])}"),
            ("random frame read, warm: median ms", rr["warm_median_ms"])]
    return (f"{d['cpu_cores']} CPU cores; page cache dropped ({d['cache_drop']}) before each timed run.\n\n"
            + table(["quantity", "measured"], rows))


def render_datasets(d: dict) -> str:
    """``bench_datasets.py``: the same generator sequences in each data set's layout, preprocessed."""
    rows = [(r["format"], f"{r['frames']:,}", r["preprocess_s"], r["frames_per_s"], r["vs_msra"],
             r["raw_bytes"] / 1e6, r["store_bytes"] / 1e6, r["store_over_raw"], f"{r['real_frames']:,}",
             r["extrapolated_real_s"] / 60) for r in d["rows"]]
    return (f"{d['frames_per_sequence']} frames a sequence, {d['cores']} cores; {d['note']}.\n\n"
            + table(["layout", "frames", "preprocess s", "frames/s", "vs MSRA", "raw MB", "store MB", "store / raw",
                     "real set frames", "real set extrapolated, min"], rows))


def render_live(d: dict) -> str:
    """``bench_live.py``: the live loop's engines side by side, and accuracy at each camera (one engine's,
    or every engine's where the run measured each)."""
    lat = d["latency"]
    base = "torch" if "torch" in lat else next(iter(lat))
    rows = [(name, r["frames_per_s"], r["frames_per_s"] / lat[base]["frames_per_s"],
             r.get("median_ms", {}).get("network"), r.get("p99_ms", {}).get("network"),
             r.get("median_ms", {}).get("total"), r.get("p99_ms", {}).get("total"),
             f"{r['found']} / {r['frames']}" if "found" in r else r["frames"]) for name, r in lat.items()]
    acc = []
    for cam, r in d.get("accuracy", {}).items():
        for engine, e in (r["engines"].items() if "engines" in r else [(d["fastest_engine"], r)]):
            acc.append((cam, engine, f"{e['found']} / {e['frames']}", e["mean_error_mm"], e["median_error_mm"]))
    load = d.get("load_average_before")
    out = (f"Recorded streams played back through `run_live` on {d['cores']} cores ({d.get('torch_threads')} torch "
           f"threads), {d['frames_per_stream']} frames a stream, weights `{Path(d['checkpoint']).name}`; latency on "
           f"the {d['latency_camera']} stream" + (f", median of {d['repeats']} repeats" if d.get("repeats") else "")
           + (f", load average {load[0]:.1f} before" if load else "") + f"; fastest engine: {d['fastest_engine']}.\n\n"
           + table(["engine", "frames/s", f"vs {base}", "network ms median", "network ms p99", "whole frame ms median",
                    "whole frame ms p99", "found"], rows))
    if acc:
        out += "\n\nAccuracy against the renderer's joints, each camera's stream:\n\n" + table(
            ["camera", "engine", "found", "mean joint error mm", "median mm"], acc)
    return out


def render_heads(d: dict) -> str:
    """``bench_heads.py``: the heads and dropouts trained side by side on one small grid."""
    c, b = d["config"], d["baselines_mm"]
    rows = [(r["name"], r["head"], r["dropout"], r["lr"], r["parameters"], r["mean_error_mm"], r["median_error_mm"],
             r["train_seconds"]) for r in d["runs"]]
    return (f"Grid {c['grid']}, batch {c['batch']}, {c['steps']} steps ({c['schedule']} schedule), subject "
            f"{c['test_subject']} held out, refs {c['refs']!r}, {c['threads']} threads; evaluated on {b['frames']} "
            f"held-out frames. Baselines: the joints placed at the reference point {b['joints_at_ref']:.1f} mm, the "
            f"reference point plus the mean offset {b['ref_plus_mean_offset']:.1f} mm.\n\n"
            + table(["run", "head", "dropout", "lr", "parameters", "mean mm", "median mm", "train s"], rows))


def render_generic(d, depth=0) -> str:
    """Flat ``key: value`` lines for results without a dedicated renderer."""
    lines = []
    for k, v in d.items():
        if isinstance(v, dict) and depth < 2:
            lines.append(f"{'  ' * depth}- {k}:")
            lines.append(render_generic(v, depth + 1))
        elif not isinstance(v, (list, dict)):
            lines.append(f"{'  ' * depth}- {k}: {_fmt(v)}")
    return "\n".join(lines)


RENDERERS = {"bench_voxelize_gpu.json": render_voxelize_gpu, "bench_voxelize_cpu.json": render_voxelize_cpu,
             "profile_forward.json": render_profile_forward, "bench_e2e.json": render_e2e,
             "bench_gather.json": render_gather, "bench_preprocess.json": render_preprocess,
             "bench_heads.json": render_heads}


def renderer_for(name: str):
    if name.startswith(("eval_", "fold")):
        return render_evaluation
    if name.startswith("inference"):
        return render_inference
    if name.startswith("bench_train"):  # bench_train.json and named-row runs (bench_train_rows*.json)
        return render_train
    if name.startswith("bench_datasets"):
        return render_datasets
    if name.startswith("bench_live"):
        return render_live
    if name.startswith("bench_e2e_variants"):
        return render_e2e_variants
    if name.startswith("bench_e2e"):  # bench_e2e.json and a baseline's run beside it (bench_e2e_before.json)
        return render_e2e
    return RENDERERS.get(name, render_generic)


# --- training logs -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainingRun:
    """What one ``fastv2c train`` metrics log says about its run."""

    fold: int | None
    head: str
    options: str
    steps: int
    batch: int
    span_s: float          # start event -> final event
    steady_frames_per_s: float | None  # median of the logged frames/s after the first epoch
    held_out_mm: list      # after each epoch (the run's own held-out check)


def training_run(records: list) -> TrainingRun | None:
    start = next((r for r in records if r.get("event") == "start"), None)
    final = next((r for r in reversed(records) if r.get("event") == "final"), None)
    if start is None or final is None:
        return None
    train = start.get("config", {}).get("train", {})
    steps = [r for r in records if "event" not in r and "frames_per_s" in r]
    steady = [r["frames_per_s"] for r in steps if r.get("epoch", 0) >= 1]
    opts = [f"dropout {train.get('dropout', 0):g}", f"amp {train.get('amp')}"]
    opts += [name.replace("_", " ") for name in ("compile", "gather_block") if train.get(name)]
    opts += ["fixed tile capacity"] if train.get("gather_block") and train.get("gather_tiles") == "fixed" else []
    opts += ["conv1 as a matmul"] if train.get("gather_block") and train.get("gather_first") == "matmul" else []
    opts.append(f"voxels: {'C++ in the loader workers' if train.get('voxelize') == 'loader' else 'Warp in the step'}")
    batch = train.get("batch_size") or 64
    return TrainingRun(fold=train.get("test_subject"), head=train.get("head", "?"), options=", ".join(opts),
                       steps=final.get("step", 0), batch=batch,
                       span_s=final["time"] - start["time"],
                       steady_frames_per_s=statistics.median(steady) if steady else None,
                       held_out_mm=[r["eval_mm"] for r in records if r.get("event") == "epoch_end"])


def training_run_of(path: Path) -> TrainingRun | None:
    """The run of a metrics log, or of the log that belongs to an evaluation JSON."""
    log_path = training_log_of(path)
    if log_path is None:
        return None
    return training_run([json.loads(x) for x in log_path.read_text().splitlines() if x.strip()])


def _fmt_rate(x: float | None) -> str:
    return "-" if x is None else f"{x:,.0f}"


def render_training_logs(srcs: list[Source]) -> str:
    rows = []
    for s in srcs:
        run = training_run(load(s))
        if run is None:
            continue
        rows.append((f"`{s.rel}`", run.fold, run.head, run.options, f"{run.steps:,} x {run.batch} = {run.steps * run.batch:,}",
                     f"{run.span_s:.0f}", _fmt_rate(run.steady_frames_per_s), " / ".join(f"{e:.2f}" for e in run.held_out_mm),
                     f"{s.date}{' · v' + str(s.generator) if s.generator else ''}", f"`{s.command}`"))
    if not rows:
        return ""
    return ("`fastv2c train` runs, from their metrics logs: the span is the log's start event to its final event "
            "(compilation and the per-epoch held-out checks included, Python start-up not); steady frames/s is "
            "the median of the logged rates after the first epoch; held-out mm is the run's own check on 256 "
            "held-out frames after each epoch.\n\n"
            + table(["log", "fold", "head", "options", "steps x batch = frames", "span s", "steady frames/s",
                     "held-out mm per epoch", "date · generator", "command"], rows))


# --- the group blocks --------------------------------------------------------------------------------

def by_machine(srcs: list[Source]) -> dict[tuple[str, str], list[Source]]:
    """``{(folder, machine): sources}``: folders in the order met, each folder's own machine first."""
    folders = list(dict.fromkeys(s.folder for s in srcs))
    out: dict[tuple[str, str], list[Source]] = {}
    for s in sorted(srcs, key=lambda s: (folders.index(s.folder), not s.own_machine)):
        out.setdefault((s.folder, s.machine), []).append(s)
    return out


def render_file(s: Source) -> str:
    data = load(s)
    try:
        body = renderer_for(s.path.name)(data)
    except (KeyError, IndexError, TypeError, AttributeError) as e:  # written by another version of its script
        log.warning("%s: not in the layout its renderer expects (%s: %s); shown as key: value lines",
                    s.path, type(e).__name__, e)
        body = render_generic(data) if isinstance(data, dict) else f"({len(data)} records)"
    note = f"\n\n{s.note}" if s.note else ""
    return f"#### `{s.rel}`\n\n{s.stamp()}{note}\n\n{body}"


def render_recorded(srcs: list[Source]) -> str:
    rows = [(r.entry["what"], r.entry["figure"], r.date, r.machine, f"`{r.command}`", r.note or "-") for r in srcs]
    return ("Figures printed by the command named but not kept as a file:\n\n"
            + table(["what", "figure", "date", "machine", "command", "source"], rows))


def render_group(srcs: list[Source], group: str) -> str:
    """Every result of one group, machine by machine, the newest first within each."""
    parts = []
    for (folder, machine), items in by_machine(srcs).items():
        files = sorted((s for s in items if s.path is not None and s.path.suffix == ".json" and s.render),
                       key=lambda s: (s.date, s.rel), reverse=True)
        logs = [s for s in items if s.path is not None and s.path.suffix == ".jsonl" and s.render]
        recorded = [s for s in items if s.path is None]
        skipped = [s for s in items if s.path is not None and not s.render]
        section = [f"### {machine} (`docs/results/{folder}/`)"]
        if group == "training" and logs:
            section.append(render_training_logs(logs))
        section += [render_file(s) for s in files]
        if recorded:
            section.append(render_recorded(recorded))
        if skipped:
            section.append("Kept, not shown here: " + "; ".join(f"`{s.rel}` ({s.why})" for s in skipped) + ".")
        if len(section) > 1:
            parts.append("\n\n".join(section))
    return "\n\n".join(parts) if parts else "(no results in this group yet)"


def render_machines(srcs: list[Source], results: Path) -> str:
    """One row per machine that measured something: its folder, its description and what it measured."""
    rows, seen = [], {}
    for s in srcs:
        seen.setdefault((s.folder, s.machine), []).append(s)
    for (folder, machine), items in seen.items():
        desc = load_sources(results / folder)["machine"]
        details = desc.get("details", "") if machine == desc.get("label") else ""
        dates = sorted({s.date for s in items})
        span = dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}"
        rows.append((f"`docs/results/{folder}/`", machine, details or "-", len(items), span))
    return table(["folder", "machine", "details", "results", "dates"], rows)


def render_backends(srcs: list[Source]) -> str | None:
    """One table of every voxelizer back end: the CPU benchmark's rows per machine, the GPU one's per card."""
    rows = []
    for s in srcs:
        if s.path is None or not s.render:
            continue
        if s.path.name == "bench_voxelize_cpu.json":
            d = load(s)
            t64, t8 = d["cases"]["batch64"]["us_per_frame_median"], d["cases"]["batch8"]["us_per_frame_median"]
            threads = d["machine"].get("threads_all")
            rows += [(f"{s.machine}, {s.date}", label.replace("all threads", f"{threads} threads"), "uint8",
                      t8.get(key), t64[key], None) for label, key in CPU_BACKENDS if key in t64]
        elif s.path.name == "bench_voxelize_gpu.json":
            b = load(s)["batches"]
            for dtype in ("float32", "bf16", "uint8"):
                for label, key in GPU_BACKENDS:
                    def cell(n):
                        return b.get(n, {}).get("rows", {}).get(dtype, {}).get(key, {}).get("per_frame_us")
                    rows.append((f"{s.machine}, {s.date}", label, dtype, None, cell("64"), cell("256")))
    if not rows:
        return None
    return ("Every back end of `fastv2c.voxelize_depth` on one page, us per frame (median), from "
            "`bench/bench_voxelize_cpu.py` (CPUs: batch 8 and 64) and `bench/bench_voxelize_gpu.py` "
            "(GPUs: batch 64 and 256, depth already on the GPU). Ratios are only meaningful within one "
            "machine.\n\n" + table(["machine, date", "back end", "grid dtype", "batch 8", "batch 64", "batch 256"], rows))


#: (label, key) of the CPU benchmark's methods in the back-end table.
CPU_BACKENDS = [("NumPy, the V2V-PoseNet way", "a_v2v_numpy"), ("NumPy, best vectorised", "b_numpy_vectorised"),
                ("numba", "c_numba"), ("C++ (`backend='cpp'`), 1 thread", "d_cpp_1t"),
                ("C++, all threads", "d_cpp_all"), ("Warp CPU device (`backend='warp'`, CPU tensors)", "f_warp_cpu"),
                ("floor: `out.fill(0)`", "e_fill_floor")]
GPU_BACKENDS = [("Warp CUDA kernel", "warp_kernel"), ("Warp CUDA, public function", "warp_api"),
                ("torch-only scatter", "torch"), ("floor: `zero_()`", "floor_zero")]


# --- the 9-fold protocol -----------------------------------------------------------------------------

FOLD_FILE = re.compile(r"fold(\d+)\.json")


def fold_table(srcs: list[Source]) -> dict[int, tuple[Source, dict]]:
    """``{K: (source, evaluation)}`` of every ``folds-v2/foldK.json``; a fold found twice, or a file whose
    held-out subject is not its K, is an error."""
    folds: dict[int, tuple[Source, dict]] = {}
    for s in srcs:
        m = FOLD_FILE.fullmatch(s.path.name) if s.path is not None and s.group == "folds" else None
        if not m:
            continue
        k, d = int(m.group(1)), load(s)
        if d.get("test_subject") != k:
            raise ValueError(f"{s.path}: named fold {k} but holds subject {d.get('test_subject')!r} out")
        if k in folds:
            raise ValueError(f"fold {k} is in both {folds[k][0].path} and {s.path}: keep one")
        folds[k] = (s, d)
    heads = {d["head"] for _, d in folds.values()}
    if len(heads) > 1:
        raise ValueError(f"the 9-fold table takes one head; the fold files hold {sorted(heads)}")
    return dict(sorted(folds.items()))


def fold_summary(folds: dict) -> tuple[float, float | None]:
    means = [d["mean_error_mm"] for _, d in folds.values()]
    return statistics.mean(means), statistics.stdev(means) if len(means) > 1 else None


def localize_seconds(fold_json: Path) -> float | None:
    """The ``localize_s N`` line of a fold's ``foldK_localize.log`` (``bench/gpu_train.sh`` writes it), if any."""
    log = fold_json.with_name(f"{fold_json.stem}_localize.log")
    m = re.search(r"^localize_s (\d+(?:\.\d+)?)$", log.read_text(), re.M) if log.is_file() else None
    return float(m.group(1)) if m else None


def fold_seconds(fold_json: Path, evaluation: dict) -> tuple[float, float, float] | None:
    """``(localize, train, evaluate)`` seconds of one fold's evaluation JSON (its ``_localize.log``'s
    ``localize_s``, its training log's start-to-final span, the evaluation's own ``seconds``); ``None``
    when the localize time or the training log is not recorded."""
    run, loc = training_run_of(fold_json), localize_seconds(fold_json)
    if run is None or loc is None:
        return None
    return loc, run.span_s, float(evaluation["seconds"])


def protocol_time(folds: dict) -> str:
    """The folds' localize + train + evaluation seconds, summed where every part was recorded."""
    parts = [sum(t) for t in (fold_seconds(s.path, d) for s, d in folds.values()) if t is not None]
    if not parts:
        return ""
    return (f" Localize + train + evaluate: {statistics.mean(parts):.0f} s a fold on average over the {len(parts)} "
            f"fold{'s' if len(parts) > 1 else ''} with all three recorded, {statistics.mean(parts) * 9 / 60:.1f} "
            "minutes for nine such folds.")


def render_folds(srcs: list[Source]) -> str:
    folds = fold_table(srcs)
    if not folds:
        return f"(no `docs/results/<machine>/{FOLDS_DIR}/foldK.json` yet)"
    rows = []
    for k, (s, d) in folds.items():
        run, loc = training_run_of(s.path), localize_seconds(s.path)
        rows.append((k, f"{d['frames_evaluated']:,} / {d['frames_in_fold']:,}", f"{d['mean_error_mm']:.2f}",
                     f"{d['median_error_mm']:.2f}", f"{100 * d['success_at_mm']['20']:.1f}%",
                     f"{loc:.0f}" if loc is not None else "-", f"{run.span_s:.0f}" if run else "-",
                     f"{d['seconds']:.0f}", s.card or s.machine, s.date, f"`{s.command}`", f"`{s.rel}`"))
    mean, sd = fold_summary(folds)
    missing = [k for k in PROTOCOL_FOLDS if k not in folds]
    head = next(iter(folds.values()))[1]["head"]
    summary = (f"{len(folds)} of {len(PROTOCOL_FOLDS)} folds, {head} head: mean of the fold means **{mean:.2f} mm**"
               + (f", standard deviation {sd:.2f} mm (sample, n - 1)" if sd is not None else "") + "."
               + (f" Not run yet: fold{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))}." if missing else "")
               + protocol_time(folds))
    return ("Fold K holds subject K out: a LocalizationNet trained for the fold gives the reference points, "
            "`fastv2c train --fast` trains 3 epochs on the other eight subjects, and `fastv2c evaluate` scores "
            "every held-out frame. One row per `docs/results/<machine>/" + FOLDS_DIR + "/foldK.json`; localize s "
            "is `fastv2c localize`'s wall time (its log's `localize_s`; `-` where the fold applied shipped "
            "weights), train s the training log's start-to-final span, evaluate s the evaluation's own "
            "`seconds`.\n\n"
            + table(["fold", "frames", "mean mm", "median mm", "within 20 mm", "localize s", "train s", "evaluate s",
                     "card", "date", "command", "file"], rows) + "\n\n" + summary)


# --- the headline table ------------------------------------------------------------------------------

def _row(d: dict, batch: int, variant: str) -> dict:
    """The inference row of ``batch`` whose variant starts with ``variant`` (KeyError if the file has none)."""
    for r in d["rows"]:
        if r["batch"] == batch and r["variant"].startswith(variant) and "error" not in r:
            return r
    raise KeyError(f"no {variant!r} row at batch {batch}")


def _warp_voxelizer(d: dict) -> str:
    r = d["batches"]["256"]["rows"]["float32"]
    kernel, api, floor = (r[k]["per_frame_us"] for k in ("warp_kernel", "warp_api", "floor_zero"))
    return (f"{kernel:.2f} us a frame (batch 256, float32 grids; {kernel / floor:.2f}x the `zero_()` of the output); "
            f"{api:.2f} us through the public `voxelize_depth`")


def _cpp_voxelizer(d: dict) -> str:
    c = d["cases"]["batch64"]
    t, ratio = c["us_per_frame_median"], c["ratios_median"]
    return (f"batch 64, 88^3 uint8: 2 threads {t['d_cpp_all']:.1f} us a frame against the 2-thread fill floor "
            f"{t['e_fill_floor_all']:.1f} us ({ratio['cpp_all_over_floor_all']:.2f}x); 1 thread {t['d_cpp_1t']:.1f} "
            f"against `out.fill(0)` {t['e_fill_floor']:.1f} ({ratio['cpp_1t_over_floor']:.2f}x)")


def _fastest_gpu(d: dict) -> str:
    fast, eager = _row(d, 64, "gather stem (matmul)"), _row(d, 64, "eager fp32")
    return (f"{fast['ms_per_frame']:.3f} ms a frame ({eager['ms_per_frame'] / fast['ms_per_frame']:.2f}x eager "
            f"float32's {eager['ms_per_frame']:.3f}; the paper's figure on a P100: 0.185 ms)")


def _fastest_and_fixed_gpu(d: dict) -> str:
    fixed = _row(d, 64, "gather stem (matmul), fixed tiles")
    return (_fastest_gpu(d).replace("a frame (", "a frame, `FastPredictor.fastest` (", 1)
            + f"; the same with the tiles fixed, the whole network compiled and replayed from a CUDA graph "
              f"{fixed['ms_per_frame']:.3f} ms")


#: What a bench_e2e_variants row computed, for files that predate the recorded settings (their
#: rows' names then: ``host`` and ``gather`` had the centre of mass on the host, the default then).
_OLD_VARIANTS = {"host": ("host", False, None), "device-centre": ("device", False, None),
                 "gather": ("host", True, None), "gather-device-centre": ("device", True, None),
                 "gather-compiled-device-centre": ("device", True, "max-autotune")}


def _variant(d: dict, centre: str, gather: bool, compiled: str | None) -> dict:
    """The row of ``d`` that computed the centre of mass on ``centre``, with or without the gather stem
    and ``torch.compile`` mode (KeyError if none did)."""
    for name, row in d["variants"].items():
        settings = (row["centre"], row["gather_stem"], row["compile_mode"]) if "centre" in row else _OLD_VARIANTS.get(name)
        if settings == (centre, gather, compiled):
            return row
    raise KeyError(f"no variant with centre={centre!r}, gather_stem={gather}, compile_mode={compiled!r}")


def _e2e_variants(plain: dict, compiled: dict) -> str:
    host, dev = _variant(plain, "host", False, None)["realtime"], _variant(plain, "device", False, None)["realtime"]
    fast = min((r for r in compiled["variants"].values() if r.get("compile_mode")),
               key=lambda r: r["realtime"]["median_ms"])
    base = _variant(compiled, "host", False, None)["realtime"]
    what = ("the fixed-tile gather stem and the rest of the network" if fast["gather_stem"] else "the network")
    return (f"median {dev['median_ms']:.2f} ms, p99 {dev['p99_ms']:.2f} (the centre of mass on the device, CUDA's "
            f"default) against {host['median_ms']:.2f} / {host['p99_ms']:.2f} with it on the host, side by side; "
            f"with {what} compiled into the graphs (`compile_mode=\"{fast['compile_mode']}\"`, "
            f"{fast['setup_s']:.0f} s of set-up) {fast['realtime']['median_ms']:.2f} / {fast['realtime']['p99_ms']:.2f} "
            f"against {base['median_ms']:.2f} / {base['p99_ms']:.2f} ({plain['frames']} frames each, in turns)")


def _e2e_compiled(d: dict) -> str:
    """The fastest compiled variant of one ``bench_e2e_variants`` run against its uncompiled host-centre
    row, with the stages that moved (LocalizationNet's, the network's, the inverse's)."""
    fast = min((r for r in d["variants"].values() if r.get("compile_mode")), key=lambda r: r["realtime"]["median_ms"])
    base = _variant(d, "host", False, None)["realtime"]
    what = "the fixed-tile gather stem, the rest of the network" if fast["gather_stem"] else "the network"
    st = fast["stage_median_ms"]
    return (f"median {fast['realtime']['median_ms']:.2f} ms, p99 {fast['realtime']['p99_ms']:.2f} ({what} and "
            f"LocalizationNet compiled into the device graphs, `compile_mode=\"{fast['compile_mode']}\"`, "
            f"{fast['setup_s']:.0f} s of set-up; the inverse to mm in the graph) against {base['median_ms']:.2f} / "
            f"{base['p99_ms']:.2f} with the centre on the host, nothing compiled, side by side; its stages: segment "
            f"{st['segment']:.2f} (host), localize {st['localize']:.2f}, network {st['network']:.2f}, inverse "
            f"{st['inverse']:.2f} ms ({d['frames']} frames each, in turns)")


def _whole_folds(*srcs: Source) -> str:
    """Each fold's three commands' own times (its ``_localize.log``'s ``localize_s``, the training span,
    the evaluation's seconds) and their sum, nine times the mean sum, and the held-out errors, from the
    folds' evaluation JSONs among ``srcs`` (their training logs are the other files)."""
    parts, totals = [], []
    for src in (s for s in srcs if s.path.suffix == ".json"):
        evaluation = load(src)
        times = fold_seconds(src.path, evaluation)
        if times is None:
            raise KeyError(f"{src.path.stem}_localize.log's localize_s or the training span")
        loc, train, ev = times
        totals.append(sum(times))
        parts.append(f"fold {evaluation['test_subject']}: {sum(times):.0f} s (`fastv2c localize` {loc:.0f} s, 3 "
                     f"epochs of `fastv2c train --fast` {train:.0f} s, `fastv2c evaluate` {ev:.0f} s), held-out mean "
                     f"{evaluation['mean_error_mm']:.2f} mm ({evaluation['head']} head)")
    such = "nine such folds" if len(totals) == 1 else "nine folds at their mean"
    return "; ".join(parts) + f"; {such} {9 * statistics.mean(totals) / 60:.1f} minutes"


def _localize_graph(d: dict) -> str:
    eager, graphed = d["runs"]["current"], d["runs"]["current_cuda_graph"]
    return (f"{graphed['fit_s']:.1f} s with the step replayed from a CUDA graph (`fastv2c localize`'s default) "
            f"against {eager['fit_s']:.1f} s eager, side by side ({eager['epochs']} epochs of "
            f"{eager['train_frames']:,} frames, fold {d['fold']}); held-out reference error "
            f"{graphed['loc_error_mm']['test']:.2f} against {eager['loc_error_mm']['test']:.2f} mm")


def _training_pair(fixed: list, listed: list) -> str:
    a, b = training_run(fixed), training_run(listed)
    return (f"{a.span_s:.0f} s, {a.head} head, the gather block on a fixed tile capacity (`--fast`'s choice on a "
            f"GPU) against {b.span_s:.0f} s with its tiles listed, one after the other on one machine ({b.options}; "
            f"{a.steps * a.batch:,} frames)")


def _e2e(d: dict) -> str:
    rt = d["realtime"]
    return (f"median {rt['median_ms']:.2f} ms, p99 {rt['p99_ms']:.2f} ms over {d['frames']:,} frames "
            f"(`RealtimeEstimator`: LocalizationNet, {d['dtype']}, CUDA graphs; segmentation stage "
            f"{d['stages']['segment']['median_ms']:.2f} ms)")


def _training(*logs: list) -> str:
    runs = [training_run(records) for records in logs]
    spans = [r.span_s for r in runs]
    head = runs[0].head
    if len(runs) == 1:
        return f"{spans[0]:.0f} s, {head} head ({runs[0].options}; {runs[0].steps * runs[0].batch:,} frames)"
    return (f"{min(spans):.0f}-{max(spans):.0f} s, {head} head, folds "
            + ", ".join(str(r.fold) for r in runs) + f" ({runs[0].options})")


def _preprocess(d: dict) -> str:
    return (f"{d['preprocess_full_set_s']:.1f} s for {d['frames']:,} frames ({d['speedup']:.1f}x the pure NumPy "
            f"loader's {d['naive_full_set_s']:.0f} s); store {d['store_over_raw']:.2f} of the raw `.bin` size")


def _live(d: dict) -> str:
    lat = sorted(d["latency"].items(), key=lambda kv: -kv[1]["frames_per_s"])
    return (", ".join(f"{name} {r['frames_per_s']:.2f}" for name, r in lat)
            + f" frames/s (whole loop, {d['latency_camera']} stream)")


def _cpu_inference(d: dict) -> str:
    fast1, fast4, eager1 = _row(d, 1, "+ gather stem"), _row(d, 4, "+ gather stem"), _row(d, 1, "eager fp32")
    bf16 = fast1["precision"] == "bf16"
    return (f"`FastPredictor.fastest` ({'bf16' if bf16 else 'float32: no bf16 instructions'}) "
            f"{fast1['ms_per_frame']:.1f} ms a frame at batch 1 ({fast4['ms_per_frame']:.1f} at batch 4); eager "
            f"float32 {eager1['ms_per_frame']:.0f} ms" + (". The bf16 figure needs bf16 instructions (AMX or "
                                                          "AVX512-BF16)" if bf16 else ""))


def _evaluation(d: dict) -> str:
    return (f"{d['mean_error_mm']:.2f} mm mean joint error on all {d['frames_evaluated']:,} held-out frames "
            f"(median {d['median_error_mm']:.2f}; {100 * d['success_at_mm']['20']:.1f}% of frames with every joint "
            f"within 20 mm)")


def _demo_evaluation(d: dict) -> str:
    return (f"{d['mean_error_mm']:.2f} mm mean joint error on {d['frames_evaluated']} held-out frames (median "
            f"{d['median_error_mm']:.2f}; {100 * d['success_at_mm']['20']:.0f}% of frames with every joint within 20 mm)")


@dataclass(frozen=True)
class Headline:
    """One row of the headline table: what, and the figure made from the files (``rel`` under the results
    folder; ``folder#id`` for a recorded figure, whose own text is the figure)."""

    what: str
    rels: tuple[str, ...]
    figure: Callable[..., str] | None = None
    sources: bool = False  # the figure is made from the files' Sources (their paths find their logs)


HEADLINES = (
    Headline("Warp voxelizer, depth crops on the GPU -> 88^3 grids", ("h100/bench_voxelize_gpu.json",), _warp_voxelizer),
    Headline("C++ voxelizer against the memory floor", ("cpu-2core/bench_voxelize_cpu.json",), _cpp_voxelizer),
    Headline("FastV2CNet forward, batch 64, `FastPredictor.fastest` (gather stem + compiled tail, bf16)",
             ("h100/2026-12-17/inference_compile.json",), _fastest_gpu),
    Headline("FastV2CNet forward, batch 64", ("h200/inference_compile_generator.json",), _fastest_and_fixed_gpu),
    Headline("One frame, depth image on the host -> 21 joints in mm on the host (`bench_e2e`)",
             ("h100/bench_e2e.json",), _e2e),
    Headline("One frame, depth image on the host -> 21 joints in mm on the host (`bench_e2e_variants`)",
             ("h200/bench_e2e_variants_one_graph.json", "h200/bench_e2e_variants_one_graph_compiled.json"),
             _e2e_variants),
    Headline("One frame, depth image on the host -> 21 joints in mm on the host, compiled (`bench_e2e_variants`)",
             ("h200/bench_e2e_variants_inverse_compiled.json",), _e2e_compiled),
    Headline("One frame, depth image on the host -> 21 joints in mm on the host, compiled (`bench_e2e_variants`)",
             ("h100/bench_e2e_variants_inverse_compiled.json",), _e2e_compiled),
    Headline("3 training epochs of a fold (`fastv2c train --fast`), the shipped recipe",
             tuple(f"h100/folds-v2/fold{k}_train_metrics.jsonl" for k in (0, 1, 2, 4)), _training),
    Headline("3 training epochs of a fold (`fastv2c train --fast`), the shipped recipe",
             ("h200/train_fold3_fast_fixed_metrics.jsonl", "h200/train_fold3_fast_listed_metrics.jsonl"),
             _training_pair),
    Headline("LocalizationNet training for a fold (`fastv2c localize`'s fit)", ("h200/bench_localize_graph.json",),
             _localize_graph),
    Headline("One fold of the protocol, every part timed (localize, train, evaluate)",
             ("h200/eval_fold0_fast.json", "h200/train_fold0_fast_metrics.jsonl"), _whole_folds, sources=True),
    Headline("Two folds of the protocol in a row on one machine, every part timed",
             ("h200/eval_fold0_counted.json", "h200/train_fold0_counted_metrics.jsonl", "h200/eval_fold1_counted.json",
              "h200/train_fold1_counted_metrics.jsonl"), _whole_folds, sources=True),
    Headline("Three of four folds of the protocol run one after another on one machine, every part timed",
             tuple(f"h200/{kind}_fold{k}_fast{end}" for k in (5, 6, 8)
                   for kind, end in (("eval", ".json"), ("train", "_metrics.jsonl"))), _whole_folds, sources=True),
    Headline("Three folds of the protocol run one after another on one H100, every part timed",
             tuple(f"h100/{kind}_fold{k}_fast{end}" for k in (0, 1, 2)
                   for kind, end in (("eval", ".json"), ("train", "_metrics.jsonl"))), _whole_folds, sources=True),
    Headline("3 training epochs of a fold (`fastv2c train --fast`), the paper's dense head",
             ("h100/train_fold3_fast_gather_block_metrics.jsonl",), _training),
    Headline("3 training epochs of a fold (`fastv2c train --fast`), the paper's dense head",
             ("h200/weights-v2/train_fold3_dense_d0_metrics.jsonl",), _training),
    Headline("Preprocessing the 76,392-frame set (`fastv2c preprocess`)", ("cpu-2core/bench_preprocess.json",),
             _preprocess),
    Headline("Preprocessing the 76,392-frame set (`fastv2c preprocess`)", ("h100/bench_preprocess.json",),
             _preprocess),
    Headline("Live loop (`fastv2c live`) per CPU engine", ("cpu-2core/bench_live_cpu_engines.json",), _live),
    Headline("CPU inference, FastV2CNet at 88^3, batch 1", ("cpu-2core-xeon/inference.json",), _cpu_inference),
    Headline("CPU inference, FastV2CNet at 88^3, batch 1", ("cpu-2core/inference.json",), _cpu_inference),
    Headline("Accuracy: integral head (the shipped weights), fold 3", ("h200/folds-v2/fold3.json",), _evaluation),
    Headline("Accuracy: the paper's dense head (dropout 0), fold 3", ("h200/weights-v2/eval_fold3_dense_d0.json",),
             _evaluation),
    Headline("Accuracy: the 9-fold protocol so far", ("folds",)),
    Headline("Accuracy: the shipped pair on `make demo`'s 100 held-out frames, on a CPU",
             ("cpu-2core/eval_fold3_demo_shipped.json",), _demo_evaluation),
)


def headline_row(h: Headline, by_rel: dict[str, Source], srcs: list[Source]) -> tuple | None:
    """``(what, figure, machine, date, command)``; None (with a warning) when a file it needs is absent."""
    if h.rels == ("folds",):
        return folds_headline(srcs)
    missing = [r for r in h.rels if r not in by_rel]
    if missing:
        log.warning("headline %r left out: no %s", h.what, ", ".join(missing))
        return None
    used = [by_rel[r] for r in h.rels]
    try:
        if h.figure is None:
            figure = used[0].entry["figure"]
        else:
            figure = h.figure(*used) if h.sources else h.figure(*(load(s) for s in used))
    except (KeyError, IndexError, TypeError) as e:  # a file written by another version of its script
        log.warning("headline %r left out: %s lack %s", h.what, ", ".join(s.rel for s in used), e)
        return None
    gen = sorted({s.generator for s in used if s.generator})
    if gen:
        figure += f"; generator version {', '.join(map(str, gen))}"
    return (h.what, figure, ", ".join(dict.fromkeys(s.machine for s in used)),
            ", ".join(sorted({s.date for s in used})), "; ".join(f"`{c}`" for c in commands_of(used)))


def commands_of(used: list[Source]) -> list[str]:
    """The distinct commands of a row's sources; several folds of one folder entry show its template once."""
    if len(used) == 1:
        return [used[0].command]
    return list(dict.fromkeys((s.command_template or s.command).replace("{K}", "K") for s in used))


def folds_headline(srcs: list[Source]) -> tuple | None:
    folds = fold_table(srcs)
    if not folds:
        return None
    mean, sd = fold_summary(folds)
    each = ", ".join(f"fold {k} {d['mean_error_mm']:.2f}" for k, (_, d) in folds.items())
    figure = (f"{len(folds)} of {len(PROTOCOL_FOLDS)} folds: mean {mean:.2f} mm"
              + (f", standard deviation {sd:.2f}" if sd is not None else "") + f" ({each} mm); generator version 2")
    cards = dict.fromkeys(s.card or s.machine for s, _ in folds.values())
    machines = "; ".join(f"{card} (fold{'s' if len(ks) > 1 else ''} {', '.join(map(str, ks))})" for card, ks in
                         ((c, [k for k, (s, _) in folds.items() if (s.card or s.machine) == c]) for c in cards))
    dates = ", ".join(sorted({s.date for s, _ in folds.values()}))
    return ("Accuracy: the 9-fold protocol so far, integral head", figure, machines, dates,
            "per fold, see [the 9-fold protocol](#the-9-fold-protocol-on-generator-version-2)")


def render_headline(srcs: list[Source]) -> str:
    by_rel = {s.rel: s for s in srcs}
    rows = [row for row in (headline_row(h, by_rel, srcs) for h in HEADLINES) if row is not None]
    return ("Each figure with the machine that measured it (a GPU figure names the card; a CPU figure the CPU "
            "model and whether it has bf16 instructions), the date and the command; the detail is in the "
            "sections below.\n\n" + table(["what", "figure", "machine", "date", "command"], rows))


# --- the doc -----------------------------------------------------------------------------------------

def plot(srcs: list[Source], png: Path) -> bool:
    """Inference ms/frame per variant and batch, one panel per inference.json (with the batch-64
    compiled rows of the inference_compile.json beside it as stars)."""
    files = [s for s in srcs if s.path is not None and s.path.name == "inference.json"]
    if not files:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(2, len(files))
    rows_n = -(-len(files) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(10 * cols, 4.8 * rows_n), squeeze=False)
    for ax in axes.flat[len(files):]:
        ax.set_visible(False)
    for ax, s in zip(axes.flat, files):
        plot_panel(ax, s, plt)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(png)
    return True


def plot_panel(ax, s: Source, plt) -> None:
    d = load(s)
    for v in dict.fromkeys(r["variant"] for r in d["rows"]):
        pts = [(r["batch"], r["ms_per_frame"]) for r in d["rows"] if r["variant"] == v and "error" not in r]
        if pts:
            ax.plot(*zip(*pts), marker="o", label=v)
    compiled = s.path.parent / "inference_compile.json"  # batch-64 torch.compile rows: one point each
    if compiled.exists():
        stars = [r for r in json.loads(compiled.read_text())["rows"] if "compile" in r["variant"] and "error" not in r]
        colours = plt.get_cmap("Dark2")  # apart from the lines' default cycle
        for i, r in enumerate(stars):
            ax.plot([r["batch"]], [r["ms_per_frame"]], marker="*", ms=12, ls="none", color=colours(i % 8),
                    markeredgecolor="k", markeredgewidth=0.5, label=r["variant"])
    if str(d.get("device", "")).startswith("cuda"):  # the paper's figure is a GPU's
        ax.axhline(0.185, color="k", ls="--", lw=1, label="paper's figure 0.185 ms")
    ax.set(xscale="log", yscale="log", xlabel="batch", ylabel="ms per frame", title=f"{s.machine}, {s.date}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))


def render_blocks(srcs: list[Source], results: Path, png_ok: bool) -> dict[str, str]:
    grouped = {g: [s for s in srcs if s.group == g] for g in GROUPS}
    blocks = {"headline": render_headline(srcs), "machines": render_machines(srcs, results),
              "folds": render_folds(srcs)}
    for g in GROUPS:
        items = grouped[g]
        if g == "accuracy":
            blocks["accuracy-v1"] = render_group([s for s in items if s.generator == 1], g)
            items = [s for s in items if s.generator != 1]
        blocks[g] = render_group(items, g)
    backends = render_backends(grouped["voxelizers"])
    if backends:
        blocks["voxelizers"] = "### Every back end, every machine\n\n" + backends + "\n\n" + blocks["voxelizers"]
    if png_ok:
        blocks["inference"] += "\n\n![FastV2CNet forward, ms per frame, per batch](benchmarks.png)"
    return blocks


def fill(text: str, blocks: dict[str, str]) -> str:
    """``text`` with each generated block replaced; the hand-written text around them is kept as it is."""
    for name in BLOCKS:
        b, e = begin(name), end(name)
        if text.count(b) != 1 or text.count(e) != 1 or text.index(b) > text.index(e):
            raise ValueError(f"the doc needs exactly one {b} ... {e} pair, in that order")
        body = f"{b}\n<!-- generated by bench/report.py from docs/results; do not edit by hand -->\n\n{blocks[name]}\n\n{e}"
        text = text[:text.index(b)] + body + text[text.index(e) + len(e):]
    return text


def skeleton() -> str:
    """A doc with every generated block and no hand-written text, for a fresh results folder."""
    return "# Benchmarks\n\n" + "\n\n".join(f"## {name}\n\n{begin(name)}\n{end(name)}" for name in BLOCKS) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("docs/results"))
    ap.add_argument("--doc", type=Path, default=Path("docs/benchmarks.md"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="report: warning: %(message)s")
    try:
        if not args.results.is_dir():
            raise ValueError(f"{args.results}: no such results folder")
        srcs = discover(args.results)
        png_ok = plot(srcs, args.doc.parent / "benchmarks.png")
        text = args.doc.read_text() if args.doc.is_file() else skeleton()
        text = fill(text, render_blocks(srcs, args.results, png_ok))
    except (ValueError, OSError) as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 2
    tmp = args.doc.with_suffix(".md.tmp")
    tmp.write_text(text)
    tmp.replace(args.doc)
    print(f"wrote {args.doc} ({len(srcs)} results)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
