"""Where live depth frames come from: one small interface, several sources.

A source is an iterable of :class:`Frame` (and a context manager that lets go of its device or
files on exit). Every frame carries what the pipeline needs to be camera-agnostic: the raw uint16
depth, the depth unit in mm, the camera's intrinsics and a timestamp. Sources:

- :class:`PngFolderSource` (``pngs:DIR``): 16-bit depth PNGs in name order plus ``intrinsics.json``;
- :class:`SyntheticSource` (``synthetic``): the generator's whole frames (hand, forearm, wall or
  table) animated over gesture sequences, with the rendered joints as ground truth;
- :class:`fastv2c.live.realsense.RealSenseSource` (``realsense``, ``bag:FILE``): an Intel RealSense
  camera or a recorded ``.bag``, through the optional ``pyrealsense2``.

:func:`fastv2c.live.source_spec.open_source` turns the command line's ``--source`` string into one of them.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from fastv2c.errors import Unavailable
from fastv2c.spec import MSRA_INTRINSICS, Intrinsics

#: ``intrinsics.json`` of a PNG folder: fx, fy, cx, cy, width, height, and depth_unit_mm (default 1).
INTRINSICS_FILE = "intrinsics.json"


class CameraLost(Unavailable):
    """The source's camera stopped delivering frames (unplugged, timed out). A source that can start
    again has a ``reconnect()`` method; :func:`fastv2c.live.loop.run_live` calls it and goes on."""


@dataclass
class Frame:
    """One depth frame: ``depth`` ``(H, W)`` uint16 raw units (0 = no data), ``depth_unit_mm`` mm per
    unit, the camera's ``intrinsics``, ``timestamp_s`` (the source's clock, seconds), its ``index``
    in the stream, and ``truth`` ``(J, 3)`` mm when the source knows the joints (synthetic)."""

    depth: np.ndarray
    depth_unit_mm: float
    intrinsics: Intrinsics
    timestamp_s: float
    index: int
    truth: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        d = self.depth
        if not isinstance(d, np.ndarray) or d.dtype != np.uint16 or d.ndim != 2:
            raise ValueError(f"Frame.depth must be an (H, W) uint16 array, got "
                             f"{getattr(d, 'dtype', type(d).__name__)} of shape {getattr(d, 'shape', None)}")
        if d.shape != (self.intrinsics.height, self.intrinsics.width):
            raise ValueError(f"Frame.depth is {d.shape[1]} x {d.shape[0]} but its intrinsics say "
                             f"{self.intrinsics.width} x {self.intrinsics.height}")
        if not (np.isfinite(self.depth_unit_mm) and self.depth_unit_mm > 0):
            raise ValueError(f"Frame.depth_unit_mm must be a positive number, got {self.depth_unit_mm!r}")

    def depth_mm(self) -> np.ndarray:
        """The depth in mm: the uint16 array itself when the unit is 1 mm, else float32."""
        if self.depth_unit_mm == 1.0:
            return self.depth
        return self.depth.astype(np.float32) * np.float32(self.depth_unit_mm)


class FrameSource:
    """Base of every source: iterate for frames; ``with`` (or :meth:`close`) releases it.

    ``describe()`` names the source for logs and the live view.
    """

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def close(self) -> None:
        """Let go of the device or files (idempotent)."""

    def describe(self) -> str:
        return type(self).__name__

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_intrinsics_file(path) -> tuple[Intrinsics, float]:
    """``(intrinsics, depth_unit_mm)`` of an ``intrinsics.json``; ValueError naming the file and key."""
    from fastv2c.files import read_regular_file

    path = Path(path)
    try:
        spec = json.loads(read_regular_file(path, 1 << 16, "intrinsics file").decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        if isinstance(exc, ValueError) and str(path) in str(exc):
            raise
        raise ValueError(f"{path}: not a JSON intrinsics file: {exc}") from None
    if not isinstance(spec, dict):
        raise ValueError(f"{path}: expected a JSON object with fx, fy, cx, cy, width, height")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in spec]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)} (needs fx, fy, cx, cy, width, height; "
                         "optional depth_unit_mm)")
    try:
        intr = Intrinsics(fx=float(spec["fx"]), fy=float(spec["fy"]), cx=float(spec["cx"]), cy=float(spec["cy"]),
                          width=int(spec["width"]), height=int(spec["height"]))
        unit = float(spec.get("depth_unit_mm", 1.0))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    if not (np.isfinite(unit) and unit > 0):
        raise ValueError(f"{path}: depth_unit_mm must be a positive number, got {unit!r}")
    return intr, unit


def write_intrinsics_file(path, intrinsics: Intrinsics, depth_unit_mm: float = 1.0) -> Path:
    """Write ``intrinsics.json`` for a PNG folder (atomically)."""
    from fastv2c.files import write_json_atomic

    return write_json_atomic(path, {**asdict(intrinsics), "depth_unit_mm": float(depth_unit_mm)})


class PngFolderSource(FrameSource):
    """16-bit depth PNGs of a folder in name order, with the folder's ``intrinsics.json``.

    ``fps``: the timestamps' rate (frames carry ``index / fps``); ``loop``: start again at the end.
    A PNG that cannot be read, or of the wrong size, raises ValueError naming it.
    """

    def __init__(self, folder, fps: float = 30.0, loop: bool = False):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"PNG source {self.folder} is not a folder")
        self.intrinsics, self.depth_unit_mm = read_intrinsics_file(self.folder / INTRINSICS_FILE)
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() == ".png")
        if not self.files:
            raise ValueError(f"PNG source {self.folder} holds no .png files")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps!r}")
        self.fps, self.loop = float(fps), bool(loop)

    def describe(self) -> str:
        c = self.intrinsics
        return f"pngs:{self.folder} ({len(self.files)} frames, {c.width}x{c.height}, fx {c.fx:g})"

    def __iter__(self) -> Iterator[Frame]:
        from fastv2c.datasets import read_depth_png

        index = 0
        while True:
            for path in self.files:
                depth = read_depth_png(path, "gray16")
                if depth.shape != (self.intrinsics.height, self.intrinsics.width):
                    raise ValueError(f"{path}: the image is {depth.shape[1]} x {depth.shape[0]}, its folder's "
                                     f"{INTRINSICS_FILE} says {self.intrinsics.width} x {self.intrinsics.height}")
                yield Frame(depth, self.depth_unit_mm, self.intrinsics, index / self.fps, index)
                index += 1
            if not self.loop:
                return


class SyntheticSource(FrameSource):
    """The generator's whole frames, animated: gesture sequences of one subject, one after another.

    ``intrinsics``: the camera (any resolution; the scene is the same, seen through its field of
    view); ``frames_per_gesture`` frames of each of ``gestures`` (indices into MSRA's 17); ``fps``
    the timestamps' rate; ``realtime``: pace the frames at ``fps`` like a camera. Each frame's
    ``truth`` is the rendered 21 joints (MSRA order, mm). ``depth_unit_mm`` < 1 stores finer units
    (a RealSense's 1/1000 m is 1 mm; its D4xx at high accuracy 0.1 mm).
    """

    def __init__(self, intrinsics: Intrinsics = MSRA_INTRINSICS, *, subject: int = 3, gestures=range(17),
                 frames_per_gesture: int = 60, seed: int = 0, fps: float = 30.0, realtime: bool = False,
                 depth_unit_mm: float = 1.0, noise_mm: float | None = None):
        from fastv2c.synth import render

        self.intrinsics = intrinsics
        self.subject, self.gestures = int(subject), [int(g) for g in gestures]
        self.frames_per_gesture, self.seed = int(frames_per_gesture), int(seed)
        if self.frames_per_gesture < 1 or not self.gestures:
            raise ValueError("a synthetic source needs at least one gesture and one frame per gesture")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps!r}")
        self.fps, self.realtime, self.depth_unit_mm = float(fps), bool(realtime), float(depth_unit_mm)
        self.noise_mm = render.NOISE_MM if noise_mm is None else float(noise_mm)

    def describe(self) -> str:
        c = self.intrinsics
        return (f"synthetic (subject {self.subject}, {len(self.gestures)} gestures x {self.frames_per_gesture} frames, "
                f"{c.width}x{c.height}, fx {c.fx:g})")

    def __len__(self) -> int:
        return len(self.gestures) * self.frames_per_gesture

    def __iter__(self) -> Iterator[Frame]:
        from fastv2c import synth

        index, start = 0, time.perf_counter()
        for g in self.gestures:
            for f in synth.render_sequence(self.seed, self.subject, g, self.frames_per_gesture, True, self.noise_mm,
                                           intrinsics=self.intrinsics):
                mm = np.nan_to_num(f.crop, nan=0.0, posinf=0.0, neginf=0.0)
                units = np.rint(mm / self.depth_unit_mm)
                units[(units < 0) | (units > 65535)] = 0
                if self.realtime:
                    wait = start + index / self.fps - time.perf_counter()
                    if wait > 0:
                        time.sleep(wait)
                yield Frame(units.astype(np.uint16), self.depth_unit_mm, self.intrinsics, index / self.fps, index,
                            truth=f.joints.astype(np.float64))
                index += 1


__all__ = ["CameraLost", "Frame", "FrameSource", "PngFolderSource", "SyntheticSource", "read_intrinsics_file",
           "write_intrinsics_file", "INTRINSICS_FILE"]
