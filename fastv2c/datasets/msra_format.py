"""The two MSRA15 file formats (docs/design.md §4), written and parsed in one place.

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
import re
from pathlib import Path

import numpy as np

from fastv2c.checks import bad_joint_row
from fastv2c.files import open_regular_file, read_regular_file, read_up_to
from fastv2c.files import read_error as _os_error
from fastv2c.spec import MAX_DEPTH_MM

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

# Limits on what a reader takes from disk, so that a hostile or broken file (a link to /dev/zero,
# a header claiming a huge image, a joint.txt of gigabytes) is refused before it is read.

#: Largest image (width x height pixels) a ``_depth.bin`` header may declare: 4096 x 4096 is beyond
#: every depth camera (MSRA's is 320 x 240), and bounds one crop to 64 MiB of float32.
MAX_IMAGE_PIXELS = 4096 * 4096
#: Largest ``_depth.bin`` file: the header and a crop of a whole :data:`MAX_IMAGE_PIXELS` image.
MAX_DEPTH_BIN_BYTES = HEADER_BYTES + MAX_IMAGE_PIXELS * DEPTH_DTYPE.itemsize
#: Most frames one sequence can hold: depth file names have six digits (000000 .. 999999).
MAX_FRAMES = 1_000_000
#: Longest line 1 (the frame count) of a ``joint.txt``.
MAX_COUNT_LINE_BYTES = 64
#: Bytes a ``joint.txt`` may spend per frame its count line gives (a data line as written here is
#: about 700 bytes); a file larger than its count allows is refused before it is read.
MAX_JOINT_LINE_BYTES = 4096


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
    dtype whose values float32 holds exactly); it must be finite, non-negative (0 = no hand) and at
    most :data:`~fastv2c.spec.MAX_DEPTH_MM`, as the reader requires.
    """
    if isinstance(width, bool) or isinstance(height, bool) or int(width) != width or int(height) != height \
            or not (0 < width < 2**31 and 0 < height < 2**31):
        raise ValueError(f"width and height must be positive integers, got {width!r} x {height!r}")
    if int(width) * int(height) > MAX_IMAGE_PIXELS:  # never write what the reader refuses
        raise ValueError(f"a {width} x {height} image exceeds MAX_IMAGE_PIXELS = {MAX_IMAGE_PIXELS:,} pixels")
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
    if not np.all(np.isfinite(crop32)) or np.any(crop32 < 0) or np.any(crop32 > MAX_DEPTH_MM):
        raise ValueError(f"depth_crop must hold finite, non-negative depths of at most {MAX_DEPTH_MM:g} mm "
                         "(0 = no hand)")
    if np.issubdtype(crop.dtype, np.floating) and crop.dtype.itemsize > 4 and np.any(crop32 != crop):
        raise TypeError("depth_crop has float64 values that float32 cannot hold exactly; pass float32")
    header = np.array([width, height, left, top, right, bottom], dtype=HEADER_DTYPE)
    return header.tobytes() + np.ascontiguousarray(crop32).tobytes()


def write_depth_bin(path, depth_crop, box, width: int = WIDTH, height: int = HEIGHT) -> None:
    """Write one ``_depth.bin`` file (see :func:`encode_depth_bin` for the arguments)."""
    data = encode_depth_bin(depth_crop, box, width, height)
    with open(path, "wb") as f:
        f.write(data)


def _depth_bin_layout(header, nbytes: int, name: str) -> tuple[int, int, tuple[int, int, int, int]]:
    """Check a ``_depth.bin`` header against the file's length ``nbytes``: ``(width, height, box)``.

    Raises ValueError naming ``name`` for a short header, an empty or too large image (over
    :data:`MAX_IMAGE_PIXELS`), a box outside the image, or a length other than the box implies.
    """
    if nbytes < HEADER_BYTES or len(header) < HEADER_BYTES:
        raise ValueError(f"{name}: truncated: {nbytes} bytes, shorter than the {HEADER_BYTES}-byte header")
    width, height, left, top, right, bottom = (int(x) for x in np.frombuffer(header, HEADER_DTYPE, 6))
    if width == 0 or height == 0:
        raise ValueError(f"{name}: header gives an empty image {width} x {height}")
    if width * height > MAX_IMAGE_PIXELS:
        raise ValueError(f"{name}: header gives a {width} x {height} image, more than the "
                         f"{MAX_IMAGE_PIXELS:,} pixels (4096 x 4096) a depth file may have; is it a _depth.bin at all?")
    box = _check_box((left, top, right, bottom), width, height, name)
    h, w = bottom - top, right - left
    want = HEADER_BYTES + h * w * DEPTH_DTYPE.itemsize
    if nbytes < want:
        raise ValueError(f"{name}: truncated: {nbytes} bytes, but the header's box {box} "
                         f"needs {want} ({h} x {w} float32 after the header)")
    if nbytes > want:
        raise ValueError(f"{name}: too long: {nbytes} bytes, but the header's box {box} "
                         f"needs exactly {want} ({nbytes - want} extra bytes)")
    return width, height, box


def decode_depth_bin(data, name: str = "<bytes>") -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Parse the bytes of one ``_depth.bin``; errors name ``name`` and the problem.

    Returns ``(crop, box, (width, height))``: ``crop`` float32 ``(bottom - top, right - left)``
    (a read-only view of ``data`` when it is a bytes object), ``box`` int64 ``(4,)``.
    """
    buf = memoryview(data).cast("B")
    width, height, (left, top, right, bottom) = _depth_bin_layout(buf[:HEADER_BYTES], buf.nbytes, name)
    h, w = bottom - top, right - left
    crop = np.frombuffer(buf, DEPTH_DTYPE, h * w, HEADER_BYTES).reshape(h, w)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(crop) | (crop < 0) | (crop > MAX_DEPTH_MM)
    if np.any(bad):
        r, c = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}: depth at crop row {r}, column {c} is {crop[r, c]}; depths must be finite, "
                         f"non-negative and at most {MAX_DEPTH_MM:g} mm (0 = no hand)")
    if DEPTH_DTYPE != np.dtype(np.float32):  # big-endian host: give native float32
        crop = crop.astype(np.float32)
    return crop, np.array([left, top, right, bottom], dtype=np.int64), (width, height)


def read_depth_bin(path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Read one ``_depth.bin``: ``(crop float32 (h, w), box int64 (4,), (width, height))``.

    Only a regular file (links followed) of at most :data:`MAX_DEPTH_BIN_BYTES` is opened, and its
    header is checked against its size before the pixels are read. Raises FileNotFoundError for a
    missing file and ValueError naming the file for anything else: a directory, FIFO, device, link
    loop or unreadable file, a truncated or too long file, an image over :data:`MAX_IMAGE_PIXELS`,
    a box outside the image, or a NaN/inf/negative depth or one beyond :data:`~fastv2c.spec.MAX_DEPTH_MM`.
    """
    path = os.fspath(path)
    fd, size = open_regular_file(path, MAX_DEPTH_BIN_BYTES, "depth file",
                                 "a header and a crop of at most 4096 x 4096 float32")
    try:
        header = read_up_to(fd, HEADER_BYTES)
        _depth_bin_layout(header, size, path)
        data = header + read_up_to(fd, size - HEADER_BYTES + 1)  # one byte more: growth shows as "too long"
    except OSError as exc:
        raise _os_error(path, exc, "depth file") from None
    finally:
        os.close(fd)
    return decode_depth_bin(data, path)


def format_joint_rows(joints) -> str:
    """The ``N`` data lines of a ``joint.txt`` (z negated), each ending in a newline."""
    j = np.asarray(joints)
    if j.ndim != 3 or j.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints must have shape (N, {NUM_JOINTS}, 3) in mm, got {j.shape}")
    if not np.issubdtype(j.dtype, np.number):
        raise TypeError(f"joints must be numeric, got dtype {j.dtype}")
    bad = bad_joint_row(j.astype(np.float64))
    if bad is not None:  # never write what the reader refuses
        raise ValueError(f"joints must be finite and within the reader's range; frame {bad[0]} holds {bad[1]}")
    j32 = j.astype(np.float32)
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


_DIGITS = re.compile(r"[0-9]+")


_UTF8_BOM = b"\xef\xbb\xbf"


def _decode_ascii(data: bytes) -> str:
    """ASCII text with every other byte replaced (U+FFFD), except a leading UTF-8 byte-order mark,
    which stays U+FEFF so that errors can name it."""
    if data.startswith(_UTF8_BOM):
        return "\ufeff" + data[len(_UTF8_BOM):].decode("ascii", errors="replace")
    return data.decode("ascii", errors="replace")


def _non_ascii_hint(text: str) -> str:
    if text.startswith("\ufeff"):
        return "; it starts with a UTF-8 byte-order mark (save the file as plain ASCII)"
    return "; it holds non-ASCII bytes (a binary file?)" if "\ufffd" in text else ""


def parse_count_line(line: str, name: str = "<text>") -> int:
    """The frame count on line 1 of a ``joint.txt``: ASCII digits (spaces around allowed), at most
    :data:`MAX_FRAMES`. Raises ValueError naming ``name`` for anything else: empty, ``2.0``, ``-1``,
    ``+3``, a byte-order mark, binary, or a count too large for six-digit file names.
    """
    if len(line) > MAX_COUNT_LINE_BYTES:
        raise ValueError(f"{name}: line 1 must be the frame count, but it is longer than {MAX_COUNT_LINE_BYTES} "
                         f"characters (starts {line[:40]!r}){_non_ascii_hint(line)}")
    text = line.strip()
    if _DIGITS.fullmatch(text) is None:
        if text.startswith("-") and _DIGITS.fullmatch(text[1:]):
            raise ValueError(f"{name}: line 1 gives a negative frame count {text}")
        raise ValueError(f"{name}: line 1 must be the frame count (digits only), got {text[:40]!r}"
                         f"{_non_ascii_hint(text)}")
    digits = text.lstrip("0") or "0"
    if len(digits) > len(str(MAX_FRAMES)) or int(digits) > MAX_FRAMES:
        raise ValueError(f"{name}: line 1 gives {digits[:40]} frames, more than the {MAX_FRAMES:,} that six-digit "
                         "depth file names (000000 .. 999999) allow")
    return int(digits)


def _read_count_line(fd: int, name: str) -> int:
    """The count on line 1 of an open ``joint.txt``, reading at most :data:`MAX_COUNT_LINE_BYTES` + 1 bytes."""
    head = read_up_to(fd, MAX_COUNT_LINE_BYTES + 1)
    text = _decode_ascii(head)
    if not text.strip():
        raise ValueError(f"{name}: empty file; expected a frame count on line 1")
    lines = text.splitlines(keepends=True)
    ended = len(lines) > 1 or lines[0].splitlines()[0] != lines[0] or len(head) <= MAX_COUNT_LINE_BYTES
    return parse_count_line(lines[0].splitlines()[0] if ended else text, name)


def _check_joint_txt_size(size: int, count: int, name: str) -> None:
    """A ``joint.txt`` may hold line 1 and :data:`MAX_JOINT_LINE_BYTES` a frame (one line of slack)."""
    allowed = MAX_COUNT_LINE_BYTES + (count + 1) * MAX_JOINT_LINE_BYTES
    if size > allowed:
        raise ValueError(f"{name}: {size:,} bytes is more than a joint.txt of {count} frames may have "
                         f"({allowed:,}: {MAX_JOINT_LINE_BYTES} bytes a frame)")


#: Largest ``joint.txt`` of all (the count line at :data:`MAX_FRAMES`).
MAX_JOINT_TXT_BYTES = MAX_COUNT_LINE_BYTES + (MAX_FRAMES + 1) * MAX_JOINT_LINE_BYTES


def read_joint_count(path) -> int:
    """The frame count on line 1 of a ``joint.txt``, reading no more than that line.

    Raises FileNotFoundError for a missing file and ValueError naming the file for one that is
    not a regular file (a FIFO, a device, a directory, a link loop), whose count line is bad
    (see :func:`parse_count_line`), or that is too large for its count.
    """
    path = os.fspath(path)
    fd, size = open_regular_file(path, MAX_JOINT_TXT_BYTES, JOINT_FILE)
    try:
        count = _read_count_line(fd, path)
        _check_joint_txt_size(size, count, path)
        return count
    except OSError as exc:
        raise _os_error(path, exc, JOINT_FILE) from None
    finally:
        os.close(fd)


def read_joint_text(path) -> str:
    """The text of a ``joint.txt`` (non-ASCII bytes replaced), read only once its count line is
    good and its size fits that count (:data:`MAX_JOINT_LINE_BYTES` a frame).

    Raises FileNotFoundError for a missing file and ValueError naming the file as
    :func:`read_joint_count` does, and for a file too large for its count.
    """
    path = os.fspath(path)
    fd, size = open_regular_file(path, MAX_JOINT_TXT_BYTES, JOINT_FILE)
    try:
        _check_joint_txt_size(size, _read_count_line(fd, path), path)
        os.lseek(fd, 0, os.SEEK_SET)
        data = read_up_to(fd, size + 1)
    except OSError as exc:
        raise _os_error(path, exc, JOINT_FILE) from None
    finally:
        os.close(fd)
    if len(data) != size:
        raise ValueError(f"{path}: the joint.txt changed size while it was read")
    return _decode_ascii(data)


def parse_joint_txt(text: str, name: str = "<text>") -> np.ndarray:
    """Parse the text of a ``joint.txt`` into ``(N, 21, 3)`` float32 with z positive."""
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise ValueError(f"{name}: empty file; expected a frame count on line 1")
    count = parse_count_line(lines[0], name)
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
    bad = bad_joint_row(values)  # before the cast: 1e300 would become inf in float32
    if bad is not None:
        raise ValueError(f"{name}: line {bad[0] + 2} holds {bad[1]}")
    out = values.astype(np.float32)
    out[:, :, 2] *= -1  # the file stores z negative
    return out


def read_joint_txt(path) -> np.ndarray:
    """Read ``joint.txt``: ``(N, 21, 3)`` float32 mm camera coordinates, z positive again.

    Raises FileNotFoundError for a missing file and ValueError naming the file (and line)
    for a file that is not a regular one or too large for its count (:func:`read_joint_text`),
    a bad count line or one that disagrees with the rows, a row without 63 numbers, or a value that
    is NaN/inf or beyond :data:`~fastv2c.spec.MAX_JOINT_MM` (1e300 would overflow float32).
    """
    path = os.fspath(path)
    return parse_joint_txt(read_joint_text(path), path)


def sequence_dir(root, subject: str, gesture: str) -> Path:
    """``root/subject/gesture`` with both names checked against :data:`SUBJECTS` and :data:`GESTURES`."""
    if subject not in SUBJECTS:
        raise ValueError(f"subject must be one of {SUBJECTS}, got {subject!r}")
    if gesture not in GESTURES:
        raise ValueError(f"gesture must be one of {GESTURES}, got {gesture!r}")
    return Path(root) / subject / gesture
