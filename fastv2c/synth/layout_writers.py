"""Synthetic NYU, ICVL and HANDS2017 trees: the generator's hand written in each data set's files.

The same sequences as the synthetic MSRA set (:mod:`fastv2c.synth.generator`: 9 subjects x 17
gestures, each a pure function of its keys), rendered as whole frames (forearm, wall or table)
with the data set's camera and written in its layout (:mod:`fastv2c.datasets.layouts`), with the
generator's 21 joints mapped onto the data set's joints (:func:`joint_map`). The whole pipeline
(preprocess, train, evaluate, predict) therefore runs on each layout in the tests and benchmarks.

Splits: NYU and ICVL put the last subject written into their test group (ICVL: its first half of
gestures in ``test_seq_1``, the rest in ``test_seq_2``), the others into training; HANDS2017 has
one training annotation, whose held-out part the reader takes (:mod:`fastv2c.datasets.layouts`).

Each sequence's images are written (atomically) by a worker, which then records the sequence's
joints in ``OUT/.synth/``; the label files are written last, from those records, so a killed run
resumes where it stopped and a tree with its label files is complete.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fastv2c.datasets import ENCODING, NYU, NYU_EVAL_JOINTS, get_dataset, layouts, write_depth_png
from fastv2c.files import save_npy_atomic, write_text_atomic
from fastv2c.jobs import worker_count
from fastv2c.synth import generator as synth
from fastv2c.datasets import msra_format as mf

FORMATS = ("msra", "nyu", "icvl", "hands2017")
RECORDS = ".synth"

# The generator's joints (MSRA order): wrist 0; index 1-4, middle 5-8, ring 9-12, little 13-16,
# thumb 17-20, each mcp, pip, dip, tip.
_W, _MCP, _PIP, _DIP, _TIP = 0, 0, 1, 2, 3
_FINGER = {"index": 1, "middle": 5, "ring": 9, "little": 13, "thumb": 17}


def _j(finger: str, part: int) -> int:
    return _FINGER[finger] + part


def joint_map(dataset) -> np.ndarray:
    """``(J, 21)`` weights taking the generator's 21 joints to the data set's J (rows sum to 1).

    Joints a data set has and the generator has too are copied (HANDS2017: all 21; ICVL: root, mid
    and tip = mcp, pip and tip; NYU: tips, middles = pip, thumb root/mid = pip/dip). Palm points
    the generator lacks are fixed blends of its joints: a consistent stand-in, not anatomy.
    """
    info = get_dataset(dataset)
    rows = []
    if info.name == "msra":
        return np.eye(21)
    if info.name == "hands2017":
        order = [_W] + [_j(f, _MCP) for f in ("thumb", "index", "middle", "ring", "little")]
        order += [_j(f, p) for f in ("thumb", "index", "middle", "ring", "little") for p in (_PIP, _DIP, _TIP)]
        return np.eye(21)[order]
    if info.name == "icvl":
        rows.append({_W: 0.5, _j("middle", _MCP): 0.5})  # palm
        for f in ("thumb", "index", "middle", "ring", "little"):
            rows += [{_j(f, _MCP): 1.0}, {_j(f, _PIP): 1.0}, {_j(f, _TIP): 1.0}]
    elif info.name == "nyu":
        for f in ("little", "ring", "middle", "index"):
            rows += [{_j(f, _TIP): 1.0}, {_j(f, _PIP): 1.0}]
        rows += [{_j("thumb", _TIP): 1.0}, {_j("thumb", _DIP): 1.0}, {_j("thumb", _PIP): 1.0},
                 {_W: 0.75, _j("thumb", _MCP): 0.25},   # back of the wrist, toward the thumb
                 {_W: 0.75, _j("little", _MCP): 0.25},  # wrist, toward the little finger
                 {_W: 0.5, _j("middle", _MCP): 0.5}]    # palm
    else:
        raise ValueError(f"no joint map for {info.name!r}")
    out = np.zeros((len(rows), 21))
    for r, weights in enumerate(rows):
        for j, w in weights.items():
            out[r, j] = w
    if out.shape[0] != info.joints:
        raise AssertionError(f"{info.name}: joint map has {out.shape[0]} rows, the data set {info.joints} joints")
    return out


def nyu_all_joints(joints14: np.ndarray) -> np.ndarray:
    """``(N, 36, 3)`` for ``joint_data.mat`` from the 14 evaluated joints: each of the 22 joints the field
    does not evaluate copies the evaluated joint before it in NYU's order (they are never read back)."""
    out = np.empty((joints14.shape[0], layouts.NYU_ALL_JOINTS, 3))
    src = np.searchsorted(np.asarray(NYU_EVAL_JOINTS), np.arange(layouts.NYU_ALL_JOINTS), side="right") - 1
    out[:] = joints14[:, np.maximum(src, 0)]
    return out


def _group_of(fmt: str, subject: int, gesture: int, last_subject: int, position: int, gestures: int) -> tuple[int, str]:
    """``(group, sequence label)`` of a generator sequence in layout ``fmt``; ``position`` is the
    gesture's place among the ``gestures`` written."""
    if fmt == "hands2017" or subject != last_subject:
        return 0, f"P{subject}_{mf.GESTURES[gesture]}"
    if fmt == "icvl":
        return 1, layouts.ICVL_TEST_SEQUENCES[0 if position < (gestures + 1) // 2 else 1]
    return 1, "test"


def plan_layout(fmt: str, lengths: np.ndarray, subjects: list[int], gestures: list[int]) -> list[dict]:
    """One task per generator sequence, in writing order, with where its frames go: group, the
    sequence label, and the first frame's index within its group (and within its ICVL sequence)."""
    last = max(subjects) if fmt != "hands2017" and len(subjects) > 1 else -1
    tasks, next_in_group, next_in_seq = [], {}, {}
    for s in subjects:
        for position, g in enumerate(gestures):
            group, label = _group_of(fmt, s, g, last, position, len(gestures))
            n = int(lengths[s, g])
            tasks.append({"subject": s, "gesture": g, "n": n, "group": group, "label": label,
                          "first": next_in_group.get(group, 0), "first_in_seq": next_in_seq.get(label, 0)})
            next_in_group[group] = next_in_group.get(group, 0) + n
            next_in_seq[label] = next_in_seq.get(label, 0) + n
    return tasks


def _image_path(root: Path, fmt: str, task: dict, i: int) -> Path:
    """Where frame ``i`` of ``task`` goes."""
    k = task["first"] + i
    if fmt == "nyu":
        return root / layouts.NYU_GROUP_FOLDERS[task["group"]] / layouts.nyu_image_name(k)
    if fmt == "hands2017":
        return root / layouts.HANDS2017_IMAGES / layouts.hands2017_image_name(k)
    return layouts.icvl_depth_folder(root, task["group"]) / layouts.icvl_image_name(task["label"], task["first_in_seq"] + i)


def _record(root: Path, task: dict) -> Path:
    return root / RECORDS / f"{task['subject']}_{task['gesture']:02d}.npy"


def write_task(root: str, fmt: str, options: synth.SynthOptions, task: dict) -> int:
    """Render and write one sequence's images, then record its joints; returns the frame count."""
    root = Path(root)
    info = get_dataset(fmt)
    record = _record(root, task)
    if record.exists():
        return task["n"]
    weights = joint_map(info)
    joints = np.zeros((task["n"], info.joints, 3))
    # The background beyond the data set's cube, as the MSRA set keeps it beyond its 200 mm one.
    frames = synth.render_sequence(options.seed, task["subject"], task["gesture"], task["n"], True,
                                   options.noise_mm, intrinsics=info.intrinsics, background_gap_mm=info.cube_mm)
    for i, frame in enumerate(frames):
        image = np.nan_to_num(frame.crop, nan=0.0, posinf=0.0, neginf=0.0)
        image[(image < 0) | (image > 65535)] = 0
        write_depth_png(_image_path(root, fmt, task, i), image, ENCODING[fmt])
        joints[i] = weights @ frame.joints.astype(np.float64)
    save_npy_atomic(record, joints)
    return task["n"]


def _write_labels(root: Path, fmt: str, tasks: list[dict]) -> None:
    """The layout's label files from every sequence's record (atomically, each)."""
    by_group: dict[int, list] = {}
    for t in tasks:
        by_group.setdefault(t["group"], []).append((t, np.load(_record(root, t))))
    if fmt == "nyu":
        for group, items in by_group.items():
            joints = np.concatenate([j for _, j in items])
            layouts.write_nyu_joints(root / layouts.NYU_GROUP_FOLDERS[group], nyu_all_joints(joints), NYU)
    elif fmt == "hands2017":
        items = by_group[0]
        joints = np.concatenate([j for _, j in items])
        names = [layouts.hands2017_image_name(k) for k in range(joints.shape[0])]
        write_text_atomic(root / layouts.HANDS2017_LABELS, layouts.hands2017_label_text(names, joints))
    else:
        lines: dict[Path, list[str]] = {}
        for group, items in sorted(by_group.items()):
            for t, joints in items:
                names = [layouts.icvl_image_name(t["label"], t["first_in_seq"] + i) for i in range(t["n"])]
                label_file = (layouts.icvl_label_file(root, 0)[0] if group == 0 else
                              root / "Testing" / f"{t['label']}.txt")
                lines.setdefault(label_file, []).append(layouts.icvl_label_text(names, joints))
        for path, texts in lines.items():
            write_text_atomic(path, "".join(texts))


def generate_layout(out_dir, fmt: str, options: synth.SynthOptions = synth.SynthOptions(), workers: int | None = None,
                    progress: bool = True, subjects=None, gestures=None) -> dict:
    """Write (or finish) a synthetic tree in layout ``fmt`` (``"nyu"``, ``"icvl"``, ``"hands2017"``).

    Arguments as :func:`fastv2c.synth.generator.generate` (``options.full_frame`` is implied). Holds an
    exclusive lock on ``out_dir``; returns a summary dict.
    """
    if fmt not in FORMATS or fmt == "msra":
        raise ValueError(f"generate_layout writes nyu, icvl or hands2017, got {fmt!r} (msra: synth.generate)")
    with synth.synth_job(out_dir) as job:
        return _generate_locked(job, fmt, options, workers, progress, subjects, gestures)


def _generate_locked(job, fmt: str, options, workers, progress, subjects, gestures) -> dict:
    """:func:`generate_layout` once ``out_dir``'s lock is held: every argument checked, then the work."""
    root = job.out
    synth.refuse_store_folder(root)
    s_idx = synth._indices(subjects, mf.SUBJECTS, "subjects")
    g_idx = synth._indices(gestures, mf.GESTURES, "gestures")
    _check_layout_needs(fmt, s_idx, g_idx)
    tasks = plan_layout(fmt, options.sequence_lengths(), s_idx, g_idx)
    todo = [t for t in tasks if not _record(root, t).exists()]
    workers = min(worker_count(workers), max(1, len(todo)))
    job.start({"format": f"fastv2c-synthetic-{fmt}", "version": synth.FORMAT_VERSION, "seed": options.seed,
               "frames_per_sequence": options.frames_per_sequence, "noise_mm": options.noise_mm,
               "subjects": s_idx, "gestures": g_idx})
    _write_tasks(root, fmt, options, todo, workers, progress)
    _write_labels(root, fmt, tasks)
    return {"out_dir": str(root), "format": fmt, "sequences_written": len(todo),
            "frames_written": sum(t["n"] for t in todo), "frames": sum(t["n"] for t in tasks), "workers": workers}


def _check_layout_needs(fmt: str, s_idx: list[int], g_idx: list[int]) -> None:
    """The test splits of NYU and ICVL need two subjects, ICVL's two test sequences two gestures."""
    if fmt in ("nyu", "icvl") and len(s_idx) < 2:
        raise ValueError(f"the {fmt} layout needs at least two subjects: the last one is its test set")
    if fmt == "icvl" and len(g_idx) < 2:  # checked before any frame is rendered
        raise ValueError("the icvl layout needs at least two gestures: the last subject's are split between "
                         "test_seq_1 and test_seq_2")


def _write_tasks(root: Path, fmt: str, options, todo: list[dict], workers: int, progress: bool) -> None:
    """Render and write every task of ``todo`` (in ``workers`` processes)."""
    from tqdm import tqdm

    from fastv2c.progress import bar_options

    bar = tqdm(total=sum(t["n"] for t in todo), unit="frame", desc=f"synth {fmt}", **bar_options(progress))
    try:
        if workers == 1:
            for t in todo:
                bar.update(write_task(str(root), fmt, options, t))
        else:
            from fastv2c.workers import results_of_workers
            for n in results_of_workers(write_task, [(str(root), fmt, options, t) for t in todo], workers,
                                        f"synth {root}", "the finished parts are kept, and the same call finishes "
                                                         "the rest"):
                bar.update(n)
    finally:
        bar.close()


__all__ = ["FORMATS", "generate_layout", "joint_map", "nyu_all_joints", "plan_layout"]
