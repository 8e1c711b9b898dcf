"""Values beyond what a hand can be (issue 24, items 3 and 9).

A joint that overflows float32 (``1e300`` in a joint.txt) or lies beyond 10 m, and a depth beyond
65535 mm (or ``1e30``) in a ``_depth.bin``, are one error naming the file (and the line), or under
``skip_bad`` a skip that is counted: never a frame dropped without a word, never an abort that
``--skip-bad`` cannot get past. A training run whose loss is not finite stops, saying at which step.
"""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.datasets import layouts, msra
from fastv2c.datasets import msra_format as mf
from fastv2c.store.frame_store import FrameStore, record_checksums
MAX_JOINT_MM = 10_000.0  # fastv2c.spec.MAX_JOINT_MM (a literal, so the old code can run this file)
from test_msra_reader import write_tree

FRAMES = 2


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("range") / "MSRA", frames=FRAMES, seed=24)


def copy_tree(tree: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(tree, tmp_path / "MSRA"))


def set_joint_value(folder: Path, line: int, value: str) -> Path:
    """Put ``value`` as the first number of data line ``line`` (1-based, as in the file) of a joint.txt."""
    path = folder / mf.JOINT_FILE
    lines = path.read_text().splitlines()
    numbers = lines[line - 1].split()
    numbers[0] = value
    lines[line - 1] = " ".join(numbers)
    path.write_text("\n".join(lines) + "\n")
    return path


def set_depth_value(path: Path, value: float) -> None:
    """Put ``value`` in the first hand pixel of a _depth.bin."""
    raw = path.read_bytes()
    crop = np.frombuffer(raw[mf.HEADER_BYTES:], "<f4").copy()
    crop[np.flatnonzero(crop > 0)[0]] = value
    path.write_bytes(raw[:mf.HEADER_BYTES] + crop.tobytes())


def one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


# --- item 3: joints -------------------------------------------------------------------------------

@pytest.mark.parametrize("value", ["1e300", "-1e300", "3e38", "10000.5"])
def test_a_joint_out_of_range_is_named_with_its_line(tree, tmp_path, value):
    """1e300 was cast to inf and its frame dropped with '0 skipped'; 3e38 (a float32) went on to train as inf."""
    root = copy_tree(tree, tmp_path)
    path = set_joint_value(root / "P2" / "5", 3, value)  # frame 1's line
    seq = msra.Sequence(2, 4, path.parent)
    with pytest.raises(ValueError, match=re.escape(f"{path}: line 3 holds a value beyond the 10000 mm (10 m)") + ".*"
                       + re.escape(f"(joint 0 x = {float(value):g} mm")):
        msra.read_sequence(seq)
    data = msra.read_sequence(seq, skip_bad=True)
    assert list(data.frame) == [0]
    assert [(s.files, s.frames) for s in data.skipped] == [((str(path),), 1)]
    assert "line 3" in data.skipped[0].message and "frame 1 skipped" in data.skipped[0].message


def test_the_joint_limit_itself_is_a_joint(tree, tmp_path):
    root = copy_tree(tree, tmp_path)
    set_joint_value(root / "P2" / "5", 2, f"{-MAX_JOINT_MM:.1f}")
    data = msra.read_sequence(msra.Sequence(2, 4, root / "P2" / "5"))
    assert len(data) == FRAMES and data.joints[0, 0, 0] == -MAX_JOINT_MM


def test_preprocess_names_or_counts_a_joint_beyond_float32(tree, tmp_path, capsys):
    root = copy_tree(tree, tmp_path)
    path = set_joint_value(root / "P0" / "1", 2, "1e300")
    err = one_line_error(capsys, ["preprocess", str(root), str(tmp_path / "S"), "--workers", "1", "--quiet"])
    assert f"{path}: line 2 holds a value beyond" in err and "(joint 0 x = 1e+300 mm" in err
    assert not (tmp_path / "S").exists()
    assert main(["preprocess", str(root), str(tmp_path / "S2"), "--workers", "1", "--quiet", "--skip-bad"]) == 0
    assert "1 skipped" in capsys.readouterr().out
    manifest = FrameStore.open(tmp_path / "S2").manifest
    assert manifest["frames"] == 9 * 17 * FRAMES - 1 and manifest["skipped"] == 1
    assert manifest["skipped_files"] == [str(path)]


def test_the_writer_refuses_what_the_reader_refuses(tmp_path):
    joints = np.full((1, 21, 3), 300.0)
    joints[0, 4, 1] = 2e4
    with pytest.raises(ValueError, match=r"frame 0 holds a value beyond .* \(joint 4 y = 20000 mm"):
        mf.write_joint_txt(tmp_path / "joint.txt", joints)
    assert not (tmp_path / "joint.txt").exists()


def label_lines(names, rows) -> str:
    return "".join(f"{n} " + " ".join(f"{v:g}" for v in row) + "\n" for n, row in zip(names, rows))


def test_label_files_of_the_other_data_sets_name_the_line(tmp_path):
    from fastv2c.datasets import ICVL
    rows = np.full((3, 63), 300.0)
    rows[1, 5] = 1e300  # joint 1 z
    path = tmp_path / "Training_Annotation.txt"
    path.write_text(label_lines(["a.png", "b.png", "c.png"], rows))
    with pytest.raises(ValueError, match=re.escape(f"{path}, line 2: a value beyond") + ".*" + re.escape("(joint 1 z = 1e+300 mm")):
        layouts.read_hands2017_labels(path)
    uvd = np.tile([160.0, 120.0, 300.0], (2, ICVL.joints, 1))
    uvd[1, 2, 2] = 3e38  # a depth of 3e38 mm
    icvl = tmp_path / "labels.txt"
    icvl.write_text(label_lines(["x.png", "y.png"], uvd.reshape(2, -1)))
    with pytest.raises(ValueError, match=re.escape(f"{icvl}, line 2: a value beyond") + ".*" + re.escape("(joint 2 z = 3e+38 mm")):
        layouts.read_icvl_labels(icvl)


# --- item 3: a loss that is not finite ------------------------------------------------------------

def test_training_stops_at_the_first_step_whose_loss_is_not_finite(tiny_store, tmp_path, capsys):
    """Joints at 3e38 mm (a float32, beyond 10 m) in a store: the old run logged 'loss: inf' and finished."""
    store = Path(shutil.copytree(tiny_store, tmp_path / "S"))
    joints = np.load(store / "joints.npy")
    joints[:] = 3e38
    np.save(store / "joints.npy", joints)
    record_checksums(store)  # a store damaged consistently: only the loss can tell
    out = tmp_path / "run"
    err = one_line_error(capsys, ["train", str(store), "--test-subject", "0", "--out", str(out), "--grid", "16",
                                  "--epochs", "1", "--batch-size", "4", "--max-steps", "3", "--log-every", "2",
                                  "--eval-frames", "0", "--threads", "2", "--no-progress"])
    assert "training loss is inf at step 1" in err
    assert not (out / "model.safetensors").exists()
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["event"] == "loss_not_finite" and records[-1]["step"] == 1


# --- item 9: depths -------------------------------------------------------------------------------

@pytest.mark.parametrize("value", [70000.0, 1e30, np.nextafter(np.float32(65535), np.float32(np.inf))])
def test_a_depth_beyond_65535_names_its_file_and_is_skipped_under_skip_bad(tree, tmp_path, capsys, value):
    """The old run aborted even under --skip-bad, with 'found 70000.0 at frame 0, pixel 73' (no file named)."""
    root = copy_tree(tree, tmp_path)
    path = root / "P6" / "TIP" / "000001_depth.bin"
    set_depth_value(path, float(value))
    err = one_line_error(capsys, ["preprocess", str(root), str(tmp_path / "S"), "--workers", "2", "--quiet"])
    assert f"{path}: depth at crop row" in err and "at most 65535 mm" in err
    assert main(["preprocess", str(root), str(tmp_path / "S2"), "--workers", "2", "--quiet", "--skip-bad"]) == 0
    manifest = FrameStore.open(tmp_path / "S2").manifest
    assert manifest["skipped"] == 1 and manifest["skipped_files"] == [str(path)]
    assert manifest["frames"] == 9 * 17 * FRAMES - 1


def test_65535_itself_is_a_depth(tree, tmp_path):
    root = copy_tree(tree, tmp_path)
    path = root / "P6" / "TIP" / "000001_depth.bin"
    set_depth_value(path, 65535.0)
    crop, _, _ = mf.read_depth_bin(path)
    assert crop.max() == 65535.0
    assert len(msra.read_sequence(msra.Sequence(6, 15, path.parent))) == FRAMES


def test_the_depth_writer_refuses_what_the_reader_refuses(tmp_path):
    with pytest.raises(ValueError, match="at most 65535 mm"):
        mf.write_depth_bin(tmp_path / "000000_depth.bin", np.full((2, 2), 7e4, np.float32), [0, 0, 2, 2])
