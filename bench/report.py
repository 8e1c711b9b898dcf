"""Regenerate the measured tables of docs/benchmarks.md and docs/benchmarks.png from the JSON results.

    python bench/report.py [--results docs/results] [--doc docs/benchmarks.md]

Each benchmark script writes a JSON (``--out DIR``); copies of those files live in
``docs/results/<machine>/``. This script renders them between the markers
``<!-- results:begin -->`` and ``<!-- results:end -->`` of the doc, so the numbers in the
doc are always the ones the benchmarks printed. Hand-written text stays outside the markers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def _fmt(x, digits=3):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:,.0f}"
    return str(x)


def table(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def render_inference(d: dict) -> str:
    rows = [(r["batch"], r["variant"], r["precision"], r["ms_per_frame"], r["speedup_vs_eager"], r["tflops"],
             None if r.get("peak_fraction") is None else 100 * r["peak_fraction"], r.get("compile_s"))
            for r in d["rows"] if "error" not in r]
    rows += [(r["batch"], r["variant"], "failed: " + r["error"][:80], None, None, None, None, None)
             for r in d["rows"] if "error" in r]
    head = (f"FastV2CNet forward, grid {d['grid']}, {d['flops_per_frame'] / 1e9:.1f} GFLOP/frame; {d['card']}, "
            f"torch {d['torch']}, CUDA {d['cuda']}" + (f", warp {d['warp']}" if d.get("warp") else "")
            + f"; median of {d['repeats']} after warm-up (CUDA events). "
            f"'fp32' rows use cuDNN's TF32 convolutions (PyTorch default, allow_tf32={d['cudnn_tf32']}).")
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
    workload = d.get("workload", "blobs")  # results from before bench/frames.py timed MSRA-like blobs
    what = "synthetic generator frames" if workload == "generator" else "MSRA-like blob frames"
    parts = [f"CPU voxelizer, 88^3 uint8, {what}; {m.get('threads_all')} threads available, "
             f"load average at start {m.get('loadavg')}. us per frame (median, min); ratios from the medians."]
    for case, c in d["cases"].items():
        rows = [(k, c["us_per_frame_median"][k], c["us_per_frame_min"][k],
                 c.get("voxels_differing_from_reference", {}).get(k)) for k in sorted(c["us_per_frame_median"])]
        ratios = ", ".join(f"{k} {v:.2f}" for k, v in c["ratios_median"].items())
        parts.append(f"**{case}**\n\n" + table(["method", "median us/frame", "min us/frame", "voxels differing"], rows)
                     + f"\n\nRatios: {ratios}. Compact form: {c['compact_bytes_per_frame']:,.0f} bytes/frame "
                       f"(dense {c['dense_bytes_per_frame']:,}).")
    return "\n\n".join(parts)


def render_evaluation(d: dict) -> str:
    """``fastv2c evaluate``'s fold JSON: the headline figures and the per-joint errors."""
    head = (f"Subject {d['test_subject']} held out, {d['frames_evaluated']:,} of {d['frames_in_fold']:,} frames, "
            f"{d['head']} head, grid {d['grid']}, reference points {d['ref_source']!r}: mean joint error "
            f"**{d['mean_error_mm']:.2f} mm** (median {d['median_error_mm']:.2f}); mean of the per-frame maximum "
            f"{d['max_joint_error_mm_mean']:.2f} mm; frames with every joint within 20 / 40 / 80 mm: "
            + " / ".join(f"{100 * v:.1f}%" for v in d["success_at_mm"].values())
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
    """``bench_e2e.py``: full depth frame on the host -> joints in mm, per method and per stage."""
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
    ratios = ", ".join(f"{k.replace('_over_', ' / ')} {v:.3f}" for k, v in d["ratios"].items())
    out = head + "\n\n" + table(["variant", "frames/s", "ms/step", "amp (row)", "voxelizer", "loss"], rows)
    out += f"\n\nRatios: {ratios}." if ratios else ""
    inf = d.get("inference_fp32_eager") or []
    if inf:
        out += "\n\nEager fp32 inference, input on the device:\n\n" + table(
            ["batch", "ms/frame", "frames/s"], [(r["batch"], r.get("ms_per_frame", r.get("error")),
                                                r.get("frames_per_s")) for r in inf])
    return out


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


RENDERERS = {"inference.json": render_inference, "bench_voxelize_gpu.json": render_voxelize_gpu,
             "bench_voxelize_cpu.json": render_voxelize_cpu, "profile_forward.json": render_profile_forward,
             "bench_e2e.json": render_e2e, "bench_train.json": render_train}


def renderer_for(name: str):
    if name.startswith("eval_"):
        return render_evaluation
    if name.startswith("inference"):
        return render_inference
    if name.startswith("bench_train"):  # bench_train.json and named-row runs (bench_train_rows*.json)
        return render_train
    return RENDERERS.get(name, render_generic)


def plot(results: Path, png: Path) -> bool:
    """Inference ms/frame per variant and batch, one panel per machine folder that has inference.json
    (with its folder's batch-64 compiled rows as stars)."""
    files = sorted(results.glob("*/inference.json"))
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
    for ax, f in zip(axes.flat, files):
        d = json.loads(f.read_text())
        variants = list(dict.fromkeys(r["variant"] for r in d["rows"]))
        for v in variants:
            pts = [(r["batch"], r["ms_per_frame"]) for r in d["rows"] if r["variant"] == v and "error" not in r]
            if pts:
                ax.plot(*zip(*pts), marker="o", label=v)
        compiled = f.parent / "inference_compile.json"  # batch-64 torch.compile rows: one point each
        if compiled.exists():
            stars = [r for r in json.loads(compiled.read_text())["rows"] if "compile" in r["variant"] and "error" not in r]
            colours = plt.get_cmap("Dark2")  # apart from the lines' default cycle
            for i, r in enumerate(stars):
                ax.plot([r["batch"]], [r["ms_per_frame"]], marker="*", ms=12, ls="none", color=colours(i % 8),
                        markeredgecolor="k", markeredgewidth=0.5, label=r["variant"])
        if str(d.get("device", "")).startswith("cuda"):  # the paper's figure is a GPU's
            ax.axhline(0.185, color="k", ls="--", lw=1, label="paper's claim 0.185 ms")
        ax.set(xscale="log", yscale="log", xlabel="batch", ylabel="ms per frame", title=f"{d['card']} ({f.parent.name})")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(png)
    return True


#: (label, key) of the CPU benchmark's methods in the back-end table.
CPU_BACKENDS = [("NumPy, the V2V-PoseNet way", "a_v2v_numpy"), ("NumPy, best vectorised", "b_numpy_vectorised"),
                ("numba", "c_numba"), ("C++ (`backend='cpp'`), 1 thread", "d_cpp_1t"),
                ("C++, all threads", "d_cpp_all"), ("Warp CPU device (`backend='warp'`, CPU tensors)", "f_warp_cpu"),
                ("floor: `out.fill(0)`", "e_fill_floor")]


def render_backends(results: Path) -> str | None:
    """One table of every voxelizer back end: the CPU benchmark's rows per CPU machine, the GPU one's per card."""
    rows = []
    for f in sorted(results.glob("*/bench_voxelize_cpu.json")):
        d = json.loads(f.read_text())
        t64, t8 = d["cases"]["batch64"]["us_per_frame_median"], d["cases"]["batch8"]["us_per_frame_median"]
        threads = d["machine"].get("threads_all")
        for label, key in CPU_BACKENDS:
            if key in t64:
                rows.append((f.parent.name, label.replace("all threads", f"{threads} threads"), "uint8",
                             t8.get(key), t64[key], None))
    for f in sorted(results.glob("*/bench_voxelize_gpu.json")):
        d = json.loads(f.read_text())
        b = d["batches"]
        for dtype in ("float32", "bf16", "uint8"):
            for label, key in (("Warp CUDA kernel", "warp_kernel"), ("Warp CUDA, public function", "warp_api"),
                               ("torch-only scatter", "torch"), ("floor: `zero_()`", "floor_zero")):
                cell = lambda n: b.get(n, {}).get("rows", {}).get(dtype, {}).get(key, {}).get("per_frame_us")  # noqa: E731
                rows.append((f.parent.name, label, dtype, None, cell("64"), cell("256")))
    if not rows:
        return None
    return ("Every back end of `fastv2c.voxelize_depth` on one page, us per frame (median), from "
            "`bench/bench_voxelize_cpu.py` (CPU machines: batch 8 and 64) and `bench/bench_voxelize_gpu.py` "
            "(GPU cards: batch 64 and 256, depth already on the GPU). Ratios are only meaningful within one "
            "machine.\n\n" + table(["machine", "back end", "grid dtype", "batch 8", "batch 64", "batch 256"], rows))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("docs/results"))
    ap.add_argument("--doc", type=Path, default=Path("docs/benchmarks.md"))
    args = ap.parse_args()
    sections = []
    backends = render_backends(args.results)
    if backends:
        sections.append("### Voxelizer back ends, all machines\n\n" + backends)
    for folder in sorted(p for p in args.results.iterdir() if p.is_dir()):
        note = (folder / "README.md").read_text().strip() if (folder / "README.md").is_file() else ""
        sections.append(f"### {folder.name}\n\n{note}".rstrip())
        for f in sorted(folder.glob("*.json")):
            d = json.loads(f.read_text())
            body = renderer_for(f.name)(d)
            sections.append(f"#### {f.stem} (`{f.relative_to(args.doc.parent.parent)}`)\n\n{body}")
    if plot(args.results, args.doc.parent / "benchmarks.png"):
        sections.append("![inference per frame](benchmarks.png)")
    generated = BEGIN + "\n<!-- generated by bench/report.py from docs/results; do not edit by hand -->\n\n" + \
        "\n\n".join(sections) + "\n\n" + END
    text = args.doc.read_text() if args.doc.is_file() else "# Benchmarks\n\n"
    if BEGIN in text and END in text:
        text = text[:text.index(BEGIN)] + generated + text[text.index(END) + len(END):]
    else:
        text = text.rstrip() + "\n\n" + generated + "\n"
    tmp = args.doc.with_suffix(".md.tmp")
    tmp.write_text(text)
    tmp.replace(args.doc)
    print(f"wrote {args.doc} ({len(sections)} sections)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
