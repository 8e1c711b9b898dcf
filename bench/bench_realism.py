"""How real a synthetic MSRA15 tree looks: every statistic of docs/design.md §4, beside the real set's figure.

Reads a tree in the MSRA15 format (``fastv2c synth OUT ...`` writes one) with the package's
reader, one sequence at a time (:func:`fastv2c.datasets.msra.read_sequence`, the reader that
:func:`~fastv2c.datasets.msra.read_msra` runs for each sequence, so a 76k-frame tree never sits in
memory whole, and a tree of only some subjects can be read), and measures with its own NumPy
code (an independent check of the generator; it does not call ``synth.frame_stats``):

1. hand pixels per frame (non-zero pixels of the crop), and the share of frames in [5000, 12000];
2. hand centre depth: the pipeline's reference point (``voxel.reference``, docs/design.md §3) of the points;
3. neighbour-pixel depth steps (horizontal and vertical neighbours, both non-zero), binned at 0.1 mm;
4. the share of depths that are whole millimetres;
5. the image position (u, v) of the hand centre;
6. crop box width and height;
7. the viewpoint (yaw, pitch, roll) of each frame from joints 0, 1, 5, 13 (the generator's
   Euler order, the branch with |roll| <= 90), and its sweep within each sequence (range,
   per-frame change);
8. frames per sequence, per subject and in total.

Statistics 1-6 use the frames kept by ``--max-frames`` (evenly spread, deterministic), 7-8 all frames.

    .venv/bin/python bench/bench_realism.py TREE [--out DIR] [--label NAME] [--max-frames N]
    .venv/bin/python bench/bench_realism.py --generate 20 [--seed 0] [--subjects P0 P3 P6] [--out DIR]
    .venv/bin/python bench/bench_realism.py --compare OLD/bench_realism.json NEW/bench_realism.json

``--generate F`` writes a temporary tree of F frames a sequence and measures it; ``--compare``
prints the synthetic columns of two earlier runs (before / after a change) beside the real figures.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

import fastv2c
from fastv2c.datasets import msra
from fastv2c.datasets import msra_format as mf
from fastv2c.spec import MSRA_INTRINSICS
from fastv2c.voxel.reference import depth_to_points, reference_point
from fastv2c.files import write_json_atomic

STEP_BIN_MM = 0.1  # resolution of the depth-step histogram (exact for whole-mm depths)
STEP_CAP_MM = 1000.0  # larger steps go into the last bin
PIXEL_RANGE = (5000, 12000)
REAL_SUBJECT_FRAMES = (8499, 8499, 8406, 8498, 8500, 8497, 8498, 8499, 8496)  # docs/design.md §4

REAL = {  # key: (figure as text, numbers or None, source)
    "hand_pixels": ("about 5,000-12,000", {"low": 5000, "high": 12000}, "docs/design.md §4"),
    "centre_depth_mm": ("median ~320 (p5-p95 236-426)", {"median": 320, "p5": 236, "p95": 426}, "docs/design.md §4"),
    "depth_steps_mm": ("median 1, p90 4", {"median": 1, "p90": 4}, "docs/design.md §4"),
    "whole_mm": ("all whole mm (100%)", {"fraction": 1.0}, "docs/design.md §4"),
    "centre_u_px": ("—", None, "no real figure"),
    "centre_v_px": ("about 135 (p5-p95 106-168)", {"median": 135, "p5": 106, "p95": 168},
                    "V2V-PoseNet's MSRA centre files (docs/design.md §4)"),
    "box_width_px": ("—", None, "no real figure in docs/design.md §4"),
    "box_height_px": ("—", None, "no real figure in docs/design.md §4"),
    "yaw_deg": ("about N(-9, 31)", {"mean": -9, "sd": 31}, "docs/design.md §4"),
    "pitch_deg": ("about N(36, 22)", {"mean": 36, "sd": 22}, "docs/design.md §4"),
    "roll_deg": ("—", None, "no real figure"),
    "viewpoint_sweep": ("sweeps smoothly within a sequence (no number)", None, "docs/design.md §4"),
    "sequence_lengths": ("about 500 a sequence, 76,392 in all",
                         {"per_sequence": 500, "total": 76392, "per_subject": list(REAL_SUBJECT_FRAMES)}, "docs/design.md §4"),
}


# --- one function per statistic (per frame) -----------------------------------------------------

def hand_pixels(crop: np.ndarray) -> int:
    """Statistic 1: the non-zero (hand) pixels of a crop."""
    return int(np.count_nonzero(crop))


def hand_centre(crop: np.ndarray, box) -> np.ndarray:
    """Statistic 2: the reference point (mm, camera coordinates) the pipeline centres its cube on."""
    return reference_point(depth_to_points(crop, box))


def depth_steps(crop: np.ndarray) -> np.ndarray:
    """Statistic 3: |depth difference| (mm) of every horizontal and vertical neighbour pair, both non-zero."""
    d = np.asarray(crop, dtype=np.float64)
    valid = d > 0
    dx = np.abs(d[:, 1:] - d[:, :-1])[valid[:, 1:] & valid[:, :-1]]
    dy = np.abs(d[1:, :] - d[:-1, :])[valid[1:, :] & valid[:-1, :]]
    return np.concatenate([dx, dy])


def step_histogram(steps: np.ndarray) -> np.ndarray:
    """Counts of ``steps`` in bins of STEP_BIN_MM from 0 to STEP_CAP_MM (the last bin takes the rest)."""
    bins = np.minimum(np.rint(steps / STEP_BIN_MM), round(STEP_CAP_MM / STEP_BIN_MM)).astype(np.int64)
    return np.bincount(bins, minlength=round(STEP_CAP_MM / STEP_BIN_MM) + 1)


def whole_mm(crop: np.ndarray) -> tuple[int, int]:
    """Statistic 4: (depths that are whole millimetres, all depths) of the hand pixels."""
    d = np.asarray(crop, dtype=np.float64)
    d = d[d > 0]
    return int(np.count_nonzero(d == np.round(d))), int(d.size)


def centre_pixel(centre: np.ndarray, k=MSRA_INTRINSICS) -> tuple[float, float]:
    """Statistic 5: (u, v) pixel of a camera point: u = x fx / z + cx, v = cy - y fy / z."""
    x, y, z = (float(c) for c in centre)
    return x * k.fx / z + k.cx, k.cy - y * k.fy / z


def box_size(box) -> tuple[int, int]:
    """Statistic 6: (width, height) of a (left, top, right, bottom) box, pixels."""
    left, top, right, bottom = (int(b) for b in box)
    return right - left, bottom - top


def hand_frame(joints: np.ndarray) -> np.ndarray:
    """Statistic 7: ``(N, 3, 3)`` hand frame -> camera rotations from joints ``(N, 21, 3)``.

    y = wrist -> middle mcp; x = little mcp -> index mcp made orthogonal to y; z = x cross y;
    R = [x y z] as columns.
    """
    j = np.asarray(joints, dtype=np.float64).reshape(-1, 21, 3)
    y = j[:, 5] - j[:, 0]
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    x = j[:, 1] - j[:, 13]
    x -= np.sum(x * y, axis=1, keepdims=True) * y
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=2)


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """``(N, 3)`` yaw, pitch, roll (degrees) of ``R = Rz(roll) @ Rx(pitch) @ Ry(yaw)`` (the generator's order).

    Every R has two such triples, ``(y, p, r)`` and ``(y + 180, 180 - p, r + 180)``; this takes the
    one with ``|roll| <= 90`` (fingers up rather than down in the image), so pitch may pass 90
    degrees (the generator draws it up to 100) while yaw and roll stay put. Angles in [-180, 180).
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    pitch = np.rad2deg(np.arcsin(np.clip(R[:, 2, 1], -1.0, 1.0)))
    yaw = np.rad2deg(np.arctan2(-R[:, 2, 0], R[:, 2, 2]))
    roll = np.rad2deg(np.arctan2(-R[:, 0, 1], R[:, 1, 1]))
    flip = np.abs(roll) > 90.0
    out = np.stack([np.where(flip, yaw + 180.0, yaw), np.where(flip, 180.0 - pitch, pitch),
                    np.where(flip, roll + 180.0, roll)], axis=1)
    return (out + 180.0) % 360.0 - 180.0


def hand_angles(joints: np.ndarray) -> np.ndarray:
    """``(N, 3)`` yaw, pitch, roll (degrees) of each frame's joints."""
    return rotation_angles(hand_frame(joints))


# --- summaries ----------------------------------------------------------------------------------

def distribution(values) -> dict:
    """median, p5, p95, mean, sd (population) and n of some numbers (None's when there are none)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "median": None, "p5": None, "p95": None, "mean": None, "sd": None}
    p5, median, p95 = np.percentile(v, [5, 50, 95])
    return {"n": int(v.size), "median": float(median), "p5": float(p5), "p95": float(p95),
            "mean": float(v.mean()), "sd": float(v.std())}


def histogram_quantile(hist: np.ndarray, q: float, bin_width: float = STEP_BIN_MM) -> float | None:
    """The smallest binned value whose cumulative share reaches ``q`` (NumPy's 'inverted_cdf')."""
    total = int(hist.sum())
    if total == 0:
        return None
    return float(np.searchsorted(np.cumsum(hist), q * total, side="left") * bin_width)


def step_summary(hist: np.ndarray, total_mm: float) -> dict:
    """Median, p5, p90, p95 and mean of the neighbour steps from their histogram and exact sum."""
    n = int(hist.sum())
    out = {"n": n, "bin_mm": STEP_BIN_MM, "mean": total_mm / n if n else None}
    for name, q in (("median", 0.5), ("p5", 0.05), ("p90", 0.9), ("p95", 0.95)):
        out[name] = histogram_quantile(hist, q)
    out["zero_fraction"] = float(hist[0] / n) if n else None
    return out


def viewpoint_sweep(angles: np.ndarray, sequence: np.ndarray) -> dict:
    """Per sequence: range (max - min) of yaw and pitch, median over sequences; and the median and
    p95 per-frame |change| over all consecutive frames of a sequence (angles unwrapped)."""
    ranges, steps = {"yaw": [], "pitch": []}, {"yaw": [], "pitch": []}
    for k in np.unique(sequence):
        a = angles[sequence == k]
        for i, name in enumerate(("yaw", "pitch")):
            v = np.unwrap(a[:, i], period=360.0)
            ranges[name].append(float(v.max() - v.min()))
            steps[name].extend(np.abs(np.diff(v)).tolist())
    out = {"sequences": int(np.unique(sequence).size)}
    for name in ("yaw", "pitch"):
        out[f"{name}_range_median"] = float(np.median(ranges[name])) if ranges[name] else None
        out[f"{name}_step_median"] = float(np.median(steps[name])) if steps[name] else None
        out[f"{name}_step_p95"] = float(np.percentile(steps[name], 95)) if steps[name] else None
    return out


def sequence_lengths(counts: dict) -> dict:
    """Statistic 8 from ``{(subject, gesture): frames}``: min, median, max per sequence, totals."""
    n = np.array(list(counts.values()), dtype=np.int64)
    per_subject = {}
    for (s, _), c in counts.items():
        per_subject[mf.SUBJECTS[s]] = per_subject.get(mf.SUBJECTS[s], 0) + int(c)
    return {"sequences": int(n.size), "min": int(n.min()), "median": float(np.median(n)), "max": int(n.max()),
            "total": int(n.sum()), "per_subject": per_subject}


# --- reading ------------------------------------------------------------------------------------

def tree_sequences(root: Path) -> list[msra.Sequence]:
    """The gesture folders present under ``root``, in the data set's order (a partial tree is fine)."""
    out = [msra.Sequence(s, g, root / subject / gesture)
           for s, subject in enumerate(mf.SUBJECTS) for g, gesture in enumerate(mf.GESTURES)
           if (root / subject / gesture).is_dir()]
    if not out:
        raise FileNotFoundError(f"{root}: no MSRA gesture folders (expected P0..P8/<gesture>/ inside)")
    return out


def measure(root, max_frames: int | None = None) -> dict:
    """Every statistic of a tree (see the module docstring), as a dict of dicts."""
    root = Path(root)
    seqs = tree_sequences(root)
    counts = [msra.joint_count(s) for s in seqs]
    total = int(sum(counts))
    keep = np.arange(total) if not max_frames or max_frames >= total else \
        (np.arange(max_frames) * total) // max_frames  # evenly spread, distinct, deterministic
    starts = np.concatenate([[0], np.cumsum(counts)])
    pixels, depth_z, us, vs, widths, heights = [], [], [], [], [], []
    hist = np.zeros(round(STEP_CAP_MM / STEP_BIN_MM) + 1, dtype=np.int64)
    step_sum, whole, depths, empty = 0.0, 0, 0, 0
    angles, seq_of_frame, lengths = [], [], {}
    for k, seq in enumerate(seqs):
        data = msra.read_sequence(seq)
        lengths[(seq.subject, seq.gesture)] = data.count
        angles.append(hand_angles(data.joints))
        seq_of_frame.append(np.full(len(data), k))
        lo, hi = np.searchsorted(keep, [starts[k], starts[k + 1]])
        for i in keep[lo:hi] - starts[k]:
            box = data.boxes[i]
            left, top, right, bottom = box
            crop = data.depth[data.offsets[i]:data.offsets[i + 1]].reshape(bottom - top, right - left)
            w, h = box_size(box)
            widths.append(w)
            heights.append(h)
            pixels.append(hand_pixels(crop))
            if pixels[-1] == 0:
                empty += 1
                continue
            centre = hand_centre(crop, box)
            depth_z.append(centre[2])
            u, v = centre_pixel(centre)
            us.append(u)
            vs.append(v)
            steps = depth_steps(crop)
            hist += step_histogram(steps)
            step_sum += float(steps.sum())
            n_whole, n = whole_mm(crop)
            whole += n_whole
            depths += n
    angles = np.concatenate(angles)
    pix = distribution(pixels)
    pix["fraction_in_range"] = float(np.mean((np.array(pixels) >= PIXEL_RANGE[0]) &
                                             (np.array(pixels) <= PIXEL_RANGE[1]))) if pixels else None
    pix["range"] = list(PIXEL_RANGE)
    stats = {
        "hand_pixels": pix,
        "centre_depth_mm": distribution(depth_z),
        "depth_steps_mm": step_summary(hist, step_sum),
        "whole_mm": {"fraction": whole / depths if depths else None, "depths": depths},
        "centre_u_px": distribution(us),
        "centre_v_px": distribution(vs),
        "box_width_px": distribution(widths),
        "box_height_px": distribution(heights),
        "yaw_deg": distribution(angles[:, 0]),
        "pitch_deg": {**distribution(angles[:, 1]),
                      "beyond_90_fraction": float(np.mean(np.abs(angles[:, 1]) > 90.0)) if angles.size else None},
        "roll_deg": distribution(angles[:, 2]),
        "viewpoint_sweep": viewpoint_sweep(angles, np.concatenate(seq_of_frame)),
        "sequence_lengths": sequence_lengths(lengths),
    }
    for key, (text, values, source) in REAL.items():
        stats[key].update({"real": text, "real_values": values, "source": source})
    return {"frames": total, "frames_measured": int(keep.size), "empty_frames": empty, "stats": stats}


# --- the table ----------------------------------------------------------------------------------

def _n(x, digits: int | None = None) -> str:
    if x is None:
        return "n/a"
    if digits is None:
        digits = 0 if abs(x) >= 100 else 1 if abs(x) >= 10 else 2
    return f"{x:,.{digits}f}"


def _dist(d: dict) -> str:
    if not d.get("n"):
        return "n/a"
    return f"median {_n(d['median'])}, p5-p95 [{_n(d['p5'])}, {_n(d['p95'])}]; mean {_n(d['mean'])} ± {_n(d['sd'])}"


def _angle(d: dict) -> str:
    if not d.get("n"):
        return "n/a"
    return f"N({_n(d['mean'], 1)}, {_n(d['sd'], 1)}); median {_n(d['median'], 1)}, p5-p95 [{_n(d['p5'], 1)}, " \
           f"{_n(d['p95'], 1)}]"


ROWS = [  # (quantity, stats key, how to write the synthetic figure, the real figure if not REAL[key]'s)
    ("hand pixels per frame", "hand_pixels", _dist, None),
    ("frames with 5,000-12,000 hand pixels", "hand_pixels",
     lambda d: "n/a" if d.get("fraction_in_range") is None else f"{100 * d['fraction_in_range']:.1f}%",
     "— (only the range is given)"),
    ("hand centre depth (mm)", "centre_depth_mm", _dist, None),
    ("neighbour depth step (mm)", "depth_steps_mm",
     lambda d: f"median {_n(d['median'], 1)}, p90 {_n(d['p90'], 1)} (p95 {_n(d['p95'], 1)}, mean "
               f"{_n(d['mean'], 2)}, zero {_n(None if d['zero_fraction'] is None else 100 * d['zero_fraction'], 1)}%)",
     None),
    ("depths that are whole mm", "whole_mm",
     lambda d: "n/a" if d["fraction"] is None else f"{100 * d['fraction']:.2f}% of {d['depths']:,} depths", None),
    ("hand centre u (px)", "centre_u_px", _dist, None),
    ("hand centre v (px)", "centre_v_px", _dist, None),
    ("crop box width (px)", "box_width_px", _dist, None),
    ("crop box height (px)", "box_height_px", _dist, None),
    ("yaw (deg)", "yaw_deg", _angle, None),
    ("pitch (deg)", "pitch_deg", _angle, None),
    ("roll (deg)", "roll_deg", _angle, None),
    ("viewpoint range within a sequence (deg, median over sequences)", "viewpoint_sweep",
     lambda d: f"yaw {_n(d['yaw_range_median'], 1)}, pitch {_n(d['pitch_range_median'], 1)}", None),
    ("viewpoint change per frame (deg, median / p95 of abs diff)", "viewpoint_sweep",
     lambda d: f"yaw {_n(d['yaw_step_median'], 2)} / {_n(d['yaw_step_p95'], 2)}, "
               f"pitch {_n(d['pitch_step_median'], 2)} / {_n(d['pitch_step_p95'], 2)}", "smooth (no number)"),
    ("frames per sequence (min / median / max)", "sequence_lengths",
     lambda d: f"{d['min']} / {_n(d['median'], 0)} / {d['max']} ({d['sequences']} sequences)",
     "about 500 (153 sequences)"),
    ("frames in total; per subject", "sequence_lengths",
     lambda d: f"{d['total']:,}; " + ", ".join(f"{s} {c}" for s, c in d["per_subject"].items()),
     "76,392; " + ", ".join(f"P{s} {c}" for s, c in enumerate(REAL_SUBJECT_FRAMES))),
]


def _cell(report: dict, key: str, render) -> str:
    stat = report["stats"].get(key)
    if stat is None:
        return "n/a"
    try:
        return render(stat)
    except (KeyError, TypeError):  # a report written by another version of this bench
        return "n/a"


def table(reports: list[dict], labels: list[str]) -> str:
    """A Markdown table: one row per quantity, one synthetic column per report, then the real figure."""
    head = "| quantity | " + " | ".join(f"synthetic ({label})" for label in labels) + " | real MSRA (docs/design.md §4) |"
    lines = [head, "|" + "---|" * (len(labels) + 2)]
    for quantity, key, render, real in ROWS:
        cells = [_cell(r, key, render) for r in reports]
        lines.append(f"| {quantity} | " + " | ".join(cells) + f" | {real or REAL[key][0]} |")
    return "\n".join(lines)


def describe(report: dict) -> str:
    gen = report.get("synth_manifest")
    gen_text = ", ".join(f"{k}={v}" for k, v in gen.items()) if gen else "no synth.json"
    return (f"{report['label']}: tree {report['tree']} ({report['frames']:,} frames, {report['frames_measured']:,} "
            f"measured, {report['empty_frames']} empty); generator: {gen_text}; fastv2c {report['fastv2c_version']}")


# --- command line -------------------------------------------------------------------------------

def _report(tree: Path, label: str, max_frames: int | None) -> dict:
    manifest_path = tree / "synth.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else None
    start = time.perf_counter()
    out = measure(tree, max_frames)
    return {"benchmark": "realism", "label": label, "tree": str(tree), "synth_manifest": manifest,
            "fastv2c_version": fastv2c.__version__, "measure_seconds": round(time.perf_counter() - start, 2), **out}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tree", nargs="?", type=Path, help="an MSRA15-format tree to measure")
    parser.add_argument("--generate", type=int, metavar="FRAMES_PER_SEQ",
                        help="measure a temporary synthetic tree of this many frames a sequence instead")
    parser.add_argument("--seed", type=int, default=0, help="--generate's seed (default %(default)s)")
    parser.add_argument("--subjects", nargs="+", default=None, help="--generate only these subjects (P0 ... P8)")
    parser.add_argument("--workers", type=int, default=None, help="--generate's processes (default: all cores)")
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("OLD.json", "NEW.json"),
                        help="print two earlier reports side by side (no tree)")
    parser.add_argument("--max-frames", type=int, default=None, help="measure at most N frames, evenly spread")
    parser.add_argument("--label", default=None, help="name of the synthetic column (default: the tree's name)")
    parser.add_argument("--out", type=Path, default=None, help="write bench_realism.json into this folder")
    args = parser.parse_args(argv)
    if sum(x is not None for x in (args.tree, args.generate, args.compare)) != 1:
        parser.error("give exactly one of TREE, --generate FRAMES_PER_SEQ, --compare OLD.json NEW.json")
    if args.max_frames is not None and args.max_frames < 1:
        parser.error("--max-frames must be positive")

    if args.compare:
        reports = [json.loads(p.read_text()) for p in args.compare]
        labels = [r.get("label", p.stem) for r, p in zip(reports, args.compare)]
        if labels[0] == labels[1]:
            labels = [f"{labels[0]}, before", f"{labels[1]}, after"]
        for r in reports:
            print(describe(r))
        print()
        print(table(reports, labels))
        return 0

    if args.generate is not None:
        from fastv2c import synth
        with tempfile.TemporaryDirectory(prefix="bench_realism_") as tmp:
            tree = Path(tmp) / "tree"
            start = time.perf_counter()
            synth.generate(tree, synth.SynthOptions(seed=args.seed, frames_per_sequence=args.generate),
                           progress=False, subjects=args.subjects, workers=args.workers)
            seconds = time.perf_counter() - start
            label = args.label or f"seed {args.seed}, {args.generate}/seq"
            report = _report(tree, label, args.max_frames)
            report["generated"] = {"seed": args.seed, "frames_per_sequence": args.generate,
                                   "subjects": args.subjects, "seconds": round(seconds, 2)}
    else:
        report = _report(args.tree, args.label or args.tree.name, args.max_frames)

    print(describe(report))
    print()
    print(table([report], [report["label"]]))
    if args.out is not None:
        write_json_atomic(args.out / "bench_realism.json", report, indent=1, sort_keys=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
