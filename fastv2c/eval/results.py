"""The field's results format: one text line per frame of ``J x 3`` numbers ``u v d``.

The community comparison repository of published hand-pose results
(xinghaochen/awesome-hand-pose-estimation, folder ``evaluation/``) keeps each method's test-set
predictions, and the ground truth, as plain text: one line per test frame, in the test list's
order, holding every joint's pixel column ``u``, pixel row ``v`` and depth ``d`` (mm), joint after
joint, the numbers separated by spaces (its ground-truth files: three decimals, single spaces).
It turns them into millimetres with one rounded camera per data set
(:attr:`fastv2c.datasets.DatasetInfo.results_camera`) and scores the Euclidean joint errors;
its success curve counts the frames whose maximum joint error is ``<= D``.

This module writes fastv2c's predictions in that format (:func:`write_results`), reads such files
strictly (:func:`read_results`), converts both ways (:func:`uvd_to_mm`, :func:`mm_to_uvd`) and
scores results files against a ground-truth file (:func:`score_files`), so fastv2c's numbers can
be compared with the published ones on the same footing.

Coordinates: fastv2c's camera millimetres (x right, y UP, z the depth, positive):
``x = (u - cx) * d / fx``, ``y = (cy - v) * d / |fy|``, ``z = d``. The comparison repository's NYU
camera has a negative ``fy``, and its MSRA and ICVL cameras a positive one (so its own y points up
for NYU and down for the others); only the sign of y differs, so joint distances, and every
score, are the same whichever sign is used. These functions therefore use ``|fy|``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from fastv2c import checks as check
from fastv2c.spec import Intrinsics
from fastv2c.datasets import DatasetInfo, get_dataset
from fastv2c.eval import metrics
from fastv2c.files import open_regular_file, read_up_to, write_text_atomic

#: Largest results file read (bytes): HANDS2017's 295,510 test frames x 63 numbers at about 10
#: bytes each are about 190 MB; anything over this is refused before it is read.
MAX_RESULTS_BYTES = 1 << 30
#: Decimals written per number: u and v to 1e-4 px and d to 1e-4 mm, so a round trip moves a joint
#: by about 1e-4 mm (a NYU joint 1 m away: 0.5e-4 px * 1000 / 588 < 1e-4 mm).
DECIMALS = 4
#: Thresholds (mm) of the success fractions printed and stored per file (the paper's table's).
SCORE_THRESHOLDS = (20, 40, 80)


def _camera(camera) -> tuple[float, float, float, float]:
    """``(fx, |fy|, cx, cy)`` of a DatasetInfo (its ``results_camera``), a data set name or a 4-tuple."""
    if isinstance(camera, (DatasetInfo, str)):
        camera = get_dataset(camera).results_camera
    try:
        fx, fy, cx, cy = (float(c) for c in camera)
    except (TypeError, ValueError):
        raise ValueError(f"camera must be (fx, fy, cx, cy) or a data set, got {camera!r}") from None
    if not all(np.isfinite((fx, fy, cx, cy))) or fx <= 0 or fy == 0:
        raise ValueError(f"camera (fx, fy, cx, cy) must be finite with fx > 0 and fy != 0, got {camera!r}")
    return fx, abs(fy), cx, cy


def _intrinsics(camera) -> Intrinsics:
    """The pinhole camera of :func:`_camera` (the image size plays no part in the conversions)."""
    fx, fy, cx, cy = _camera(camera)
    return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=1, height=1)


def uvd_to_mm(uvd, camera) -> np.ndarray:
    """``(..., 3)`` pixel ``(u, v, d)`` -> float64 ``(..., 3)`` camera mm (x right, y up, z = d).

    ``camera`` is ``(fx, fy, cx, cy)`` (or a DatasetInfo / its name: its ``results_camera``).
    ``x = (u - cx) * d / fx``, ``y = (cy - v) * d / |fy|``: the sign of ``fy`` is ignored, since the
    comparison repository's negative NYU ``fy`` only mirrors y and leaves every distance unchanged.
    """
    from fastv2c.voxel.reference import pixels_to_points

    a = check.as_array("uvd", uvd, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(f"uvd must have shape (..., 3), got {a.shape}")
    return pixels_to_points(a.reshape(-1, 3), _intrinsics(camera)).reshape(a.shape)


def mm_to_uvd(xyz, camera) -> np.ndarray:
    """``(..., 3)`` camera mm (x right, y up, z > 0) -> float64 ``(..., 3)`` pixel ``(u, v, d)``.

    The inverse of :func:`uvd_to_mm`: ``u = cx + x * fx / z``, ``v = cy - y * |fy| / z``, ``d = z``
    (the sign of ``fy`` ignored, as there). ValueError for a point not in front of the camera.
    """
    from fastv2c.voxel.reference import points_to_pixels

    a = check.as_array("xyz", xyz, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(f"xyz must have shape (..., 3), got {a.shape}")
    check.check_finite("xyz", a)
    if np.any(a[..., 2] <= 0):
        raise ValueError(f"xyz must lie in front of the camera (z > 0); {int(np.sum(a[..., 2] <= 0))} points do not")
    return points_to_pixels(a.reshape(-1, 3), _intrinsics(camera)).reshape(a.shape)


def format_results(joints_mm, dataset) -> str:
    """The text of a results file of ``(N, J, 3)`` joints in mm, projected with ``dataset``'s ``results_camera``."""
    info = get_dataset(dataset)
    j = check.as_array("joints_mm", joints_mm, dtype=np.float64)
    if j.ndim != 3 or j.shape[2] != 3 or j.shape[0] == 0:
        raise ValueError(f"joints_mm must have shape (N, J, 3) with N >= 1, got {j.shape}")
    if j.shape[1] != info.joints:
        raise ValueError(f"{info.name} has {info.joints} joints, but joints_mm has {j.shape[1]} (shape {j.shape})")
    uvd = mm_to_uvd(j, info.results_camera).reshape(j.shape[0], -1)
    fmt = f"%.{DECIMALS}f"
    lines = [" ".join(fmt % x for x in row) for row in uvd]
    return "\n".join(lines) + "\n"


def write_results(path, joints_mm, dataset) -> Path:
    """Write ``(N, J, 3)`` joints (fastv2c's camera mm) as a results file of the field's format.

    One line per frame, ``J x 3`` numbers ``u v d`` (``DECIMALS`` decimals, single spaces),
    projected with the data set's ``results_camera`` (``u = cx + x * fx / z``,
    ``v = cy - y * |fy| / z``, ``d = z``). Written atomically; returns ``path``.
    """
    return write_text_atomic(path, format_results(joints_mm, dataset))


#: Bytes of a results file read and parsed at once: memory beyond the result array stays a few times this.
CHUNK_BYTES = 1 << 20
#: Longest line read (bytes): a frame of 36 joints at 20 characters a number is 2 KB.
MAX_LINE_BYTES = 1 << 20


def _line_blocks(path) -> Iterator[tuple[int, list[bytes]]]:
    """``(number of the first line, lines)`` of a results file, about :data:`CHUNK_BYTES` at a time.

    Lines end at ``\n``, ``\r\n`` or ``\r`` (as ``splitlines`` splits them); only a regular file of
    at most :data:`MAX_RESULTS_BYTES` is read (:func:`~fastv2c.files.open_regular_file`'s errors).
    """
    name = os.fspath(path)
    fd, _ = open_regular_file(path, MAX_RESULTS_BYTES, what="results file",
                              why="a results file is a few hundred MB at most")
    try:
        rest, number = b"", 1
        while True:
            data = rest + read_up_to(fd, CHUNK_BYTES)
            if len(data) == len(rest):  # end of the file
                break
            cut = data.rfind(b"\n") + 1  # never inside a \r\n
            if cut == 0 and len(data) > MAX_LINE_BYTES:
                raise ValueError(f"{name}, line {number}: longer than {MAX_LINE_BYTES:,} bytes (not a results file)")
            lines, rest = data[:cut].splitlines(), data[cut:]
            if lines:
                yield number, lines
                number += len(lines)
        if rest:
            yield number, rest.splitlines()
    except OSError as exc:
        raise ValueError(f"{name}: cannot read the results file: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def count_results_lines(path) -> int:
    """The frames (lines) of a results file: its lines up to the last one that is not blank.

    Reads :data:`CHUNK_BYTES` at a time (flat memory, whatever the size); errors as :func:`read_results`'
    for a missing, special, oversized or unreadable file. ValueError for an empty file.
    """
    last = 0
    for number, lines in _line_blocks(path):
        for i in range(len(lines) - 1, -1, -1):
            if lines[i].strip():
                last = number + i
                break
    if last == 0:
        raise ValueError(f"{os.fspath(path)}: the results file is empty (it must hold one line of u v d numbers "
                         "per frame)")
    return last


def read_results(path, joints: int | None = None, frames: int | None = None) -> np.ndarray:
    """A results file of the field's format as float64 ``(N, J, 3)`` ``(u, v, d)``.

    Numbers are separated by whitespace (single spaces as written here; the comparison repository's
    own reader splits on any whitespace, and so does this one); blank lines at the end are ignored.
    ``joints``: the expected J (e.g. the data set's), else every line must match the first.
    ``frames``: the file's line count when the caller has it already (:func:`count_results_lines`).
    The file is read twice, :data:`CHUNK_BYTES` at a time (its lines counted, then parsed into the
    result), so memory is the result array and a few chunks, not several times the file.
    Raises FileNotFoundError for a missing file, and ValueError naming the file (and line number)
    for a directory or other special file, a file over :data:`MAX_RESULTS_BYTES`, text that is not
    ASCII, an empty file, a blank line between frames, a line whose count of numbers is not a
    multiple of 3 or differs from the first line's or ``joints x 3``, a token that is not a
    number, or a NaN / infinite value.
    """
    name = os.fspath(path)
    if joints is not None and (isinstance(joints, bool) or int(joints) != joints or joints < 1):
        raise ValueError(f"joints must be a positive integer or None, got {joints!r}")
    frames = count_results_lines(path) if frames is None else int(frames)
    want = None if joints is None else 3 * int(joints)
    out, filled = None, 0
    for number, lines in _line_blocks(path):
        lines = lines[:max(0, frames - number + 1)]  # not the blank lines after the last frame
        if not lines:
            break
        if want is None:
            want = _first_line_width(name, number, lines[0])
        if out is None:
            out = np.empty((frames, want), dtype=np.float64)
        out[number - 1:number - 1 + len(lines)] = _parse_lines(name, number, lines, want, joints is not None)
        filled = number - 1 + len(lines)
    if out is None or filled != frames:
        raise ValueError(f"{name}: the results file changed while it was read")
    return out.reshape(frames, want // 3, 3)


def _first_line_width(name: str, number: int, line: bytes) -> int:
    """How many numbers the first line holds (every line must hold as many), checked to be a multiple of 3."""
    n = len(line.split())
    if n and n % 3 == 0:
        return n
    return _parse_lines(name, number, [line], max(3, n), False)  # raises the named error


def _parse_lines(name: str, number: int, lines: list[bytes], want: int, told: bool) -> np.ndarray:
    """``(len(lines), want)`` float64 of lines ``number ..`` of file ``name``; ValueError naming the first bad line."""
    block = b"\n".join(lines)
    counts = [len(line.split()) for line in lines]
    if block.isascii() and b"_" not in block and all(c == want for c in counts):
        try:
            values = np.array(block.split(), dtype=np.float64).reshape(len(lines), want)
        except ValueError:
            values = None
        if values is not None and np.isfinite(values).all():
            return values
    for i, line in enumerate(lines):  # something is off: the line-by-line checks name it
        _check_line(f"{name}, line {number + i}", line, want, told)
    raise ValueError(f"{name}, lines {number}..{number + len(lines) - 1}: the results file does not parse")


def _check_line(where: str, line: bytes, want: int, told: bool) -> None:
    """ValueError naming ``where`` when ``line`` is not ``want`` finite numbers (the old reader's wording)."""
    if not line.isascii():
        k = next(i for i, b in enumerate(line) if b > 127)
        raise ValueError(f"{where}: not a text file of numbers (byte {line[k]:#04x})")
    tokens = line.decode("ascii").split()
    if not tokens:
        raise ValueError(f"{where}: blank line (every line must hold one frame's u v d numbers)")
    n = len(tokens)
    if n % 3:
        raise ValueError(f"{where}: {n} numbers, not a multiple of 3 (u v d per joint)")
    if n != want:
        expected = f"{want} ({want // 3} joints x 3)"
        why = f"the expected {expected}" if told else f"the first line's {expected}"
        raise ValueError(f"{where}: {n} numbers ({n // 3} joints), not {why}")
    bad = next((t for t in tokens if not _is_number(t)), None)  # float() takes "1_000"; no results file does
    if bad is not None:
        raise ValueError(f"{where}: {bad[:40]!r} is not a number")
    row = np.array([float(t) for t in tokens], dtype=np.float64)
    if not np.all(np.isfinite(row)):
        k = int(np.flatnonzero(~np.isfinite(row))[0])
        raise ValueError(f"{where}: value {k + 1} ({tokens[k][:40]!r}, joint {k // 3}) is not finite")


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return "_" not in token


def read_results_mm(path, dataset, frames: int | None = None) -> np.ndarray:
    """A results file as float64 ``(N, J, 3)`` camera mm, with the data set's J and ``results_camera``
    (``frames``: its line count, when known)."""
    info = get_dataset(dataset)
    return uvd_to_mm(read_results(path, joints=info.joints, frames=frames), info.results_camera)


def score_files(results_paths, gt_path, dataset, thresholds=metrics.DEFAULT_THRESHOLDS_MM,
                auc_max_mm=metrics.AUC_MAX_MM) -> list[dict]:
    """Score results files against a ground-truth file, all in the field's ``u v d`` format.

    Every file is read with :func:`read_results` (the data set's J joints per line), converted to mm
    with the data set's ``results_camera`` and scored with :func:`fastv2c.eval.metrics.summary`
    (mean and median error, per-joint error under the data set's joint names, the success curve of
    frames whose maximum joint error is <= D over ``thresholds``, its AUC over 0..``auc_max_mm``
    mm). Returns one summary per results file, in order, each with ``"file"`` (its path),
    ``"joints"`` and ``"success_at_mm"`` at 20, 40 and 80 mm added. ValueError naming both files and
    both counts when a results file's frame count differs from the ground truth's: every file's lines
    are counted before any is parsed.
    """
    info = get_dataset(dataset)
    auc_max_mm = metrics.check_max_mm(auc_max_mm)  # before any file is read
    paths = [results_paths] if isinstance(results_paths, (str, os.PathLike)) else list(results_paths)
    if not paths:
        raise ValueError("score_files needs at least one results file")
    frames = count_results_lines(gt_path)
    for path in paths:  # every count before any parsing: a wrong file is refused in seconds, in flat memory
        n = count_results_lines(path)
        if n != frames:
            raise ValueError(f"{os.fspath(path)} has {n} frames but the ground truth {os.fspath(gt_path)} has "
                             f"{frames}: a results file holds one line per test frame, in the ground truth's order")
    gt = read_results_mm(gt_path, info, frames)
    out = []
    for path in paths:
        pred = read_results_mm(path, info, frames)
        s = metrics.summary(pred, gt, thresholds, names=info.joint_names, auc_max_mm=auc_max_mm)
        s["file"] = os.fspath(path)
        s["joints"] = info.joints
        s["success_at_mm"] = metrics.success_at(pred, gt, SCORE_THRESHOLDS)
        out.append(s)
    return out


__all__ = ["uvd_to_mm", "mm_to_uvd", "format_results", "write_results", "read_results", "read_results_mm",
           "count_results_lines", "score_files", "MAX_RESULTS_BYTES", "DECIMALS", "SCORE_THRESHOLDS"]
