"""``fastv2c preprocess DATA_DIR STORE``: pack an MSRA, NYU, ICVL or HANDS2017 tree into a :mod:`~fastv2c.store.frame_store`.

MSRA trees are read one gesture folder at a time (:mod:`fastv2c.datasets.msra`); NYU, ICVL and
HANDS2017 trees as parts of up to 250 full frames, each frame cut down to the hand as its data
set's descriptor says (:mod:`fastv2c.datasets.full_frames`).

Two phases, both resumable:

1. Worker processes (one sequence each, all cores) read and check every frame once, compute
   its centre-of-mass reference point, and write a chunk folder ``STORE.partial/chunks/S_GG``
   (built under a temp name, then renamed: a chunk is either complete or absent).
2. The main process joins the chunks in the data set's order into the store's arrays, writes
   the manifest last, drops the chunks and renames ``STORE.partial`` to ``STORE``.

Killed at any point, a rerun skips the finished chunks and redoes the rest; the result is
byte-identical to an uninterrupted run (the manifest's ``created`` time is the first start's).
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fastv2c import __version__
from fastv2c.datasets import GESTURES, SUBJECTS, DatasetInfo, full_frames, get_dataset, msra
from fastv2c.spec import Intrinsics
from fastv2c.store.centers import read_center_dir
from fastv2c.store.frame_store import FORMAT, MANIFEST, VERSION, store_files, write_json_atomic
from fastv2c.files import NpyWriter, file_checksum, save_npy, writing
from fastv2c.jobs import CHUNKS, JOB_FILE, ArgumentRefused, ResumableJob, chunk_folder, worker_count
from fastv2c.workers import WorkerDied, dies_with_parent

JOB = JOB_FILE
#: What ``job.json`` is renamed to in the finished store.
DONE = "job.done.json"
_CHUNK_ARRAYS = ("depth", "boxes", "joints", "frame", "refs_com")


def resolve_backend(backend: str) -> str:
    """``"auto"`` -> ``"cpp"`` when the C++ core is built, else ``"numpy"``."""
    if backend not in ("auto", "cpp", "numpy"):
        raise ValueError(f"backend must be 'auto', 'cpp' or 'numpy', got {backend!r}")
    if backend != "auto":
        return backend
    from fastv2c.voxel import default_backend
    return default_backend()


def as_store_depth(depth: np.ndarray) -> np.ndarray:
    """uint16 when every depth is a whole millimetre in [0, 65535] (exact), else float32 unchanged."""
    if depth.size == 0 or (np.all(depth == np.floor(depth)) and float(depth.max()) <= 65535.0):
        return depth.astype(np.uint16)
    return depth.astype(np.float32)


def _chunk_name(seq) -> str:
    if isinstance(seq, full_frames.Part):
        return seq.chunk
    return f"{seq.subject}_{seq.gesture:02d}"


def segment_crops(depth: np.ndarray, boxes: np.ndarray, offsets: np.ndarray, intrinsics: Intrinsics,
                  cube_mm: float, backend: str):
    """Segment the hand out of each crop (docs/design.md §3: nearest depth + cube band, largest 8-connected part).

    For trees of full 320 x 240 frames (or loose crops with background); returns the tight
    ragged batch ``(depth, boxes, offsets)``. Crops whose every depth is 0 stay as they are.
    """
    out_depth, out_boxes = [], []
    for i in range(boxes.shape[0]):
        left, top, right, bottom = (int(x) for x in boxes[i])
        crop = depth[offsets[i]:offsets[i + 1]].reshape(bottom - top, right - left)
        if not np.any(crop > 0):
            out_depth.append(crop.reshape(-1))
            out_boxes.append(boxes[i])
            continue
        if backend == "cpp":
            from fastv2c.voxel.cpp import segment_hand
        else:
            from fastv2c.voxel.reference import segment_hand
        part, box = segment_hand(crop, cube_mm)
        out_depth.append(np.ascontiguousarray(part).reshape(-1))
        out_boxes.append(np.asarray(box, np.int64) + np.array([left, top, left, top]))
    boxes = np.asarray(out_boxes, np.int64).reshape(-1, 4)
    offsets = np.zeros(boxes.shape[0] + 1, np.int64)
    np.cumsum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), out=offsets[1:])
    return (np.concatenate(out_depth) if out_depth else depth[:0]), boxes, offsets


def process_sequence(seq, chunk_root: str, skip_bad: bool, backend: str,
                     intrinsics: Intrinsics, cube_mm: float, segment: bool = False) -> dict:
    """Phase 1 for one sequence (an MSRA gesture folder or a :class:`~fastv2c.datasets.full_frames.Part`):
    read, check, reference points, write the chunk. Returns its meta."""
    data, raw_bytes = _read_sequence(seq, skip_bad, backend, intrinsics, cube_mm, segment)
    depth, offsets, keep, skipped = _drop_empty_crops(data, seq, skip_bad)
    boxes, joints, frame = data.boxes[keep], data.joints[keep], data.frame[keep]
    stored = as_store_depth(depth)
    refs = _reference_points(stored, boxes, offsets, intrinsics, cube_mm, backend)
    meta = {"name": _chunk_name(seq), "subject": seq.subject, "gesture": seq.gesture, "frames": int(boxes.shape[0]),
            "count": data.count, "pixels": int(stored.size), "depth_dtype": stored.dtype.name,
            "bad": [item.message for item in skipped], "skipped_frames": sum(item.frames for item in skipped),
            "skipped_files": [path for item in skipped for path in item.files], "raw_bytes": raw_bytes}
    _write_chunk(Path(chunk_root) / meta["name"], meta, (stored, boxes, joints, frame, refs))
    return meta


def _read_sequence(seq, skip_bad: bool, backend: str, intrinsics: Intrinsics, cube_mm: float, segment: bool):
    """``(data, raw bytes read)`` of one sequence, its crops segmented when ``segment``."""
    if isinstance(seq, full_frames.Part):
        data = full_frames.read_part(seq, skip_bad, cube_mm, backend)
        raw_bytes = sum(os.stat(f).st_size for f in seq.files if os.path.exists(f))
    else:
        data = msra.read_sequence(seq, skip_bad, intrinsics)
        raw_bytes = int(len(data) * 24 + 4 * data.depth.size)
    if segment and len(data):
        data.depth, data.boxes, data.offsets = segment_crops(data.depth, data.boxes, data.offsets, intrinsics,
                                                             cube_mm, backend)
    return data, raw_bytes


def _drop_empty_crops(data, seq, skip_bad: bool):
    """``(depth, offsets, keep, skipped)``: the crops with a hand pixel; one without is an error, or
    with ``skip_bad`` left out and listed with the frames the reader skipped."""
    depth, skipped = data.depth, list(data.skipped)
    keep = np.ones(len(data), dtype=bool)
    if len(data):
        keep = np.logical_or.reduceat(depth > 0, data.offsets[:-1])  # any hand pixel per frame
    if keep.all():
        return depth, data.offsets, keep, skipped
    empty = [str(seq.path / f"{int(data.frame[i]):06d}_depth.bin") for i in np.flatnonzero(~keep)]
    if not skip_bad:
        raise msra.BadFrameError(f"{empty[0]}: the crop has no hand pixels (every depth is 0)")
    skipped += [msra.Skipped((p,), 1, f"{p}: the crop has no hand pixels (every depth is 0)") for p in empty]
    sizes = np.diff(data.offsets)[keep]
    pieces = [depth[data.offsets[i]:data.offsets[i + 1]] for i in np.flatnonzero(keep)]
    depth = np.concatenate(pieces) if pieces else np.zeros(0, np.float32)
    return depth, np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64), keep, skipped


def _reference_points(stored, boxes, offsets, intrinsics: Intrinsics, cube_mm: float, backend: str) -> np.ndarray:
    """The centre-of-mass reference point of each crop, ``(N, 3)`` float64."""
    from fastv2c.voxel import reference_points

    if not boxes.shape[0]:
        return np.zeros((0, 3), np.float64)
    # One thread per worker process: the processes already use every core.
    return reference_points(stored, boxes, offsets, intrinsics=intrinsics, cube_mm=cube_mm, backend=backend,
                            threads=1)


def _write_chunk(final: Path, meta: dict, arrays) -> None:
    """One sequence's chunk folder, whole or not at all (a racing duplicate keeps the first)."""
    with chunk_folder(final) as tmp:
        for name, arr in zip(_CHUNK_ARRAYS, arrays):
            save_npy(tmp / f"{name}.npy", np.ascontiguousarray(arr))
        with writing(tmp / "meta.json"):
            (tmp / "meta.json").write_text(json.dumps(meta), encoding="utf-8")


def _job_spec(data_dir: Path, centers, skip_bad: bool, backend: str, intrinsics: Intrinsics, cube_mm: float,
              segment: bool, dataset: DatasetInfo) -> dict:
    return {"format": FORMAT, "version": VERSION, "source": str(data_dir.resolve()), "segment": bool(segment),
            "dataset": dataset.name,
            "centers": None if centers is None else str(Path(centers).resolve()), "skip_bad": bool(skip_bad),
            "ref_backend": backend, "intrinsics": asdict(intrinsics), "cube_mm": float(cube_mm)}


def _new_job_record(spec: dict) -> dict:
    """What ``STORE.partial/job.json`` holds: the settings, and the first start's time and version."""
    return {"spec": spec, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "fastv2c": __version__}


def _resumable_with_skip_bad(theirs: dict, ours: dict) -> bool:
    """A run stopped by a bad frame, resumed with skip_bad: the sequences it finished had nothing to skip,
    so their chunks are what skip_bad writes too; they are kept and the new setting recorded."""
    return bool(ours["skip_bad"]) and theirs == {**ours, "skip_bad": False}


def _frame_counts(seqs: list, skip_bad: bool, centers) -> np.ndarray:
    """(S,) int64 joint.txt count of each sequence, read up front (for progress and center files).

    With ``skip_bad`` a sequence whose count cannot be read counts 0 (its worker then skips it
    whole), unless ``centers`` are given: their lines are mapped by these counts, so it stays an error.
    """
    counts = []
    for seq in seqs:
        if isinstance(seq, full_frames.Part):
            counts.append(seq.count)
            continue
        try:
            counts.append(msra.joint_count(seq))
        except (ValueError, FileNotFoundError) as exc:
            if not skip_bad:
                raise msra.skippable(exc) from exc
            if centers is not None:
                raise ValueError(f"{exc}; the center files map their lines onto frames by every sequence's "
                                 "count, so this sequence cannot be skipped") from None
            counts.append(0)
    return np.array(counts, dtype=np.int64)


#: Most skipped messages and files a manifest lists (the counts cover them all).
MAX_LISTED_SKIPS = 1000


def _skip_summary(metas: list[dict]) -> dict:
    """The manifest's account of what ``skip_bad`` left out.

    ``skipped``: frames of the data set left out (one per bad frame, every depth file of a sequence
    left out whole); ``skipped_items``: the messages; ``skipped_files``: the files at fault, each
    once (both lists cut at :data:`MAX_LISTED_SKIPS`); ``skipped_files_total``: how many files.
    """
    messages = [msg for m in metas for msg in m["bad"]]
    files = list(dict.fromkeys(path for m in metas for path in m.get("skipped_files", [])))
    return {"skipped": sum(m.get("skipped_frames", len(m["bad"])) for m in metas),
            "skipped_items": messages[:MAX_LISTED_SKIPS], "skipped_files": files[:MAX_LISTED_SKIPS],
            "skipped_files_total": len(files)}


def _assemble(partial: Path, seqs: list, job: dict, centers, progress: bool, dataset: DatasetInfo,
              sequence_names: list[str]) -> dict:
    """Phase 2: chunks -> store arrays, manifest last."""
    metas = [json.loads((partial / CHUNKS / _chunk_name(s) / "meta.json").read_text(encoding="utf-8")) for s in seqs]
    n, p = sum(m["frames"] for m in metas), sum(m["pixels"] for m in metas)
    dtype = np.uint16 if all(m["depth_dtype"] == "uint16" for m in metas) else np.float32
    parts = _join_chunks(partial, metas, dtype, p, progress)
    arrays = _store_arrays(parts, metas, n, dataset)
    sources = {"com": {"file": "refs_com.npy", "invalid": 0,
                       "note": f"centre of mass refined in the cube (docs/design.md §3), backend {job['spec']['ref_backend']}"}}
    if centers is not None:
        _add_center_refs(arrays, sources, centers, metas, parts["frame"], job["spec"]["centers"])
    for name, arr in arrays.items():
        save_npy(partial / f"{name}.npy", arr)
    files = {name: {"shape": list(arr.shape), "dtype": arr.dtype.name} for name, arr in arrays.items()}
    files["depth"] = {"shape": [p], "dtype": np.dtype(dtype).name}
    return {
        "format": FORMAT, "version": VERSION, "fastv2c": job["fastv2c"], "created": job["created"],
        "frames": n, "pixels": p, "depth_dtype": np.dtype(dtype).name,
        "intrinsics": job["spec"]["intrinsics"], "cube_mm": job["spec"]["cube_mm"],
        "ref_sources": sources, "source": job["spec"]["source"], "skip_bad": job["spec"]["skip_bad"],
        "segmented": job["spec"]["segment"] or dataset.segmentation != "none",
        "dataset": dataset.name, "joints": dataset.joints, "joint_names": list(dataset.joint_names),
        "subjects": list(dataset.groups), "gestures": list(sequence_names),
        "frames_per_subject": [int(x) for x in np.bincount(arrays["subject"], minlength=len(dataset.groups))],
        **_skip_summary(metas), "raw_bin_bytes": sum(m["raw_bytes"] for m in metas),
        "files": files,
    }


def _join_chunks(partial: Path, metas: list[dict], dtype, pixels: int, progress: bool) -> dict:
    """Write the chunks' depth into ``depth.npy`` in order; returns their other arrays, listed per chunk,
    and each crop's pixel count (``"sizes"``)."""
    from tqdm import tqdm

    from fastv2c.progress import bar_options

    parts = {k: [] for k in ("boxes", "joints", "frame", "refs_com", "sizes")}
    # Written with write(), in order: through a memory map, a full disk would be a SIGBUS, not an error.
    with NpyWriter(partial / "depth.npy", dtype, pixels) as depth:
        for meta in tqdm(metas, desc="assemble", unit="seq", **bar_options(progress)):
            folder = partial / CHUNKS / meta["name"]
            depth.append(np.load(folder / "depth.npy", mmap_mode="r"))  # uint16 -> float32 is exact
            for k in ("boxes", "joints", "frame", "refs_com"):
                parts[k].append(np.load(folder / f"{k}.npy"))
            boxes = parts["boxes"][-1]
            parts["sizes"].append((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))
    return parts


def _store_arrays(parts: dict, metas: list[dict], n: int, dataset: DatasetInfo) -> dict:
    """The store's per-frame arrays (all but depth) from the chunks' parts, in the chunks' order."""
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.concatenate(parts["sizes"]) if parts["sizes"] else np.zeros(0, np.int64), out=offsets[1:])
    counts = [m["frames"] for m in metas]
    return {
        "offsets": offsets,
        "boxes": np.concatenate(parts["boxes"]).astype(np.int64).reshape(n, 4),
        "joints": np.concatenate(parts["joints"]).astype(np.float32).reshape(n, dataset.joints, 3),
        "subject": np.repeat(np.array([m["subject"] for m in metas], np.int16), counts),
        "gesture": np.repeat(np.array([m["gesture"] for m in metas], np.int16), counts),
        "frame": np.concatenate(parts["frame"]).astype(np.int32),
        "refs_com": np.concatenate(parts["refs_com"]).astype(np.float64).reshape(n, 3),
    }


def _add_center_refs(arrays: dict, sources: dict, centers, metas: list[dict], frames: list, folder) -> None:
    """The center files' reference points (all, and per fold) as ``refs_centers*`` arrays and sources."""
    full, folds = centers
    seq_counts = np.array([m["count"] for m in metas], np.int64)
    starts = np.concatenate([[0], np.cumsum(seq_counts)[:-1]])
    rows = np.concatenate([starts[i] + frames[i].astype(np.int64) for i in range(len(metas))]) \
        if metas else np.zeros(0, np.int64)
    for name, arr in [("centers", full)] + [(f"centers_fold{k}", f) for k, f in sorted(folds.items())]:
        arrays[f"refs_{name}"] = np.ascontiguousarray(arr[rows])
        sources[name] = {"file": f"refs_{name}.npy", "invalid": int(np.isnan(arr[rows]).any(axis=1).sum()),
                         "note": f"center files from {folder}"
                                 + (f" (fold {name[12:]}: train + test files)" if name != "centers" else "")}


def preprocess(data_dir, store, *, centers=None, skip_bad: bool = False, workers: int | None = None,
               backend: str = "auto", overwrite: bool = False, max_sequences: int | None = None,
               progress: bool = True, intrinsics: Intrinsics | None = None, cube_mm: float | None = None,
               segment: bool = False, dataset="msra", icvl_rotated: bool = False):
    """Build the store ``store`` from the tree ``data_dir`` of data set ``dataset``; returns its path.

    ``dataset``: ``"msra"`` (default), ``"nyu"``, ``"icvl"`` or ``"hands2017"`` (or a
    :class:`~fastv2c.datasets.DatasetInfo`); its descriptor gives the layout, the camera (unless
    ``intrinsics`` is given), the cube (unless ``cube_mm``), the joints and how frames are cut down
    to the hand; ``icvl_rotated`` adds ICVL's rotated training copies. ``segment`` cuts the hand out
    of each MSRA frame first (:func:`segment_crops`), for trees of full 320 x 240 frames with forearm
    and background; MSRA's own crops come segmented already, and the full-frame data sets are always
    segmented.

    ``max_sequences`` stops after that many sequences (parts) of phase 1 and returns ``None`` (the
    partial store stays; a rerun resumes): a hook for tests and for splitting long jobs.

    ``overwrite`` rebuilds an existing store: the new one is built in ``STORE.partial`` and takes the
    old one's place only once complete (:func:`fastv2c.files.replace_folder`), so a run refused or
    stopped on the way (a wrong ``data_dir``, a bad file, a partial store of other settings, a full
    disk) leaves the old store as it was. A full or read-only disk is an OSError naming the file.

    The whole run, resume and ``overwrite`` included, holds an exclusive lock on ``store``
    (:func:`fastv2c.files.folder_lock`): a second run, or ``overwrite`` of a store a job has open,
    raises :class:`fastv2c.files.FolderLocked` naming the holder and touches nothing. The finished
    store's manifest records the checksum of each array file.
    """
    info = get_dataset(dataset)
    intrinsics = info.intrinsics if intrinsics is None else intrinsics
    cube_mm = info.cube_mm if cube_mm is None else cube_mm
    job = ResumableJob(store, what="preprocess", noun="store", overwrite=overwrite, marker=MANIFEST, kept_as=DONE,
                       write_settings=write_json_atomic)
    with job:
        return _preprocess_locked(job, data_dir, centers=centers, skip_bad=skip_bad, workers=workers,
                                  backend=backend, max_sequences=max_sequences, progress=progress,
                                  intrinsics=intrinsics, cube_mm=cube_mm, segment=segment, dataset=info,
                                  icvl_rotated=icvl_rotated)


def _preprocess_locked(job: ResumableJob, data_dir, *, centers, skip_bad, workers, backend, max_sequences, progress,
                       intrinsics, cube_mm, segment, dataset: DatasetInfo, icvl_rotated: bool = False):
    """:func:`preprocess` once the store's lock is held: the job's steps in order."""
    data_dir = Path(data_dir)
    backend = resolve_backend(backend)
    n_workers = worker_count(workers, per_core=2)  # two per core: while one waits on the disk the other computes
    seqs, sequence_names = _sequences(dataset, data_dir, centers, segment, intrinsics, skip_bad, icvl_rotated)
    counts = _frame_counts(seqs, skip_bad, centers)
    center_data = None
    if centers is not None:
        center_data = read_center_dir(centers, counts.reshape(len(SUBJECTS), len(GESTURES)).sum(axis=1))
    spec = _job_spec(data_dir, centers, skip_bad, backend, intrinsics, cube_mm, segment, dataset)
    if icvl_rotated:
        spec["icvl_rotated"] = True
    record = job.start(spec, record=_new_job_record(spec), key="spec", accept=_resumable_with_skip_bad)
    if job.finished:  # killed between the manifest and the rename
        return job.finish()
    args = (str(job.chunks), skip_bad, backend, intrinsics, cube_mm, segment)
    if not _read_all_sequences(job, seqs, counts, args, n_workers, max_sequences, progress):
        return None
    manifest = _assemble(job.folder, seqs, record, center_data, progress, dataset, sequence_names)
    # Checksums go in with the manifest, before the rename: a finished store always has them.
    manifest["checksums"] = {name: file_checksum(job.folder / name) for name in store_files(manifest)}
    write_json_atomic(job.folder / MANIFEST, manifest)
    return job.finish()  # an old store (overwrite) goes only once the new one is in place


def _sequences(dataset: DatasetInfo, data_dir: Path, centers, segment: bool, intrinsics: Intrinsics,
               skip_bad: bool, icvl_rotated: bool) -> tuple[list, list[str]]:
    """``(sequences, sequence names)`` of the tree: MSRA gesture folders, or the parts of a full-frame tree."""
    if dataset.name == "msra":
        return msra.sequences(data_dir), list(GESTURES)
    if centers is not None:
        raise ArgumentRefused("centers", f"reads MSRA's per-fold center files; for {dataset.title} store them "
                                         "after preprocessing (FrameStore.save_refs)")
    if segment:
        raise ArgumentRefused("segment", f"is for MSRA trees of full frames; {dataset.title} frames are always "
                                         f"segmented ({dataset.segmentation!r}, see fastv2c.datasets)")
    if intrinsics != dataset.intrinsics:
        raise ValueError(f"{dataset.title} trees are read with the data set's own camera; intrinsics cannot be changed")
    return full_frames.parts(dataset, data_dir, skip_bad, icvl_rotated)


def _read_all_sequences(job: ResumableJob, seqs: list, counts: np.ndarray, args: tuple, n_workers: int,
                        max_sequences, progress: bool) -> bool:
    """Phase 1: a chunk for every sequence not done yet (at most ``max_sequences``); False when stopped early."""
    from tqdm import tqdm

    from fastv2c.progress import bar_options

    todo = [(s, int(c)) for s, c in zip(seqs, counts) if not job.chunk_done(_chunk_name(s))]
    stop = max_sequences is not None and max_sequences < len(todo)
    if max_sequences is not None:
        todo = todo[:max(0, int(max_sequences))]
    bar = tqdm(total=sum(c for _, c in todo), desc="preprocess", unit="frame", smoothing=0.1,
               **bar_options(progress))
    if n_workers == 1 or len(todo) <= 1:
        for seq, c in todo:
            process_sequence(seq, *args)
            bar.update(c)
    else:
        _read_in_workers(job, seqs, todo, args, n_workers, bar)
    bar.close()
    return not stop


def _read_in_workers(job: ResumableJob, seqs: list, todo: list, args: tuple, n_workers: int, bar) -> None:
    """:func:`process_sequence` of each ``(sequence, frames)`` of ``todo`` in a pool of worker processes."""
    with ProcessPoolExecutor(max_workers=min(n_workers, len(todo)), **dies_with_parent()) as pool:
        futures = {pool.submit(process_sequence, seq, *args): c for seq, c in todo}
        try:
            for fut in as_completed(futures):
                fut.result()
                bar.update(futures[fut])
        except BrokenProcessPool:
            done = sum(1 for s in seqs if job.chunk_done(_chunk_name(s)))
            raise WorkerDied(f"preprocess {job.out}: a worker process died (killed by a signal, as the "
                             f"out-of-memory killer or kill -9 would); {done} of {len(seqs)} sequences are "
                             f"done and kept in {job.folder}, and the same call resumes them") from None
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
