"""Depth images as PNG files, the way the public data sets store them, read and written in one place.

Two encodings:

- ``"gray16"`` (ICVL, HANDS2017, RealSense recordings): a 16-bit greyscale PNG, one pixel = the
  depth in the data set's unit (millimetres for all of them), 0 = no measurement.
- ``"nyu"`` (NYU Hand Pose): an 8-bit RGB PNG with the depth in mm split over two channels,
  ``depth = green * 256 + blue`` (red unused).

Reading checks the file is a regular file of sane size (no FIFO or device is ever opened) and
that its bit depth and channels are the encoding's; a mismatch names the file and what it holds.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from fastv2c.files import atomic_write, read_regular_file

ENCODINGS = ("gray16", "nyu")
#: Largest PNG read (bytes): a 16-bit 4096 x 4096 image stored raw, with room for the container.
MAX_PNG_BYTES = 40 * 2**20
#: Largest image side accepted (pixels).
MAX_SIDE = 4096


def _image_module():
    from PIL import Image
    return Image


def decode_depth_png(data: bytes, encoding: str, name: str = "<bytes>") -> np.ndarray:
    """PNG bytes -> ``(H, W)`` uint16 depth, checked against ``encoding``; ValueError naming ``name``."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    Image = _image_module()
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise ValueError(f"{name}: not a PNG file (the first bytes are {data[:8]!r})")
    try:
        with Image.open(io.BytesIO(data)) as img:
            if img.width > MAX_SIDE or img.height > MAX_SIDE:
                raise ValueError(f"{name}: the image is {img.width} x {img.height}, larger than {MAX_SIDE} a side")
            mode = img.mode
            if encoding == "gray16":
                if mode not in ("I;16", "I;16B", "I;16L", "I"):
                    raise ValueError(f"{name}: {_describe(mode)} PNG; depth PNGs of this data set are 16-bit greyscale")
                arr = np.asarray(img)
            else:
                if mode != "RGB":
                    raise ValueError(f"{name}: {_describe(mode)} PNG; NYU depth PNGs are 8-bit RGB "
                                     "(depth = green * 256 + blue)")
                rgb = np.asarray(img)
                arr = (rgb[:, :, 1].astype(np.uint16) << 8) | rgb[:, :, 2].astype(np.uint16)
    except ValueError:
        raise
    except Exception as exc:  # Pillow's own errors on damaged files (truncated, bad CRC, ...)
        raise ValueError(f"{name}: cannot decode the PNG: {exc}") from None
    if arr.dtype != np.uint16:
        if arr.dtype.kind not in "iu" or (arr.size and (int(arr.min()) < 0 or int(arr.max()) > 65535)):
            raise ValueError(f"{name}: pixel values outside 16 bits ({arr.dtype})")
        arr = arr.astype(np.uint16)
    return np.ascontiguousarray(arr)


def _describe(mode: str) -> str:
    """``mode`` as words with their article ("an 8-bit greyscale")."""
    return {"L": "an 8-bit greyscale", "P": "a palette (8-bit)", "1": "a 1-bit", "RGB": "an 8-bit RGB",
            "RGBA": "an 8-bit RGBA", "LA": "an 8-bit greyscale + alpha", "I;16": "a 16-bit greyscale",
            "F": "a floating-point"}.get(mode, f"a mode {mode!r}")


def read_depth_png(path, encoding: str) -> np.ndarray:
    """The ``(H, W)`` uint16 depth of a PNG file in ``encoding`` (see the module docstring)."""
    path = os.fspath(path)
    return decode_depth_png(read_regular_file(path, MAX_PNG_BYTES, "depth PNG"), encoding, path)


def encode_depth_png(depth, encoding: str) -> bytes:
    """``(H, W)`` depth (whole units, 0..65535; float input is rounded) -> PNG bytes in ``encoding``."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    d = np.asarray(depth)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth must be a non-empty (H, W) image, got shape {d.shape}")
    if d.dtype.kind == "f":
        if not np.all(np.isfinite(d)):
            raise ValueError("depth must be finite to be written as a PNG")
        d = np.rint(d)
    if d.size and (d.min() < 0 or d.max() > 65535):
        raise ValueError(f"depth must lie in 0..65535 to be written as a PNG, got {d.min()} .. {d.max()}")
    d = d.astype(np.uint16)
    Image = _image_module()
    if encoding == "gray16":
        img = Image.fromarray(d)
        if img.mode != "I;16":
            img = Image.frombytes("I;16", (d.shape[1], d.shape[0]), d.astype("<u2").tobytes())
    else:
        rgb = np.zeros(d.shape + (3,), np.uint8)
        rgb[:, :, 1], rgb[:, :, 2] = (d >> 8).astype(np.uint8), (d & 0xFF).astype(np.uint8)
        img = Image.fromarray(rgb)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def write_depth_png(path, depth, encoding: str) -> Path:
    """Write ``depth`` as a PNG in ``encoding``, atomically (temp file + rename)."""
    data = encode_depth_png(depth, encoding)
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


__all__ = ["ENCODINGS", "decode_depth_png", "encode_depth_png", "read_depth_png", "write_depth_png"]
