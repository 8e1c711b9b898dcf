"""Reader of the MSRA hand gesture data set (MSRA15) as published (center files: :mod:`fastv2c.store.centers`).

Frame order (stable, documented, the order V2V-PoseNet's center files follow): subject
``P0..P8``, then gesture in :data:`~fastv2c.datasets.msra_format.GESTURES` order, then frame
number. A sequence's frame count is the count on line 1 of its ``joint.txt``; its folder must
hold exactly the ``000000_depth.bin ... (N-1)_depth.bin`` files that count implies.

Bad data (a missing folder or file, a count line that disagrees with the rows, a truncated
or too long ``.bin``, a box outside the 320 x 240 image, NaN, a depth beyond 65535 mm, a joint
coordinate beyond 10 m (or float32's range, as 1e300), a "file" that is a directory, a FIFO, a
device or a link loop, a file over the limits of :mod:`~fastv2c.datasets.msra_format`)
raises an error naming the file and the problem: FileNotFoundError for what is missing,
ValueError for the rest. With ``skip_bad=True`` a bad frame is logged and left out instead; a
bad ``joint.txt`` (its count line missing, empty, not digits, negative or too large, a BOM,
binary, disagreeing with the rows; the file missing or unreadable) leaves out its whole
sequence, since no row can be trusted, and so does an empty gesture folder.
:attr:`SequenceData.skipped` / :attr:`MSRAData.skipped` say what was left out (files and
frames), :attr:`~SequenceData.bad` gives the messages. A missing gesture or subject folder
stays an error: it means a wrong root, not a bad sequence.
"""

from __future__ import annotations

import logging
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fastv2c.checks import bad_joint_row
from fastv2c.spec import MAX_DEPTH_MM, MSRA_INTRINSICS, Intrinsics
from fastv2c.files import open_regular_file, read_up_to
from fastv2c.datasets.msra_format import (DEPTH_DTYPE, GESTURES, HEADER_BYTES, JOINT_FILE, MAX_DEPTH_BIN_BYTES,
                                          NUM_JOINTS, SUBJECTS, depth_bin_name, parse_count_line, parse_joint_txt,
                                          read_depth_bin, read_joint_count, read_joint_text)
from fastv2c.datasets.types import (BadFrameError, FramesRead, MissingFrameError, SequenceData, SkippableError, Skipped,
                                    skippable)

log = logging.getLogger(__name__)

_BIN_RE = re.compile(r"([0-9]{6})_depth\.bin")


@dataclass(frozen=True)
class Sequence:
    """One gesture folder: subject index (0..8), gesture index into GESTURES, its path."""

    subject: int
    gesture: int
    path: Path

    @property
    def name(self) -> str:
        return f"{SUBJECTS[self.subject]}/{GESTURES[self.gesture]}"


def sequences(root) -> list[Sequence]:
    """The 153 gesture folders of an MSRA tree in the data set's order.

    Raises FileNotFoundError naming the first missing folder (root, subject or gesture).
    """
    root = Path(root)
    if not root.is_dir():
        what = "is not a folder" if root.exists() else "does not exist"
        raise FileNotFoundError(f"MSRA root {root} {what} (expected P0..P8 inside)")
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


def _folder_names(folder: Path) -> list[str]:
    """The names in a gesture folder; an unreadable folder is a ValueError naming it."""
    try:
        with os.scandir(folder) as it:
            return [entry.name for entry in it]
    except OSError as exc:
        raise ValueError(f"{folder}: cannot list the gesture folder: {exc.strerror or exc}") from None


def _depth_file_numbers(folder: Path) -> list[int]:
    """Frame numbers of the ``NNNNNN_depth.bin`` names in a folder (whatever kind of file each is)."""
    return [int(m.group(1)) for m in map(_BIN_RE.fullmatch, _folder_names(folder)) if m]


def _missing_joint_file(seq: Sequence) -> FileNotFoundError:
    if not _folder_names(seq.path):
        return FileNotFoundError(f"{seq.path}: empty gesture folder (no joint.txt, no depth files)")
    return FileNotFoundError(f"{seq.path / JOINT_FILE}: missing joint.txt")


def joint_count(seq: Sequence) -> int:
    """The frame count on line 1 of a sequence's joint.txt (reads only that line).

    Raises FileNotFoundError for a missing joint.txt or an empty folder, ValueError naming the
    file for a bad count line or a joint.txt that is not a regular file.
    """
    try:
        return read_joint_count(seq.path / JOINT_FILE)
    except FileNotFoundError:
        raise _missing_joint_file(seq) from None


def _joint_rows_tolerant(text: str, name: str) -> tuple[np.ndarray, list[Skipped]]:
    """Per-row parse for skip_bad: bad rows (not 63 numbers, or a value NaN, infinite or beyond
    :data:`~fastv2c.spec.MAX_JOINT_MM`) become NaN plus a :class:`Skipped`."""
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
        if values.size != 3 * NUM_JOINTS:
            bad.append(Skipped((name,), 1, f"{name}: line {i + 2} is not 63 numbers (frame {i} skipped)"))
            continue
        problem = bad_joint_row(values.reshape(1, NUM_JOINTS, 3))  # before the cast: 1e300 is inf in float32
        if problem is not None:
            bad.append(Skipped((name,), 1, f"{name}: line {i + 2} holds {problem[1]} (frame {i} skipped)"))
            continue
        out[i] = values.reshape(NUM_JOINTS, 3)
        out[i, :, 2] *= -1
    return out, bad


def _skip_whole_sequence(seq: Sequence, exc: Exception) -> Skipped:
    """The record of a sequence left out whole: its frames are the depth files its folder holds."""
    try:
        names = _folder_names(seq.path)
    except ValueError:
        names = []
    frames = sum(1 for name in names if _BIN_RE.fullmatch(name))
    where = seq.path / JOINT_FILE if names else seq.path  # an empty folder has no joint.txt to blame
    return Skipped((str(where),), frames, f"{exc} (whole sequence skipped, {frames} frame(s))")


def _joint_text(seq: Sequence) -> str:
    try:
        return read_joint_text(seq.path / JOINT_FILE)
    except FileNotFoundError:
        raise _missing_joint_file(seq) from None


def _rows_match_count(text: str, name: str) -> bool:
    """Whether the data lines of a joint.txt are as many as its (already checked) count line says."""
    lines = text.splitlines()
    rows = lines[1:]
    while rows and not rows[-1].strip():
        rows.pop()
    try:
        return parse_count_line(lines[0], name) == len(rows)
    except (ValueError, IndexError):
        return False


def _read_joints(seq: Sequence, skip_bad: bool) -> tuple[np.ndarray | None, list[Skipped]]:
    """``(joints (count, 21, 3), skipped)``, NaN rows for bad lines; ``None`` joints: skip the whole sequence."""
    path = str(seq.path / JOINT_FILE)
    try:
        text = _joint_text(seq)
    except (ValueError, FileNotFoundError) as exc:  # no file, not a regular one, or a bad count line
        if not skip_bad:
            raise skippable(exc) from exc
        return None, [_skip_whole_sequence(seq, exc)]
    try:
        return parse_joint_txt(text, path), []
    except ValueError as exc:
        if not skip_bad:
            raise skippable(exc) from exc
        if not _rows_match_count(text, path):
            return None, [_skip_whole_sequence(seq, exc)]
    return _joint_rows_tolerant(text, path)


def _check_bin_files(seq: Sequence, count: int, skip_bad: bool) -> list[Skipped]:
    """The .bin files must be exactly 000000..count-1; extra ones are errors too."""
    numbers = _depth_file_numbers(seq.path)
    present = {k for k in numbers if k < count}
    extra = sorted(depth_bin_name(k) for k in numbers if k >= count)
    skipped = []
    if extra:
        msg = (f"{seq.path}: {len(extra)} depth file(s) beyond the {count} frames joint.txt lists, "
               f"first {extra[0]}")
        if not skip_bad:
            raise BadFrameError(msg)
        skipped.append(Skipped(tuple(str(seq.path / name) for name in extra), 0, msg + " (ignored)"))
    if len(present) != count and not skip_bad:
        missing = next(k for k in range(count) if k not in present)
        raise MissingFrameError(f"{seq.path / depth_bin_name(missing)}: missing depth file "
                                f"(joint.txt lists {count} frames, found {len(present)} .bin files)")
    return skipped


def _count_or_zero(seq: Sequence) -> int:
    """The count line of a sequence left out whole, when it can still be read (center files map by it)."""
    try:
        return joint_count(seq)
    except (ValueError, FileNotFoundError):
        return 0


def _empty_sequence(seq: Sequence, skipped: list[Skipped]) -> SequenceData:
    return SequenceData(seq, np.zeros(0, np.float32), np.zeros(1, np.int64), np.zeros((0, 4), np.int64),
                        np.zeros((0, NUM_JOINTS, 3), np.float32), np.zeros(0, np.int32), _count_or_zero(seq),
                        skipped)


def read_sequence(seq: Sequence, skip_bad: bool = False, intrinsics: Intrinsics = MSRA_INTRINSICS) -> SequenceData:
    """Read every frame of one sequence (see the module docstring for errors and ``skip_bad``)."""
    joints, skipped = _read_joints(seq, skip_bad)
    if joints is None:  # the count line cannot be trusted: the whole sequence is skipped
        log.warning("skipped %s: %s", seq.name, skipped[0].message)
        return _empty_sequence(seq, skipped)
    count = joints.shape[0]
    try:
        skipped = skipped + _check_bin_files(seq, count, skip_bad)
    except ValueError as exc:  # the folder cannot be listed
        if not skip_bad:
            raise skippable(exc) from exc
        return _empty_sequence(seq, [_skip_whole_sequence(seq, exc)])
    joints_ok = np.isfinite(joints).all(axis=(1, 2))
    fast = _read_bins_fast(seq, count, intrinsics) if joints_ok.all() else None
    if fast is not None:
        depth, boxes = fast
        frames = list(range(count))
    else:  # something is off: the frame-by-frame path names it (or skips it)
        depth, boxes, frames = _read_bins_checked(seq, count, joints_ok, skip_bad, intrinsics, skipped)
    for item in skipped:
        log.warning("skipped: %s", item.message)
    keep = np.asarray(frames, dtype=np.int64)
    boxes = np.asarray(boxes, np.int64).reshape(-1, 4)
    offsets = np.zeros(boxes.shape[0] + 1, dtype=np.int64)
    np.cumsum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), out=offsets[1:])
    return SequenceData(seq, depth, offsets, boxes, np.ascontiguousarray(joints[keep]), keep.astype(np.int32),
                        count, skipped)


_HEADER = struct.Struct("<6I")


_WINDOW = 64


def _open_depth_file(path: str) -> int:
    """An fd of a regular depth file within the size limit, or -1 (the checked path then names the problem)."""
    try:
        return open_regular_file(path, MAX_DEPTH_BIN_BYTES, "depth file")[0]
    except (OSError, ValueError):
        return -1


def _read_files(paths):
    """Yield each file's bytes (None if it cannot be read, or is no regular file within the size limit),
    asking the kernel for the next ``_WINDOW`` files at once (POSIX_FADV_WILLNEED), so a cold disk
    serves many reads in parallel."""
    advise = getattr(os, "posix_fadvise", None)
    for start in range(0, len(paths), _WINDOW):
        fds = [_open_depth_file(path) for path in paths[start:start + _WINDOW]]
        if advise is not None:
            for fd in fds:
                if fd >= 0:
                    advise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
        try:
            for fd in fds:
                if fd < 0:
                    yield None
                    continue
                try:
                    # one byte more: a file that grew is caught by the length check
                    yield read_up_to(fd, os.fstat(fd).st_size + 1)
                except OSError:
                    yield None
        finally:
            for fd in fds:
                if fd >= 0:
                    os.close(fd)


def _read_bins_fast(seq: Sequence, count: int, intrinsics: Intrinsics):
    """All .bin files of a sequence, checked in bulk: ``(depth (P,) float32, boxes)`` or None.

    Checks each header (image size, box inside it, file length) with ``struct`` and every depth
    (finite, non-negative, at most :data:`~fastv2c.spec.MAX_DEPTH_MM`) once over the joined array;
    any doubt returns None so that the frame-by-frame path
    (:func:`~fastv2c.datasets.msra_format.decode_depth_bin`) names the problem.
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
    if depth.size and not (np.isfinite(depth).all() and depth.min() >= 0 and depth.max() <= MAX_DEPTH_MM):
        return None
    return depth, boxes


def _read_frame(path: str, count: int, intrinsics: Intrinsics):
    """``(crop, box)`` of one depth file, checked against the camera; errors name the file."""
    try:
        crop, box, size = read_depth_bin(path)
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"{exc} (joint.txt lists {count} frames)") from None
    if size != (intrinsics.width, intrinsics.height):
        raise ValueError(f"{path}: header gives a {size[0]} x {size[1]} image, expected "
                         f"{intrinsics.width} x {intrinsics.height}")
    return crop, box


def _read_bins_checked(seq, count, joints_ok, skip_bad, intrinsics, skipped):
    """Frame by frame with named errors; with ``skip_bad`` a bad frame goes to ``skipped`` and is left out.

    A frame whose joint.txt line is bad (``joints_ok`` False) is left out without a second record.
    """
    crops, boxes, frames = [], [], []
    folder = str(seq.path)
    for k in range(count):
        if not joints_ok[k]:  # its joint.txt line is already recorded in skipped
            continue
        path = os.path.join(folder, depth_bin_name(k))
        try:
            crop, box = _read_frame(path, count, intrinsics)
        except (ValueError, FileNotFoundError) as exc:
            if not skip_bad:
                raise skippable(exc) from exc
            skipped.append(Skipped((path,), 1, str(exc)))
            continue
        crops.append(crop.reshape(-1))
        boxes.append(box)
        frames.append(k)
    depth = np.concatenate(crops) if crops else np.zeros(0, np.float32)
    return depth, boxes, frames


@dataclass
class MSRAData(FramesRead):
    """A whole tree read into memory, in the data set's frame order (see module docstring).

    ``subject``/``gesture`` (N,) int16, ``frame`` (N,) int32; the rest as in :class:`SequenceData`.
    ``counts`` is each sequence's joint.txt count (153 entries), so center files can be mapped.
    ``skipped`` is what ``skip_bad`` left out, in order (:class:`Skipped`).
    """

    depth: np.ndarray
    offsets: np.ndarray
    boxes: np.ndarray
    joints: np.ndarray
    subject: np.ndarray
    gesture: np.ndarray
    frame: np.ndarray
    counts: np.ndarray
    skipped: list[Skipped] = field(default_factory=list)

    @property
    def skipped_frames(self) -> int:
        """Frames of the data set left out (see :class:`Skipped`)."""
        return sum(s.frames for s in self.skipped)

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
        skipped=[item for p in parts for item in p.skipped],
    )


def read_msra(root, skip_bad: bool = False, intrinsics: Intrinsics = MSRA_INTRINSICS) -> MSRAData:
    """Read a whole MSRA tree into memory, one process (``fastv2c preprocess`` is the fast path)."""
    data = concat_sequences([read_sequence(s, skip_bad, intrinsics) for s in sequences(root)])
    if data.skipped:
        log.warning("read_msra: skipped %d frame(s) (%d bad item(s)) in %s", data.skipped_frames, len(data.skipped),
                    root)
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
        crop, box = _read_frame(str(seq.path / depth_bin_name(frame)), int(self.counts[k]), self.intrinsics)
        return crop, box, self._joints[k][frame]

