"""V2V-PoseNet's reference-point ("center") files, both ways: read onto a tree's frames, write from a store.

A center file holds one line per frame, in the data set's order (for MSRA: subject ``P0..P8``, then
gesture, then frame number): ``x y z`` in mm, camera coordinates with z the depth (positive), or the
word ``invalid`` for a frame without a usable centre. Lines map onto frames by position, so a file
is only meaningful next to the exact frame counts it was made for.

Conventions of V2V-PoseNet's published files (V2V-PoseNet_RELEASE, ``src/data/<DATASET>/data.lua``
and its README; the MSRA files as copied into dragonbook/V2V-PoseNet-pytorch, ``datasets/msra_center``):

* MSRA, leave one subject out: ``center_test_{k}_refined.txt`` holds subject k's frames and
  ``center_train_{k}_refined.txt`` every other subject's, both in the data set's order, for
  k = 0..8. NYU, ICVL and HANDS2017: one ``center_train_refined.txt`` and one
  ``center_test_refined.txt``.
* z is positive (the depth; MSRA's joint.txt stores z negative, its center files do not).
  x is right. y is up for MSRA and NYU; ICVL's and HANDS2017's loaders use y DOWN
  (``worldY = (v - cy) * z / fy``), so :func:`write_center_dir` writes y negated for those two.
* A frame without a centre is a line whose first word is ``invalid`` (the loaders skip it);
  V2V's MSRA files have none.
* Numbers are float32 values printed with 14 significant digits (Lua's ``%.14g``), one space
  between them, ``\\n`` after every line, the last included.

V2V's MSRA files cover 76,391 frames: P7 has 8,498 frames there, one fewer than in the
76,392-frame release docs/design.md §4 counts (8,499 for P7, every other subject the same). The reader
accepts files of either release against a tree of the same release and names the release when
they are crossed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fastv2c.errors import Hint, with_hints
from fastv2c.files import read_regular_file

#: Longest line of a center file ("x y z" in mm or "invalid"; V2V-PoseNet's are about 30 bytes).
MAX_CENTER_LINE_BYTES = 256
#: Largest center file read when the caller does not say how many frames it covers (some 8 M lines).
MAX_CENTER_FILE_BYTES = 256 * 2**20

#: Frames per subject P0..P8 in the 76,392-frame release of MSRA (docs/design.md §4).
MSRA_SUBJECT_FRAMES_76392 = (8499, 8499, 8406, 8498, 8500, 8497, 8498, 8499, 8496)
#: Frames per subject in the 76,391-frame release, the one V2V-PoseNet's center files follow (P7: 8,498).
MSRA_SUBJECT_FRAMES_76391 = (8499, 8499, 8406, 8498, 8500, 8497, 8498, 8498, 8496)
#: The two releases by total frame count.
MSRA_RELEASES = {76392: MSRA_SUBJECT_FRAMES_76392, 76391: MSRA_SUBJECT_FRAMES_76391}

#: The word V2V-PoseNet writes for a frame without a centre.
INVALID = "invalid"
#: Data sets whose V2V-PoseNet loaders take y pointing down (fastv2c's y points up).
V2V_Y_DOWN = frozenset({"icvl", "hands2017"})
#: Center files of the fixed-split data sets, for store group 0 (train) and 1 (test).
FIXED_SPLIT_FILES = ("center_train_refined.txt", "center_test_refined.txt")


def center_file_name(kind: str, k: int | None = None) -> str:
    """``center_{kind}_{k}_refined.txt`` (MSRA's fold k), or ``center_{kind}_refined.txt`` without ``k``."""
    if kind not in ("train", "test"):
        raise ValueError(f"kind must be 'train' or 'test', got {kind!r}")
    return f"center_{kind}_refined.txt" if k is None else f"center_{kind}_{int(k)}_refined.txt"


# ---------------------------------------------------------------------------------------------
# Reading


def _center_file_limit(expected: int | None) -> tuple[int, str, str]:
    """``(max_bytes, what, why)`` for :func:`~fastv2c.files.read_regular_file`."""
    if expected is None:
        return MAX_CENTER_FILE_BYTES, "center file", "MAX_CENTER_FILE_BYTES"
    return ((int(expected) + 1) * MAX_CENTER_LINE_BYTES, "center file",
            f"{expected} frames of at most {MAX_CENTER_LINE_BYTES} bytes a line")


def read_centers(path, expected: int | None = None) -> np.ndarray:
    """One ``x y z`` line (mm, camera coordinates, z positive) per frame, or the word ``invalid``.

    Returns ``(N, 3)`` float64 with NaN rows for ``invalid``. ``expected`` (the frame count the
    file must cover) gives a count-mismatch error naming the file, and bounds the file to
    :data:`MAX_CENTER_LINE_BYTES` a frame before it is read (:data:`MAX_CENTER_FILE_BYTES` without it).
    Raises FileNotFoundError for a missing file, ValueError naming it for one that is not a
    regular file (a FIFO, a device, a directory, a link loop), too large, or has a bad line.
    """
    return _read_centers(Path(path), expected)


def _read_centers(path: Path, expected: int | None, explain=None) -> np.ndarray:
    """:func:`read_centers`; ``explain(lines)`` adds to a count mismatch's message what disagrees."""
    data = read_regular_file(path, *_center_file_limit(expected))
    lines = data.decode("ascii", errors="replace").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if expected is not None and len(lines) != expected:
        detail = f": {explain(len(lines))}" if explain is not None else ""
        raise ValueError(f"{path}: center file has {len(lines)} lines but the data set has {expected} frames "
                         f"for it (one 'x y z' or 'invalid' line per frame, in the data set's order){detail}")
    out = np.full((len(lines), 3), np.nan, dtype=np.float64)
    for i, line in enumerate(lines):
        parts = line.split()
        if len(parts) == 1 and parts[0].lower() == INVALID:
            continue
        try:
            values = [float(x) for x in parts]
        except ValueError:
            values = []
        if len(values) != 3 or not all(np.isfinite(values)):
            raise ValueError(f"{path}: line {i + 1} must be 'x y z' (three finite numbers, mm) or 'invalid', "
                             f"got {line.strip()[:60]!r}")
        if values[2] <= 0:
            raise ValueError(f"{path}: line {i + 1} has z = {values[2]}; center files give camera coordinates "
                             "with z positive (the depth), so z must be > 0")
        out[i] = values
    return out


def _center_file(directory: Path, kind: str, k: int) -> Path | None:
    for name in (center_file_name(kind, k), f"center_{kind}_{k}.txt"):
        if os.path.lexists(directory / name):  # not is_file(): a FIFO or a bad link gets its own error
            return directory / name
    return None


def _subject(k: int) -> str:
    return f"P{k}"


def _release_hint(counts: np.ndarray, subjects: list[int], lines: int) -> str:
    """Why ``lines`` may disagree with the tree: the file follows the other release of MSRA.

    Empty unless the tree's per-subject counts are one release's and ``lines`` is what the other
    release has for the same subjects.
    """
    tree = tuple(int(c) for c in counts)
    for total, release in MSRA_RELEASES.items():
        if tree == release:
            continue
        if len(release) != len(tree) or sum(release[j] for j in subjects) != lines:
            continue
        other = [j for j in range(len(tree)) if tree[j] != release[j]]
        if not other:
            continue
        differs = ", ".join(f"{release[j]:,} for {_subject(j)}" for j in other)
        whose = " (V2V-PoseNet's published MSRA files are)" if total == 76391 else ""
        return (f" (the {total:,}-frame release of MSRA has {differs}: these center files were made for that "
                f"release{whose}; read them next to a tree of that release, or write center files for this "
                "tree with `fastv2c export-centers`)")
    return ""


def _explain_test(name: str, counts: np.ndarray, k: int):
    def explain(lines: int) -> str:
        return (f"{name} has {lines:,} lines, subject {_subject(k)} of this tree has {int(counts[k]):,} frames"
                + _release_hint(counts, [k], lines))
    return explain


def _explain_train(name: str, counts: np.ndarray, k: int):
    others = [j for j in range(counts.size) if j != k]

    def explain(lines: int) -> str:
        total = sum(int(counts[j]) for j in others)
        terms = " + ".join(f"{int(counts[j]):,} ({_subject(j)})" for j in others)
        return (f"{name} has {lines:,} lines, the other subjects of this tree (all but {_subject(k)}) have "
                f"{total:,} frames: {terms}" + _release_hint(counts, others, lines))
    return explain


def _explain_all(name: str, counts: np.ndarray):
    def explain(lines: int) -> str:
        return (f"{name} has {lines:,} lines, this tree has {int(counts.sum()):,} frames"
                + _release_hint(counts, list(range(counts.size)), lines))
    return explain


def read_center_dir(directory, subject_counts) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """V2V-PoseNet's per-fold center files for MSRA, mapped onto the full frame order.

    ``directory`` holds ``center_test_{k}_refined.txt`` for k = 0..8 (subject k's frames, the
    model of fold k) and optionally ``center_train_{k}_refined.txt`` (the other subjects' frames
    in order, the same model). A single file ``centers.txt`` covering all frames is also
    accepted. ``subject_counts`` is the joint.txt frame count of each subject: files of either
    MSRA release (76,392 or 76,391 frames, :data:`MSRA_RELEASES`) read against a tree of the same
    release; a file whose line count disagrees raises ValueError naming the subjects and both
    counts (and the release when the file follows the other one).

    Returns ``(centers (N, 3), folds)``: ``centers`` joins the 9 test files (each frame once);
    ``folds[k]`` is the full ``(N, 3)`` array of fold k where train and test files both exist.
    NaN rows mean ``invalid``.
    """
    directory = Path(directory)
    counts = np.asarray(subject_counts, dtype=np.int64)
    total = int(counts.sum())
    if not directory.is_dir():  # one file; read_centers names what is wrong with it
        return _read_centers(directory, total, _explain_all(directory.name, counts)), {}
    if os.path.lexists(directory / "centers.txt"):
        return _read_centers(directory / "centers.txt", total, _explain_all("centers.txt", counts)), {}
    starts = np.concatenate([[0], np.cumsum(counts)])
    tests = {}
    for k in range(counts.size):
        path = _center_file(directory, "test", k)
        if path is None:
            raise FileNotFoundError(f"center folder {directory}: missing center_test_{k}_refined.txt "
                                    f"(expected one per subject 0..{counts.size - 1}, or a single centers.txt)")
        tests[k] = _read_centers(path, int(counts[k]), _explain_test(path.name, counts, k))
    centers = np.concatenate([tests[k] for k in range(counts.size)])
    folds = {}
    for k in range(counts.size):
        path = _center_file(directory, "train", k)
        if path is None:
            continue
        train = _read_centers(path, total - int(counts[k]), _explain_train(path.name, counts, k))
        fold = np.empty((total, 3), dtype=np.float64)
        mask = np.ones(total, dtype=bool)
        mask[starts[k]:starts[k + 1]] = False
        fold[mask] = train
        fold[~mask] = tests[k]
        folds[k] = fold
    return centers, folds


# ---------------------------------------------------------------------------------------------
# Writing


def format_centers(refs, y_down: bool = False) -> str:
    """``(N, 3)`` mm -> center-file text in V2V-PoseNet's form: float32 values at ``%.14g``, NaN rows ``invalid``.

    ``y_down`` negates y (ICVL's and HANDS2017's files). ValueError for a row that is neither
    finite with z > 0 nor all NaN (the reader would refuse it).
    """
    return "".join(_center_lines(refs, y_down))


def _center_lines(refs, y_down: bool) -> list[str]:
    """One line (with its newline) per row of ``refs``, as :func:`format_centers` writes them."""
    arr = np.asarray(refs, dtype=np.float64).reshape(-1, 3)
    invalid = np.isnan(arr).any(axis=1)
    bad = np.flatnonzero(~invalid & ~(np.isfinite(arr).all(axis=1) & (arr[:, 2] > 0)))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"frame {i}: reference point {arr[i].tolist()} cannot go into a center file "
                         f"(finite with z > 0, or NaN for 'invalid'); {bad.size} such frame(s)")
    values = arr.astype(np.float32).astype(np.float64)
    if y_down:
        values[:, 1] = -values[:, 1]
    return [f"{INVALID}\n" if bad_row else f"{x:.14g} {y:.14g} {z:.14g}\n"
            for bad_row, (x, y, z) in zip(invalid.tolist(), values.tolist())]


def _msra_positions(store, sequence_counts) -> tuple[np.ndarray, int]:
    """``(rows, total)``: each store frame's line in files of the full tree, and the tree's frame count."""
    n_seq = len(store.manifest.get("gestures", ())) or 17
    n_groups = len(store.dataset.groups)
    counts = np.asarray(sequence_counts, dtype=np.int64).reshape(-1)
    if counts.size != n_groups * n_seq:
        raise ValueError(f"sequence_counts must give {n_groups} x {n_seq} = {n_groups * n_seq} sequence frame "
                         f"counts, got {counts.size}")
    seq = np.asarray(store.subject, np.int64) * n_seq + np.asarray(store.gesture, np.int64)
    frame = np.asarray(store.frame, np.int64)
    if frame.size and np.any(frame >= counts[seq]):
        i = int(np.flatnonzero(frame >= counts[seq])[0])
        raise ValueError(f"store {store.path}: frame {i} is frame {int(frame[i])} of sequence "
                         f"{_subject(int(store.subject[i]))}/{store.manifest['gestures'][int(store.gesture[i])]}, "
                         f"which has {int(counts[seq[i]])} frames by the counts given: they are not this store's tree's")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return starts[seq] + frame, int(counts.sum())


def _tree_sequence_counts(store) -> np.ndarray:
    """Each sequence's joint.txt count, read from the tree the store was built from (its manifest's ``source``)."""
    from fastv2c.datasets import msra

    source = store.manifest.get("source")
    try:
        if not source:
            raise FileNotFoundError("the manifest names no source tree")
        return np.array([msra.joint_count(s) for s in msra.sequences(source)], np.int64)
    except (FileNotFoundError, ValueError) as exc:
        gaps = Hint(allow_gaps=True)
        raise with_hints(ValueError(f"store {store.path}: {gaps} places the missing frames by each sequence's "
                                    "frame count, which the store does not record, and its source tree cannot "
                                    f"give them ({exc}); pass sequence_counts, or write center files without "
                                    "gaps"), gaps) from None


def _fold_lines(store, refs: np.ndarray, allow_gaps: bool, sequence_counts) -> tuple[np.ndarray, np.ndarray]:
    """``(full_refs, subject_of_line)`` over every frame of the tree, NaN where the store has no frame."""
    n = len(store)
    skipped = int(store.manifest.get("skipped", 0) or 0)
    subject = np.asarray(store.subject, np.int64)
    if skipped == 0:
        return refs, subject
    if not allow_gaps:
        per_subject = store.manifest.get("frames_per_subject")
        detail = f" (per subject, the store holds {', '.join(f'{int(c):,}' for c in per_subject)})" \
            if per_subject else ""
        skip, gaps = Hint(job="preprocess", skip_bad=True), Hint(allow_gaps=True)
        raise with_hints(ValueError(
            f"store {store.path} holds {n:,} frames but the tree it was built from had {n + skipped:,}: "
            f"{skipped:,} were left out ({skip}){detail}. Center files give one line per frame of the tree, by "
            f"position, so they cannot be written faithfully without those frames; pass {gaps} to write "
            "'invalid' lines in their places"), skip, gaps)
    if sequence_counts is None:
        sequence_counts = _tree_sequence_counts(store)
    rows, total = _msra_positions(store, sequence_counts)
    if total != n + skipped:
        raise ValueError(f"store {store.path}: the sequence counts give a tree of {total:,} frames, but the store "
                         f"holds {n:,} and left out {skipped:,} ({n + skipped:,} in all): the tree has changed "
                         "since the store was built")
    if np.unique(rows).size != rows.size:
        raise ValueError(f"store {store.path}: two frames share one position of the tree; its frame numbers are broken")
    full = np.full((total, 3), np.nan, np.float64)
    full[rows] = refs
    counts = np.asarray(sequence_counts, np.int64).reshape(len(store.dataset.groups), -1).sum(axis=1)
    return full, np.repeat(np.arange(counts.size), counts)


def _planned_files(store, allow_gaps: bool, sequence_counts) -> dict[str, str]:
    """File name -> text of every center file of the store's open reference source."""
    refs = np.asarray(store.refs, np.float64)
    info = store.dataset
    y_down = info.name in V2V_Y_DOWN
    if info.split != "subjects":
        skipped = int(store.manifest.get("skipped", 0) or 0)
        if skipped:
            skip = Hint(job="preprocess", skip_bad=True)
            raise with_hints(ValueError(
                f"store {store.path} ({info.name}) holds {len(store):,} frames but the tree it was built from had "
                f"{len(store) + skipped:,}: {skipped:,} were left out ({skip}), and center files give one line "
                "per frame by position; fastv2c places missing frames only for MSRA stores, so rebuild the store "
                "without skipping frames"), skip)
        lines, subject = np.array(_center_lines(refs, y_down), dtype=object), np.asarray(store.subject)
        return {name: "".join(lines[subject == g]) for g, name in enumerate(FIXED_SPLIT_FILES)}
    full, subject = _fold_lines(store, refs, allow_gaps, sequence_counts)
    lines = np.array(_center_lines(full, y_down), dtype=object)  # each frame formatted once, for all 18 files
    files = {}
    for k in range(len(info.groups)):
        files[center_file_name("train", k)] = "".join(lines[subject != k])
        files[center_file_name("test", k)] = "".join(lines[subject == k])
    return files


def write_center_dir(store, source: str, out_dir, *, overwrite: bool = False, allow_gaps: bool = False,
                     sequence_counts=None) -> list[Path]:
    """Write a store's reference source ``source`` as V2V-PoseNet center files in ``out_dir``; returns their paths.

    ``store`` is a :class:`~fastv2c.store.frame_store.FrameStore` or a store's path. MSRA (a ``"subjects"``
    split): ``center_train_{k}_refined.txt`` and ``center_test_{k}_refined.txt`` for every subject
    k, the test file holding subject k's frames and the train file every other subject's, in the
    data set's order. Other data sets: ``center_train_refined.txt`` (group 0) and
    ``center_test_refined.txt`` (group 1). Lines as :func:`format_centers` writes them (NaN rows:
    ``invalid``); :func:`read_center_dir` reads the MSRA files back to the same refs (float32).

    A store built with ``skip_bad`` lacks frames whose lines the files must still have: ValueError
    naming both counts, unless ``allow_gaps`` (MSRA only), which writes ``invalid`` in their places,
    found from each frame's number and each sequence's count: ``sequence_counts`` (9 x 17), or else
    read from the tree the manifest names.

    ``out_dir`` is created when missing and held under an exclusive
    :func:`fastv2c.files.folder_lock` while the files are written, each atomically (temp + rename).
    FileExistsError, before anything is written, when a file to write exists and ``overwrite`` is
    off, or when ``out_dir`` holds a ``centers.txt`` (:func:`read_center_dir` would read that instead).
    """
    from fastv2c.store.frame_store import FrameStore
    from fastv2c.files import folder_lock, write_text_atomic

    if not isinstance(store, FrameStore):
        with FrameStore.open(store, refs=source) as opened:
            return write_center_dir(opened, source, out_dir, overwrite=overwrite, allow_gaps=allow_gaps,
                                    sequence_counts=sequence_counts)
    if store.ref_source != source:
        with FrameStore.open(store.path, refs=source, lock=False) as other:
            return write_center_dir(other, source, out_dir, overwrite=overwrite, allow_gaps=allow_gaps,
                                    sequence_counts=sequence_counts)
    files = _planned_files(store, allow_gaps, sequence_counts)  # errors before anything is touched
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} exists and is not a folder; center files go into a folder")
    out.mkdir(parents=True, exist_ok=True)
    with folder_lock(out, what="export-centers"):
        if os.path.lexists(out / "centers.txt"):
            centers = Hint("centers", job="preprocess")
            raise with_hints(FileExistsError(f"{out} holds a centers.txt, which read_center_dir (and {centers}) "
                                             "would read instead of the per-fold files; remove it or pick another "
                                             "folder"), centers)
        existing = [name for name in files if os.path.lexists(out / name)]
        if existing and not overwrite:
            more = f" and {len(existing) - 3} more" if len(existing) > 3 else ""
            replace = Hint(overwrite=True)
            raise with_hints(FileExistsError(f"{out} already holds {', '.join(existing[:3])}{more}; pass "
                                             f"{replace} to replace them"), replace)
        return [write_text_atomic(out / name, text) for name, text in files.items()]


__all__ = ["FIXED_SPLIT_FILES", "INVALID", "MAX_CENTER_FILE_BYTES", "MAX_CENTER_LINE_BYTES", "MSRA_RELEASES",
           "MSRA_SUBJECT_FRAMES_76391", "MSRA_SUBJECT_FRAMES_76392", "V2V_Y_DOWN", "center_file_name",
           "format_centers", "read_center_dir", "read_centers", "write_center_dir"]
