"""Every job that reads a store verifies it first, and ``--resume`` knows which store it trained on
(issue 24, items 5 and 7).

``train``, ``evaluate`` and ``localize`` compare the arrays they read with the checksums in the
manifest before any work: a flipped byte in depth, joints, refs or offsets, ``subject.npy`` swapped
with ``gesture.npy`` (which passed silently and changed the split) or a file cut to 0 bytes (an
``EOFError`` traceback) is one line naming the file, rc 2; ``--no-verify`` skips the check. A
manifest without ``checksums`` is UNVERIFIABLE to ``fastv2c check`` (rc 1). A checkpoint records
the store's identity, and a resume on another store of the same size is refused, naming it.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.store.frame_store import FrameStore, record_checksums

RUN = ["--grid", "16", "--epochs", "1", "--batch-size", "4", "--eval-frames", "0", "--threads", "2", "--no-progress"]


@pytest.fixture
def store(tiny_store, tmp_path):
    return Path(shutil.copytree(tiny_store, tmp_path / "S"))


@pytest.fixture(scope="module")
def model(tiny_store, tmp_path_factory):
    """A network trained for 2 steps with subject 0 held out (what evaluate needs)."""
    out = tmp_path_factory.mktemp("verify_model") / "run"
    assert main(["train", str(tiny_store), "--test-subject", "0", "--out", str(out), "--max-steps", "2", *RUN]) == 0
    return out / "model.safetensors"


def flip_last_byte(file: Path) -> None:
    raw = bytearray(file.read_bytes())
    raw[-1] ^= 0xFF  # array data, never the .npy header
    file.write_bytes(bytes(raw))


def flip_middle_offset(file: Path) -> None:
    """The low byte of a middle offset: two crops change size, the total stays (no structural check sees it)."""
    raw = bytearray(file.read_bytes())
    raw[(len(raw) // 2) & ~7] ^= 0x01  # past the 128-byte header, int64-aligned
    file.write_bytes(bytes(raw))


def swap(a: Path, b: Path) -> None:
    tmp = a.with_name("swap.tmp")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


DAMAGE = {
    "depth": (lambda s: flip_last_byte(s / "depth.npy"), "depth.npy differs from its checksum"),
    "joints": (lambda s: flip_last_byte(s / "joints.npy"), "joints.npy differs from its checksum"),
    "refs": (lambda s: flip_last_byte(s / "refs_com.npy"), "refs_com.npy differs from its checksum"),
    "offsets": (lambda s: flip_last_byte(s / "offsets.npy"), "offsets.npy differs from its checksum"),
    "offsets-middle": (lambda s: flip_middle_offset(s / "offsets.npy"), "offsets.npy differs from its checksum"),
    "subject-gesture-swapped": (lambda s: swap(s / "subject.npy", s / "gesture.npy"),
                                "subject.npy differs from its checksum"),
    "depth-0-bytes": (lambda s: (s / "depth.npy").write_bytes(b""), "depth.npy differs from its checksum"),
    "joints-0-bytes": (lambda s: (s / "joints.npy").write_bytes(b""), "joints.npy differs from its checksum"),
}


def one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_train_evaluate_and_localize_refuse_a_damaged_store(store, model, tmp_path, capsys, case):
    spoil, message = DAMAGE[case]
    spoil(store)
    with pytest.raises(ValueError, match=message):
        FrameStore.open(store, verify=True)
    err = one_line_error(capsys, ["train", str(store), "--test-subject", "0", "--out", str(tmp_path / "run"),
                                  "--max-steps", "1", *RUN])
    assert message in err and str(store) in err
    assert not (tmp_path / "run" / "model.safetensors").exists()
    err = one_line_error(capsys, ["evaluate", str(model), str(store), "--test-subject", "0", "--out",
                                  str(tmp_path / "eval"), "--no-progress"])
    assert message in err
    assert not (tmp_path / "eval" / "fold0.json").exists()
    err = one_line_error(capsys, ["localize", str(store), "--test-subject", "0", "--epochs", "1", "--no-progress"])
    assert message in err
    assert "loc-fold0" not in json.loads((store / "manifest.json").read_text())["ref_sources"]


@pytest.mark.parametrize("name", ["depth.npy", "joints.npy", "offsets.npy", "refs_com.npy", "subject.npy"])
def test_an_array_cut_to_0_bytes_is_named_everywhere(store, model, tmp_path, capsys, name):
    """The old check, open, train and evaluate died of 'EOFError: No data left in file' (a traceback)."""
    (store / name).write_bytes(b"")
    assert main(["check", str(store)]) == 1
    out = capsys.readouterr().out
    assert f"DAMAGED ({name})" in out and "empty (0 bytes)" in out
    with pytest.raises(ValueError, match=f"{name} is unreadable or truncated \\(empty \\(0 bytes\\)\\)"):
        FrameStore.open(store)  # not verified: named when it is mapped
    for argv in (["train", str(store), "--test-subject", "0", "--out", str(tmp_path / "run"), "--max-steps", "1",
                  "--no-verify", *RUN],
                 ["evaluate", str(model), str(store), "--test-subject", "0", "--out", str(tmp_path / "e"),
                  "--no-progress", "--no-verify"]):
        assert f"{name} is unreadable or truncated (empty (0 bytes))" in one_line_error(capsys, argv)


def test_a_manifest_without_checksums_is_unverifiable(store, tmp_path, capsys):
    manifest = json.loads((store / "manifest.json").read_text())
    del manifest["checksums"]
    (store / "manifest.json").write_text(json.dumps(manifest))
    assert main(["check", str(store)]) == 1  # the old check passed it with rc 0
    out = capsys.readouterr().out
    assert "UNVERIFIABLE" in out and "UNRECORDED" in out and "DAMAGED" not in out
    err = one_line_error(capsys, ["train", str(store), "--test-subject", "0", "--out", str(tmp_path / "run"),
                                  "--max-steps", "1", *RUN])
    assert "records no checksum for depth.npy" in err and "--no-verify" in err
    assert main(["train", str(store), "--test-subject", "0", "--out", str(tmp_path / "run"), "--max-steps", "1",
                 "--no-verify", *RUN]) == 0


def test_no_verify_skips_the_check(store, tmp_path):
    flip_last_byte(store / "joints.npy")  # a label's last bit: training runs, only the check can tell
    assert main(["train", str(store), "--test-subject", "0", "--out", str(tmp_path / "run"), "--max-steps", "1",
                 "--no-verify", *RUN]) == 0


# --- item 7: the store a checkpoint trained on ----------------------------------------------------

@pytest.fixture
def stopped_run(tiny_store, tmp_path):
    """A run stopped at step 2 with a checkpoint (--checkpoint-every 1), and its arguments."""
    out = tmp_path / "run"
    args = ["--test-subject", "0", "--out", str(out), "--checkpoint-every", "1", *RUN]
    assert main(["train", str(tiny_store), "--max-steps", "2", *args]) == 0
    assert (out / "checkpoint.pt").is_file()
    return out, args


def relabelled_copy(tiny_store, dst: Path) -> Path:
    """A store of the same size and split whose joints differ by 1 mm (another data set seed, say)."""
    shutil.copytree(tiny_store, dst)
    joints = np.load(dst / "joints.npy")
    np.save(dst / "joints.npy", joints + np.float32(1.0))
    record_checksums(dst)
    return dst


def test_resume_refuses_another_store_of_the_same_size(tiny_store, stopped_run, tmp_path, capsys):
    out, args = stopped_run
    other = relabelled_copy(tiny_store, tmp_path / "other")
    err = one_line_error(capsys, ["train", str(other), "--max-steps", "4", "--resume", *args])
    assert "--resume" in err and str(other) in err and "identity" in err and "other frames or labels" in err
    assert json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])["step"] <= 2


def test_resume_takes_the_same_store_at_another_path(tiny_store, stopped_run, tmp_path, capsys):
    out, args = stopped_run
    moved = Path(shutil.copytree(tiny_store, tmp_path / "moved"))
    assert main(["train", str(moved), "--max-steps", "4", "--resume", *args]) == 0
    assert "resumed at step 2" in capsys.readouterr().err


def test_resume_refuses_a_thread_count_change_unless_allowed(tiny_store, stopped_run, capsys):
    """--threads changes the weights (torch's CPU reductions round by thread count): part of the recipe."""
    out, args = stopped_run
    changed = [a if a != "2" or args[i - 1] != "--threads" else "1" for i, a in enumerate(args)]
    err = one_line_error(capsys, ["train", str(tiny_store), "--max-steps", "4", "--resume", *changed])
    assert "threads=2" in err and "--threads 2" in err and "--allow-change threads" in err
    assert main(["train", str(tiny_store), "--max-steps", "4", "--resume", "--allow-change", "threads", *changed]) == 0
    config = json.loads(next(line for line in (out / "metrics.jsonl").read_text().splitlines()
                             if '"config_change"' in line))
    assert config["changes"] == [{"step": 2, "field": "threads", "was": 2, "now": 1}]


def test_threads_have_one_rule(tmp_path, capsys):
    for bad in ("0", "-1", "1000000"):
        err = one_line_error(capsys, ["train", str(tmp_path / "S"), "--test-subject", "0", "--threads", bad,
                                      "--out", str(tmp_path / "run")])
        assert f"threads must be a positive integer of at most 1024, or None for all cores; got {bad}" in err
