"""The command line's ``--source`` string -> a frame source (:mod:`fastv2c.live.sources`)."""

from __future__ import annotations

from fastv2c.live.sources import FrameSource, PngFolderSource, SyntheticSource


def open_source(spec: str, **kwargs) -> FrameSource:
    """A source from the command line's ``--source``: ``realsense``, ``bag:FILE``, ``pngs:DIR`` or ``synthetic``.

    ``kwargs`` go to the source's constructor. The RealSense sources import ``pyrealsense2`` only
    here, with an install hint when it is missing.
    """
    kind, _, arg = str(spec).partition(":")
    if kind == "pngs" and arg:
        return PngFolderSource(arg, **kwargs)
    if kind == "synthetic" and not arg:
        return SyntheticSource(**kwargs)
    if kind in ("realsense", "bag"):
        from fastv2c.live.realsense import RealSenseSource
        if kind == "bag":
            if not arg:
                raise ValueError(f"frame source {spec!r}: bag:FILE needs the recording's path")
            return RealSenseSource(bag=arg, **kwargs)
        return RealSenseSource(serial=arg or None, **kwargs)
    raise ValueError(f"unknown frame source {spec!r}: use realsense[:SERIAL], bag:FILE, pngs:DIR or synthetic")


__all__ = ["open_source"]
