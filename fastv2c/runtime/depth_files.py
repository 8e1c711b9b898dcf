"""Depth files a user names (``.npy`` and ``.png`` full images, MSRA ``*_depth.bin`` crops), read and
checked for a network: the file itself first (no directory, FIFO or device), then its size against the
network's camera, then its values. ``fastv2c predict`` and :meth:`HandPoseEstimator.predict_file`
read them here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fastv2c import checks as check


@dataclass
class InputFrame:
    """One input file: ``image`` the full ``(H, W)`` depth (mm) the hand is looked for in; ``crop``
    and ``box`` the stored crop of a ``*_depth.bin`` (``None`` for full images, segmented later)."""

    path: Path
    image: np.ndarray
    crop: np.ndarray | None = None
    box: np.ndarray | None = None


def _check_camera(estimator, path: Path, width: int, height: int, what: str) -> None:
    """ValueError when a frame is not of the checkpoint's camera size, naming the network's data set."""
    from fastv2c.datasets import dataset_of

    c = estimator.intrinsics
    if (width, height) == (c.width, c.height):
        return
    info = dataset_of(estimator.config)
    name = estimator.config.get("checkpoint_path") or "the checkpoint"
    raise ValueError(f"{path}: {what} of {width} x {height} pixels, but {name} is a network for {info.title} "
                     f"({estimator.config.get('joints', info.joints)} joints, {estimator.grid.cube_mm:g} mm cube) "
                     f"whose camera gives {c.width} x {c.height} images: predict it with a network trained on "
                     f"images of its camera")


def _png_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's IHDR chunk, before any decoding; None when it has none."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR" or len(data) < 24:
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _read_image(estimator, path: Path) -> np.ndarray:
    """A ``.npy`` or ``.png`` full depth image in mm (the checkpoint's data set's PNG encoding), its
    size checked against the checkpoint's camera before anything else of it."""
    if path.suffix.lower() == ".png":
        from fastv2c.datasets import MAX_PNG_BYTES, dataset_of, decode_depth_png
        from fastv2c.files import read_regular_file
        info = dataset_of(estimator.config)
        data = read_regular_file(str(path), MAX_PNG_BYTES, "depth PNG")
        size = _png_size(data)
        if size is not None:  # another camera's PNG: say so, not that its encoding is another data set's
            _check_camera(estimator, path, *size, "a PNG image")
        image = decode_depth_png(data, "nyu" if info.name == "nyu" else "gray16", str(path))
        if info.depth_unit_mm != 1.0:
            image = image.astype(np.float32) * np.float32(info.depth_unit_mm)
        return image
    try:
        image = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable .npy depth image: {exc}") from None
    if image.ndim != 2:
        raise ValueError(f"{path}: a .npy input must be one (H, W) depth image in mm, got shape {image.shape}")
    return image


def check_input_file(path: Path) -> None:
    """FileNotFoundError for a missing input, ValueError saying what it is when it is no regular file
    (a directory, a FIFO, a device such as a link to /dev/zero), before anything opens it."""
    from fastv2c.datasets import MAX_DEPTH_BIN_BYTES
    from fastv2c.files import open_regular_file

    if not os.path.lexists(path):
        raise FileNotFoundError(f"depth file not found: {path}")
    # No size limit here beyond a depth file's (a .npy or .png full frame is far smaller); open and close.
    fd, _ = open_regular_file(path, max(MAX_DEPTH_BIN_BYTES, 1 << 30), "depth file")
    os.close(fd)


def read_depth_file(estimator, path) -> InputFrame:
    """One file read and checked for ``estimator`` (a :class:`~fastv2c.runtime.estimator.HandPoseEstimator`):
    its size against the checkpoint's camera first, then its values."""
    path = Path(path)
    check_input_file(path)
    if path.suffix.lower() in (".npy", ".png"):
        image = _read_image(estimator, path)
        _check_camera(estimator, path, image.shape[1], image.shape[0], "an image")
        try:
            image = check.check_depth(str(path), image)
        except TypeError as exc:
            raise TypeError(f"{path}: {exc}") from None
        if image.dtype == np.float32 and not (np.isfinite(image).all() and (image >= 0).all()):
            raise ValueError(f"{path}: depths must be finite and non-negative mm (0 = no data)")
        return InputFrame(path, image)
    from fastv2c.datasets import read_depth_bin
    crop, box, (w, h) = read_depth_bin(path)
    _check_camera(estimator, path, w, h, "an MSRA depth file")
    left, top, right, bottom = (int(x) for x in box)
    image = np.zeros((h, w), np.float32)
    image[top:bottom, left:right] = crop
    return InputFrame(path, image, crop, box)
