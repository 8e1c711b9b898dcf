"""What every reader of a data set tree returns: the frames read, what was left out, and the errors
``skip_bad=True`` turns into skips.

The MSRA reader (:mod:`fastv2c.datasets.msra`) and the NYU, ICVL and HANDS2017 reader
(:mod:`fastv2c.datasets.full_frames`) both give a :class:`SequenceData`, so the store is built the
same way from either.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class SkippableError(Exception):
    """Mixed into the error of one bad frame, label file or sequence that ``skip_bad=True`` would
    have logged and left out instead of stopping (:func:`skippable`)."""


class BadFrameError(SkippableError, ValueError):
    """A bad frame or label file: what ``skip_bad=True`` leaves out."""


class MissingFrameError(SkippableError, FileNotFoundError):
    """A frame's file that is missing: what ``skip_bad=True`` leaves out."""


def skippable(exc: Exception) -> SkippableError:
    """``exc`` as the :class:`SkippableError` of its kind, with the same message."""
    if isinstance(exc, SkippableError):
        return exc
    return (MissingFrameError if isinstance(exc, FileNotFoundError) else BadFrameError)(str(exc))


@dataclass(frozen=True)
class Skipped:
    """One thing ``skip_bad`` left out: the files at fault, the frames it cost, a message naming both.

    ``files`` are paths: the bad ``_depth.bin``, the ``joint.txt`` of a bad line or of a sequence
    left out whole, the folder of an empty sequence, or depth files beyond the count (0 frames:
    joint.txt does not list them). ``frames`` counts frames of the data set not read: one for a
    bad frame, every depth file of a sequence left out whole.
    """

    files: tuple[str, ...]
    frames: int
    message: str


class FramesRead:
    """What every reader's result shares: one box per frame read (``boxes``) and what was left out
    (``skipped``); its length is the frames read, :attr:`bad` the messages of what was skipped."""

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def bad(self) -> list[str]:
        """One message per thing skipped (a frame, a line, or a whole sequence)."""
        return [s.message for s in self.skipped]


@dataclass
class SequenceData(FramesRead):
    """The frames of one sequence that were read, as a ragged batch.

    ``depth`` (P,) float32 mm, every crop row-major and concatenated; ``offsets`` (n+1,) int64;
    ``boxes`` (n, 4) int64 (left, top, right, bottom); ``joints`` (n, 21, 3) float32 mm, z
    positive; ``frame`` (n,) int32 frame numbers (their positions in joint.txt, so center files
    map onto kept frames); ``count`` the frame count joint.txt gives (0 when its count line
    cannot be read); ``skipped`` what was left out (:class:`Skipped`).
    """

    sequence: object  # what was read: an msra.Sequence, or a full_frames.Part
    depth: np.ndarray
    offsets: np.ndarray
    boxes: np.ndarray
    joints: np.ndarray
    frame: np.ndarray
    count: int
    skipped: list[Skipped] = field(default_factory=list)

__all__ = ["BadFrameError", "MissingFrameError", "SequenceData", "SkippableError", "Skipped", "skippable"]
