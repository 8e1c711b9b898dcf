"""The live pipeline without hardware: frame sources, the tracker, the One Euro filter, handedness,
the loop's robustness, and accuracy against the renderer's ground truth at several cameras.

The pipelines here run the network in torch; ONNX Runtime, OpenVINO and the OpenCV view run in child
processes, so their thread pools and libraries never share the test process with torch's.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import fastv2c
from fastv2c.datasets.depth_png import write_depth_png
from fastv2c.live.loop import LivePipeline, LiveResult, run_live
from fastv2c.live.source_spec import open_source
from fastv2c.live.sources import (CameraLost, Frame, FrameSource, PngFolderSource, SyntheticSource, read_intrinsics_file,
                                  write_intrinsics_file)
from fastv2c.live.tracking import HandTracker, OneEuroFilter, mirror_frame, mirror_joints
from fastv2c.spec import MSRA_INTRINSICS, Intrinsics

WEIGHTS = Path(fastv2c.__file__).parent / "weights" / "model.safetensors"
REALSENSE_LIKE = Intrinsics(fx=421.0, fy=421.0, cx=424.0, cy=240.0, width=848, height=480)
VGA = Intrinsics(fx=475.0, fy=475.0, cx=320.0, cy=240.0, width=640, height=480)


@pytest.fixture(scope="module")
def pipeline_parts():
    from fastv2c.runtime import pipeline
    return pipeline.load_trained(WEIGHTS, "auto")


def new_pipeline(parts, **kw):
    model, config, loc = parts
    kw.setdefault("network", "torch")
    return LivePipeline(model, config, loc, device="cpu", **kw)


def frames_of(intr, n=6, gestures=(0, 7), **kw):
    return list(SyntheticSource(intr, gestures=gestures, frames_per_gesture=n, **kw))


# --- sources ---------------------------------------------------------------------------------------

def test_frames_check_what_they_carry():
    with pytest.raises(ValueError, match="uint16"):
        Frame(np.zeros((240, 320), np.float32), 1.0, MSRA_INTRINSICS, 0.0, 0)
    with pytest.raises(ValueError, match="640 x 480 but its intrinsics say 320 x 240"):
        Frame(np.zeros((480, 640), np.uint16), 1.0, MSRA_INTRINSICS, 0.0, 0)
    f = Frame(np.full((240, 320), 5000, np.uint16), 0.1, MSRA_INTRINSICS, 0.0, 0)
    assert f.depth_mm().dtype == np.float32 and float(f.depth_mm()[0, 0]) == pytest.approx(500.0)


def test_synthetic_source_renders_any_camera_with_truth():
    for intr in (MSRA_INTRINSICS, REALSENSE_LIKE):
        frames = frames_of(intr, n=2, gestures=(0,))
        assert [f.index for f in frames] == [0, 1] and frames[0].depth.shape == (intr.height, intr.width)
        f = frames[0]
        uv = f.truth[:, :2] / f.truth[:, 2:] * [intr.fx, -intr.fy] + [intr.cx, intr.cy]
        assert np.all((uv > 0) & (uv < [intr.width, intr.height]))  # the hand is in view
    tenth = frames_of(MSRA_INTRINSICS, n=1, gestures=(0,), depth_unit_mm=0.1)[0]
    mm = frames_of(MSRA_INTRINSICS, n=1, gestures=(0,))[0]
    assert np.abs(tenth.depth_mm() - mm.depth_mm().astype(np.float32)).max() <= 0.5


def test_png_folder_source_round_trip(tmp_path):
    frames = frames_of(VGA, n=2, gestures=(0,))
    for f in frames:
        write_depth_png(tmp_path / f"{f.index:06d}.png", f.depth, "gray16")
    write_intrinsics_file(tmp_path / "intrinsics.json", VGA, 1.0)
    assert read_intrinsics_file(tmp_path / "intrinsics.json") == (VGA, 1.0)
    src = open_source(f"pngs:{tmp_path}", fps=15.0)
    got = list(src)
    assert [g.timestamp_s for g in got] == [0.0, 1 / 15]
    assert all(np.array_equal(a.depth, b.depth) and a.intrinsics == VGA for a, b in zip(got, frames))
    (tmp_path / "intrinsics.json").write_text('{"fx": 1}')
    with pytest.raises(ValueError, match="missing fy, cx, cy, width, height"):
        PngFolderSource(tmp_path)
    with pytest.raises(ValueError, match="unknown frame source 'kinect'"):
        open_source("kinect")


# --- the One Euro filter ---------------------------------------------------------------------------

def test_one_euro_smooths_noise_at_rest_without_lag_in_motion():
    rng = np.random.default_rng(0)
    t = np.arange(300) / 30.0
    f = OneEuroFilter(min_cutoff=1.0, beta=0.02)
    still = np.array([f(np.array([100.0 + rng.normal(0, 2.0)]), ti)[0] for ti in t])
    assert np.std(still[30:]) < 2.0 / 2  # noise (sd 2 mm) at least halved at rest
    assert abs(np.mean(still[30:]) - 100.0) < 0.5                        # and no bias
    f.reset()
    ramp = 500.0 * t                                                     # 500 mm/s
    out = np.array([f(np.array([x]), ti)[0] for x, ti in zip(ramp, t)])
    slow = OneEuroFilter(min_cutoff=1.0, beta=0.0)
    out_slow = np.array([slow(np.array([x]), ti)[0] for x, ti in zip(ramp, t)])
    assert np.mean(ramp[60:] - out[60:]) < 0.3 * np.mean(ramp[60:] - out_slow[60:])  # beta cuts the lag
    assert f(np.array([1.0]), t[-1])[0] == out[-1]  # a repeated timestamp holds the output
    with pytest.raises(ValueError, match="min_cutoff"):
        OneEuroFilter(min_cutoff=0)


# --- tracking and handedness -----------------------------------------------------------------------

def test_tracker_finds_follows_loses_and_finds_again():
    frames = frames_of(MSRA_INTRINSICS, n=3, gestures=(0,))
    tracker = HandTracker(200.0)
    first = tracker.look(frames[0].depth_mm(), MSRA_INTRINSICS)
    assert first.found and first.status == "found" and first.confidence > 0.5
    tracker.update(first.centre)
    second = tracker.look(frames[1].depth_mm(), MSRA_INTRINSICS)
    assert second.found and second.status == "tracking"
    # something nearer to the camera outside the search box does not steal the track
    cluttered = frames[2].depth_mm().copy()
    cluttered[200:236, 280:316] = 150 + 40
    tracker.update(second.centre)
    third = tracker.look(cluttered, MSRA_INTRINSICS)
    assert third.found and third.status == "tracking"
    assert np.linalg.norm(third.centre - second.centre) < 60
    empty = np.zeros_like(cluttered)
    assert tracker.look(empty, MSRA_INTRINSICS).status == "no depth" and tracker.last_ref is None
    again = tracker.look(frames[0].depth_mm(), MSRA_INTRINSICS)
    assert again.found and again.status == "found"
    far = np.zeros_like(cluttered)
    far[100:140, 100:140] = 2000
    assert tracker.look(far, MSRA_INTRINSICS).status == "too far"
    near = np.zeros_like(cluttered)
    near[100:200, 100:200] = 100
    assert tracker.look(near, MSRA_INTRINSICS).status == "too near"
    speck = np.zeros_like(cluttered)
    speck[100:103, 100:103] = 400
    assert tracker.look(speck, MSRA_INTRINSICS).status == "no hand"


def test_mirroring_is_exact():
    f = frames_of(VGA, n=1, gestures=(0,))[0]
    image, intr = mirror_frame(f.depth, VGA)
    back, intr2 = mirror_frame(image, intr)
    assert np.array_equal(back, f.depth) and intr2 == VGA
    # a joint's pixel in the mirrored image is its mirrored pixel, with x negated
    j = f.truth[0]
    u = VGA.cx + j[0] * VGA.fx / j[2]
    m = mirror_joints(j[None])[0]
    u_m = intr.cx + m[0] * intr.fx / m[2]
    assert u_m == pytest.approx(VGA.width - 1 - u)


# --- accuracy and the loop -------------------------------------------------------------------------

def _errors(results, frames, mirror=False):
    pred = np.stack([r.raw_joints for r in results])
    truth = np.stack([f.truth for f in frames])
    if mirror:
        truth = mirror_joints(truth)
    error = np.linalg.norm(pred - truth, axis=2).mean()
    baseline = np.linalg.norm(truth - truth.mean(axis=1, keepdims=True), axis=2).mean()  # joints at the centre
    return error, baseline


@pytest.mark.parametrize("intr", [MSRA_INTRINSICS, VGA, REALSENSE_LIKE], ids=["msra", "640x480", "848x480"])
def test_live_joints_match_the_renderers_truth_at_each_camera(pipeline_parts, intr):
    frames = frames_of(intr, n=4)
    pipe = new_pipeline(pipeline_parts, smooth=False)
    results = [pipe.process(f) for f in frames]
    assert all(r.found and r.joints.shape == (21, 3) and r.confidence > 0.3 for r in results)
    error, baseline = _errors(results, frames)
    # The shipped weights were trained on generator-v2 frames at MSRA's camera: 6.3-6.7 mm at all three
    # cameras here, against 47 mm for every joint at the hand's centre.
    assert error < 15.0 and error < 0.3 * baseline, (error, baseline)


def test_left_hands_are_mirrored_in_and_out(pipeline_parts):
    frames = frames_of(MSRA_INTRINSICS, n=3, gestures=(0,))
    left = [Frame(*mirror_frame(f.depth, f.intrinsics)[:1], f.depth_unit_mm, f.intrinsics, f.timestamp_s, f.index,
                  truth=f.truth) for f in frames]
    # the mirrored image seen by the real camera holds a left hand whose joints are the truth mirrored about cx
    for f in left:
        t = f.truth.copy()
        u = MSRA_INTRINSICS.cx + t[:, 0] * MSRA_INTRINSICS.fx / t[:, 2]
        t[:, 0] = (MSRA_INTRINSICS.width - 1 - u - MSRA_INTRINSICS.cx) * t[:, 2] / MSRA_INTRINSICS.fx
        f.truth = t
    pipe = new_pipeline(pipeline_parts, hand="left", smooth=False)
    results = [pipe.process(f) for f in left]
    error, baseline = _errors(results, left)
    assert error < 0.5 * baseline
    auto = new_pipeline(pipeline_parts, hand="auto", smooth=False)
    picked = [auto.process(f).hand for f in left]
    assert picked.count("left") >= 2


class _Flaky(FrameSource):
    """Frames, an empty frame, a camera drop-out (then reconnect), a change of camera, then Ctrl-C."""

    def __init__(self, frames_a, frames_b):
        self.parts = [frames_a, "empty", "lost", frames_b, "interrupt"]
        self.reconnects = 0
        self.closed = False

    def __iter__(self):
        while self.parts:
            part = self.parts.pop(0)
            if part == "lost":
                raise CameraLost("USB device gone")
            if part == "interrupt":
                raise KeyboardInterrupt
            if part == "empty":
                f = self.last
                yield Frame(np.zeros_like(f.depth), 1.0, f.intrinsics, f.timestamp_s + 0.03, f.index + 1)
                continue
            for f in part:
                self.last = f
                yield f

    def reconnect(self):
        self.reconnects += 1

    def close(self):
        self.closed = True


def test_the_loop_keeps_going_and_ends_with_its_files_complete(pipeline_parts, tmp_path):
    a, b = frames_of(MSRA_INTRINSICS, n=2, gestures=(0,)), frames_of(VGA, n=2, gestures=(3,))
    src = _Flaky(a, b)
    out = tmp_path / "joints.jsonl"
    seen: list[LiveResult] = []
    summary = run_live(src, new_pipeline(pipeline_parts), out_jsonl=out, on_result=lambda f, r: seen.append(r))
    assert summary["ended"] == "interrupted" and src.closed and src.reconnects == 1
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    statuses = [line["status"] for line in lines]
    assert statuses[:2] == ["found", "tracking"] and statuses[2] == "no depth" and statuses[3] == "camera lost"
    assert statuses[4:] == ["found", "tracking"]  # the new camera's frames: the track found afresh
    assert all(("joints_mm" in line) == line["found"] for line in lines)
    assert seen[3].joints.shape == (21, 3) and np.all(seen[3].joints[:, 2] > 0)
    assert summary["frames"] == 5 and summary["found"] == 4


def test_fastv2c_live_on_the_command_line(tmp_path):
    pytest.importorskip("cv2", reason="--record needs OpenCV (the test extra has opencv-python-headless)")
    out, video = tmp_path / "j.jsonl", tmp_path / "view.mp4"
    script = (f"from fastv2c.cli import main; import sys; sys.exit(main(['live', '--source', 'synthetic', '--frames', "
              f"'3', '--out', {str(out)!r}, '--record', {str(video)!r}]))")
    assert subprocess.run([sys.executable, "-c", script]).returncode == 0
    assert len(out.read_text().splitlines()) == 3 and video.stat().st_size > 1000
    count = ("import cv2, sys; cap = cv2.VideoCapture(sys.argv[1]); n = 0\n"
             "while cap.read()[0]: n += 1\nprint(n)")
    frames = subprocess.run([sys.executable, "-c", count, str(video)], capture_output=True, text=True).stdout
    assert frames.strip() == "3"


def test_fastv2c_live_summary_names_the_engine_and_frames_per_s():
    script = ("from fastv2c.cli import main; import sys; sys.exit(main(['live', '--source', 'synthetic', '--frames', "
              "'2', '--network', 'torch']))")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["engine"] == "torch" and summary["precision"] in ("float32", "bfloat16")
    assert summary["frames"] == 2 and summary["frames_per_s"] > 0
    assert summary["frames_per_s"] == pytest.approx(summary["frames"] / summary["wall_s"])
    assert "frames/s; network torch (" in done.stderr


_ENGINE_CHECK = """
import sys, numpy as np, torch
from fastv2c.live.loop import LivePipeline
from fastv2c.live.sources import SyntheticSource
from fastv2c.spec import Intrinsics
engine, weights = sys.argv[1], sys.argv[2]
frames = list(SyntheticSource(Intrinsics(fx=475.0, fy=475.0, cx=320.0, cy=240.0, width=640, height=480),
                              gestures=[5], frames_per_gesture=2))
# float32 on both sides (a CPU with bf16 instructions would run the torch network in bf16 by default)
a = LivePipeline.from_checkpoint(weights, device="cpu", smooth=False, network="torch", dtype=torch.float32)
b = LivePipeline.from_checkpoint(weights, device="cpu", smooth=False, network=engine, dtype=torch.float32)
diff = max(float(np.abs(a.process(f).joints - b.process(f).joints).max()) for f in frames)
print(next(iter(b._estimators.values())).network, diff)
"""


@pytest.mark.parametrize("engine", ["torch-sparse", "onnxruntime", "openvino", "onnxruntime-sparse", "openvino-sparse"])
def test_cpu_engines_give_torchs_joints(engine):
    package = engine.removesuffix("-sparse")
    pytest.importorskip(package, reason=f"{package} is not installed (the test extra has it)")
    done = subprocess.run([sys.executable, "-c", _ENGINE_CHECK, engine, str(WEIGHTS)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    name, diff = done.stdout.split()
    assert name == engine and float(diff) < 0.01  # mm


def test_auto_engine_takes_the_fastest_installed():
    from fastv2c.runtime import cpu_engines
    expected = next(e for e in cpu_engines.AUTO_ORDER if cpu_engines.installed(e))
    assert cpu_engines.resolve("auto") == expected
    with pytest.raises(ValueError, match="network engine must be"):
        cpu_engines.resolve("tensorrt")


def test_cut_at_wrist_removes_only_what_lies_behind_the_wrist():
    from fastv2c.live.tracking import cut_at_wrist

    intr = MSRA_INTRINSICS
    depth = np.zeros((intr.height, intr.width), np.uint16)
    depth[100:140, 100:220] = 400                     # a bar along x at 400 mm
    u_wrist = 160
    wrist = np.array([(u_wrist - intr.cx) * 400 / intr.fx, (intr.cy - 120) * 400 / intr.fy, 400.0])
    out = cut_at_wrist(depth, intr, wrist, np.array([1.0, 0.0, 0.0]), margin_mm=10.0)
    cut_u = u_wrist - 10.0 * intr.fx / 400           # 10 mm behind the wrist, in pixels
    kept = np.flatnonzero(out[120] > 0)
    assert kept.min() == int(np.ceil(cut_u - 1e-9)) and kept.max() == 219
    assert np.array_equal(out[:, 200:], depth[:, 200:])


# --- the loop's own cost ---------------------------------------------------------------------------

def _count_segmentations(monkeypatch):
    import fastv2c.voxel.cpp as cpp
    calls = []
    real = cpp.segment_hands

    def counted(images, *a, **kw):
        calls.append(np.asarray(images).shape)
        return real(images, *a, **kw)
    monkeypatch.setattr(cpp, "segment_hands", counted)
    return calls


@pytest.mark.parametrize("hand", ["right", "left"])
def test_each_frame_is_segmented_once(pipeline_parts, monkeypatch, hand):
    """The tracker's segmentation is the estimator's: one per frame (there were two), tracking and cutting too."""
    from fastv2c.voxel import default_backend
    if default_backend() != "cpp":
        pytest.skip("counts the C++ core's segmentations; this build has none")
    frames = frames_of(MSRA_INTRINSICS, n=4, gestures=(0,))
    pipe = new_pipeline(pipeline_parts, hand=hand, smooth=False)
    calls = _count_segmentations(monkeypatch)
    results = [pipe.process(f) for f in frames]
    assert [r.status for r in results] == ["found", "tracking", "tracking", "tracking"]
    assert len(calls) == len(frames), calls


def test_the_trackers_crop_gives_the_joints_of_the_whole_window(pipeline_parts):
    """Segmenting is idempotent, so the estimator fed the tracker's crop predicts what it predicts from
    the tracker's image, exactly; mirrored too."""
    from fastv2c.live.tracking import mirror_crop
    from fastv2c.voxel import segment_hands

    frame = frames_of(VGA, n=1, gestures=(5,))[0]
    tracker = HandTracker(200.0)
    sighting = tracker.look(frame.depth_mm(), VGA)
    assert sighting.found
    pipe = new_pipeline(pipeline_parts)
    est = pipe.estimator(VGA)
    whole = est.predict(sighting.image)
    assert np.array_equal(est.predict(None, segmented=(sighting.crop, sighting.box)), whole)
    mirrored, intr_m = mirror_frame(sighting.image, VGA)
    crop, box = mirror_crop(sighting.crop, sighting.box, VGA)
    flat, boxes, _ = segment_hands(mirrored[None], cube_mm=200.0)
    assert np.array_equal(box, boxes[0]) and np.array_equal(crop.reshape(-1), flat)
    est_m = pipe.estimator(intr_m)
    assert np.array_equal(est_m.predict(None, segmented=(crop, box)), est_m.predict(mirrored))
    with pytest.raises(ValueError, match="segmented crop has 3 pixels but its box"):
        est.predict(None, segmented=(np.ones(3, np.float32), sighting.box))
    with pytest.raises(ValueError, match="segmented box must be"):
        est.predict(None, segmented=(sighting.crop, [0, 0, 10_000, 5]))


def test_cutting_the_crop_is_cutting_the_image():
    from fastv2c.live.tracking import cut_at_wrist, cut_crop_at_wrist

    frame = frames_of(VGA, n=1, gestures=(0,))[0]
    sighting = HandTracker(200.0).look(frame.depth_mm(), VGA)
    left, top, right, bottom = sighting.box
    whole = np.zeros_like(sighting.image)
    whole[top:bottom, left:right] = sighting.crop
    wrist, toward = sighting.centre, np.array([0.3, 1.0, -0.2])
    want = cut_at_wrist(whole, VGA, wrist, toward, margin_mm=0.0)[top:bottom, left:right]
    got = cut_crop_at_wrist(sighting.crop, (left, top), VGA, wrist, toward, margin_mm=0.0)
    assert np.array_equal(got, want) and 0 < np.count_nonzero(got) < np.count_nonzero(sighting.crop)


def test_network_threads_are_set_once_for_the_loop(pipeline_parts):
    import torch
    before = torch.get_num_threads()
    try:
        pipe = new_pipeline(pipeline_parts, network_threads=1)
        assert torch.get_num_threads() == 1 and pipe.estimator_options["network_threads"] == 1
        with pytest.raises(ValueError, match="network_threads must be a positive integer"):
            new_pipeline(pipeline_parts, network_threads=0)
    finally:
        torch.set_num_threads(before)


def test_the_loops_torch_engine_is_the_fast_path_with_eager_float32_joints(pipeline_parts):
    """The live loop's torch engine runs the gather stem channels-last (FastPredictor.fastest's CPU
    configuration); in float32 its joints are the eager network's within 1e-3 mm."""
    import torch
    from fastv2c.runtime import pipeline as rp

    model, config, loc = pipeline_parts
    pipe = new_pipeline(pipeline_parts, dtype=torch.float32, smooth=False)
    frames = frames_of(REALSENSE_LIKE, n=2, gestures=(12,))
    for f in frames:
        got = pipe.process(f).raw_joints
        est = pipe.estimator(REALSENSE_LIKE)
        assert est.predictor.gather_stem and est.predictor.memory_format == torch.channels_last_3d
        assert pipe.network_in_use() == {"engine": "torch", "precision": "float32"}
        with torch.no_grad():
            y = model.eval().float()(est._vox.clone()).numpy()
        want = rp.to_millimetres(y, est._refs.numpy(), est.grid)[0]
        assert np.abs(got - want).max() < 1e-3, np.abs(got - want).max()


@pytest.mark.parametrize("engine,torch_threads", [("torch", 2), ("torch-sparse", 2), ("onnxruntime-sparse", 1)])
def test_torch_keeps_one_thread_under_another_engine(pipeline_parts, engine, torch_threads):
    """Under an engine other than torch, torch runs only the LocalizationNet: one thread, so that its
    idle pool does not spin on the engine's cores; the engine still gets the threads asked for."""
    import torch
    if engine == "onnxruntime-sparse":
        pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (the test extra has it)")
    before = torch.get_num_threads()
    try:
        pipe = new_pipeline(pipeline_parts, network=engine, network_threads=2)
        assert torch.get_num_threads() == torch_threads
        assert pipe.estimator_options["network_threads"] == 2 and pipe.estimator_options["network"] == engine
    finally:
        torch.set_num_threads(before)
