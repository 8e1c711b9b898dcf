"""``fastv2c predict CHECKPOINT FILES... --out joints.json [--plot]``: hand joints (mm) per depth file.

FILES are MSRA ``*_depth.bin`` crops, ``.npy`` full depth images ``(H, W)`` in mm, or the data
set's depth ``.png`` files (NYU's RGB-packed or 16-bit greyscale, as the checkpoint's data set
stores them); each must be an image of the checkpoint's camera size (checked first: another size
is another data set's input). Every frame is first looked at as the live loop looks at a new
frame (:class:`fastv2c.live.tracking.HandTracker`): ``found``, ``status`` ("found", "no hand",
"too near", "too far", "too large", "no depth") and ``confidence``. Only frames with a hand are
predicted: a flat wall or an empty frame gets ``found: false`` and ``null`` joints, never
invented ones. Full images are segmented here (the nearest blob, docs/design.md §3). ``joints.json``
holds, per file, that verdict, the joints ``[x, y, z]`` in camera mm in the checkpoint's data
set's order (its ``joint_names``, MSRA's for checkpoints that predate them), the hand's box and
the reference point used, with the reference source named once at the top. ``--plot`` writes
``<stem>.png`` per frame with a hand beside the JSON (or into ``--plot-dir``): the skeleton
projected with the camera intrinsics over the depth image, one colour per finger, titled with the
frame's subject, gesture and frame number where its path shows them; an MSRA frame's ground truth
(its folder's ``joint.txt``) is drawn under the prediction, dashed, and named per frame as
``"plot_ground_truth"``. The JSON names each PNG (``"plots"``, and ``"plot"`` per frame); PNGs that
already exist are not replaced without ``--overwrite``, and two inputs with the same name get
``-2``, ``-3``... suffixes.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fastv2c.files import check_file_target, write_json_atomic
from fastv2c.runtime.depth_files import read_depth_file
from fastv2c.spec import GRID

#: What ``confidence`` means, written once at the top of ``joints.json`` (with the tracker's threshold).
CONFIDENCE_NOTE = ("the live loop's: the share of a typical hand's surface (mm^2 at its depth) found in the "
                   "nearest blob, capped at 1; below {min:g}, or 0 when too near, too far or too large, no hand")


def hand_sightings(estimator, frames: list) -> tuple[list, float]:
    """The live loop's first look at each frame (:meth:`fastv2c.live.tracking.HandTracker.look` with no
    track: the files are not a stream), and the tracker's confidence threshold."""
    from fastv2c.live.tracking import HandTracker

    tracker = HandTracker(estimator.grid.cube_mm)
    sightings = []
    for frame in frames:
        tracker.reset()
        sightings.append(tracker.look(frame.image, estimator.intrinsics))
    return sightings, tracker.min_confidence


def hand_crop(estimator, frame):
    """``(crop, box)`` of a frame with a hand: a ``*_depth.bin`` as stored, a full image segmented."""
    if frame.crop is not None:
        return frame.crop, frame.box
    try:
        flat, boxes, _ = estimator.to_crops(frame.image)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"{frame.path}: {exc}") from None
    left, top, right, bottom = (int(x) for x in boxes[0])
    return flat.reshape(bottom - top, right - left), boxes[0]


def plot_paths(files: list, folder: Path) -> list:
    """One PNG path per input file in ``folder``, all different.

    ``<stem>.png`` when the files share a folder, else ``<folder name>_<stem>.png`` for files outside
    the first one's; a name already taken gets ``-2``, ``-3``... so no plot overwrites another of the same call.
    """
    paths, taken = [], set()
    for f in files:
        base = f.stem if f.parent == files[0].parent else f"{f.parent.name}_{f.stem}"
        name, n = base, 1
        while name in taken:
            n += 1
            name = f"{base}-{n}"
        taken.add(name)
        paths.append(folder / f"{name}.png")
    return paths


def refuse_existing(paths: list) -> None:
    """FileExistsError naming the PNGs that a plot would replace."""
    existing = [p for p in paths if p.exists()]
    if existing:
        shown = ", ".join(str(p) for p in existing[:3]) + (f" and {len(existing) - 3} more" if len(existing) > 3 else "")
        raise FileExistsError(f"--plot would overwrite {len(existing)} existing PNG(s): {shown}; pass --overwrite "
                              "to replace them, or --plot-dir another folder")


def predict_files(estimator, files, *, out, plot: bool = False, plot_dir=None, overwrite: bool = False) -> dict:
    """Predict every file with a hand, write optional PNGs and then ``out`` (JSON, atomically); returns the JSON dict.

    Every file is read and checked before any is predicted. With ``plot``, PNGs that exist already
    are refused before any work unless ``overwrite``.
    """
    from fastv2c.datasets import dataset_of

    info = dataset_of(estimator.config)
    files = [Path(f) for f in files]
    if not files:
        raise ValueError("no input files given")
    out = check_file_target(out)  # before any work, not when the JSON is written at the end
    pngs = plot_paths(files, Path(plot_dir) if plot_dir else out.parent) if plot else []
    if not overwrite:
        refuse_existing(pngs)
    inputs = [read_depth_file(estimator, f) for f in files]
    sightings, min_confidence = hand_sightings(estimator, inputs)
    records = [{"file": str(f), "found": bool(s.found), "status": s.status, "confidence": round(float(s.confidence), 4),
                "box": None, "ref_mm": None, "joints_mm": None} for f, s in zip(files, sightings)]
    hands = [i for i, s in enumerate(sightings) if s.found]
    crops = [hand_crop(estimator, inputs[i]) for i in hands]
    if hands:
        flat, boxes, offsets = estimator.to_crops([c for c, _ in crops], np.stack([b for _, b in crops]))
        refs = estimator.reference_points(flat, boxes, offsets)
        joints = estimator.predict([c for c, _ in crops], boxes, refs=refs)
        for i, b, r, j in zip(hands, boxes, refs, joints):
            records[i].update(box=[int(x) for x in b], ref_mm=[float(x) for x in r],
                              joints_mm=j.astype(float).round(3).tolist())
    result = {
        "checkpoint": estimator.config.get("checkpoint_path"), "units": "mm (camera coordinates, z away from the camera)",
        "ref_source": estimator.ref_source, "grid": estimator.grid.grid, "fast": bool(getattr(estimator, "fast", False)),
        "dataset": info.name, "joint_names": list(estimator.config.get("joint_names", info.joint_names)),
        "confidence_note": CONFIDENCE_NOTE.format(min=min_confidence), "frames_with_hand": len(hands),
        "frames": records,
    }
    if plot:
        from fastv2c.eval.frame_info import plot_depth_file
        written = []
        for k, i in enumerate(hands):
            (crop, box), png = crops[k], pngs[i]
            drawn = plot_depth_file(files[i], crop, box, joints[k], png, info, estimator.intrinsics,
                                    note=f"refs {estimator.ref_source}")
            records[i]["plot"] = drawn["plot"]
            if drawn["ground_truth"]:
                records[i]["plot_ground_truth"] = drawn["ground_truth"]
            written.append(str(drawn["plot"]))
        for record in records:
            record.setdefault("plot", None)  # no hand: nothing to draw
        result["plots"] = written
    write_json_atomic(out, result, indent=1, sort_keys=False)  # last: it names the PNGs, which exist by now
    return result


def format_frames(result: dict) -> str:
    """The per-frame table ``fastv2c predict`` prints: file, found, status, confidence."""
    names = [Path(r["file"]).name for r in result["frames"]]
    width = max(len("file"), *(len(n) for n in names))
    lines = [f"{'file':<{width}}  found  {'status':<10}  confidence"]
    for name, r in zip(names, result["frames"]):
        lines.append(f"{name:<{width}}  {'yes' if r['found'] else 'no':<5}  {r['status']:<10}  {r['confidence']:>10.2f}")
    return "\n".join(lines)


def add_arguments(parser) -> None:
    parser.add_argument("files", nargs="+", metavar="[CHECKPOINT] FILE",
                        help="a trained model (.pt or .safetensors; default: the pretrained pair shipped in the "
                             "package), then MSRA *_depth.bin files, .npy full depth images (mm) or the data set's "
                             "depth .png files")
    parser.add_argument("--out", default="joints.json", help="output JSON (default joints.json)")
    parser.add_argument("--plot", action="store_true", help="also write a skeleton PNG per frame")
    parser.add_argument("--plot-dir", default=None, help="folder of the PNGs (default: beside --out)")
    parser.add_argument("--overwrite", action="store_true", help="with --plot: replace PNGs that already exist")
    parser.add_argument("--localizer", default="auto",
                        help="LocalizationNet weights, 'none' for the centre of mass, or 'auto' (default)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if present, else cpu)")
    parser.add_argument("--fast", action="store_true",
                        help="fastest inference path (bf16 where it pays, the gather stem; joints move by a "
                             "fraction of a mm); default: the model in float32")


#: What a model file is called; depth inputs are .bin, .npy or .png.
MODEL_SUFFIXES = (".pt", ".safetensors")


#: What a depth file is called.
DEPTH_SUFFIXES = (".bin", ".npy", ".png")


def split_checkpoint(paths: list[str]) -> tuple[str | None, list[str]]:
    """``(checkpoint or None, depth files)``: the first path is the checkpoint when it names a model file.

    A first path that does not exist and is named neither as a model nor as a depth file is reported
    as the missing file it is (a checkpoint's name mistyped, say), not as a missing depth file."""
    if paths and not Path(paths[0]).exists() and Path(paths[0]).suffix.lower() not in MODEL_SUFFIXES + DEPTH_SUFFIXES:
        raise FileNotFoundError(f"{paths[0]} does not exist (a checkpoint ends in {' or '.join(MODEL_SUFFIXES)}, "
                                f"a depth file in {', '.join(DEPTH_SUFFIXES)})")
    if paths and Path(paths[0]).suffix.lower() in MODEL_SUFFIXES:
        if len(paths) == 1:
            raise ValueError(f"no depth files given after the checkpoint {paths[0]}")
        return paths[0], paths[1:]
    return None, list(paths)


def run(args) -> int:
    from fastv2c.runtime.estimator import HandPoseEstimator

    check_file_target(args.out)  # before the model loads
    checkpoint, files = split_checkpoint(args.files)
    localizer = None if args.localizer == "none" else args.localizer
    if checkpoint is None:
        from fastv2c.nn.weights import shipped_weights
        checkpoint, shipped_localizer = shipped_weights()
        if localizer == "auto":
            localizer = shipped_localizer
    est = HandPoseEstimator.from_checkpoint(checkpoint, device=args.device, localizer=localizer, fast=args.fast)
    est.config["checkpoint_path"] = str(checkpoint)
    args.files = files
    result = predict_files(est, args.files, out=args.out, plot=args.plot, plot_dir=args.plot_dir,
                           overwrite=args.overwrite)
    print(format_frames(result))
    print(f"{len(result['frames'])} frame(s), {result['frames_with_hand']} with a hand: joints (mm) written to "
          f"{args.out}; reference points from {est.ref_source!r}")
    for png in result.get("plots", []):
        print(f"  plot: {png}")
    if est.grid.grid != GRID:
        print(f"  note: a small-grid network (grid {est.grid.grid}), not the paper's {GRID}^3", file=sys.stderr)
    return 0
