"""What the live loop sees, drawn: the depth image, the skeleton over it, frames/s and per-stage latency.

:class:`LiveView` shows it in an OpenCV window and/or writes it to a video file (``--record``),
so the same view works on a desktop and on a headless machine. OpenCV is optional
(``pip install 'fastv2c[live]'``); it is imported only when a view is made.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from fastv2c.datasets import MSRA
from fastv2c.errors import Hint, Unavailable, with_hints

_COLOURS = ((60, 60, 230), (40, 160, 250), (60, 200, 60), (230, 140, 40), (200, 60, 200))  # BGR per chain


def _cv2():
    try:
        import cv2
    except ImportError:
        raise ImportError("the live view (a window or a video file) needs OpenCV: pip install 'fastv2c[live]' "
                          "(or opencv-python-headless)") from None
    return cv2


def _chains(edges) -> list[int]:
    """A colour index per edge: each chain of bones hanging off the root gets its own."""
    colour, out, next_colour = {}, [], 0
    for a, b in edges:
        if a not in colour:
            colour[a] = None
        c = colour[a]
        if c is None:
            c, next_colour = next_colour % len(_COLOURS), next_colour + 1
        colour[b] = c
        out.append(c)
    return out


def draw(frame, result, edges=MSRA.edges, fps: float | None = None) -> np.ndarray:
    """One BGR uint8 picture of ``frame`` (a :class:`~fastv2c.live.sources.Frame`) and its
    :class:`~fastv2c.live.loop.LiveResult`: depth in grey (near bright), skeleton, status and latency."""
    cv2 = _cv2()
    depth = frame.depth_mm().astype(np.float32)
    valid = depth > 0
    img = np.zeros(depth.shape, np.uint8)
    if valid.any():
        near = float(np.percentile(depth[valid], 1))
        far = near + 800.0
        img[valid] = np.clip(255 - (depth[valid] - near) * (215.0 / (far - near)), 40, 255).astype(np.uint8)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    intr = frame.intrinsics
    if result.joints is not None:
        j = result.joints
        uv = np.stack([intr.cx + j[:, 0] * intr.fx / j[:, 2], intr.cy - j[:, 1] * intr.fy / j[:, 2]], axis=1)
        pts = np.rint(uv).astype(int)
        for (a, b), c in zip(edges, _chains(edges)):
            if a < len(pts) and b < len(pts):
                cv2.line(bgr, tuple(int(x) for x in pts[a]), tuple(int(x) for x in pts[b]), _COLOURS[c], 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(bgr, (int(p[0]), int(p[1])), 3, (255, 255, 255), -1, cv2.LINE_AA)
    lines = [f"{result.status}  conf {result.confidence:.2f}  {result.hand}"
             + (f"  {fps:.1f} fps" if fps else "")]
    t = result.timings
    if "total" in t:
        stages = [k for k in ("track", "segment", "com", "localize", "voxelize", "network", "filter") if k in t]
        lines.append(f"{t['total']:.1f} ms: " + " ".join(f"{k} {t[k]:.1f}" for k in stages))
    for i, text in enumerate(lines):
        y = 18 + 18 * i
        cv2.putText(bgr, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(bgr, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (80, 255, 80), 1, cv2.LINE_AA)
    return bgr


class NoWindow(Unavailable):
    """``window=True`` cannot open a window: no display, or an OpenCV build without a GUI back end
    (``opencv-python-headless``, the ``live`` extra's)."""


def open_window(cv2, title: str) -> None:
    """Open the window ``title`` now, or raise :class:`NoWindow` saying why (before any frame is read)."""
    window, record = Hint(window=True), Hint("record")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise with_hints(NoWindow(f"{window} needs a display, and neither DISPLAY nor WAYLAND_DISPLAY is set; a "
                                  f"video file ({record}) works without one"), window, record)
    try:
        cv2.namedWindow(title, cv2.WINDOW_AUTOSIZE)
    except cv2.error as exc:
        text = " ".join(str(exc).split())
        why = "it was built without a GUI back end" if "not implemented" in text else text[:160]
        raise with_hints(NoWindow(f"{window}: this OpenCV ({cv2.__version__}) cannot open a window: {why}. "
                                  "opencv-python-headless (the live extra) only records videos: pip uninstall "
                                  "opencv-python-headless, then pip install opencv-python (both provide cv2)"),
                         window) from None


class LiveView:
    """A window (``window=True``; needs a display) and/or a video file ``record`` (``.mp4`` or ``.avi``)
    of :func:`draw`'s pictures. The video keeps the first frame's size (later frames of another size
    are scaled to it) and ``fps`` frames a second. :meth:`close` finishes the file.

    ``window=True`` opens the window at once: :class:`NoWindow` when there is no display or OpenCV
    has no GUI back end (``opencv-python-headless`` records videos but shows no windows)."""

    def __init__(self, *, window: bool = False, record=None, fps: float = 30.0, edges=MSRA.edges,
                 title: str = "fastv2c live"):
        self.cv2 = _cv2()
        self.window, self.title, self.edges, self.fps = bool(window), title, tuple(edges), float(fps)
        if self.window:
            open_window(self.cv2, title)
        self.record = None if record is None else Path(record)
        self._writer = None
        self._size = None
        self._last = None
        self._rate = None
        self.frames = 0
        self.quit = False

    def show(self, frame, result) -> None:
        now = time.perf_counter()
        if self._last is not None and now > self._last:
            inst = 1.0 / (now - self._last)
            self._rate = inst if self._rate is None else 0.9 * self._rate + 0.1 * inst
        self._last = now
        bgr = draw(frame, result, self.edges, self._rate)
        if self._size is None:
            self._size = (bgr.shape[1], bgr.shape[0])
        elif (bgr.shape[1], bgr.shape[0]) != self._size:
            bgr = self.cv2.resize(bgr, self._size)
        if self.record is not None:
            if self._writer is None:
                self.record.parent.mkdir(parents=True, exist_ok=True)
                fourcc = self.cv2.VideoWriter_fourcc(*("mp4v" if self.record.suffix.lower() == ".mp4" else "MJPG"))
                self._writer = self.cv2.VideoWriter(str(self.record), fourcc, self.fps, self._size)
                if not self._writer.isOpened():
                    raise ValueError(f"cannot write the video {self.record} (OpenCV has no encoder for it)")
            self._writer.write(bgr)
        if self.window:
            self.cv2.imshow(self.title, bgr)
            if self.cv2.waitKey(1) & 0xFF in (27, ord("q")):
                self.quit = True
                raise KeyboardInterrupt  # Esc or q in the window ends the loop like Ctrl-C
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self.window:
            try:
                self.cv2.destroyAllWindows()
            except Exception:  # no GUI back end: nothing was shown
                pass


__all__ = ["LiveView", "draw"]
