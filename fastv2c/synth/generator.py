"""Synthetic MSRA15: sequences of a posed, rendered hand written in the data set's own format.

Each of the 9 x 17 sequences holds one gesture of one subject while the viewpoint sweeps
smoothly (yaw ~ N(-9, 31) deg, pitch ~ N(36, 22) deg, hand centre at 230-430 mm, docs/design.md §4)
and the joint angles jitter a little. Everything is a pure function of
``(seed, subject, gesture, frame)``, so a partial rerun or any number of workers writes the
same bytes. Each sequence folder is written under a temporary name and renamed when
complete; a rerun skips the completed ones.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fastv2c.files import write_json_atomic, writing
from fastv2c.jobs import ResumableJob, chunk_folder, remove_chunk_temps, worker_count
from fastv2c.spec import CUBE_MM, MSRA_INTRINSICS, Intrinsics
from fastv2c.synth import hand_model as hm
from fastv2c.datasets import msra_format as mf
from fastv2c.synth import render

#: Frames per subject in the current MSRA15 release (docs/design.md §4); they add up to 76,392.
FULL_SUBJECT_FRAMES = (8499, 8499, 8406, 8498, 8500, 8497, 8498, 8499, 8496)
DEFAULT_FRAMES_PER_SEQUENCE = 20
MANIFEST = "synth.json"
FORMAT_VERSION = 2

YAW_DEG = (-9.0, 31.0)
PITCH_DEG = (36.0, 22.0)
ROLL_DEG = (0.0, 15.0)
DEPTH_MM = (326.0, 58.0, 230.0, 440.0)  # mean, sd, low, high of the visible hand surface depth
#: A sequence sweeps through one more control point every FRAMES_PER_SWEEP frames; the eased
#: path between points has a smaller spread than the points, so they are drawn wider.
FRAMES_PER_SWEEP = 120
CONTROL_WIDEN = 1.1547  # 1 / sqrt(3/4): a cosine-eased segment keeps 3/4 of its end points' variance
KEYFRAME_STEP = 8
#: Where the joints' centroid projects (mean, sd, low, high, pixels): with the forearm below the
#: hand, the measured hand centre lands at v about 135, as in the real set.
CENTRE_U = (160.0, 30.0, 70.0, 250.0)
CENTRE_V = (96.0, 17.0, 40.0, 170.0)
#: A segmented crop keeps what lies within this many mm in depth of the hand's centre (the
#: 200 mm cube the pipeline crops): the forearm down to there, and mixed pixels at its edges.
SEGMENT_HALF_DEPTH_MM = CUBE_MM / 2
#: The forearm recedes from the camera at least this steeply (tan of its angle to the image
#: plane), as an arm holding a hand out toward a sensor does.
FOREARM_RECEDE = 0.35


@dataclass(frozen=True)
class SynthOptions:
    """What a synthetic tree is made of; stored in ``synth.json`` so a rerun can resume it safely."""

    seed: int = 0
    frames_per_sequence: int | None = DEFAULT_FRAMES_PER_SEQUENCE  # None: the real set's sizes
    full_frame: bool = False
    noise_mm: float = render.NOISE_MM

    def sequence_lengths(self) -> np.ndarray:
        """``(9, 17)`` frames per (subject, gesture)."""
        if self.frames_per_sequence is None:
            return full_sequence_lengths()
        return np.full((len(mf.SUBJECTS), len(mf.GESTURES)), int(self.frames_per_sequence), dtype=np.int64)


def full_sequence_lengths() -> np.ndarray:
    """``(9, 17)`` frame counts of the real set: each subject's total spread over its 17 gestures,
    about 500 each, the remainder going one frame each to the first gestures."""
    g = len(mf.GESTURES)
    out = np.empty((len(FULL_SUBJECT_FRAMES), g), dtype=np.int64)
    for s, total in enumerate(FULL_SUBJECT_FRAMES):
        base, extra = divmod(total, g)
        out[s] = base + (np.arange(g) < extra)
    return out


# --- per-sequence sampling --------------------------------------------------------------------

def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, *[int(k) for k in keys]])


def control_points(n: int) -> int:
    """Viewpoint control points of an ``n``-frame sequence: 2 (one sweep) up to 6 for long ones."""
    return int(min(6, 2 + n // FRAMES_PER_SWEEP))


def _smooth_path(rng: np.random.Generator, n: int, mean: float, sd: float, lo: float = -np.inf,
                 hi: float = np.inf) -> np.ndarray:
    """``n`` values moving smoothly (cosine-eased) through control points drawn from N(mean, sd)."""
    m = control_points(n)
    pts = np.clip(rng.normal(mean, sd * CONTROL_WIDEN, m), lo, hi)
    tau = np.linspace(0.0, m - 1, n) if n > 1 else np.zeros(1)
    k = np.minimum(np.floor(tau).astype(int), m - 2)
    w = 0.5 - 0.5 * np.cos(np.pi * (tau - k))
    return (1 - w) * pts[k] + w * pts[k + 1]


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Hand frame -> camera: palm toward the camera, fingers up, then yaw (about camera y),
    pitch (about camera x) and roll (about the viewing axis), degrees."""
    y, p, r = np.deg2rad([yaw, pitch, roll])
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    Rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return Rz @ Rx @ Ry


@dataclass
class SequencePlan:
    """Everything a sequence's frames are drawn from (one subject, one gesture)."""

    shape: hm.HandShape
    target: hm.Pose
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    depth: np.ndarray
    centre_uv: np.ndarray  # (n, 2) where the hand centre should project
    jitter_amp: np.ndarray  # (5, 4) degrees
    jitter_freq: np.ndarray  # (5, 4, 2) cycles per frame
    jitter_phase: np.ndarray  # (5, 4, 2)
    background: str  # "wall" or "table"
    background_mm: float
    offsets: dict = field(default_factory=dict)  # memo of _surface_offset


def plan_sequence(seed: int, subject: int, gesture: int, n: int) -> SequencePlan:
    """The sequence of ``(subject, gesture)`` (indices into SUBJECTS, GESTURES) with ``n`` frames."""
    shape = hm.HandShape.for_subject(seed, subject)
    rng = _rng(seed, subject, gesture, 1)
    offsets = rng.normal(0.0, 4.0, (5, 4))
    target = hm.gesture_pose(mf.GESTURES[gesture], shape, offsets)
    yaw = _smooth_path(rng, n, *YAW_DEG, -100.0, 80.0)
    pitch = _smooth_path(rng, n, *PITCH_DEG, -40.0, 100.0)
    roll = _smooth_path(rng, n, *ROLL_DEG)
    mean, sd, lo, hi = DEPTH_MM
    depth = _smooth_path(rng, n, mean, sd, lo + 2.0, hi - 2.0)
    cu = _smooth_path(rng, n, *CENTRE_U)
    cv = _smooth_path(rng, n, *CENTRE_V)
    return SequencePlan(
        shape=shape, target=target, yaw=yaw, pitch=pitch, roll=roll, depth=depth,
        centre_uv=np.stack([cu, cv], axis=1),
        jitter_amp=rng.uniform(1.0, 3.5, (5, 4)), jitter_freq=rng.uniform(1 / 120, 1 / 25, (5, 4, 2)),
        jitter_phase=rng.uniform(0, 2 * np.pi, (5, 4, 2)),
        background="wall" if rng.random() < 0.6 else "table", background_mm=float(rng.uniform(380.0, 650.0)))


def frame_pose(plan: SequencePlan, i: int) -> hm.Pose:
    """The target pose plus a smooth per-frame wobble (two sinusoids per angle)."""
    wave = np.sin(2 * np.pi * plan.jitter_freq * i + plan.jitter_phase).sum(axis=2) * 0.5
    delta = plan.jitter_amp * wave
    return plan.target.jittered(delta[:4], delta[4])


def _frame_rotation(plan: SequencePlan, i: int) -> np.ndarray:
    return _rotation(plan.yaw[i], plan.pitch[i], plan.roll[i])


def _hand_geometry(plan: SequencePlan, i: int) -> hm.HandGeometry:
    """Frame ``i``'s hand up to the wrist (hand frame)."""
    return hm.pose_hand(plan.shape, frame_pose(plan, i))


@dataclass
class Frame:
    """One rendered frame: the depth crop (float32 whole mm, 0 = no hand), its box and the joints."""

    crop: np.ndarray
    box: np.ndarray
    joints: np.ndarray  # (21, 3) mm camera coordinates, z positive


def _surface_offset(plan: SequencePlan, i: int, intrinsics: Intrinsics) -> float:
    """How far (mm) the joints' centroid lies behind the mean visible depth in frame ``i``:
    measured on a coarse preview (every 4th ray), memoised per plan."""
    if i not in plan.offsets:
        hand = _hand_geometry(plan, i)
        R = _frame_rotation(plan, i)
        centre = hand.joints.mean(axis=0)
        T = _fit_in_image(hand, R, centre, *_centre_pixel(plan, i, intrinsics), plan.depth[i] + 30.0, intrinsics)
        moved = hand.transformed(R, T)
        prims = render.primitive_boxes(moved, intrinsics)
        preview, _ = render.render_depth(moved, render.union_box([b for _, _, b in prims], intrinsics),
                                         intrinsics, prims, stride=4, labels=False)
        seen = preview[np.isfinite(preview)]
        z_centre = float((R @ centre + T)[2])
        plan.offsets[i] = z_centre - float(seen.mean()) if seen.size else 30.0
    return plan.offsets[i]


def _place(plan: SequencePlan, i: int, hand: hm.HandGeometry, R: np.ndarray, intrinsics: Intrinsics):
    """Translation putting the hand's visible surface at mean depth ``plan.depth[i]`` around the
    ray through ``plan.centre_uv[i]``, inside the image. The surface offset is measured every
    KEYFRAME_STEP frames and interpolated between (the motion is smooth), which keeps the cost of
    the preview small while each frame stays a pure function of its keys."""
    n = plan.depth.size
    k0 = (i // KEYFRAME_STEP) * KEYFRAME_STEP
    k1 = min(k0 + KEYFRAME_STEP, n - 1)
    off0 = _surface_offset(plan, k0, intrinsics)
    if k1 > k0:
        w = (i - k0) / (k1 - k0)
        off = (1 - w) * off0 + w * _surface_offset(plan, k1, intrinsics)
    else:
        off = off0
    return _fit_in_image(hand, R, hand.joints.mean(axis=0), *_centre_pixel(plan, i, intrinsics), plan.depth[i] + off,
                         intrinsics)


def _centre_pixel(plan: SequencePlan, i: int, intrinsics: Intrinsics) -> tuple[float, float]:
    """Where frame ``i``'s hand centre projects: the plan's MSRA pixel, or for another camera the
    pixel of the same ray, so every camera sees the same scene (cropped by its own field of view)."""
    u, v = plan.centre_uv[i]
    if intrinsics == MSRA_INTRINSICS:
        return u, v
    m = MSRA_INTRINSICS
    return (intrinsics.cx + (u - m.cx) * intrinsics.fx / m.fx, intrinsics.cy + (v - m.cy) * intrinsics.fy / m.fy)


def _fit_in_image(geom, R, centre, u, v, z, intrinsics: Intrinsics, margin: int = 3):
    """Translation putting ``centre`` at depth ``z`` on the ray through ``(u, v)``, moved
    parallel to the image until every primitive's box lies inside it with ``margin`` pixels."""
    lo0, hi0 = render.primitive_bounds(geom.transformed(R, np.zeros(3)))
    c = R @ centre
    for _ in range(40):
        T = np.array([(u - intrinsics.cx) * z / intrinsics.fx, (intrinsics.cy - v) * z / intrinsics.fy, z]) - c
        lo, hi = lo0 + T, hi0 + T
        if lo[:, 2].min() < 100.0:  # a hand reaching toward the lens: step back
            z += 110.0 - lo[:, 2].min()
            continue
        b = render.project_boxes(lo, hi, intrinsics)
        l, t, r, bo = b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()
        if r - l > intrinsics.width - 2 * margin - 8 or bo - t > intrinsics.height - 2 * margin - 8:
            z *= 1.08  # too big to fit at this depth (seen end-on and near): step back
            continue
        du = max(0, margin - l) - max(0, r - (intrinsics.width - margin))
        dv = max(0, margin - t) - max(0, bo - (intrinsics.height - margin))
        if du == 0 and dv == 0:
            return T
        # Near parts move more pixels than the centre does: scale the step by their depth.
        k = lo[:, 2].min() / z
        u, v = u + np.sign(du) * max(abs(du) * k, 0.5), v + np.sign(dv) * max(abs(dv) * k, 0.5)
    raise RuntimeError(f"could not place the hand inside the image (depth {z:.0f} mm)")


def render_frame(plan: SequencePlan, seed: int, subject: int, gesture: int, i: int, full_frame: bool = False,
                 noise_mm: float = render.NOISE_MM, intrinsics: Intrinsics = MSRA_INTRINSICS,
                 background_gap_mm: float = 0.0) -> Frame:
    """Frame ``i`` of a planned sequence, a pure function of its keys.

    The scene is the hand, its forearm and a wall or table behind; the sensor model sees all of
    it (so mixed pixels form against the real background), at least ``background_gap_mm`` behind the
    hand's nearest joint (a data set with a larger cube needs it farther). ``full_frame`` returns the whole
    image; otherwise the crop is segmented as the data set's are: the pixels within
    SEGMENT_HALF_DEPTH_MM of the hand centre's depth, cut to their bounding box.
    """
    R = _frame_rotation(plan, i)
    hand = _hand_geometry(plan, i)
    T = _place(plan, i, hand, R, intrinsics)
    geom = hand.transformed(R, T)
    geom.capsules.append(_forearm(plan, geom, R))
    prims = render.primitive_boxes(geom, intrinsics)
    rng = _rng(seed, subject, gesture, 2, i)
    if full_frame:
        box = (0, 0, intrinsics.width, intrinsics.height)
    else:
        box = render.union_box([b for _, _, b in prims], intrinsics)
    depth, _ = render.render_depth(geom, box, intrinsics, prims, labels=False)
    if not full_frame:
        # The sensor model needs the hand and one pixel around it: farther background is cut anyway.
        box, depth = _around_hits(box, depth)
    depth = np.minimum(depth, _background(plan, geom, box, intrinsics, background_gap_mm))
    img = render.sensor_effects(depth, rng, intrinsics, noise_mm=noise_mm)
    if full_frame:
        return Frame(crop=img, box=np.array(box, dtype=np.int64), joints=geom.joints.astype(np.float32))
    centre_z = float(geom.joints[:, 2].mean())
    img[np.abs(img - centre_z) > SEGMENT_HALF_DEPTH_MM] = 0.0
    out_box, crop = _around(box, img, img > 0)
    return Frame(crop=np.ascontiguousarray(crop), box=np.array(out_box, dtype=np.int64),
                 joints=geom.joints.astype(np.float32))


def _around_hits(box, depth: np.ndarray):
    """The part of ``depth`` (over pixel ``box``) holding its hits plus a one-pixel margin, and its box."""
    return _around(box, depth, np.isfinite(depth), margin=1)


def _around(box, image: np.ndarray, mask: np.ndarray, margin: int = 0):
    """The bounding box of ``mask`` grown by ``margin`` pixels (inside ``image``, which covers pixel
    ``box``): that box in image coordinates, and the view of ``image`` it holds."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    t, b = max(rows[0] - margin, 0), min(rows[-1] + 1 + margin, image.shape[0])
    l, r = max(cols[0] - margin, 0), min(cols[-1] + 1 + margin, image.shape[1])
    return (box[0] + l, box[1] + t, box[0] + r, box[1] + b), image[t:b, l:r]


def _forearm(plan: SequencePlan, geom: hm.HandGeometry, R: np.ndarray) -> hm.Capsule:
    """The forearm from the wrist (camera frame): along the hand's axis but bent at the wrist to
    recede from the camera (FOREARM_RECEDE), so the hand stays the nearest thing in the image."""
    axis = R @ np.array([0.0, -1.0, 0.0])
    axis = axis + np.array([0.0, 0.0, max(0.0, FOREARM_RECEDE - axis[2])])
    return hm.forearm(plan.shape, geom.joints[0], axis / np.linalg.norm(axis))


def _background(plan: SequencePlan, geom: hm.HandGeometry, box, intrinsics: Intrinsics, gap_mm: float = 0.0) -> np.ndarray:
    """A wall behind the hand or a table far below it, always more than a cube (200 mm) away,
    so the segmentation's depth window around the hand never reaches it."""
    near = float(geom.joints[:, 2].min())
    if plan.background == "wall":
        normal = np.array([0.08, -0.05, 1.0])
        normal /= np.linalg.norm(normal)
        offset = (near + max(plan.background_mm, gap_mm)) * normal[2]
        return render.plane_depth(box, normal, offset, intrinsics)
    # A horizontal table below: seen only at depth >= 2 * drop (rows below the centre), far behind.
    drop = max(340.0, plan.background_mm * 0.6, gap_mm)
    return render.plane_depth(box, np.array([0.0, -1.0, 0.0]), drop, intrinsics)


def render_sequence(seed: int, subject: int, gesture: int, n: int, full_frame: bool = False,
                    noise_mm: float = render.NOISE_MM, start: int = 0, stop: int | None = None,
                    intrinsics: Intrinsics = MSRA_INTRINSICS, background_gap_mm: float = 0.0):
    """Yield the frames ``start..stop`` of sequence ``(subject, gesture)`` (indices) of ``n`` frames,
    seen by the camera ``intrinsics`` (see :func:`render_frame`)."""
    plan = plan_sequence(seed, subject, gesture, n)
    for i in range(start, n if stop is None else stop):
        yield render_frame(plan, seed, subject, gesture, i, full_frame, noise_mm, intrinsics, background_gap_mm)


# --- writing the tree --------------------------------------------------------------------------

def write_sequence(root, options: SynthOptions, subject: int, gesture: int, n: int) -> bool:
    """Write one sequence folder atomically (temp name, then rename); False when it already exists."""
    final = mf.sequence_dir(root, mf.SUBJECTS[subject], mf.GESTURES[gesture])
    if final.is_dir():
        return False
    final.parent.mkdir(parents=True, exist_ok=True)
    joints = np.zeros((n, mf.NUM_JOINTS, 3), dtype=np.float32)
    # Another writer finishing it first wrote the same bytes: theirs is kept.
    with chunk_folder(final) as tmp, writing(final):  # a full disk names the sequence folder
        for i, frame in enumerate(render_sequence(options.seed, subject, gesture, n, options.full_frame,
                                                  options.noise_mm)):
            mf.write_depth_bin(tmp / mf.depth_bin_name(i), frame.crop, frame.box)
            joints[i] = frame.joints
        mf.write_joint_txt(tmp / mf.JOINT_FILE, joints)
    return True


def _write_task(args) -> tuple[int, int, int, bool]:
    root, options, subject, gesture, n = args
    return subject, gesture, n, write_sequence(root, options, subject, gesture, n)


#: Files only a store (or a store being built) holds: a synthetic tree is never written beside them.
STORE_FILES = ("manifest.json", "job.json", "job.done.json")


def refuse_store_folder(root: Path) -> None:
    """ValueError when ``root`` holds a fastv2c store (``manifest.json``) or an unfinished one (``job.json``):
    P0..P8 folders written into it would mix a data tree into the store."""
    found = [name for name in STORE_FILES if (root / name).exists()]
    if found:
        raise ValueError(f"out_dir {root} holds a fastv2c store ({found[0]}); a synthetic data tree goes in a folder "
                         "of its own (preprocess then builds a store from it elsewhere)")


def _manifest(options: SynthOptions) -> dict:
    """What ``synth.json`` records: the format and every option the frames depend on."""
    return {"format": "fastv2c-synthetic-msra", "version": FORMAT_VERSION, **asdict(options)}


def write_manifest(path: Path, manifest: dict) -> None:
    """``synth.json`` (or a layout's), atomically, in the key order given."""
    write_json_atomic(path, manifest, indent=1, sort_keys=False)


def synth_job(out_dir) -> ResumableJob:
    """The resumable job of a synthetic tree: filled in place, its settings in ``synth.json``."""
    return ResumableJob(out_dir, what="synth", staged=False, settings_file=MANIFEST,
                        holding="a synthetic set made with other settings", write_settings=write_manifest,
                        argument="out_dir")


def _clean_partials(root: Path) -> None:
    """Remove the temp folders a killed run left (only ours: hidden '.<gesture>.partial-*')."""
    for subject in mf.SUBJECTS:
        remove_chunk_temps(root / subject)


def generate(out_dir, options: SynthOptions = SynthOptions(), workers: int | None = None, progress: bool = True,
             subjects=None, gestures=None) -> dict:
    """Write (or finish) a synthetic MSRA tree under ``out_dir``; returns a summary dict.

    ``subjects``/``gestures`` restrict the work to some sequences (names or indices); by
    default all 9 x 17. ``workers`` processes (default: all cores) each write whole sequences.
    The run holds an exclusive lock on ``out_dir`` (:func:`fastv2c.files.folder_lock`): a second
    run into it raises :class:`fastv2c.files.FolderLocked` naming the holder. A refused run (bad
    arguments, a folder of other settings) leaves nothing behind.
    """
    with synth_job(out_dir) as job:
        return _generate_locked(job, options, workers, progress, subjects, gestures)


def _generate_locked(job: ResumableJob, options: SynthOptions, workers, progress: bool, subjects, gestures) -> dict:
    """:func:`generate` once ``out_dir``'s lock is held: every argument checked, then the work."""
    root = job.out
    if options.frames_per_sequence is not None and not (1 <= int(options.frames_per_sequence) <= 999_999):
        raise ValueError(f"frames_per_sequence must be in [1, 999999], got {options.frames_per_sequence!r}")
    refuse_store_folder(root)
    s_idx = _indices(subjects, mf.SUBJECTS, "subjects")
    g_idx = _indices(gestures, mf.GESTURES, "gestures")
    todo, done_frames = _sequences_to_write(root, options, s_idx, g_idx)
    workers = min(worker_count(workers), max(1, len(todo)))
    job.start(_manifest(options))
    _clean_partials(root)
    written = _write_sequences(root, todo, workers, progress)
    return {"out_dir": str(root), "sequences_written": len(todo), "frames_written": written,
            "frames_skipped": done_frames, "workers": workers, **asdict(options)}


def _sequences_to_write(root: Path, options: SynthOptions, s_idx: list[int], g_idx: list[int]):
    """``(tasks, frames done)``: a task for each sequence not written yet, longest first (that keeps
    the workers busy to the end), and the frames of those written already."""
    lengths = options.sequence_lengths()
    todo, done_frames = [], 0
    for s in s_idx:
        for g in g_idx:
            if mf.sequence_dir(root, mf.SUBJECTS[s], mf.GESTURES[g]).is_dir():
                done_frames += int(lengths[s, g])
            else:
                todo.append((str(root), options, s, g, int(lengths[s, g])))
    todo.sort(key=lambda t: -t[4])
    return todo, done_frames


def _write_sequences(root: Path, todo: list, workers: int, progress: bool) -> int:
    """Write every task's sequence (in ``workers`` processes); returns the frames written."""
    from tqdm import tqdm

    from fastv2c.progress import bar_options

    written = 0
    bar = tqdm(total=sum(t[4] for t in todo), unit="frame", desc="synth", **bar_options(progress))
    try:
        if workers == 1:
            results = map(_write_task, todo)
        else:
            from fastv2c.workers import results_of_workers
            results = results_of_workers(_write_task, [(t,) for t in todo], workers, f"synth {root}",
                                         "the finished sequences are kept, and the same call finishes the rest")
        for _, _, n, _ in results:
            written += n
            bar.update(n)
    finally:
        bar.close()
    return written


def _indices(values, names: tuple, what: str) -> list[int]:
    if values is None:
        return list(range(len(names)))
    out = []
    digits_are_indices = not any(n.isdigit() for n in names)  # gestures have digit names ("1".."9"), subjects not
    for v in values:
        if isinstance(v, str) and v in names:
            out.append(names.index(v))
        elif isinstance(v, str) and digits_are_indices and v.isdigit() and int(v) < len(names):
            out.append(int(v))  # the command line's "3" for subject index 3
        elif isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 <= v < len(names):
            out.append(int(v))
        else:
            raise ValueError(f"{what} must be names from {names} or indices 0..{len(names) - 1}, got {v!r}")
    return out


# --- statistics the tests and benchmark compare with docs/design.md §4 ------------------------------------

def frame_stats(crop: np.ndarray, box, intrinsics: Intrinsics = MSRA_INTRINSICS) -> dict:
    """Hand pixel count, mean hand depth and the neighbour-pixel depth steps of one crop."""
    crop = np.asarray(crop, dtype=np.float64)
    valid = crop > 0
    steps = [np.abs(np.diff(crop, axis=a))[np.logical_and(np.delete(valid, -1, a), np.delete(valid, 0, a))]
             for a in (0, 1)]
    steps = np.concatenate(steps)
    return {"pixels": int(valid.sum()), "mean_depth": float(crop[valid].mean()) if valid.any() else 0.0,
            "steps": steps}
