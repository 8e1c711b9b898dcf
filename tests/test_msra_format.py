"""The MSRA file formats: exact round trips and a clear error for every kind of bad file."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fastv2c.datasets import msra_format as mf


def _crop(rng, h, w):
    crop = np.round(rng.uniform(200, 500, size=(h, w))).astype(np.float32)
    crop[rng.random((h, w)) < 0.3] = 0
    return crop


def test_constants():
    assert mf.SUBJECTS == ("P0", "P1", "P2", "P3", "P4", "P5", "P6", "P7", "P8")
    assert mf.GESTURES == ("1", "2", "3", "4", "5", "6", "7", "8", "9", "I", "IP", "L", "MP", "RP", "T", "TIP", "Y")
    assert len(mf.JOINT_NAMES) == 21 and mf.JOINT_NAMES[0] == "wrist" and mf.JOINT_NAMES[-1] == "thumb_tip"
    assert mf.depth_bin_name(42) == "000042_depth.bin"
    with pytest.raises(ValueError, match="frame"):
        mf.depth_bin_name(-1)


def test_depth_bin_layout_and_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    crop = _crop(rng, 7, 5)
    crop[0, 0] = 321.5  # fractional depths survive too
    box = np.array([10, 20, 15, 27])
    path = tmp_path / "000000_depth.bin"
    mf.write_depth_bin(path, crop, box)
    raw = path.read_bytes()
    assert len(raw) == 24 + 4 * crop.size
    assert list(np.frombuffer(raw[:24], "<u4")) == [320, 240, 10, 20, 15, 27]
    np.testing.assert_array_equal(np.frombuffer(raw[24:], "<f4").reshape(7, 5), crop)
    back, box_back, size = mf.read_depth_bin(path)
    assert back.dtype == np.float32 and back.shape == (7, 5)
    assert box_back.dtype == np.int64 and list(box_back) == [10, 20, 15, 27]
    assert size == (320, 240)
    assert back.tobytes() == crop.tobytes()


@settings(max_examples=40, deadline=None)
@given(left=st.integers(0, 318), top=st.integers(0, 238), w=st.integers(1, 40), h=st.integers(1, 40),
       seed=st.integers(0, 2**32 - 1))
def test_depth_bin_round_trip_hypothesis(left, top, w, h, seed):
    w, h = min(w, 320 - left), min(h, 240 - top)
    crop = np.random.default_rng(seed).uniform(0, 2000, size=(h, w)).astype(np.float32)
    box = np.array([left, top, left + w, top + h])
    data = mf.encode_depth_bin(crop, box)
    back, box_back, size = mf.decode_depth_bin(data)
    assert back.tobytes() == crop.tobytes() and list(box_back) == list(box) and size == (320, 240)


def _bin(header, payload_floats):
    return np.array(header, "<u4").tobytes() + np.asarray(payload_floats, "<f4").tobytes()


@pytest.mark.parametrize("data, match", [
    (b"\x00" * 10, "truncated.*header"),
    (_bin([320, 240, 0, 0, 2, 2], [1, 2, 3]), "truncated"),
    (_bin([320, 240, 0, 0, 2, 2], [1, 2, 3, 4, 5]), "too long"),
    (_bin([320, 240, 300, 0, 330, 2], [1] * 60), "box"),
    (_bin([320, 240, 5, 0, 5, 2], []), "box"),
    (_bin([320, 240, 0, 230, 1, 250], [1] * 20), "box"),
    (_bin([0, 240, 0, 0, 1, 1], [1]), "empty image"),
    (_bin([320, 240, 0, 0, 2, 1], [1, np.nan]), "row 0, column 1"),
    (_bin([320, 240, 0, 0, 1, 2], [1, np.inf]), "finite"),
    (_bin([320, 240, 0, 0, 1, 1], [-3]), "non-negative"),
])
def test_bad_depth_bin_names_the_file(tmp_path, data, match):
    path = tmp_path / "000007_depth.bin"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=match) as err:
        mf.read_depth_bin(path)
    assert "000007_depth.bin" in str(err.value)


def test_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        mf.read_depth_bin(tmp_path / "nope_depth.bin")
    with pytest.raises(FileNotFoundError):
        mf.read_joint_txt(tmp_path / "joint.txt")


def test_write_depth_bin_refuses_bad_input(tmp_path):
    p = tmp_path / "x.bin"
    with pytest.raises(ValueError, match="shape"):
        mf.write_depth_bin(p, np.zeros((3, 3), np.float32), [0, 0, 4, 3])
    with pytest.raises(ValueError, match="box"):
        mf.write_depth_bin(p, np.zeros((3, 3), np.float32), [318, 0, 321, 3])
    with pytest.raises(ValueError, match="finite"):
        mf.write_depth_bin(p, np.full((1, 1), np.nan, np.float32), [0, 0, 1, 1])
    with pytest.raises(TypeError, match="float32"):
        mf.write_depth_bin(p, np.full((1, 1), 0.1, np.float64), [0, 0, 1, 1])
    with pytest.raises(ValueError, match="box"):
        mf.write_depth_bin(p, np.zeros((1, 1), np.float32), [0.5, 0, 1, 1])
    assert not p.exists()


def test_joint_txt_negates_z_and_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(1)
    joints = rng.normal(0, 80, size=(5, 21, 3)).astype(np.float32)
    joints[:, :, 2] = np.abs(joints[:, :, 2]) + 250
    path = tmp_path / "joint.txt"
    mf.write_joint_txt(path, joints)
    lines = path.read_text().splitlines()
    assert lines[0] == "5" and len(lines) == 6
    first = np.array(lines[1].split(), dtype=np.float64).reshape(21, 3)
    assert np.all(first[:, 2] < 0)  # stored negative, as MSRA does
    back = mf.read_joint_txt(path)
    assert back.dtype == np.float32 and back.shape == (5, 21, 3)
    assert back.tobytes() == joints.tobytes()


def test_joint_txt_empty_sequence(tmp_path):
    path = tmp_path / "joint.txt"
    mf.write_joint_txt(path, np.zeros((0, 21, 3), np.float32))
    assert mf.read_joint_txt(path).shape == (0, 21, 3)


def _row(v=1.0):
    return " ".join([str(v)] * 63)


@pytest.mark.parametrize("text, match", [
    ("", "empty"),
    ("abc\n" + _row() + "\n", "line 1"),
    ("3\n" + _row() + "\n" + _row() + "\n", "says 3 frames but the file has 2"),
    ("1\n" + _row() + "\n" + _row() + "\n", "says 1 frames but the file has 2"),
    ("2\n" + _row() + "\n" + " ".join(["1"] * 62) + "\n", "line 3 has 62 values"),
    ("2\n" + _row() + "\n" + _row().replace("1.0", "x", 1) + "\n", "line 3"),
    ("2\n" + _row() + "\n" + _row("nan") + "\n", "line 3 .*NaN"),
])
def test_bad_joint_txt_names_file_and_line(tmp_path, text, match):
    path = tmp_path / "joint.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        mf.read_joint_txt(path)
    assert "joint.txt" in str(err.value)


def test_joint_txt_tolerates_trailing_blank_lines_and_spacing(tmp_path):
    path = tmp_path / "joint.txt"
    path.write_text("1 \n  " + "  ".join(["2"] * 63) + " \n\n")
    back = mf.read_joint_txt(path)
    assert back[0, 0].tolist() == [2.0, 2.0, -2.0]


def test_write_joint_txt_refuses_bad_input(tmp_path):
    with pytest.raises(ValueError, match=r"\(N, 21, 3\)"):
        mf.write_joint_txt(tmp_path / "j.txt", np.zeros((2, 20, 3)))
    with pytest.raises(ValueError, match="finite"):
        mf.write_joint_txt(tmp_path / "j.txt", np.full((1, 21, 3), np.nan))


def test_sequence_dir_checks_names(tmp_path):
    assert mf.sequence_dir(tmp_path, "P3", "TIP") == tmp_path / "P3" / "TIP"
    with pytest.raises(ValueError, match="subject"):
        mf.sequence_dir(tmp_path, "P9", "1")
    with pytest.raises(ValueError, match="gesture"):
        mf.sequence_dir(tmp_path, "P0", "0")
