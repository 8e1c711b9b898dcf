"""`fastv2c preprocess`: what it stores, that it resumes byte for byte after a stop or a SIGKILL, its errors."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.datasets.msra import read_msra
from fastv2c.store.build import CHUNKS, preprocess
from fastv2c.store.frame_store import FrameStore, partial_path
from fastv2c.voxel.reference import reference_points
from test_msra_reader import write_tree

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("pre") / "MSRA", frames=3, seed=11)


@pytest.fixture(scope="module")
def baseline(tree, tmp_path_factory):
    """An uninterrupted run with two worker processes."""
    return preprocess(tree, tmp_path_factory.mktemp("base") / "store", workers=2, progress=False)


def assert_same_store(a: Path, b: Path):
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for name in names:
        if name.endswith(".npy"):
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    ma, mb = (json.loads((p / "manifest.json").read_text()) for p in (a, b))
    for m in (ma, mb):
        m.pop("created")
        m.pop("source")
        for src in m["ref_sources"].values():
            src.pop("note", None)
    assert ma == mb


def test_contents(tree, baseline):
    data = read_msra(tree)
    s = FrameStore.open(baseline)
    np.testing.assert_array_equal(s.depth, data.depth)
    np.testing.assert_array_equal(s.offsets, data.offsets)
    np.testing.assert_array_equal(s.boxes, data.boxes)
    np.testing.assert_array_equal(s.gesture, data.gesture)
    ref = reference_points(data.depth, data.boxes, data.offsets)
    np.testing.assert_allclose(s.refs, ref, rtol=0, atol=1e-9)
    assert s.manifest["raw_bin_bytes"] == sum(p.stat().st_size for p in tree.rglob("*_depth.bin"))
    assert not partial_path(baseline).exists()
    assert s.manifest["skipped"] == 0 and s.manifest["frames_per_subject"] == [51] * 9


def test_stop_and_resume_is_byte_identical(tree, baseline, tmp_path):
    out = tmp_path / "store"
    assert preprocess(tree, out, workers=2, max_sequences=40, progress=False) is None
    assert not out.exists() and len(list((partial_path(out) / CHUNKS).iterdir())) == 40
    with pytest.raises(FileNotFoundError, match="unfinished run"):
        FrameStore.open(out)
    assert preprocess(tree, out, workers=1, max_sequences=70, progress=False) is None
    assert preprocess(tree, out, workers=2, progress=False) == out
    assert_same_store(out, baseline)


def test_sigkill_then_resume_is_byte_identical(tree, baseline, tmp_path):
    out = tmp_path / "store"
    # A child that sleeps 20 ms a sequence, so the kill lands partway through phase 1.
    code = ("import sys, time; import fastv2c.store.build as p; f = p.process_sequence;"
            "p.process_sequence = lambda *a: (time.sleep(0.02), f(*a))[1];"
            f"p.preprocess({str(tree)!r}, {str(out)!r}, workers=1, progress=False)")
    child = subprocess.Popen([sys.executable, "-c", code], cwd=REPO)
    chunks = partial_path(out) / CHUNKS
    deadline = time.time() + 60
    while time.time() < deadline and child.poll() is None:
        if chunks.is_dir() and len([c for c in chunks.iterdir() if "tmp" not in c.name]) >= 30:
            break
        time.sleep(0.01)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL
    assert not out.exists() and partial_path(out).is_dir()
    done = len([c for c in chunks.iterdir() if "tmp" not in c.name])
    assert 30 <= done < 153
    assert preprocess(tree, out, progress=False) == out
    assert_same_store(out, baseline)


def test_numpy_backend_gives_the_same_refs(tree, baseline, tmp_path):
    s = FrameStore.open(preprocess(tree, tmp_path / "store", workers=1, backend="numpy", progress=False))
    np.testing.assert_allclose(s.refs, FrameStore.open(baseline).refs, rtol=0, atol=1e-9)


def test_existing_store_and_other_job(tree, baseline, tmp_path):
    with pytest.raises(FileExistsError, match="already exists"):
        preprocess(tree, baseline, progress=False)
    out = tmp_path / "store"
    preprocess(tree, out, max_sequences=2, progress=False)
    with pytest.raises(ValueError, match="different settings"):
        preprocess(tree, out, segment=True, progress=False)
    # (turning skip_bad on is the one change a stopped run accepts: tests/test_cli_release.py)


def test_bad_frame_error_and_skip(tmp_path):
    root = write_tree(tmp_path / "MSRA", frames=2, seed=2)
    path = root / "P6" / "RP" / "000001_depth.bin"
    path.write_bytes(path.read_bytes()[:-8])
    with pytest.raises(ValueError, match=r"P6[/\\]RP[/\\]000001_depth.bin: truncated"):
        preprocess(root, tmp_path / "a", workers=2, progress=False)
    s = FrameStore.open(preprocess(root, tmp_path / "b", skip_bad=True, workers=2, progress=False))
    assert len(s) == 9 * 17 * 2 - 1 and s.manifest["skipped"] == 1 and "000001_depth.bin" in s.manifest["skipped_items"][0]
    assert s.manifest["skipped_files"] == [str(path)] and s.manifest["skipped_files_total"] == 1
    # an all-zero crop is refused too (it has no reference point)
    empty = root / "P0" / "1" / "000000_depth.bin"
    raw = bytearray(empty.read_bytes())
    raw[24:] = bytes(len(raw) - 24)
    empty.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="no hand pixels"):
        preprocess(root, tmp_path / "c", workers=1, progress=False)


def test_centers(tree, tmp_path):
    data = read_msra(tree)
    counts = np.bincount(data.subject, minlength=9)
    starts = np.concatenate([[0], np.cumsum(counts)])
    refs = reference_points(data.depth, data.boxes, data.offsets) + 2.0
    folder = tmp_path / "center"
    folder.mkdir()
    for k in range(9):
        lines = [f"{x!r} {y!r} {z!r}" for x, y, z in refs[starts[k]:starts[k + 1]].tolist()]
        if k == 1:
            lines[0] = "invalid"
        (folder / f"center_test_{k}_refined.txt").write_text("\n".join(lines) + "\n")
    rc = main(["preprocess", str(tree), str(tmp_path / "store"), "--centers", str(folder), "--quiet"])
    assert rc == 0
    s = FrameStore.open(tmp_path / "store", refs="centers")
    expect = refs.copy()
    expect[starts[1]] = np.nan
    np.testing.assert_array_equal(s.refs, expect)
    assert s.manifest["ref_sources"]["centers"]["invalid"] == 1
    (folder / "center_test_8_refined.txt").write_text("1 2 300\n")
    rc = main(["preprocess", str(tree), str(tmp_path / "store2"), "--centers", str(folder), "--quiet"])
    assert rc == 2  # count mismatch, reported before any work starts
    assert not partial_path(tmp_path / "store2").exists()


def test_cli_missing_folder(tmp_path, capsys):
    assert main(["preprocess", str(tmp_path / "nope"), str(tmp_path / "store"), "--quiet"]) == 2
    assert "nope does not exist" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# `fastv2c voxelize STORE OUT`: grids on disk

from fastv2c.store.voxelize import VoxelFile, voxelize_store  # noqa: E402
from fastv2c.spec import PAPER_AUGMENTATION, VoxelGrid, augmentation_params  # noqa: E402
from fastv2c.voxel.reference import voxelize_depth  # noqa: E402

SMALL = VoxelGrid(grid=24, margin=2)


@pytest.mark.parametrize("fmt", ["compact", "dense"])
def test_voxelize_matches_reference_and_resumes(baseline, tmp_path, fmt):
    s = FrameStore.open(baseline)
    full = voxelize_store(s, tmp_path / "full", fmt=fmt, grid=SMALL, augment=True, seed=4, epoch=2, chunk=64,
                          progress=False)
    out = tmp_path / "resumed"
    assert voxelize_store(s, out, fmt=fmt, grid=SMALL, augment=True, seed=4, epoch=2, chunk=64, max_chunks=3,
                          progress=False) is None
    assert not out.exists()
    with pytest.raises(ValueError, match="different settings"):
        voxelize_store(s, out, fmt=fmt, grid=SMALL, augment=True, seed=5, epoch=2, chunk=64, progress=False)
    assert voxelize_store(s, out, fmt=fmt, grid=SMALL, augment=True, seed=4, epoch=2, chunk=64, progress=False) == out
    for name in sorted(p.name for p in full.iterdir() if p.suffix == ".npy"):
        assert (full / name).read_bytes() == (out / name).read_bytes(), name
    vf = VoxelFile(out)
    assert len(vf) == len(s)
    aug = augmentation_params(4, 2, np.arange(len(s)), PAPER_AUGMENTATION)
    np.testing.assert_array_equal(vf.aug, aug)
    pick = [0, 77, len(s) - 1]
    g = s.gather(pick)
    expect = voxelize_depth(g["depth"], g["boxes"], g["offsets"], g["refs"], aug[pick], grid=SMALL)
    for k, i in enumerate(pick):
        np.testing.assert_array_equal(vf.grid(i), expect[k])
    with pytest.raises(FileExistsError):
        voxelize_store(s, out, fmt=fmt, grid=SMALL, progress=False)


def test_voxelize_cli(baseline, tmp_path):
    assert main(["voxelize", str(baseline), str(tmp_path / "v"), "--grid", "16", "--margin", "2", "--quiet"]) == 0
    vf = VoxelFile(tmp_path / "v")
    assert vf.kind == "compact" and vf.indices.dtype == np.int32 and vf.offsets.dtype == np.int64
    assert vf.offsets.shape == (len(FrameStore.open(baseline)) + 1,) and np.all(np.diff(vf.offsets) > 0)
    assert main(["voxelize", str(tmp_path / "nostore"), str(tmp_path / "w"), "--quiet"]) == 2


def test_segment_full_frames(tmp_path):
    """--segment: full 320 x 240 frames (hand + a far wall + a speck) -> the reference segmentation."""
    from fastv2c.datasets.msra_format import GESTURES, SUBJECTS, write_depth_bin, write_joint_txt
    from fastv2c.voxel.reference import segment_hand

    rng = np.random.default_rng(8)
    root = tmp_path / "MSRA"
    images = []
    for subject in SUBJECTS:
        for gesture in GESTURES:
            folder = root / subject / gesture
            folder.mkdir(parents=True)
            image = np.full((240, 320), 700.0, np.float32)
            image[rng.random((240, 320)) < 0.05] = 0
            u, v = int(rng.integers(40, 260)), int(rng.integers(40, 180))
            yy, xx = np.mgrid[0:240, 0:320]
            hand = (yy - v) ** 2 / 400 + (xx - u) ** 2 / 250 < 1
            image[hand] = np.round(300 + 0.2 * (xx[hand] - u))
            image[5, 5] = 600.0  # inside the band only if the band were 300 mm deep
            write_depth_bin(folder / "000000_depth.bin", image, np.array([0, 0, 320, 240]))
            write_joint_txt(folder / "joint.txt", np.full((1, 21, 3), 300.0, np.float32))
            images.append(image)
    for backend in ("cpp", "numpy"):
        s = FrameStore.open(preprocess(root, tmp_path / backend, segment=True, backend=backend, progress=False))
        assert s.manifest["segmented"] and s.depth.dtype == np.uint16
        for i in (0, 77, 152):
            crop, box = segment_hand(images[i])
            np.testing.assert_array_equal(s.boxes[i], box)
            np.testing.assert_array_equal(s.crop(i), crop)
        assert np.all(s.refs[:, 2] < 340)  # the wall does not pull the centre back


def test_centers_follow_skipped_frames(tmp_path):
    """With --skip-bad, each kept frame still gets its own line of the center file."""
    root = write_tree(tmp_path / "MSRA", frames=2, seed=21)
    (root / "P0" / "3" / "000000_depth.bin").unlink()
    n = 9 * 17 * 2
    lines = [f"{i}.5 -{i}.25 {300 + i}" for i in range(n)]
    (tmp_path / "centers.txt").write_text("\n".join(lines) + "\n")
    s = FrameStore.open(preprocess(root, tmp_path / "store", centers=tmp_path / "centers.txt", skip_bad=True,
                                   workers=2, progress=False), refs="centers")
    gone = 2 * 2  # P0, gesture "3" (third), frame 0
    keep = np.delete(np.arange(n), gone)
    np.testing.assert_array_equal(s.refs[:, 2], 300.0 + keep)
    assert len(s) == n - 1 and s.manifest["skipped"] == 1


def test_centers_follow_a_sequence_skipped_whole(tmp_path):
    """A joint.txt whose count line (3) disagrees with its rows (2) leaves its sequence out; the three
    center lines its count line claims are passed over, so every later frame keeps its own line.
    (The old chunk counted such a sequence as 0 frames, shifting every later center by 3.)"""
    root = write_tree(tmp_path / "MSRA", frames=2, seed=22)
    path = root / "P0" / "3" / "joint.txt"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(["3"] + lines[1:]) + "\n")
    n = 9 * 17 * 2 + 1  # the center file follows the count lines
    (tmp_path / "centers.txt").write_text("".join(f"{i}.5 -{i}.25 {300 + i}\n" for i in range(n)))
    s = FrameStore.open(preprocess(root, tmp_path / "store", centers=tmp_path / "centers.txt", skip_bad=True,
                                   workers=2, progress=False), refs="centers")
    keep = np.delete(np.arange(n), np.arange(2 * 2, 2 * 2 + 3))  # P0/3 (third gesture): lines 4, 5, 6
    np.testing.assert_array_equal(s.refs[:, 2], 300.0 + keep)
    assert s.manifest["skipped"] == 2 and s.manifest["skipped_files"] == [str(path)]


def test_centers_refuse_to_skip_a_sequence_of_unknown_count(tmp_path):
    """With --centers, a count line that cannot be read stays an error under --skip-bad: the center
    lines are mapped by every sequence's count."""
    root = write_tree(tmp_path / "MSRA", frames=1, seed=23)
    (root / "P5" / "T" / "joint.txt").write_text("2.0\n")
    with pytest.raises(ValueError, match=r"P5[/\\]T[/\\]joint.txt: line 1 .*cannot be skipped"):
        preprocess(root, tmp_path / "store", centers=tmp_path / "centers.txt", skip_bad=True, progress=False)
    assert not partial_path(tmp_path / "store").exists()
