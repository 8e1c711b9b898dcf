"""What a new user meets in the first hour, from a fresh clone: each mistake or missing device gets
one line naming it, and the library's entry points agree with the command line."""

from __future__ import annotations

import sys
import types

import pytest

from fastv2c.cli import main
from fastv2c.live.sources import CameraLost
from fastv2c.live.view import NoWindow, open_window


def one_line(capsys, argv, command: str) -> str:
    """Run ``fastv2c ARGV``: exit status 2 and a single ``fastv2c COMMAND: error:`` line, returned."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith(f"fastv2c {command}: error: "), err
    return lines[0]


# ---- live: no camera, no display ----------------------------------------------------------------

def test_a_camera_that_is_not_there_is_one_line(capsys, monkeypatch):
    """Before: `fastv2c live --source realsense` without a camera ended in a 25-line traceback."""
    import fastv2c.live.source_spec as source_spec

    def no_camera(spec, **kwargs):
        raise CameraLost("could not start a RealSense camera with depth 848x480 @ 30 fps: No device connected")

    monkeypatch.setattr(source_spec, "open_source", no_camera)
    line = one_line(capsys, ["live", "--source", "realsense", "--frames", "1"], "live")
    assert "No device connected" in line


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is Linux's (DISPLAY, WAYLAND_DISPLAY)")
def test_a_window_without_a_display_is_one_line_before_any_frame(capsys, monkeypatch):
    pytest.importorskip("cv2", reason="--window needs OpenCV (the test extra has opencv-python-headless)")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    line = one_line(capsys, ["live", "--source", "synthetic", "--frames", "2", "--window"], "live")
    assert "--window needs a display" in line and "(--record)" in line


def test_an_opencv_without_a_gui_is_named_with_the_package_that_has_one(monkeypatch):
    """Before: the live extra's opencv-python-headless failed in the first frame's imshow with a cv2.error."""
    class Cv2Error(Exception):
        pass

    def named_window(title, flags):
        raise Cv2Error("OpenCV(5.1.0) window.cpp:1241: error: (-2:Unspecified error) The function is not "
                       "implemented. Rebuild the library with Windows, GTK+ 2.x or Cocoa support.")

    headless = types.SimpleNamespace(error=Cv2Error, WINDOW_AUTOSIZE=1, __version__="5.1.0", namedWindow=named_window)
    monkeypatch.setenv("DISPLAY", ":0")
    with pytest.raises(NoWindow, match="built without a GUI back end.*pip install opencv-python"):
        open_window(headless, "fastv2c live")
    shown = []
    working = types.SimpleNamespace(error=Cv2Error, WINDOW_AUTOSIZE=1, __version__="5.1.0",
                                    namedWindow=lambda title, flags: shown.append(title))
    open_window(working, "fastv2c live")
    assert shown == ["fastv2c live"]


# ---- an output path that is a folder ------------------------------------------------------------

def test_writing_onto_a_folder_names_the_folder_not_a_temp_file(tmp_path):
    from fastv2c.files import write_text_atomic
    with pytest.raises(IsADirectoryError, match=f"{tmp_path} is a folder; give the name of a file"):
        write_text_atomic(tmp_path, "x")
    assert list(tmp_path.iterdir()) == []


def test_predict_and_live_refuse_a_folder_as_out_before_any_work(capsys, tmp_path, monkeypatch):
    """Before: predict ran the network (and wrote --plot's PNGs), then failed naming '.OUT.xxxx.tmp'."""
    import numpy as np

    import fastv2c.runtime.estimator as estimator

    def no_model(*args, **kwargs):
        raise AssertionError("the model was loaded before --out was checked")

    monkeypatch.setattr(estimator.HandPoseEstimator, "from_checkpoint", no_model)
    frame = tmp_path / "frame.npy"
    np.save(frame, np.zeros((240, 320), np.float32))
    folder = tmp_path / "results"
    folder.mkdir()
    line = one_line(capsys, ["predict", str(frame), "--out", str(folder)], "predict")
    assert f"{folder} is a folder" in line
    line = one_line(capsys, ["live", "--source", "synthetic", "--frames", "1", "--out", str(folder)], "live")
    assert f"{folder} is a folder" in line
    assert list(folder.iterdir()) == []


# ---- wrong names, swapped arguments, damaged shipped weights ------------------------------------

def test_a_mistyped_checkpoint_is_named_as_itself(capsys, tmp_path):
    """Before: `predict runs/x/model.safetensor frame.npy` said 'depth file not found' of the checkpoint."""
    line = one_line(capsys, ["predict", str(tmp_path / "model.safetensor"), str(tmp_path / "f.npy")], "predict")
    assert "model.safetensor does not exist" in line and ".safetensors" in line


def test_a_folder_given_as_the_model_says_so(capsys, tmp_path):
    """Before: `evaluate STORE MODEL` (swapped) said the store folder 'does not exist'."""
    line = one_line(capsys, ["evaluate", str(tmp_path), str(tmp_path), "--test-subject", "0"], "evaluate")
    assert f"{tmp_path} is a folder, not a model file" in line


def test_a_file_given_as_the_store_says_so(capsys, tmp_path):
    lib = tmp_path / "lib.py"
    lib.write_text("x = 1\n")
    line = one_line(capsys, ["train", str(lib), "--test-subject", "0", "--out", str(tmp_path / "run")], "train")
    assert f"{lib} is a file, not a store" in line


def test_synth_takes_subject_indices_as_its_message_says(tmp_path):
    from fastv2c.datasets.msra_format import GESTURES, SUBJECTS
    from fastv2c.synth.generator import _indices

    assert _indices(["3", "P5"], SUBJECTS, "subjects") == [3, 5]
    assert _indices(["1"], GESTURES, "gestures") == [GESTURES.index("1")]  # a gesture's name, not index 1
    with pytest.raises(ValueError, match="indices 0..8"):
        _indices(["9"], SUBJECTS, "subjects")


def test_the_demo_checks_its_shipped_weights_before_the_first_step(capsys, tmp_path, monkeypatch):
    """Before: a damaged shipped model ran steps 1-4 (minutes) and then failed in step 5 without saying
    what was wrong; a missing --checkpoint was skipped with exit status 0."""
    import fastv2c.nn.weights as weights

    model = tmp_path / "model.safetensors"
    model.write_bytes(weights.SHIPPED_MODEL.read_bytes()[:1000])
    monkeypatch.setattr(weights, "SHIPPED_MODEL", model)
    import fastv2c.cli.demo as demo
    monkeypatch.setattr(demo, "DEFAULT_CHECKPOINT", model)
    out = tmp_path / "demo"
    line = one_line(capsys, ["demo", "--out", str(out), "--checkpoint", str(model)], "demo")
    assert "damaged" in line and "reinstall fastv2c" in line and not out.exists()
    line = one_line(capsys, ["demo", "--out", str(out), "--checkpoint", str(tmp_path / "none.safetensors")], "demo")
    assert "none.safetensors does not exist" in line and not out.exists()


# ---- the library's entry points agree with the command line --------------------------------------

@pytest.fixture(scope="module")
def pretrained():
    from fastv2c.runtime.estimator import HandPoseEstimator
    return HandPoseEstimator.from_pretrained(device="cpu")


@pytest.fixture(scope="module")
def a_frame(pretrained):
    """One synthetic full frame of the shipped model's camera, with a hand."""
    from fastv2c.live.sources import SyntheticSource
    frame = next(iter(SyntheticSource(pretrained.intrinsics, gestures=[0], frames_per_gesture=1)))
    return (frame.depth.astype("float32") * frame.depth_unit_mm).astype("float32")


def test_depth_in_metres_is_refused_by_the_library_too(pretrained, a_frame):
    """Before: est.predict(depth / 1000) gave joints 56 mm from the camera, without a word."""
    assert pretrained.predict(a_frame).shape == (1, 21, 3)
    with pytest.raises(ValueError, match="depth must be in millimetres"):
        pretrained.predict(a_frame / 1000)


def test_predict_file_reads_what_fastv2c_predict_reads(pretrained, a_frame, tmp_path):
    """Before: predict_file read every file as an MSRA .bin ('header gives a 1297436307 x 88400 image')."""
    import numpy as np
    from fastv2c.datasets.depth_png import write_depth_png

    np.save(tmp_path / "frame.npy", a_frame)
    write_depth_png(tmp_path / "frame.png", np.round(a_frame).astype(np.uint16), "gray16")
    want = pretrained.predict(a_frame)
    np.testing.assert_allclose(pretrained.predict_file(tmp_path / "frame.npy"), want, atol=1e-3)
    np.testing.assert_allclose(pretrained.predict_file(tmp_path / "frame.png"), want, atol=2.0)  # whole mm
    with pytest.raises(ValueError, match="read_file reads MSRA"):
        pretrained.read_file(tmp_path / "frame.npy")


@pytest.mark.parametrize("on_torch", [False, True])
def test_the_metres_check_names_the_frame_and_leaves_empty_frames_to_their_own_check(on_torch):
    import numpy as np
    import torch

    from fastv2c.crops import CropBatch
    from fastv2c.runtime.estimator import _in_millimetres
    from fastv2c.spec import MSRA_INTRINSICS

    depth = np.array([500, 600, 0.5, 0.9, 0.2, 0, 0], np.float32)
    boxes, offsets = np.array([[0, 0, 2, 1], [0, 0, 3, 1], [0, 0, 2, 1]]), np.array([0, 2, 5, 7])
    as_given = torch.from_numpy if on_torch else np.asarray
    with pytest.raises(ValueError, match="depth frame 1: its largest depth is 0.9"):
        _in_millimetres(CropBatch(as_given(depth), boxes, offsets, MSRA_INTRINSICS))
    fine = CropBatch(as_given(np.array([500, 600, 0, 0], np.float32)), boxes[[0, 2]], np.array([0, 2, 4]),
                     MSRA_INTRINSICS)
    assert _in_millimetres(fine) is fine  # frame 1 is all zeros: "no valid depth" is said where it is checked
