"""The MSRA reader: frame order, center files, and a named error (or a logged skip) for each kind of bad data."""

from pathlib import Path

import numpy as np
import pytest

from fastv2c.datasets import msra
from fastv2c.store.centers import read_center_dir, read_centers
from fastv2c.datasets.msra_format import GESTURES, SUBJECTS, write_depth_bin, write_joint_txt
from fastv2c.voxel.reference import depth_to_points


def write_tree(root, frames=2, seed=0, fractional=False, counts=None):
    """A tiny MSRA-format tree: 9 x 17 sequences of small random crops (whole mm unless ``fractional``).

    ``counts`` optionally maps (subject, gesture) -> frame count. Returns ``root``. The joints of
    frame k are the 3D points of 21 of its pixels, so they lie on the hand.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    for s, subject in enumerate(SUBJECTS):
        for g, gesture in enumerate(GESTURES):
            folder = root / subject / gesture
            folder.mkdir(parents=True)
            n = frames if counts is None else counts.get((s, g), frames)
            joints = np.zeros((n, 21, 3), np.float32)
            for k in range(n):
                h, w = int(rng.integers(6, 14)), int(rng.integers(6, 14))
                left, top = int(rng.integers(0, 320 - w)), int(rng.integers(0, 240 - h))
                crop = rng.integers(250, 450, size=(h, w)).astype(np.float32)
                if fractional:
                    crop += 0.25
                crop[rng.random((h, w)) < 0.3] = 0
                crop[h // 2, w // 2] = 300  # at least one hand pixel
                box = np.array([left, top, left + w, top + h], np.int64)
                write_depth_bin(folder / f"{k:06d}_depth.bin", crop, box)
                pts = depth_to_points(crop, box)
                joints[k] = pts[rng.integers(0, len(pts), 21)]
            write_joint_txt(folder / "joint.txt", joints)
    return root


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("msra") / "MSRA", frames=2)


def test_order_and_contents(tree):
    data = msra.read_msra(tree)
    assert len(data) == 9 * 17 * 2
    assert np.all(np.diff(data.subject.astype(int) * 17 + data.gesture) >= 0)  # subject, then gesture order
    assert list(data.frame[:4]) == [0, 1, 0, 1]
    # frame 3 is P0/2/000001_depth.bin
    from fastv2c.datasets.msra_format import read_depth_bin, read_joint_txt
    crop, box, _ = read_depth_bin(tree / "P0" / "2" / "000001_depth.bin")
    np.testing.assert_array_equal(data.crop(3), crop)
    np.testing.assert_array_equal(data.boxes[3], box)
    np.testing.assert_array_equal(data.joints[3], read_joint_txt(tree / "P0" / "2" / "joint.txt")[1])
    assert data.joints[:, :, 2].min() > 0  # z negated back to positive
    ds = msra.MSRADataset(tree)
    assert len(ds) == len(data)
    c, b, j = ds[3]
    np.testing.assert_array_equal(c, crop)
    np.testing.assert_array_equal(j, data.joints[3])
    assert ds.locate(len(ds) - 1)[0].name == "P8/Y"
    np.testing.assert_array_equal(data.source_rows(), np.arange(len(data)))


def _copy(tree, tmp_path):
    import shutil
    dst = tmp_path / "MSRA"
    shutil.copytree(tree, dst)
    return dst


def test_missing_folder(tree, tmp_path):
    root = _copy(tree, tmp_path)
    import shutil
    shutil.rmtree(root / "P4" / "TIP")
    with pytest.raises(FileNotFoundError, match=r"P4[/\\]TIP"):
        msra.read_msra(root)
    with pytest.raises(FileNotFoundError, match="nowhere does not exist"):
        msra.read_msra(tmp_path / "nowhere")


def test_missing_bin_named(tree, tmp_path):
    root = _copy(tree, tmp_path)
    (root / "P2" / "5" / "000001_depth.bin").unlink()
    with pytest.raises(FileNotFoundError, match=r"P2[/\\]5[/\\]000001_depth.bin: missing"):
        msra.read_msra(root)
    data = msra.read_msra(root, skip_bad=True)
    assert len(data) == 9 * 17 * 2 - 1 and len(data.bad) == 1
    # the kept frames still map onto the right rows of a center file
    rows = data.source_rows()
    assert rows.size == len(data) and np.all(np.diff(rows) > 0) and (2 * 17 * 2 + 4 * 2 + 1) not in rows


def test_extra_bin_is_an_error(tree, tmp_path):
    root = _copy(tree, tmp_path)
    (root / "P0" / "1" / "000002_depth.bin").write_bytes((root / "P0" / "1" / "000001_depth.bin").read_bytes())
    with pytest.raises(ValueError, match="beyond the 2 frames"):
        msra.read_msra(root)
    assert len(msra.read_msra(root, skip_bad=True)) == 9 * 17 * 2


def test_count_line_disagrees(tree, tmp_path):
    root = _copy(tree, tmp_path)
    path = root / "P1" / "L" / "joint.txt"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(["3"] + lines[1:]) + "\n")
    with pytest.raises(ValueError, match=r"P1[/\\]L[/\\]joint.txt: line 1 says 3 frames but the file has 2"):
        msra.read_msra(root)
    data = msra.read_msra(root, skip_bad=True)
    assert len(data) == 9 * 17 * 2 - 2 and "whole sequence" in data.bad[0]


@pytest.mark.parametrize("problem", ["short", "long", "box", "nan", "size"])
def test_bad_bin(tree, tmp_path, problem):
    root = _copy(tree, tmp_path)
    path = root / "P3" / "IP" / "000000_depth.bin"
    raw = bytearray(path.read_bytes())
    header = np.frombuffer(bytes(raw[:24]), "<u4").copy()
    if problem == "short":
        raw = raw[:-4]
        match = "truncated"
    elif problem == "long":
        raw += b"\0\0\0\0"
        match = "too long"
    elif problem == "box":
        w = header[4] - header[2]
        header[2], header[4] = 318, 318 + w  # right edge beyond 320
        raw[:24] = header.tobytes()
        match = "box"
    elif problem == "nan":
        raw[24:28] = np.float32(np.nan).tobytes()
        match = "nan"
    else:
        header[0], header[1] = 640, 480
        raw[:24] = header.tobytes()
        match = "640 x 480 image"
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=match) as info:
        msra.read_msra(root)
    assert "000000_depth.bin" in str(info.value)
    data = msra.read_msra(root, skip_bad=True)
    assert len(data) == 9 * 17 * 2 - 1 and len(data.bad) == 1 and "P3" in data.bad[0]


def test_nan_joint_row(tree, tmp_path):
    root = _copy(tree, tmp_path)
    path = root / "P5" / "Y" / "joint.txt"
    lines = path.read_text().splitlines()
    parts = lines[2].split()
    parts[7] = "nan"
    lines[2] = " ".join(parts)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"joint.txt: line 3"):
        msra.read_msra(root)
    data = msra.read_msra(root, skip_bad=True)
    assert len(data) == 9 * 17 * 2 - 1 and "line 3" in data.bad[0]


def test_center_files(tree, tmp_path):
    data = msra.read_msra(tree)
    counts = np.bincount(data.subject, minlength=9)
    rng = np.random.default_rng(1)
    truth = np.column_stack([rng.uniform(-50, 50, (len(data), 2)), rng.uniform(250, 450, len(data))])
    invalid = 5
    folder = tmp_path / "center"
    folder.mkdir()
    starts = np.concatenate([[0], np.cumsum(counts)])

    def lines(rows):
        return "".join("invalid\n" if r == invalid else f"{float(truth[r, 0])!r} {float(truth[r, 1])!r} {float(truth[r, 2])!r}\n"
                       for r in rows)

    for k in range(9):
        rows = np.arange(starts[k], starts[k + 1])
        (folder / f"center_test_{k}_refined.txt").write_text(lines(rows))
    train0 = np.arange(starts[1], starts[-1])
    (folder / "center_train_0_refined.txt").write_text(lines(train0))
    centers, folds = read_center_dir(folder, counts)
    expect = truth.copy()
    expect[invalid] = np.nan
    np.testing.assert_array_equal(centers, expect)
    assert list(folds) == [0]
    np.testing.assert_array_equal(folds[0], expect)
    # count mismatch names the file
    (folder / "center_test_3_refined.txt").write_text(lines(np.arange(starts[3], starts[4] - 1)))
    with pytest.raises(ValueError, match=r"center_test_3_refined.txt: center file has 33 lines but the data set has 34"):
        read_center_dir(folder, counts)
    (folder / "center_test_3_refined.txt").unlink()
    with pytest.raises(FileNotFoundError, match="center_test_3"):
        read_center_dir(folder, counts)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2\n")
    with pytest.raises(ValueError, match=r"line 1 must be 'x y z'"):
        read_centers(bad)
    bad.write_text("1 2 -300\n")
    with pytest.raises(ValueError, match="z must be > 0"):
        read_centers(bad)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), special=st.sampled_from([None, np.nan, np.inf, -1.0, -0.0, 1e-42, 7e4]))
def test_fast_path_agrees_with_the_checked_reader(tmp_path_factory, seed, special):
    """The bulk reader gives the per-frame decoder's bytes, or declines so the decoder names the problem."""
    rng = np.random.default_rng(seed)
    folder = tmp_path_factory.mktemp("seq")
    n = int(rng.integers(1, 4))
    for k in range(n):
        h, w = int(rng.integers(1, 9)), int(rng.integers(1, 9))
        crop = rng.uniform(0, 600, (h, w)).astype(np.float32)
        if special is not None and k == n - 1:
            crop[rng.integers(0, h), rng.integers(0, w)] = special
        left, top = int(rng.integers(0, 320 - w)), int(rng.integers(0, 240 - h))
        box = np.array([left, top, left + w, top + h], np.int64)
        header = np.array([320, 240, *box], "<u4").tobytes()
        (folder / f"{k:06d}_depth.bin").write_bytes(header + crop.astype("<f4").tobytes())
    seq = msra.Sequence(0, 0, folder)
    fast = msra._read_bins_fast(seq, n, msra.MSRA_INTRINSICS)
    bad = special is not None and (np.isnan(special) or np.isinf(special) or special < 0 or special > 65535)
    if bad:
        assert fast is None
        with pytest.raises(ValueError, match="depth at crop row"):
            msra._read_bins_checked(seq, n, np.ones(n, bool), False, msra.MSRA_INTRINSICS, [])
    else:
        depth, boxes, frames = msra._read_bins_checked(seq, n, np.ones(n, bool), False, msra.MSRA_INTRINSICS, [])
        assert fast is not None
        assert fast[0].tobytes() == depth.tobytes() and np.array_equal(np.asarray(fast[1]), np.asarray(boxes))
