"""The two MSRA15 file formats (NOTES §4), written and parsed in one place.

The synthetic generator writes with these functions and the data set reader parses with
them, so both sides share one definition of the bytes on disk:

- ``NNNNNN_depth.bin``: 6 little-endian uint32 ``width, height, left, top, right, bottom``
  (half-open box in a ``width x height`` image), then ``(right - left) * (bottom - top)``
  little-endian float32 depths in mm, row-major; non-hand pixels are 0.
- ``joint.txt``: first line ``N``, then ``N`` lines of 63 floats (21 joints x ``x y z`` in mm,
  camera coordinates, x right, y up). z is stored NEGATIVE; these functions take and give
  z positive (``z = depth``).

Tree layout: ``<root>/P0..P8/<gesture>/`` with the gestures of :data:`GESTURES`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

#: The 9 subjects, in the data set's order.
SUBJECTS = tuple(f"P{i}" for i in range(9))

#: The 17 gesture folders of each subject, in the data set's (and every loader's) order.
GESTURES = ("1", "2", "3", "4", "5", "6", "7", "8", "9", "I", "IP", "L", "MP", "RP", "T", "TIP", "Y")

#: The 21 joints in file order: wrist; index, middle, ring, little, thumb (mcp, pip, dip, tip each).
JOINT_NAMES = ("wrist",) + tuple(f"{finger}_{part}" for finger in ("index", "middle", "ring", "little", "thumb")
                                 for part in ("mcp", "pip", "dip", "tip"))
NUM_JOINTS = 21

#: Image size of every MSRA frame.
WIDTH, HEIGHT = 320, 240

HEADER_DTYPE = np.dtype("<u4")
DEPTH_DTYPE = np.dtype("<f4")
HEADER_BYTES = 6 * HEADER_DTYPE.itemsize
JOINT_FILE = "joint.txt"


def depth_bin_name(frame: int) -> str:
    """File name of frame ``frame`` in a gesture folder: ``'000042_depth.bin'``."""
    if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or not 0 <= frame <= 999_999:
        raise ValueError(f"frame must be an integer in [0, 999999], got {frame!r}")
    return f"{int(frame):06d}_depth.bin"


def _check_box(box, width: int, height: int, where: str) -> tuple[int, int, int, int]:
    left, top, right, bottom = (int(x) for x in box)
    if not (0 <= left < right <= width and 0 <= top < bottom <= height):
        raise ValueError(f"{where}: box (left, top, right, bottom) = {(left, top, right, bottom)} must satisfy "
                         f"0 <= left < right <= {width} and 0 <= top < bottom <= {height}")
    return left, top, right, bottom


def encode_depth_bin(depth_crop, box, width: int = WIDTH, height: int = HEIGHT) -> bytes:
    """The bytes of one ``_depth.bin`` file: header, then the crop as little-endian float32.

    ``depth_crop`` is ``(bottom - top, right - left)`` depth in mm (float32, or any numeric
    dtype whose values float32 holds exactly); it must be finite and non-negative (0 = no hand).
    """
    if isinstance(width, bool) or isinstance(height, bool) or int(width) != width or int(height) != height \
            or not (0 < width < 2**31 and 0 < height < 2**31):
        raise ValueError(f"width and height must be positive integers, got {width!r} x {height!r}")
    box = np.asarray(box)
    if box.shape != (4,) or not np.issubdtype(box.dtype, np.integer):
        raise ValueError(f"box must be 4 integers (left, top, right, bottom), got {box!r}")
    left, top, right, bottom = _check_box(box, int(width), int(height), "write_depth_bin")
    crop = np.asarray(depth_crop)
    if crop.ndim != 2 or crop.shape != (bottom - top, right - left):
        raise ValueError(f"depth_crop must have shape {(bottom - top, right - left)} for box "
                         f"{(left, top, right, bottom)}, got {crop.shape}")
    if not (np.issubdtype(crop.dtype, np.floating) or np.issubdtype(crop.dtype, np.integer)):
        raise TypeError(f"depth_crop must be numeric depth in mm, got dtype {crop.dtype}")
    crop32 = crop.astype(DEPTH_DTYPE)
    if not np.all(np.isfinite(crop32)) or np.any(crop32 < 0):
        raise ValueError("depth_crop must hold finite, non-negative depths in mm (0 = no hand)")
    if np.issubdtype(crop.dtype, np.floating) and crop.dtype.itemsize > 4 and np.any(crop32 != crop):
        raise TypeError("depth_crop has float64 values that float32 cannot hold exactly; pass float32")
    header = np.array([width, height, left, top, right, bottom], dtype=HEADER_DTYPE)
    return header.tobytes() + np.ascontiguousarray(crop32).tobytes()


def write_depth_bin(path, depth_crop, box, width: int = WIDTH, height: int = HEIGHT) -> None:
    """Write one ``_depth.bin`` file (see :func:`encode_depth_bin` for the arguments)."""
    data = encode_depth_bin(depth_crop, box, width, height)
    with open(path, "wb") as f:
        f.write(data)


def decode_depth_bin(data, name: str = "<bytes>") -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Parse the bytes of one ``_depth.bin``; errors name ``name`` and the problem.

    Returns ``(crop, box, (width, height))``: ``crop`` float32 ``(bottom - top, right - left)``
    (a read-only view of ``data`` when it is a bytes object), ``box`` int64 ``(4,)``.
    """
    buf = memoryview(data).cast("B")
    if buf.nbytes < HEADER_BYTES:
        raise ValueError(f"{name}: truncated: {buf.nbytes} bytes, shorter than the {HEADER_BYTES}-byte header")
    width, height, left, top, right, bottom = (int(x) for x in np.frombuffer(buf, HEADER_DTYPE, 6))
    if width == 0 or height == 0:
        raise ValueError(f"{name}: header gives an empty image {width} x {height}")
    _check_box((left, top, right, bottom), width, height, name)
    h, w = bottom - top, right - left
    want = HEADER_BYTES + h * w * DEPTH_DTYPE.itemsize
    if buf.nbytes < want:
        raise ValueError(f"{name}: truncated: {buf.nbytes} bytes, but the header's box {(left, top, right, bottom)} "
                         f"needs {want} ({h} x {w} float32 after the header)")
    if buf.nbytes > want:
        raise ValueError(f"{name}: too long: {buf.nbytes} bytes, but the header's box {(left, top, right, bottom)} "
                         f"needs exactly {want} ({buf.nbytes - want} extra bytes)")
    crop = np.frombuffer(buf, DEPTH_DTYPE, h * w, HEADER_BYTES).reshape(h, w)
    bad = ~np.isfinite(crop) | (crop < 0)
    if np.any(bad):
        r, c = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}: depth at crop row {r}, column {c} is {crop[r, c]}; "
                         "depths must be finite and non-negative (0 = no hand)")
    if DEPTH_DTYPE != np.dtype(np.float32):  # big-endian host: give native float32
        crop = crop.astype(np.float32)
    return crop, np.array([left, top, right, bottom], dtype=np.int64), (width, height)


def read_depth_bin(path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Read one ``_depth.bin``: ``(crop float32 (h, w), box int64 (4,), (width, height))``.

    Raises FileNotFoundError for a missing file and ValueError naming the file for a
    truncated or too long file, a box outside the image, or a NaN/inf/negative depth.
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        data = f.read()
    return decode_depth_bin(data, path)


def format_joint_rows(joints) -> str:
    """The ``N`` data lines of a ``joint.txt`` (z negated), each ending in a newline."""
    j = np.asarray(joints)
    if j.ndim != 3 or j.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints must have shape (N, {NUM_JOINTS}, 3) in mm, got {j.shape}")
    if not np.issubdtype(j.dtype, np.number):
        raise TypeError(f"joints must be numeric, got dtype {j.dtype}")
    j32 = j.astype(np.float32)
    if not np.all(np.isfinite(j32)):
        raise ValueError("joints must be finite")
    j32 = j32 * np.array([1, 1, -1], dtype=np.float32)  # the file stores z negative
    # %.9g prints every float32 exactly enough to read back bit for bit.
    return "".join(" ".join(f"{x:.9g}" for x in row) + "\n" for row in j32.reshape(-1, 3 * NUM_JOINTS).tolist())


def write_joint_txt(path, joints) -> None:
    """Write ``joint.txt``: the count, then one line of 63 floats per frame with z NEGATED.

    ``joints`` is ``(N, 21, 3)`` mm camera coordinates with z positive (in front of the camera),
    joint order :data:`JOINT_NAMES`. Values are stored as float32, exactly.
    """
    rows = format_joint_rows(joints)
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write(f"{np.asarray(joints).shape[0]}\n{rows}")


def parse_joint_txt(text: str, name: str = "<text>") -> np.ndarray:
    """Parse the text of a ``joint.txt`` into ``(N, 21, 3)`` float32 with z positive."""
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise ValueError(f"{name}: empty file; expected a frame count on line 1")
    try:
        count = int(lines[0].strip())
    except ValueError:
        raise ValueError(f"{name}: line 1 must be the frame count (an integer), got {lines[0].strip()[:40]!r}") from None
    if count < 0:
        raise ValueError(f"{name}: line 1 gives a negative frame count {count}")
    rows = lines[1:]
    if len(rows) != count:
        raise ValueError(f"{name}: line 1 says {count} frames but the file has {len(rows)} data lines")
    tokens: list[str] = []
    per_row = 3 * NUM_JOINTS
    for i, line in enumerate(rows):
        parts = line.split()
        if len(parts) != per_row:
            raise ValueError(f"{name}: line {i + 2} has {len(parts)} values, expected {per_row} (21 joints x 3)")
        tokens.extend(parts)
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        for i, line in enumerate(rows):
            try:
                np.array(line.split(), dtype=np.float64)
            except ValueError as exc:
                raise ValueError(f"{name}: line {i + 2} is not 63 numbers: {exc}") from None
        raise
    values = values.reshape(count, NUM_JOINTS, 3)
    finite = np.isfinite(values).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(f"{name}: line {int(np.flatnonzero(~finite)[0]) + 2} holds a NaN or infinite value")
    out = values.astype(np.float32)
    out[:, :, 2] *= -1  # the file stores z negative
    return out


def read_joint_txt(path) -> np.ndarray:
    """Read ``joint.txt``: ``(N, 21, 3)`` float32 mm camera coordinates, z positive again.

    Raises FileNotFoundError for a missing file and ValueError naming the file (and line)
    for a count line that disagrees with the rows, a row without 63 numbers, or NaN/inf.
    """
    path = os.fspath(path)
    with open(path, "r", encoding="ascii", errors="replace") as f:
        return parse_joint_txt(f.read(), path)


def sequence_dir(root, subject: str, gesture: str) -> Path:
    """``root/subject/gesture`` with both names checked against :data:`SUBJECTS` and :data:`GESTURES`."""
    if subject not in SUBJECTS:
        raise ValueError(f"subject must be one of {SUBJECTS}, got {subject!r}")
    if gesture not in GESTURES:
        raise ValueError(f"gesture must be one of {GESTURES}, got {gesture!r}")
    return Path(root) / subject / gesture
