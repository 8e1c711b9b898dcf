"""The live pipeline: frames from any camera in, joints with a per-frame status out.

:class:`LivePipeline` takes one :class:`~fastv2c.live.sources.Frame` at a time: the tracker finds
or follows the hand, a :class:`~fastv2c.runtime.realtime.RealtimeEstimator` built for *that
frame's camera* (intrinsics and resolution from the frame, one estimator kept per camera) predicts
the joints, the One Euro filter smooths them, and a left hand is mirrored in and out. Each call
returns a :class:`LiveResult`: the joints (or ``None``), whether a hand was found, a confidence,
the status in words and the per-stage latency, so a caller can drop bad frames.

:func:`run_live` drives a source through the pipeline, writing JSON lines and an optional view
(:mod:`fastv2c.live.view`), and keeps going through frames with no hand, a camera that drops out
(it reconnects) and changes of resolution or depth unit; Ctrl-C ends it with its files complete.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import numpy as np

from fastv2c.datasets import geometry_of
from fastv2c.live.sources import Frame
from fastv2c.live.tracking import (HandTracker, OneEuroFilter, cut_crop_at_wrist, mirror_crop, mirror_joints,
                                   mirrored_intrinsics)
from fastv2c.spec import Geometry, Intrinsics

HANDS = ("right", "left", "auto")
#: The forearm is cut at the previous frame's wrist only while the blob's centre of mass moved less
#: than this since, and only when the cut keeps at least this share of the blob's pixels.
CUT_MAX_MOVE_MM, CUT_MIN_KEPT = 40.0, 0.4


def torch_device_type(device) -> str:
    return str(device).split(":")[0]


def _msra_names():
    from fastv2c.datasets import MSRA
    return MSRA.joint_names


@dataclass
class LiveResult:
    """One frame's outcome. ``joints`` ``(J, 3)`` mm (camera coordinates; smoothed when the filter is
    on) or ``None``; ``raw_joints`` before the filter; ``found``; ``confidence`` in [0, 1];
    ``status`` ("tracking", "found", "no hand", "too near", "too far", "too large", "no depth", "camera lost",
    "error: ..."); ``hand`` ("right"/"left"); ``ref`` the reference point (mm); ``timings`` ms per
    stage (``track``, the estimator's stages, ``filter``, ``total``)."""

    index: int
    timestamp_s: float
    found: bool
    status: str
    confidence: float
    joints: np.ndarray | None = None
    raw_joints: np.ndarray | None = None
    hand: str = "right"
    ref: np.ndarray | None = None
    timings: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """A JSON-ready dict (one line of ``--out joints.jsonl``)."""
        out = {"index": self.index, "timestamp_s": round(self.timestamp_s, 6), "found": self.found,
               "status": self.status, "confidence": round(float(self.confidence), 4), "hand": self.hand,
               "timings_ms": {k: round(float(v), 4) for k, v in self.timings.items()}}
        if self.joints is not None:
            out["joints_mm"] = np.round(self.joints, 3).tolist()
        if self.ref is not None:
            out["ref_mm"] = np.round(self.ref, 3).tolist()
        return out


def _fit_error(joints: np.ndarray, depth_mm: np.ndarray, intr: Intrinsics) -> float:
    """How badly ``joints`` fit the observed surface: the median over joints of the gap (mm) between a
    joint's depth and the depth seen at its pixel, a joint off the hand counting as a 100 mm gap.
    A right-hand model on an unmirrored left hand fits worse than on the mirrored one."""
    u = np.rint(intr.cx + joints[:, 0] * intr.fx / joints[:, 2]).astype(int)
    v = np.rint(intr.cy - joints[:, 1] * intr.fy / joints[:, 2]).astype(int)
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    gaps = np.full(joints.shape[0], 100.0)
    seen = depth_mm[v[inside], u[inside]].astype(np.float64)
    gaps[np.flatnonzero(inside)] = np.where(seen > 0, np.minimum(np.abs(seen - joints[inside, 2]), 100.0), 100.0)
    return float(np.median(gaps))


def _set_network_threads(threads: int | None, engine: str) -> int:
    """The network's threads (``None``: every core this process may use), and torch's intra-op threads
    set once for the loop: the same for a torch engine; 1 for another engine, where torch runs only
    the small LocalizationNet and its idle pool threads, spinning between frames, would take the cores
    the engine's threads need."""
    import torch

    from fastv2c.checks import check_threads
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"network_threads must be a positive integer or None, got {threads!r}")
    threads = check_threads(threads)
    from fastv2c.runtime.cpu_engines import package_of
    torch_threads = threads if package_of(engine) == "torch" else 1
    if torch.get_num_threads() != torch_threads:
        torch.set_num_threads(torch_threads)
    return threads


class LivePipeline:
    """Frame -> :class:`LiveResult`, for any camera.

    Args:
        model, config, localizer: a trained network, its checkpoint config and its LocalizationNet
            (or ``None``), as :func:`fastv2c.runtime.pipeline.load_trained` returns them; or use
            :meth:`from_checkpoint`.
        device: ``"cpu"`` or ``"cuda"``.
        hand: ``"right"`` (the model's own), ``"left"`` (mirror in and out) or ``"auto"`` (both, each
            frame, keeping the one whose joints fit the observed surface better; twice the network cost).
        smooth: the One Euro filter on the joints (``min_cutoff``, ``beta`` as :class:`OneEuroFilter`).
        cut_forearm: while tracking, cut the forearm off at the previous frame's wrist (the joints
            named ``wrist`` and ``middle_mcp`` give the plane) before the network sees the hand.
        network: the CPU's network engine (``"auto"``: the fastest installed float32 engine, in the
            order of :data:`fastv2c.runtime.cpu_engines.AUTO_ORDER`; an int8 engine only by name);
            ignored on CUDA.
        network_threads: on the CPU, the threads of the network, given to the engine of every camera's
            estimator and set once here for torch (its intra-op pool, process-wide; 1 under another
            engine than torch); ``None``: every core this process may use.
        estimator_options: other keyword arguments of :class:`~fastv2c.runtime.realtime.RealtimeEstimator`.

    ``geometry`` (:class:`~fastv2c.spec.Geometry`) is the checkpoint config's (what an old config lacks,
    its data set's): the tracker segments with its cube, and each camera's estimator gets its cube, grid
    and margin with that frame's camera.
    """

    def __init__(self, model, config: dict, localizer=None, *, device="cpu", hand: str = "right",
                 smooth: bool = True, min_cutoff: float = 1.0, beta: float = 0.02, network: str = "auto",
                 cut_forearm: bool = True, network_threads: int | None = None, **estimator_options):
        if hand not in HANDS:
            raise ValueError(f"hand must be one of {HANDS}, got {hand!r}")
        self.model, self.config, self.localizer = model, dict(config), localizer
        self.device, self.hand = device, hand
        self.estimator_options = dict(estimator_options)
        if str(torch_device_type(device)) == "cpu":
            from fastv2c.runtime.cpu_engines import resolve
            engine = resolve(self.estimator_options.setdefault("network", network))
            self.estimator_options["network"] = engine
            self.estimator_options.setdefault("network_threads", _set_network_threads(network_threads, engine))
        # One geometry for the tracker and every camera's estimator (an old config's gaps: its data set's).
        self.geometry = geometry_of(self.config)
        self.cube_mm = self.geometry.cube_mm
        self.tracker = HandTracker(self.cube_mm)
        self.filter = OneEuroFilter(min_cutoff, beta) if smooth else None
        self._estimators: dict = {}
        names = list(config.get("joint_names") or _msra_names())
        self._wrist_axis = (names.index("wrist"), names.index("middle_mcp")) \
            if cut_forearm and "wrist" in names and "middle_mcp" in names else None
        self._last: tuple | None = None  # (raw joints, blob centre) of the previous frame, while tracking

    @classmethod
    def from_checkpoint(cls, path, *, localizer="auto", **kwargs) -> "LivePipeline":
        """Load a trained network (and its LocalizationNet, as :meth:`HandPoseEstimator.from_checkpoint` finds it)."""
        from fastv2c.runtime import pipeline
        model, config, loc = pipeline.load_trained(path, localizer)
        return cls(model, config, loc, **kwargs)

    def estimator(self, intr: Intrinsics):
        """The :class:`RealtimeEstimator` for camera ``intr`` (built on first use, then kept)."""
        est = self._estimators.get(intr)
        if est is None:
            from fastv2c.runtime.realtime import RealtimeEstimator
            config = {**self.config, **Geometry(intr, self.geometry.grid).to_config()}
            est = RealtimeEstimator(self.model, config, localizer=self.localizer, device=self.device,
                                    **self.estimator_options)
            self._estimators[intr] = est
        return est

    def network_in_use(self) -> dict:
        """``{"engine": ..., "precision": ...}`` of the network: the estimators' (one per camera seen),
        or before the first frame what ``network`` resolves to."""
        names = sorted({e.network for e in self._estimators.values()})
        precisions = sorted({e.precision for e in self._estimators.values()})
        if not names:
            if torch_device_type(self.device) != "cpu":
                return {"engine": "torch", "precision": "bfloat16"}
            from fastv2c.runtime.cpu_engines import resolve
            return {"engine": resolve(self.estimator_options.get("network", "torch")), "precision": None}
        return {"engine": ", ".join(names), "precision": ", ".join(precisions)}

    def reset(self) -> None:
        """Forget the track and the filter's state (a new scene, a new camera)."""
        self._last = None
        self.tracker.reset()
        if self.filter is not None:
            self.filter.reset()

    def _predict(self, crop: np.ndarray, box: np.ndarray, intr: Intrinsics, hand: str, timings: dict):
        """Joints of the segmented hand ``(crop, box)`` (the tracker's: the frame is segmented once)."""
        if hand == "left":
            crop, box = mirror_crop(crop, box, intr)
            intr = mirrored_intrinsics(intr)
        joints = self.estimator(intr).predict(None, timings=timings, segmented=(crop, box)).astype(np.float64)
        return mirror_joints(joints) if hand == "left" else joints

    def _cut_forearm(self, sighting, intr: Intrinsics) -> np.ndarray:
        """The tracker's segmented hand, its forearm cut at the previous frame's wrist while tracking."""
        crop = sighting.crop
        if self._wrist_axis is None or self._last is None or sighting.status != "tracking":
            return crop
        # Only while the hand is where it was: a wrist plane from another place would cut the hand.
        last_joints, last_centre = self._last
        if np.linalg.norm(sighting.centre - last_centre) >= CUT_MAX_MOVE_MM:
            return crop
        w, m = last_joints[self._wrist_axis[0]], last_joints[self._wrist_axis[1]]
        cut = cut_crop_at_wrist(crop, sighting.box[:2], intr, w, m - w)
        return cut if np.count_nonzero(cut) >= CUT_MIN_KEPT * np.count_nonzero(crop) else crop

    def process(self, frame: Frame) -> LiveResult:
        """One frame through the tracker, the network and the filter."""
        t0 = time.perf_counter()
        depth = frame.depth_mm()
        sighting = self.tracker.look(depth, frame.intrinsics)
        t1 = time.perf_counter()
        base = dict(index=frame.index, timestamp_s=frame.timestamp_s, confidence=sighting.confidence)
        if not sighting.found:
            self._last = None
            if self.filter is not None:
                self.filter.reset()
            return LiveResult(found=False, status=sighting.status,
                              timings={"track": (t1 - t0) * 1e3, "total": (time.perf_counter() - t0) * 1e3}, **base)
        timings: dict = {}
        crop = self._cut_forearm(sighting, frame.intrinsics)
        t_cut = time.perf_counter()
        hands = ("right", "left") if self.hand == "auto" else (self.hand,)
        best = None
        for hand in hands:
            stage: dict = {}
            joints = self._predict(crop, sighting.box, frame.intrinsics, hand, stage)
            fit = _fit_error(joints, depth, frame.intrinsics) if len(hands) > 1 else 0.0
            if best is None or fit < best[0]:
                best = (fit, hand, joints, stage)
            for k, v in stage.items():
                timings[k] = timings.get(k, 0.0) + v
        _, hand, raw, _ = best
        t2 = time.perf_counter()
        joints = self.filter(raw, frame.timestamp_s) if self.filter is not None else raw
        t3 = time.perf_counter()
        ref = (raw.min(axis=0) + raw.max(axis=0)) / 2
        self.tracker.update(ref)
        self._last = (raw, sighting.centre)
        timings.pop("total", None)
        timings.update(track=(t1 - t0) * 1e3, cut=(t_cut - t1) * 1e3, network_total=(t2 - t_cut) * 1e3,
                       filter=(t3 - t2) * 1e3, total=(t3 - t0) * 1e3)
        return LiveResult(found=True, status=sighting.status, joints=joints, raw_joints=raw, hand=hand, ref=ref,
                          timings=timings, **base)


def run_live(source, pipeline: LivePipeline, *, out_jsonl=None, view=None, max_frames: int | None = None,
             reconnect_tries: int = 5, on_result=None) -> dict:
    """Drive ``source`` through ``pipeline`` until it ends, ``max_frames`` frames, or Ctrl-C.

    ``out_jsonl``: a path; one JSON line per frame (:meth:`LiveResult.to_json`), flushed as it goes.
    ``view``: a :class:`fastv2c.live.view.LiveView` (window and/or video). A camera that drops out
    (:class:`fastv2c.live.sources.CameraLost`) is reconnected up to ``reconnect_tries`` times in a
    row, each logged as a "camera lost" line. Returns a summary (frames, found, per-stage medians).
    Files are closed (complete) however the loop ends; Ctrl-C ends it like the end of the stream
    (the summary's ``ended`` says ``"interrupted"``). The summary also names the network ``engine``
    and its ``precision`` and gives ``frames_per_s``: frames over the loop's wall time (reading the
    source included).
    """
    record = _LoopRecord(pipeline, out_jsonl, view, on_result)
    try:
        return record.summary(_drive(source, record, max_frames, reconnect_tries))
    except KeyboardInterrupt:  # Ctrl-C: a normal end of a live session, with every file complete
        return record.summary("interrupted")
    finally:
        record.close()
        source.close()


class _LoopRecord:
    """What :func:`run_live` keeps while it runs: counts, per-stage times, the JSON lines and the view."""

    def __init__(self, pipeline, out_jsonl, view, on_result):
        self.started = time.perf_counter()
        self.pipeline, self.view, self.on_result = pipeline, view, on_result
        self.frames = self.found = self.lost_in_a_row = 0
        self.stage_ms: dict = {}
        self.out = open(out_jsonl, "w", encoding="utf-8") if out_jsonl is not None else None

    def write(self, line: dict) -> None:
        """One JSON line, flushed, so a killed loop leaves every line before it whole."""
        if self.out is not None:
            self.out.write(json.dumps(line) + "\n")
            self.out.flush()

    def add(self, frame: Frame, result: LiveResult) -> None:
        """Count one frame's result, write its line, show it and hand it to ``on_result``."""
        self.frames += 1
        self.found += int(result.found)
        for k, v in result.timings.items():
            self.stage_ms.setdefault(k, []).append(v)
        self.write(result.to_json())
        if self.view is not None:
            self.view.show(frame, result)
        if self.on_result is not None:
            self.on_result(frame, result)

    def summary(self, ended: str) -> dict:
        return _loop_summary(self.frames, self.found, self.stage_ms, ended, time.perf_counter() - self.started,
                             self.pipeline)

    def close(self) -> None:
        if self.out is not None:
            self.out.close()
        if self.view is not None:
            self.view.close()


def _drive(source, record: _LoopRecord, max_frames: int | None, reconnect_tries: int) -> str:
    """The source's frames through the pipeline, reconnecting a lost camera; returns how the loop ended."""
    from fastv2c.live.sources import CameraLost

    while True:
        try:
            return _stream(source, record, max_frames)
        except CameraLost as exc:
            if not _reconnect(source, record, exc, reconnect_tries):
                return f"camera lost: {exc}"


def _stream(source, record: _LoopRecord, max_frames: int | None) -> str:
    """Frames until the stream ends or ``max_frames`` are done; a frame the pipeline cannot use is said
    in its line (``"error: ..."``) and the loop goes on."""
    for frame in source:
        record.lost_in_a_row = 0
        try:
            result = record.pipeline.process(frame)
        except ValueError as exc:
            record.pipeline.reset()
            result = LiveResult(frame.index, frame.timestamp_s, False, f"error: {exc}", 0.0)
        record.add(frame, result)
        if max_frames is not None and record.frames >= max_frames:
            return "max frames"
    return "end of stream"


def _reconnect(source, record: _LoopRecord, exc: Exception, tries: int) -> bool:
    """Log a lost camera and reconnect it; ``False`` when it was lost more than ``tries`` times in a row
    (or the source cannot reconnect)."""
    record.lost_in_a_row += 1
    record.pipeline.reset()
    record.write({"index": record.frames, "status": "camera lost", "found": False, "error": str(exc)})
    if record.lost_in_a_row > tries or not hasattr(source, "reconnect"):
        return False
    time.sleep(min(2.0, 0.2 * record.lost_in_a_row))
    source.reconnect()
    return True


def _loop_summary(frames: int, found: int, stage_ms: dict, ended: str, wall_s: float, pipeline) -> dict:
    return {"frames": frames, "found": found, "ended": ended, "wall_s": wall_s,
            "frames_per_s": frames / wall_s if wall_s > 0 else 0.0,
            **(pipeline.network_in_use() if hasattr(pipeline, "network_in_use") else {}),
            "median_ms": {k: float(np.median(v)) for k, v in stage_ms.items()},
            "p99_ms": {k: float(np.percentile(v, 99)) for k, v in stage_ms.items()}}


__all__ = ["LivePipeline", "LiveResult", "run_live", "HANDS"]
