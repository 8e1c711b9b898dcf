"""Reader of the MSRA hand gesture data set (MSRA15) as published, and of V2V-style center files.

Frame order (stable, documented, the order V2V-PoseNet's center files follow): subject
``P0..P8``, then gesture in :data:`~fastv2c.data.msra_format.GESTURES` order, then frame
number. A sequence's frame count is the count on line 1 of its ``joint.txt``; its folder must
hold exactly the ``000000_depth.bin ... (N-1)_depth.bin`` files that count implies.

Bad data (a missing folder or file, a count line that disagrees with the rows, a truncated
or too long ``.bin``, a box outside the 320 x 240 image, NaN) raises an error naming the file
and the problem. With ``skip_bad=True`` a bad frame is logged and left out instead (a bad
``joint.txt`` count line leaves out its whole sequence, since no row can be trusted), and
:attr:`SequenceData.bad` / :attr:`MSRAData.bad` say what was skipped.
"""

from __future__ import annotations

import logging
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fastv2c.spec import MSRA_INTRINSICS, Intrinsics
from fastv2c.data.msra_format import (DEPTH_DTYPE, GESTURES, HEADER_BYTES, JOINT_FILE, NUM_JOINTS, SUBJECTS, decode_depth_bin,
                          depth_bin_name, parse_joint_txt)

log = logging.getLogger(__name__)

_BIN_RE = re.compile(r"^(\d{6})_depth\.bin$")


@dataclass(frozen=True)
class Sequence:
    """One gesture folder: subject index (0..8), gesture index into GESTURES, its path."""

    subject: int
    gesture: int
    path: Path

    @property
    def name(self) -> str:
        return f"{SUBJECTS[self.subject]}/{GESTURES[self.gesture]}"


@dataclass
class SequenceData:
    """The frames of one sequence that were read, as a ragged batch.

    ``depth`` (P,) float32 mm, every crop row-major and concatenated; ``offsets`` (n+1,) int64;
    ``boxes`` (n, 4) int64 (left, top, right, bottom); ``joints`` (n, 21, 3) float32 mm, z
    positive; ``frame`` (n,) int32 frame numbers; ``rows`` (n,) int64 positions in joint.txt
    (the same as ``frame``; kept apart so center files map onto kept frames); ``count`` the
    frame count joint.txt gives; ``bad`` one message per skipped frame (or sequence).
    """

    sequence: Sequence
    depth: np.ndarray
    offsets: np.ndarray
    boxes: np.ndarray
    joints: np.ndarray
    frame: np.ndarray
    count: int
    bad: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def sequences(root) -> list[Sequence]:
    """The 153 gesture folders of an MSRA tree in the data set's order.

    Raises FileNotFoundError naming the first missing folder (root, subject or gesture).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"MSRA root {root} is not a folder (expected P0..P8 inside)")
    out = []
    for s, subject in enumerate(SUBJECTS):
        if not (root / subject).is_dir():
            raise FileNotFoundError(f"MSRA root {root}: missing subject folder {root / subject}")
        for g, gesture in enumerate(GESTURES):
            path = root / subject / gesture
            if not path.is_dir():
                raise FileNotFoundError(f"MSRA root {root}: missing gesture folder {path}")
            out.append(Sequence(s, g, path))
    return out


def joint_count(seq: Sequence) -> int:
    """The frame count on line 1 of a sequence's joint.txt (reads only that line)."""
    path = seq.path / JOINT_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing joint.txt")
    with open(path, "r", encoding="ascii", errors="replace") as f:
        first = f.readline().strip()
    try:
        count = int(first)
    except ValueError:
        raise ValueError(f"{path}: line 1 must be the frame count (an integer), got {first[:40]!r}") from None
    if count < 0:
        raise ValueError(f"{path}: line 1 gives a negative frame count {count}")
    return count


def _joint_rows_tolerant(text: str, name: str) -> tuple[np.ndarray, list[str]]:
    """Per-row parse for skip_bad: bad rows (not 63 finite numbers) become NaN plus a message."""
    rows = text.splitlines()[1:]
    while rows and not rows[-1].strip():
        rows.pop()
    out = np.full((len(rows), NUM_JOINTS, 3), np.nan, dtype=np.float32)
    bad = []
    for i, line in enumerate(rows):
        parts = line.split()
        try:
            values = np.array(parts, dtype=np.float64)
        except ValueError:
            values = np.zeros(0)
        if values.size != 3 * NUM_JOINTS or not np.all(np.isfinite(values)):
            bad.append(f"{name}: line {i + 2} is not 63 finite numbers")
            continue
        out[i] = values.reshape(NUM_JOINTS, 3)
        out[i, :, 2] *= -1
    return out, bad


def _read_joints(seq: Sequence, skip_bad: bool) -> tuple[np.ndarray | None, list[str]]:
    path = seq.path / JOINT_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing joint.txt")
    with open(path, "r", encoding="ascii", errors="replace") as f:
        text = f.read()
    try:
        return parse_joint_txt(text, str(path)), []
    except ValueError as exc:
        if not skip_bad:
            raise
        lines = [ln for ln in text.splitlines()[1:]]
        while lines and not lines[-1].strip():
            lines.pop()
        try:
            count = int(text.splitlines()[0].strip())
        except (ValueError, IndexError):
            count = -1
        if count != len(lines):
            return None, [f"{exc} (whole sequence skipped)"]
        return _joint_rows_tolerant(text, str(path))


def _check_bin_files(seq: Sequence, count: int, skip_bad: bool) -> list[str]:
    """The .bin files must be exactly 000000..count-1; extra ones are errors too."""
    present = set()
    extra = []
    with os.scandir(seq.path) as it:
        for entry in it:
            m = _BIN_RE.match(entry.name)
            if m:
                k = int(m.group(1))
                (present.add(k) if k < count else extra.append(entry.name))
    messages = []
    if extra:
        msg = (f"{seq.path}: {len(extra)} depth file(s) beyond the {count} frames joint.txt lists, "
               f"first {sorted(extra)[0]}")
        if not skip_bad:
            raise ValueError(msg)
        messages.append(msg + " (ignored)")
    if len(present) != count:
        missing = next(k for k in range(count) if k not in present)
        if not skip_bad:
            raise FileNotFoundError(f"{seq.path / depth_bin_name(missing)}: missing depth file "
                                    f"(joint.txt lists {count} frames, found {len(present)} .bin files)")
    return messages


def read_sequence(seq: Sequence, skip_bad: bool = False, intrinsics: Intrinsics = MSRA_INTRINSICS) -> SequenceData:
    """Read every frame of one sequence (see the module docstring for errors and ``skip_bad``)."""
    joints, bad = _read_joints(seq, skip_bad)
    if joints is None:  # the count line cannot be trusted: the whole sequence is skipped
        log.warning("skipped %s: %s", seq.name, bad[0])
        empty = np.zeros(0, np.float32)
        return SequenceData(seq, empty, np.zeros(1, np.int64), np.zeros((0, 4), np.int64),
                            np.zeros((0, NUM_JOINTS, 3), np.float32), np.zeros(0, np.int32), 0, bad)
    count = joints.shape[0]
    bad = bad + _check_bin_files(seq, count, skip_bad)
    joints_ok = np.isfinite(joints).all(axis=(1, 2))
    fast = _read_bins_fast(seq, count, intrinsics) if joints_ok.all() else None
    if fast is not None:
        depth, boxes = fast
        frames = list(range(count))
    else:  # something is off: the frame-by-frame path names it (or skips it)
        depth, boxes, frames = _read_bins_checked(seq, count, joints_ok, skip_bad, intrinsics, bad)
    for msg in bad:
        log.warning("skipped: %s", msg)
    keep = np.asarray(frames, dtype=np.int64)
    boxes = np.asarray(boxes, np.int64).reshape(-1, 4)
    offsets = np.zeros(boxes.shape[0] + 1, dtype=np.int64)
    np.cumsum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), out=offsets[1:])
    return SequenceData(seq, depth, offsets, boxes, np.ascontiguousarray(joints[keep]), keep.astype(np.int32),
                        count, bad)


_HEADER = struct.Struct("<6I")


_WINDOW = 64


def _read_files(paths):
    """Yield each file's bytes (None if it cannot be read), asking the kernel for the next
    ``_WINDOW`` files at once (POSIX_FADV_WILLNEED), so a cold disk serves many reads in parallel."""
    advise = getattr(os, "posix_fadvise", None)
    for start in range(0, len(paths), _WINDOW):
        fds = []
        for path in paths[start:start + _WINDOW]:
            try:
                fd = os.open(path, os.O_RDONLY)
            except OSError:
                fd = -1
            if fd >= 0 and advise is not None:
                advise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
            fds.append(fd)
        try:
            for i, fd in enumerate(fds):
                if fd < 0:
                    yield None
                    continue
                size = os.fstat(fd).st_size
                data = os.read(fd, size + 1)  # one byte more: a file that grew is caught by the length check
                yield data
        finally:
            for fd in fds:
                if fd >= 0:
                    os.close(fd)


def _read_bins_fast(seq: Sequence, count: int, intrinsics: Intrinsics):
    """All .bin files of a sequence, checked in bulk: ``(depth (P,) float32, boxes)`` or None.

    Checks each header (image size, box inside it, file length) with ``struct`` and every depth
    (finite, non-negative) once over the joined array; any doubt returns None so that the
    frame-by-frame path (:func:`~fastv2c.data.msra_format.decode_depth_bin`) names the problem.
    """
    folder = str(seq.path)
    pieces, boxes = [], []
    width, height = intrinsics.width, intrinsics.height
    for data in _read_files([os.path.join(folder, f"{k:06d}_depth.bin") for k in range(count)]):
        if data is None:
            return None
        if len(data) < HEADER_BYTES:
            return None
        w, h, left, top, right, bottom = _HEADER.unpack_from(data)
        if (w, h) != (width, height) or not (0 <= left < right <= w and 0 <= top < bottom <= h) \
                or len(data) != HEADER_BYTES + 4 * (right - left) * (bottom - top):
            return None
        pieces.append(memoryview(data)[HEADER_BYTES:])
        boxes.append((left, top, right, bottom))
    depth = np.frombuffer(b"".join(pieces), dtype=DEPTH_DTYPE).astype(np.float32, copy=False)
    if depth.size and not (np.isfinite(depth).all() and depth.min() >= 0):
        return None
    return depth, boxes


def _read_bins_checked(seq, count, joints_ok, skip_bad, intrinsics, bad):
    """Frame by frame with named errors; with ``skip_bad`` a bad frame is logged in ``bad`` and left out."""
    crops, boxes, frames = [], [], []
    folder = str(seq.path)
    for k in range(count):
        path = os.path.join(folder, f"{k:06d}_depth.bin")
        try:
            if not joints_ok[k]:
                raise ValueError(f"{seq.path / JOINT_FILE}: frame {k} has no valid joints")
            try:
                with open(path, "rb") as f:
                    data = f.read()
            except FileNotFoundError:
                raise FileNotFoundError(f"{path}: missing depth file (joint.txt lists {count} frames)") from None
            crop, box, size = decode_depth_bin(data, path)
            if size != (intrinsics.width, intrinsics.height):
                raise ValueError(f"{path}: header gives a {size[0]} x {size[1]} image, expected "
                                 f"{intrinsics.width} x {intrinsics.height}")
        except (ValueError, FileNotFoundError) as exc:
            if not skip_bad:
                raise
            bad.append(str(exc))
            continue
        crops.append(crop.reshape(-1))
        boxes.append(box)
        frames.append(k)
    depth = np.concatenate(crops) if crops else np.zeros(0, np.float32)
    return depth, boxes, frames


@dataclass
class MSRAData:
    """A whole tree read into memory, in the data set's frame order (see module docstring).

    ``subject``/``gesture`` (N,) int16, ``frame`` (N,) int32; the rest as in :class:`SequenceData`.
    ``counts`` is each sequence's joint.txt count (153 entries), so center files can be mapped.
    """

    depth: np.ndarray
    offsets: np.ndarray
    boxes: np.ndarray
    joints: np.ndarray
    subject: np.ndarray
    gesture: np.ndarray
    frame: np.ndarray
    counts: np.ndarray
    bad: list[str]

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def crop(self, i: int) -> np.ndarray:
        left, top, right, bottom = self.boxes[i]
        return self.depth[self.offsets[i]:self.offsets[i + 1]].reshape(bottom - top, right - left)

    def source_rows(self) -> np.ndarray:
        """(N,) int64 position of each frame in the full, unskipped order (center files' lines)."""
        starts = np.concatenate([[0], np.cumsum(self.counts)[:-1]])
        seq_index = (self.subject.astype(np.int64) * len(GESTURES) + self.gesture)
        return starts[seq_index] + self.frame


def concat_sequences(parts: list[SequenceData]) -> MSRAData:
    """Join per-sequence data into one :class:`MSRAData` (parts in the data set's order)."""
    sizes = [len(p) for p in parts]
    offsets = np.zeros(sum(sizes) + 1, dtype=np.int64)
    base = 0
    pos = 1
    for p in parts:
        offsets[pos:pos + len(p)] = p.offsets[1:] + base
        base += int(p.offsets[-1])
        pos += len(p)
    return MSRAData(
        depth=np.concatenate([p.depth for p in parts]) if parts else np.zeros(0, np.float32),
        offsets=offsets,
        boxes=np.concatenate([p.boxes for p in parts]).reshape(-1, 4),
        joints=np.concatenate([p.joints for p in parts]).reshape(-1, NUM_JOINTS, 3),
        subject=np.repeat(np.array([p.sequence.subject for p in parts], np.int16), sizes),
        gesture=np.repeat(np.array([p.sequence.gesture for p in parts], np.int16), sizes),
        frame=np.concatenate([p.frame for p in parts]).astype(np.int32) if parts else np.zeros(0, np.int32),
        counts=np.array([p.count for p in parts], np.int64),
        bad=[m for p in parts for m in p.bad],
    )


def read_msra(root, skip_bad: bool = False, intrinsics: Intrinsics = MSRA_INTRINSICS) -> MSRAData:
    """Read a whole MSRA tree into memory, one process (``fastv2c preprocess`` is the fast path)."""
    data = concat_sequences([read_sequence(s, skip_bad, intrinsics) for s in sequences(root)])
    if data.bad:
        log.warning("read_msra: skipped %d bad item(s) in %s", len(data.bad), root)
    return data


class MSRADataset:
    """Lazy view of an MSRA tree: the sequence list, per-sequence counts, and frame-by-frame reads.

    ``len(ds)`` is the total joint.txt count; ``ds[i]`` returns ``(crop float32 (h, w), box int64
    (4,), joints float32 (21, 3))`` of global frame ``i`` in the data set's order.
    """

    def __init__(self, root, intrinsics: Intrinsics = MSRA_INTRINSICS):
        self.root = Path(root)
        self.intrinsics = intrinsics
        self.sequences = sequences(self.root)
        self.counts = np.array([joint_count(s) for s in self.sequences], dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(self.counts)])
        self._joints: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, i: int) -> tuple[Sequence, int]:
        """(sequence, frame number) of global frame ``i``."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame index {i} out of range for {len(self)} frames")
        k = int(np.searchsorted(self.starts, i, side="right") - 1)
        return self.sequences[k], int(i - self.starts[k])

    def read_sequence(self, k: int, skip_bad: bool = False) -> SequenceData:
        return read_sequence(self.sequences[k], skip_bad, self.intrinsics)

    def __getitem__(self, i: int):
        seq, frame = self.locate(int(i))
        k = self.sequences.index(seq)
        if k not in self._joints:
            self._joints[k], _ = _read_joints(seq, False)
        path = seq.path / depth_bin_name(frame)
        with open(path, "rb") as f:
            crop, box, size = decode_depth_bin(f.read(), str(path))
        if size != (self.intrinsics.width, self.intrinsics.height):
            raise ValueError(f"{path}: header gives a {size[0]} x {size[1]} image, expected "
                             f"{self.intrinsics.width} x {self.intrinsics.height}")
        return crop, box, self._joints[k][frame]


# ---------------------------------------------------------------------------------------------
# V2V-PoseNet-style reference-point ("center") files

def read_centers(path, expected: int | None = None) -> np.ndarray:
    """One ``x y z`` line (mm, camera coordinates, z positive) per frame, or the word ``invalid``.

    Returns ``(N, 3)`` float64 with NaN rows for ``invalid``. ``expected`` (the frame count the
    file must cover) gives a count-mismatch error naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: center file not found")
    with open(path, "r", encoding="ascii", errors="replace") as f:
        lines = f.read().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if expected is not None and len(lines) != expected:
        raise ValueError(f"{path}: center file has {len(lines)} lines but the data set has {expected} frames "
                         "for it (one 'x y z' or 'invalid' line per frame, in the data set's order)")
    out = np.full((len(lines), 3), np.nan, dtype=np.float64)
    for i, line in enumerate(lines):
        parts = line.split()
        if len(parts) == 1 and parts[0].lower() == "invalid":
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
    for name in (f"center_{kind}_{k}_refined.txt", f"center_{kind}_{k}.txt"):
        if (directory / name).is_file():
            return directory / name
    return None


def read_center_dir(directory, subject_counts) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """V2V-PoseNet's per-fold center files for MSRA, mapped onto the full frame order.

    ``directory`` holds ``center_test_{k}_refined.txt`` for k = 0..8 (subject k's frames, the
    model of fold k) and optionally ``center_train_{k}_refined.txt`` (the other subjects' frames
    in order, the same model). A single file ``centers.txt`` covering all frames is also
    accepted. ``subject_counts`` is the joint.txt frame count of each subject.

    Returns ``(centers (N, 3), folds)``: ``centers`` joins the 9 test files (each frame once);
    ``folds[k]`` is the full ``(N, 3)`` array of fold k where train and test files both exist.
    NaN rows mean ``invalid``.
    """
    directory = Path(directory)
    counts = np.asarray(subject_counts, dtype=np.int64)
    total = int(counts.sum())
    if directory.is_file():
        return read_centers(directory, total), {}
    if not directory.is_dir():
        raise FileNotFoundError(f"--centers {directory}: not a file or folder")
    if (directory / "centers.txt").is_file():
        return read_centers(directory / "centers.txt", total), {}
    starts = np.concatenate([[0], np.cumsum(counts)])
    tests = {}
    for k in range(counts.size):
        path = _center_file(directory, "test", k)
        if path is None:
            raise FileNotFoundError(f"--centers {directory}: missing center_test_{k}_refined.txt "
                                    f"(expected one per subject 0..{counts.size - 1}, or a single centers.txt)")
        tests[k] = read_centers(path, int(counts[k]))
    centers = np.concatenate([tests[k] for k in range(counts.size)])
    folds = {}
    for k in range(counts.size):
        path = _center_file(directory, "train", k)
        if path is None:
            continue
        train = read_centers(path, total - int(counts[k]))
        fold = np.empty((total, 3), dtype=np.float64)
        mask = np.ones(total, dtype=bool)
        mask[starts[k]:starts[k + 1]] = False
        fold[mask] = train
        fold[~mask] = tests[k]
        folds[k] = fold
    return centers, folds
