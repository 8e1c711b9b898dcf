"""RealSense source: recordings written by record_bag (the SDK's software device and recorder) from
synthetic frames at a RealSense-like camera, played back through RealSenseSource(bag=...); the
conversion of SDK depth frames; the live path's CameraLost / reconnect with a stand-in pipeline."""

from __future__ import annotations

import re
from pathlib import Path
import sys
import time

import numpy as np
import pytest

from fastv2c.live.realsense import (CameraLost, RealSenseSource, frame_from_realsense, import_pyrealsense2,
                                    record_bag, recording_suffix)

try:  # the way the source imports it: with the packaged libusb-1.0 where the system has none
    rs = import_pyrealsense2()
except ImportError as exc:  # not installed, or installed without any libusb-1.0
    pytest.skip(f"pyrealsense2 (the 'realsense' extra) is not importable: {exc}", allow_module_level=True)
from fastv2c.live import sources
from fastv2c.live.source_spec import open_source
from fastv2c.live.sources import Frame, SyntheticSource
from fastv2c.spec import Intrinsics

#: A D4xx's depth mode at 848 x 480.
D4XX = Intrinsics(fx=421.3, fy=421.3, cx=424.0, cy=240.0, width=848, height=480)
SMALL = Intrinsics(fx=50.5, fy=51.25, cx=31.5, cy=24.25, width=64, height=48)


def f32(x: float) -> float:
    return float(np.float32(x))


@pytest.fixture(scope="module")
def suffix():
    return recording_suffix()


@pytest.fixture(scope="module", params=[1.0, 0.1], ids=["1mm", "0.1mm"])
def recording(request, tmp_path_factory, suffix):
    """(path, recorded frames) of 6 synthetic frames at the D4xx mode, in the given depth unit."""
    unit = request.param
    frames = list(SyntheticSource(D4XX, gestures=[0, 9], frames_per_gesture=3, depth_unit_mm=unit))
    path = tmp_path_factory.mktemp("rs") / f"synthetic{suffix}"
    assert record_bag(path, frames, fps=30) == len(frames)
    return path, frames


def test_recording_plays_back_what_was_recorded(recording):
    path, recorded = recording
    with RealSenseSource(bag=path) as source:
        played = list(source)
        assert str(path) in source.describe() and "848x480" in source.describe()
    assert len(played) == len(recorded)
    unit = recorded[0].depth_unit_mm
    for want, got in zip(recorded, played):
        assert isinstance(got, Frame) and got.truth is None
        assert got.depth.dtype == np.uint16 and np.array_equal(got.depth, want.depth)
        assert got.depth.any()
        assert got.depth_unit_mm == unit  # exactly 1.0 or 0.1, not the SDK's float32 scale
        c = got.intrinsics
        assert (c.width, c.height) == (848, 480)
        assert (c.fx, c.fy, c.cx, c.cy) == (f32(D4XX.fx), f32(D4XX.fy), f32(D4XX.cx), f32(D4XX.cy))
        assert got.timestamp_s == pytest.approx(want.timestamp_s, abs=1e-6)
    assert [f.index for f in played] == list(range(len(recorded)))
    times = [f.timestamp_s for f in played]
    assert all(b > a for a, b in zip(times, times[1:]))
    np.testing.assert_allclose(played[2].depth_mm(), recorded[2].depth_mm(), rtol=1e-6)


def test_each_iteration_plays_from_the_start_and_open_source_dispatches(recording):
    path, recorded = recording
    source = open_source(f"bag:{path}")
    assert isinstance(source, RealSenseSource)
    with source:
        first = [f.index for f in source]
        again = next(iter(source))
    assert first == list(range(len(recorded)))
    assert again.index == 0 and np.array_equal(again.depth, recorded[0].depth)


def test_depth_unit_change_mid_stream_shows_in_the_frames(tmp_path, suffix):
    units = [1.0, 1.0, 0.1, 0.1, 0.5]
    frames = [Frame(np.full((48, 64), 100 + i, np.uint16), u, SMALL, i / 30, i) for i, u in enumerate(units)]
    path = tmp_path / f"units{suffix}"
    record_bag(path, frames)
    played = []
    for frame in RealSenseSource(bag=path):  # a slow consumer: the playback waits, nothing is dropped
        played.append(frame)
        time.sleep(0.02)
    assert [f.depth_unit_mm for f in played] == units
    assert [int(f.depth[0, 0]) for f in played] == [100, 101, 102, 103, 104]
    assert played[0].intrinsics == Intrinsics(f32(50.5), f32(51.25), f32(31.5), f32(24.25), 64, 48)


@pytest.mark.parametrize("keep", [0.0, 0.05, 0.5, 0.95])
def test_truncated_recording_is_one_clear_error(recording, tmp_path, keep, suffix):
    path, _ = recording
    data = path.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ValueError, match=re.escape(str(cut))) as info:
        RealSenseSource(bag=cut)
    assert "truncated" in str(info.value)


def test_missing_or_misnamed_recording(tmp_path, suffix):
    missing = tmp_path / f"nope{suffix}"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        RealSenseSource(bag=missing)
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        open_source(f"bag:{missing}")
    other = tmp_path / "depth.txt"
    other.write_bytes(b"not a recording")
    with pytest.raises(ValueError, match=r"depth\.txt.*\.bag.*\.db3"):
        RealSenseSource(bag=other)
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"x" * 4096)
    with pytest.raises(ValueError, match=re.escape(str(garbage))):
        RealSenseSource(bag=garbage)


def _record_colour_only(path, n=3):
    device = rs.software_device()
    sensor = device.add_sensor("RGB Camera")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = 64, 48, 60.0, 60.0, 32.0, 24.0
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid, stream.fps = rs.stream.color, 0, 2, 30
    stream.width, stream.height, stream.bpp, stream.fmt, stream.intrinsics = 64, 48, 3, rs.format.rgb8, intr
    profile = sensor.add_video_stream(stream, True).as_video_stream_profile()
    recorder = rs.recorder(str(path), device)
    sensor.open(profile)
    sensor.start(lambda _f: None)
    for i in range(n):
        sw = rs.software_video_frame()
        sw.pixels = np.full((48, 64, 3), i, np.uint8)
        sw.stride, sw.bpp, sw.timestamp, sw.frame_number = 64 * 3, 3, i * 33.3, i
        sw.domain, sw.profile = rs.timestamp_domain.hardware_clock, profile
        sensor.on_video_frame(sw)
    sensor.stop()
    sensor.close()
    del recorder


def test_recording_without_depth_stream(tmp_path, suffix):
    path = tmp_path / f"colour{suffix}"
    _record_colour_only(path)
    with pytest.raises(ValueError, match=re.escape(str(path)) + r".*no depth stream.*color"):
        RealSenseSource(bag=path)


def test_record_bag_refuses_what_it_cannot_write(tmp_path, suffix):
    with pytest.raises(ValueError, match="no frames"):
        record_bag(tmp_path / f"empty{suffix}", [])
    a = Frame(np.zeros((48, 64), np.uint16), 1.0, SMALL, 0.0, 0)
    b = Frame(np.zeros((24, 32), np.uint16), 1.0, Intrinsics(25.0, 25.0, 16.0, 12.0, 32, 24), 0.033, 1)
    with pytest.raises(ValueError, match="one camera mode"):
        record_bag(tmp_path / f"two{suffix}", [a, b])
    with pytest.raises(ValueError, match="fps"):
        record_bag(tmp_path / f"fps{suffix}", [a], fps=0)
    if suffix == ".db3":  # this SDK records ROS2 files only: a .bag name is refused, naming the file
        bag = tmp_path / "old.bag"
        with pytest.raises(ValueError, match=re.escape(str(bag)) + r".*\.db3"):
            record_bag(bag, [a])


# -- the conversion, on the SDK's own frames ------------------------------------------------------

class SoftwareCamera:
    """A software device's depth sensor whose frames come back out of a frame queue: real SDK
    depth frames, with the intrinsics and depth units they were made with."""

    def __init__(self, intrinsics: Intrinsics, fps: int = 30):
        self.device = rs.software_device()
        self.sensor = self.device.add_sensor("Stereo Module")
        intr = rs.intrinsics()
        intr.width, intr.height = intrinsics.width, intrinsics.height
        intr.fx, intr.fy, intr.ppx, intr.ppy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid, stream.fps = rs.stream.depth, 0, 1, fps
        stream.width, stream.height, stream.bpp, stream.fmt = intrinsics.width, intrinsics.height, 2, rs.format.z16
        stream.intrinsics = intr
        self.profile = self.sensor.add_video_stream(stream, True).as_video_stream_profile()
        self.sensor.add_read_only_option(rs.option.depth_units, 0.001)
        self.queue = rs.frame_queue(64, keep_frames=True)
        self.sensor.open(self.profile)
        self.sensor.start(self.queue)
        self.width = intrinsics.width

    def frame(self, depth: np.ndarray, number: int, timestamp_ms: float, units_m: float = 0.001):
        sw = rs.software_video_frame()
        sw.pixels = np.ascontiguousarray(depth, np.uint16)
        sw.stride, sw.bpp, sw.timestamp, sw.frame_number = 2 * self.width, 2, timestamp_ms, number
        sw.domain, sw.profile, sw.depth_units = rs.timestamp_domain.hardware_clock, self.profile, units_m
        self.sensor.on_video_frame(sw)
        return self.queue.wait_for_frame(2000).as_depth_frame()

    def close(self):
        self.sensor.stop()
        self.sensor.close()


@pytest.fixture
def camera():
    cam = SoftwareCamera(SMALL)
    yield cam
    cam.close()


def test_frame_from_realsense(camera):
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 65535, (48, 64), dtype=np.uint16)
    sdk = camera.frame(depth, 7, 1234.5)
    frame = frame_from_realsense(sdk, sdk.get_units(), 3)
    assert np.array_equal(frame.depth, depth) and frame.depth.flags.owndata
    assert frame.depth_unit_mm == 1.0 and frame.index == 3 and frame.timestamp_s == pytest.approx(1.2345)
    assert frame.intrinsics == Intrinsics(f32(50.5), f32(51.25), f32(31.5), f32(24.25), 64, 48)
    assert frame_from_realsense(sdk, 0.0001, 0).depth_unit_mm == 0.1
    assert frame_from_realsense(sdk, 0.00025, 0).depth_unit_mm == 0.25
    with pytest.raises(ValueError, match="depth scale"):
        frame_from_realsense(sdk, 0.0, 0)


def test_missing_pyrealsense2_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(ImportError, match=re.escape("pip install 'fastv2c[realsense]'")):
        import_pyrealsense2()
    with pytest.raises(ImportError, match="fastv2c\\[realsense\\]"):
        open_source("realsense")


# -- the live path, with a stand-in pipeline ------------------------------------------------------

class _Stub:
    def __init__(self, **methods):
        for name, value in methods.items():
            setattr(self, name, value if callable(value) else (lambda v=value: v))


class FakePipeline:
    """Starts like ``rs.pipeline`` (a profile with a 64x48 depth stream and a depth scale), then
    hands out the script's frames; a script entry that is an exception is raised instead."""

    def __init__(self, script, fail_start=False):
        self.script, self.fail_start, self.started, self.stopped = script, fail_start, 0, 0

    def start(self, config):
        if self.fail_start:
            raise RuntimeError("No device connected")
        self.started += 1
        video = _Stub(width=64, height=48, fps=30)
        stream = _Stub(as_video_stream_profile=video)
        sensor = _Stub(get_depth_scale=0.001)
        device = _Stub(first_depth_sensor=sensor)
        return _Stub(get_stream=lambda _kind: stream, get_device=device)

    def wait_for_frames(self, timeout_ms):
        item = self.script.pop(0)
        if isinstance(item, Exception):
            raise item
        return _Stub(get_depth_frame=item)

    def stop(self):
        self.stopped += 1


def test_live_camera_lost_then_reconnected(camera):
    frames = [camera.frame(np.full((48, 64), v, np.uint16), v, 33.3 * v) for v in range(4)]
    pipelines = [FakePipeline([frames[0], frames[1], RuntimeError("Frame didn't arrive within 5000")]),
                 FakePipeline(fail_start=True, script=[]),
                 FakePipeline([frames[2], frames[3], RuntimeError("No device connected")])]
    made = iter(pipelines)
    source = RealSenseSource(serial="123", pipeline_factory=lambda: next(made))
    assert "realsense:123" in source.describe() and "64x48 @ 30 fps" in source.describe()
    got = []
    with pytest.raises(CameraLost, match="didn't arrive"):
        for frame in source:
            got.append(frame)
    assert [int(f.depth[0, 0]) for f in got] == [0, 1] and pipelines[0].stopped == 1
    with pytest.raises(CameraLost, match="reconnect"):  # stopped until reconnect()
        next(iter(source))
    assert source.reconnect() is False  # the camera is still away: no exception, the reason kept
    with pytest.raises(CameraLost, match="could not start RealSense camera 123.*No device connected"):
        next(iter(source))
    assert source.reconnect() is True
    with pytest.raises(CameraLost):
        for frame in source:
            got.append(frame)
    assert [f.index for f in got] == [0, 1, 2, 3]  # the index runs on across reconnects
    assert [int(f.depth[0, 0]) for f in got] == [0, 1, 2, 3]
    assert all(f.depth_unit_mm == 1.0 and f.intrinsics.width == 64 for f in got)
    assert issubclass(CameraLost, sources.CameraLost) and issubclass(CameraLost, RuntimeError)
    source.close()
    source.close()


def test_live_camera_absent_at_start():
    with pytest.raises(CameraLost, match="could not start a RealSense camera.*No device connected"):
        RealSenseSource(pipeline_factory=lambda: FakePipeline([], fail_start=True))
    with pytest.raises(ValueError, match="positive"):
        RealSenseSource(width=0, pipeline_factory=lambda: FakePipeline([]))


def test_recorded_stream_through_the_live_pipeline_matches_the_renderer(recording):
    """The joints of a recording played back through the live camera's code path, against the truth."""
    import fastv2c
    from fastv2c.live.loop import LivePipeline

    path, recorded = recording
    pipe = LivePipeline.from_checkpoint(Path(fastv2c.__file__).parent / "weights" / "model.safetensors",
                                        device="cpu", smooth=False, network="torch")
    with RealSenseSource(bag=path) as source:
        results = [pipe.process(frame) for frame in source]
    assert all(r.found for r in results)
    pred = np.stack([r.raw_joints for r in results])
    truth = np.stack([f.truth for f in recorded])
    error = np.linalg.norm(pred - truth, axis=2).mean()
    baseline = np.linalg.norm(truth - truth.mean(axis=1, keepdims=True), axis=2).mean()
    assert error < 0.5 * baseline, (error, baseline)
