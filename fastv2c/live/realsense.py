"""Intel RealSense depth: a live camera or a recording, through the optional ``pyrealsense2``.

:class:`RealSenseSource` is the :class:`~fastv2c.live.sources.FrameSource` of ``--source
realsense[:SERIAL]`` (a live camera's depth stream) and ``--source bag:FILE`` (a recording, played
as fast as it is read, once). Both paths turn each ``pyrealsense2`` depth frame into a
:class:`~fastv2c.live.sources.Frame` with the one function :func:`frame_from_realsense`: the
intrinsics come from the frame's own stream profile and the depth unit from the frame (the depth
sensor's depth scale, metres per unit), so a resolution or depth-unit change mid-stream simply
shows up in the frames.

Recordings: the SDK of ``pyrealsense2`` 2.59 records ROS2 ``.db3`` files (SQLite) and refuses any
other name; older SDKs and the RealSense Viewer wrote ROS1 ``.bag`` files, which 2.59 still opens
with its ROS1 reader (untested here: 2.59 cannot write one). ``bag:FILE`` takes either. A recording
plays through the playback device's depth sensor (see below), the live camera through
``rs.pipeline``. :func:`record_bag` writes frames (a :class:`SyntheticSource`'s, say)
into a recording through the SDK's software device and recorder; :func:`recording_suffix` tells
which file name the installed SDK records to.

A live camera that stops delivering (a ``wait_for_frames`` timeout, an unplugged cable) raises
:class:`CameraLost` (a :class:`fastv2c.live.sources.CameraLost`) from the iteration;
:func:`fastv2c.live.loop.run_live` handles it; a loop of one's own catches it, calls
:meth:`RealSenseSource.reconnect` (False while the camera is still away: iterating then raises
:class:`CameraLost` again, with the reason) and iterates again::

    with RealSenseSource() as cam:
        while True:
            try:
                for frame in cam:
                    ...
                break
            except CameraLost as exc:
                log(exc)
                time.sleep(1.0)
                cam.reconnect()
"""

from __future__ import annotations

import functools
import itertools
import queue
import tempfile
import threading
import time
from decimal import Decimal
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from fastv2c.live import sources
from fastv2c.live.sources import Frame, FrameSource
from fastv2c.spec import Intrinsics

#: The live camera's default depth mode (a D4xx's best depth resolution at 30 fps).
DEFAULT_WIDTH, DEFAULT_HEIGHT, DEFAULT_FPS = 848, 480, 30

#: How long a live ``wait_for_frames`` waits before the camera counts as lost (ms).
DEFAULT_TIMEOUT_MS = 5000

#: How long playback may stay silent before a recording counts as stalled (s).
_PLAYBACK_STALL_S = 30.0

#: File names a recording may have (ROS1 ``.bag`` of SDKs before 2.59, ROS2 ``.db3`` from 2.59).
RECORDING_SUFFIXES = (".bag", ".db3")


class CameraLost(sources.CameraLost):
    """A live RealSense camera could not be started, stopped delivering frames (a
    ``wait_for_frames`` timeout) or disappeared. The source is stopped: call
    :meth:`RealSenseSource.reconnect`, then iterate again. A RuntimeError, and a
    :class:`fastv2c.live.sources.CameraLost`, which :func:`fastv2c.live.loop.run_live` catches
    (it reconnects and goes on)."""


def _preload_packaged_libusb() -> bool:
    """Load the libusb-1.0 that the ``libusb-package`` wheel ships, under its soname, so that
    pyrealsense2 finds it on a Linux without the system library; False when that package is absent."""
    import ctypes

    try:
        import libusb_package
    except ImportError:
        return False
    path = libusb_package.get_library_path()
    if path is None:
        return False
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    return True


def import_pyrealsense2():
    """The ``pyrealsense2`` module, or ImportError with the install hint."""
    try:
        import pyrealsense2 as rs
    except ModuleNotFoundError:
        raise ImportError("RealSense cameras and recordings need pyrealsense2: pip install 'fastv2c[realsense]' "
                          "(or pip install pyrealsense2)") from None
    except ImportError as exc:  # installed, but a shared library is missing (libusb-1.0 on a bare Linux)
        if "libusb" in str(exc) and _preload_packaged_libusb():
            import pyrealsense2 as rs
            return rs
        raise ImportError(f"pyrealsense2 is installed but cannot be imported ({exc}); pip install 'fastv2c[realsense]' "
                          "(its libusb-package ships the library), or on Debian or Ubuntu apt-get install "
                          "libusb-1.0-0") from exc
    return rs


def _unit_mm(depth_scale_m: float) -> float:
    """mm per unit of a depth scale in metres per unit, read back to the decimal that was set: the SDK
    keeps the scale as float32 (0.001 is 0.0010000000475), the shortest float32 repr is 0.001, so
    the unit is exactly 1.0 mm (and 0.0001 m exactly 0.1 mm)."""
    scale = float(depth_scale_m)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"the depth scale must be a positive number of metres per unit, got {depth_scale_m!r}")
    text = np.format_float_positional(np.float32(scale), unique=True, trim="-")
    return float(Decimal(text) * 1000)


def frame_from_realsense(depth_frame, depth_scale_m: float, index: int, *, truth=None) -> Frame:
    """One ``pyrealsense2`` depth frame as a :class:`Frame` (a copy: the SDK reuses its buffers).

    ``depth_scale_m``: metres per depth unit (the depth sensor's depth scale or the frame's
    ``get_units()``); the intrinsics (fx, fy, ppx, ppy, width, height) come from the frame's stream
    profile, the timestamp from the frame (ms -> s); ``index`` is the source's running count. The
    live camera and the recordings both go through here.
    """
    rs = import_pyrealsense2()
    profile = depth_frame.get_profile()
    if profile.format() != rs.format.z16:
        raise ValueError(f"expected a z16 depth frame, got {profile.stream_type()} in {profile.format()}")
    ci = profile.as_video_stream_profile().get_intrinsics()
    intrinsics = Intrinsics(fx=float(ci.fx), fy=float(ci.fy), cx=float(ci.ppx), cy=float(ci.ppy),
                            width=int(ci.width), height=int(ci.height))
    data = np.asanyarray(depth_frame.get_data())
    if data.dtype != np.uint16 or data.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"a depth frame of {data.dtype} {data.shape} does not match its profile's "
                         f"{intrinsics.width} x {intrinsics.height} z16")
    return Frame(np.array(data, dtype=np.uint16, copy=True), _unit_mm(depth_scale_m), intrinsics,
                 float(depth_frame.get_timestamp()) / 1000.0, int(index), truth=truth)


def _frame_scale_m(depth_frame, fallback_m: float) -> float:
    """The frame's own depth units (metres per unit), else the sensor's depth scale."""
    try:
        units = float(depth_frame.get_units())
    except RuntimeError:
        return fallback_m
    return units if np.isfinite(units) and units > 0 else fallback_m


class RealSenseSource(FrameSource):
    """Depth frames of a live RealSense camera (``serial``: which one; None: the first found) or
    of a recording (``bag``: a ``.bag`` or ``.db3`` file, played once, as fast as it is read).

    Live: the depth stream at ``width`` x ``height`` and ``fps`` (z16) starts here; a camera that
    cannot be started raises :class:`CameraLost`, and so does the iteration when frames stop
    (``timeout_ms``) or the device disappears; then :meth:`reconnect` (False while the camera is
    still away) and iterate again.
    Recording: a missing file raises FileNotFoundError, an unreadable or truncated one or one
    without a depth stream ValueError, each naming the file; each iteration plays it from the start.
    ``pipeline_factory``: makes the ``pyrealsense2.pipeline`` (tests pass a stand-in).
    """

    def __init__(self, serial: str | None = None, *, bag=None, width: int = DEFAULT_WIDTH,
                 height: int = DEFAULT_HEIGHT, fps: int = DEFAULT_FPS, timeout_ms: int = DEFAULT_TIMEOUT_MS,
                 pipeline_factory: Callable | None = None):
        if serial is not None and bag is not None:
            raise ValueError("RealSenseSource takes a camera serial or a recording, not both")
        self._rs = import_pyrealsense2()
        self._factory = pipeline_factory or self._rs.pipeline
        self.serial = None if serial is None else str(serial)
        self.bag = None if bag is None else Path(bag)
        self.width, self.height, self.fps = int(width), int(height), int(fps)
        self.timeout_ms = int(timeout_ms)
        if min(self.width, self.height, self.fps, self.timeout_ms) <= 0:
            raise ValueError(f"width, height, fps and timeout_ms must be positive, got {width}, {height}, {fps}, "
                             f"{timeout_ms}")
        self._pipeline = None
        self._start_error = ""
        self._depth_scale_m = 0.001
        self._index = 0
        self._stream = ""
        if self.bag is not None:
            self._check_recording()
        else:
            self._start_live()

    # -- shared --------------------------------------------------------------------------------
    def describe(self) -> str:
        if self.bag is not None:
            return f"bag:{self.bag} ({self._stream})"
        return f"realsense{':' + self.serial if self.serial else ''} ({self._stream})"

    def _stop(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError:  # already stopped, or the device is gone
                pass

    def close(self) -> None:
        self._stop()

    def __iter__(self) -> Iterator[Frame]:
        return self._iter_recording() if self.bag is not None else self._iter_live()

    def _note_stream(self, profile) -> None:
        """Remember the depth stream's mode and the depth sensor's scale from a started pipeline."""
        rs = self._rs
        depth = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        self._depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._stream = (f"{depth.width()}x{depth.height()} @ {depth.fps()} fps, "
                        f"{_unit_mm(self._depth_scale_m):g} mm per unit")

    # -- live camera ---------------------------------------------------------------------------
    def _start_live(self) -> None:
        rs = self._rs
        config = rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        pipeline = self._factory()
        which = f"RealSense camera {self.serial}" if self.serial else "a RealSense camera"
        try:
            profile = pipeline.start(config)
            self._note_stream(profile)
        except RuntimeError as exc:
            try:
                pipeline.stop()
            except RuntimeError:
                pass
            raise CameraLost(f"could not start {which} with depth {self.width}x{self.height} @ {self.fps} fps: "
                             f"{exc}") from exc
        self._pipeline = pipeline

    def reconnect(self) -> bool:
        """Start the live camera's pipeline again (after :class:`CameraLost`, or after :meth:`close`).

        True when it streams again; False while the camera is still not there (it does not raise,
        so a loop that reconnects inside its ``except CameraLost`` goes on: its next iteration raises
        :class:`CameraLost` with the reason, and it can try again). The frame index runs on.
        """
        if self.bag is not None:
            raise RuntimeError(f"reconnect() is for live cameras; {self.bag} plays from the start on each iteration")
        self._stop()
        try:
            self._start_live()
        except CameraLost as exc:
            self._start_error = str(exc)
            return False
        self._start_error = ""
        return True

    def _iter_live(self) -> Iterator[Frame]:
        if self._pipeline is None:
            why = f" ({self._start_error})" if self._start_error else ""
            raise CameraLost(f"{self.describe()} is not streaming{why}: call reconnect()")
        while self._pipeline is not None:
            pipeline = self._pipeline
            try:
                frames = pipeline.wait_for_frames(self.timeout_ms)
                depth = frames.get_depth_frame()
            except RuntimeError as exc:
                self._stop()
                raise CameraLost(f"{self.describe()} lost: {exc} (call reconnect())") from exc
            if not depth:
                continue
            frame = frame_from_realsense(depth, _frame_scale_m(depth, self._depth_scale_m), self._index)
            self._index += 1
            yield frame

    # -- recordings ----------------------------------------------------------------------------
    # Played through the playback device's depth sensor, not rs.pipeline: a pipeline's playback can
    # only be made non-real-time after it has started, and the frames it plays in that moment are
    # dropped (seen here: 5 recorded, 3 played). The sensor's callback hands each frame over through a
    # bounded queue and waits while it is full, so a slow consumer slows the (non-real-time) playback.
    def _load_recording(self):
        """``(context, playback device, depth sensor, depth profile)``; errors name the file."""
        rs, path = self._rs, self.bag
        context = rs.context()
        try:
            device = context.load_device(str(path))
        except RuntimeError as exc:
            raise ValueError(f"{path}: not a readable RealSense recording (truncated, or not a .bag/.db3 "
                             f"file): {exc}") from None
        try:
            found, streams = None, set()
            for sensor in device.query_sensors():
                for profile in sensor.get_stream_profiles():
                    streams.add(str(profile.stream_type()).rpartition(".")[2])
                    if found is None and profile.stream_type() == rs.stream.depth and profile.format() == rs.format.z16:
                        found = sensor, profile
            if found is None:
                raise ValueError(f"{path}: the recording has no depth stream (its streams: "
                                 f"{', '.join(sorted(streams)) or 'none'})")
            sensor, profile = found
            try:
                scale = float(sensor.as_depth_sensor().get_depth_scale())
            except RuntimeError:  # a depth stream without the depth-units option: the SDK's default
                scale = 0.001
            self._depth_scale_m = scale if np.isfinite(scale) and scale > 0 else 0.001
            video = profile.as_video_stream_profile()
            self._stream = (f"{video.width()}x{video.height()} @ {video.fps()} fps, "
                            f"{_unit_mm(self._depth_scale_m):g} mm per unit")
            playback = device.as_playback()
            playback.set_real_time(False)
        except BaseException:
            self._unload(context)
            raise
        return context, playback, sensor, profile

    def _unload(self, context) -> None:
        try:
            context.unload_device(str(self.bag))
        except RuntimeError:
            pass

    def _check_recording(self) -> None:
        path = self.bag
        if not path.exists():
            raise FileNotFoundError(f"RealSense recording {path} does not exist")
        if not path.is_file():
            raise ValueError(f"RealSense recording {path} is not a file")
        if path.suffix.lower() not in RECORDING_SUFFIXES:
            raise ValueError(f"{path}: a RealSense recording is a .bag (ROS1) or .db3 (ROS2) file")
        context = self._load_recording()[0]
        self._unload(context)

    def _iter_recording(self) -> Iterator[Frame]:
        context, playback, sensor, profile = self._load_recording()
        handover = _Handover(self._rs, self._depth_scale_m)
        playback.set_status_changed_callback(handover.on_status)
        started = False
        try:
            try:
                sensor.open(profile)
                sensor.start(handover.on_frame)
                started = True
            except RuntimeError as exc:
                raise ValueError(f"{self.bag}: cannot play the depth stream: {exc}") from None
            yield from handover.frames(self.bag)
        finally:
            handover.quit.set()
            if started:
                for step in (sensor.stop, sensor.close):
                    try:
                        step()
                    except RuntimeError:
                        pass
            self._unload(context)


class _Handover:
    """Frames from the SDK's playback thread to the consumer, through a bounded queue: the SDK's
    callback waits while it is full, so a slow consumer slows the (non-real-time) playback."""

    def __init__(self, rs, depth_scale_m: float):
        self._rs, self._depth_scale_m = rs, depth_scale_m
        self.queue: queue.Queue = queue.Queue(maxsize=4)
        self.quit, self.ended = threading.Event(), threading.Event()
        self.count = 0

    def on_status(self, status) -> None:
        if status == self._rs.playback_status.stopped:
            self.ended.set()

    def on_frame(self, sdk_frame) -> None:  # the SDK's thread; it waits here while the queue is full
        try:
            depth = sdk_frame.as_depth_frame()
            item = frame_from_realsense(depth, _frame_scale_m(depth, self._depth_scale_m), self.count)
            self.count += 1
        except Exception as exc:  # handed to the consumer, who raises it
            item = exc
        while not self.quit.is_set():
            try:
                self.queue.put(item, timeout=0.1)
                return
            except queue.Full:
                pass

    def frames(self, path: Path) -> Iterator[Frame]:
        """The handed-over frames until playback ends; ValueError naming ``path`` for a frame that
        could not be read or a playback silent for :data:`_PLAYBACK_STALL_S`."""
        quiet_since = time.monotonic()
        while True:
            try:
                item = self.queue.get(timeout=0.1)
            except queue.Empty:
                if self.ended.is_set():  # playback done: take what its last callbacks still hand over
                    try:
                        item = self.queue.get(timeout=0.2)
                    except queue.Empty:
                        return
                elif time.monotonic() - quiet_since > _PLAYBACK_STALL_S:
                    raise ValueError(f"{path}: playback stalled after {self.count} frames") from None
                else:
                    continue
            quiet_since = time.monotonic()
            if isinstance(item, Exception):
                raise ValueError(f"{path}: frame {self.count}: {item}") from item
            yield item


# -- recording -----------------------------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def recording_suffix() -> str:
    """``".db3"`` when the installed SDK records ROS2 files only (2.59 on), else ``".bag"``."""
    rs = import_pyrealsense2()
    with tempfile.TemporaryDirectory() as tmp:
        device = rs.software_device()
        try:
            recorder = rs.recorder(str(Path(tmp) / "probe.bag"), device)
        except RuntimeError as exc:
            if ".db3" in str(exc):
                return ".db3"
            raise
        del recorder, device
    return ".bag"


def _software_depth_sensor(rs, c: Intrinsics, fps: int, depth_unit_mm: float):
    """``(device, sensor, profile)``: a software camera with one z16 depth stream at ``c`` and ``fps``."""
    device = rs.software_device()
    device.register_info(rs.camera_info.name, "fastv2c software camera")
    sensor = device.add_sensor("Stereo Module")
    intr = rs.intrinsics()
    intr.width, intr.height = c.width, c.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = c.fx, c.fy, c.cx, c.cy
    intr.model = rs.distortion.none
    intr.coeffs = [0.0] * 5
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = rs.stream.depth, 0, 1
    stream.width, stream.height, stream.fps = c.width, c.height, fps
    stream.bpp, stream.fmt, stream.intrinsics = 2, rs.format.z16, intr
    profile = sensor.add_video_stream(stream, True).as_video_stream_profile()
    sensor.add_read_only_option(rs.option.depth_units, depth_unit_mm / 1000.0)
    return device, sensor, profile


def _software_frame(rs, f: Frame, profile):
    """Frame ``f`` as the software sensor's video frame (its depth unit, timestamp and index)."""
    sw = rs.software_video_frame()
    sw.pixels = np.ascontiguousarray(f.depth, dtype=np.uint16)  # the SDK copies it
    sw.stride, sw.bpp = 2 * f.intrinsics.width, 2
    sw.timestamp = float(f.timestamp_s) * 1000.0
    sw.domain = rs.timestamp_domain.hardware_clock
    sw.frame_number = int(f.index)
    sw.depth_units = float(f.depth_unit_mm) / 1000.0
    sw.profile = profile
    return sw


def record_bag(path, frames: Iterable[Frame], fps: int = 30) -> int:
    """Write ``frames`` (one camera: their intrinsics must all agree) into a RealSense recording at
    ``path`` through the SDK's software device and recorder: a z16 depth stream at ``fps``, with
    each frame's depth unit, timestamp and index. Returns the number of frames written.

    The path's suffix must be the one the installed SDK records (:func:`recording_suffix`: ``.db3``
    for ``pyrealsense2`` >= 2.59); ValueError naming the file otherwise, or when there are no
    frames or their intrinsics change. The file is complete when this returns.
    """
    rs = import_pyrealsense2()
    path = Path(path)
    fps = int(fps)
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError(f"{path}: no frames to record")
    c = first.intrinsics
    device, sensor, profile = _software_depth_sensor(rs, c, fps, first.depth_unit_mm)
    try:
        recorder = rs.recorder(str(path), device)
    except RuntimeError as exc:
        hint = f" (this pyrealsense2 records {recording_suffix()} files)" if "extension" in str(exc) else ""
        raise ValueError(f"{path}: cannot record here: {exc}{hint}") from None

    count = 0
    sensor.open(profile)
    sensor.start(lambda _frame: None)
    try:
        for f in itertools.chain([first], frames):
            if f.intrinsics != c:
                raise ValueError(f"{path}: frame {f.index} has intrinsics {f.intrinsics}, the recording's are "
                                 f"{c}: one recording holds one camera mode")
            sensor.on_video_frame(_software_frame(rs, f, profile))
            count += 1
    finally:
        sensor.stop()
        sensor.close()
        del recorder  # the recorder finishes the file when it goes
    return count



__all__ = ["CameraLost", "RealSenseSource", "frame_from_realsense", "record_bag", "recording_suffix",
           "import_pyrealsense2", "RECORDING_SUFFIXES"]
