"""Outputs get the mode the user's umask gives them, as a plain ``open()`` would: a colleague can read
a store's manifest and a run's weights under umask 022, nobody else can under 077."""

import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from fastv2c.files import current_umask, save_npy_atomic, write_json_atomic, write_text_atomic


@pytest.fixture
def umask():
    """Set the process umask for one test, and put the old one back."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda mask: os.umask(mask)
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_atomic_writes_follow_the_umask(tmp_path, umask, mask):
    umask(mask)
    assert current_umask() == mask
    written = [write_text_atomic(tmp_path / "a.txt", "x"), write_json_atomic(tmp_path / "b.json", {"a": 1}),
               save_npy_atomic(tmp_path / "c.npy", np.zeros(3))]
    for path in written:
        assert _mode(path) == 0o666 & ~mask, (path, oct(_mode(path)))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_replacing_a_file_takes_the_umask_not_the_old_mode(tmp_path, umask):
    umask(0o022)
    path = write_text_atomic(tmp_path / "a.txt", "old")
    os.chmod(path, 0o600)
    write_text_atomic(path, "new")
    assert _mode(path) == 0o644


@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_every_file_of_a_store_and_a_run_follows_the_umask(tmp_path, mask):
    """A real synth -> preprocess -> train chain in a child process started with ``mask``: every file
    and folder it made has exactly the mode the umask gives."""
    script = f"""
import os
os.umask({mask:#o})
from fastv2c.synth.generator import SynthOptions, generate
from fastv2c.store.build import preprocess
from fastv2c.cli import main
root = {str(tmp_path)!r}
generate(root + "/msra", SynthOptions(seed=3, frames_per_sequence=1), workers=1, progress=False)
preprocess(root + "/msra", root + "/store", workers=1, progress=False)
rc = main(["train", root + "/store", "--out", root + "/run", "--test-subject", "1", "--grid", "16",
           "--max-steps", "2", "--batch-size", "2", "--no-progress", "--workers", "0"])
raise SystemExit(rc)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    folders = [p for p in tmp_path.rglob("*") if p.is_dir()]
    names = {p.name for p in files}
    assert {"manifest.json", "model.safetensors", "metrics.jsonl", "depth.npy"} <= names, sorted(names)
    wrong = [(str(p.relative_to(tmp_path)), oct(_mode(p))) for p in files if _mode(p) != 0o666 & ~mask]
    assert not wrong, wrong
    wrong = [(str(p.relative_to(tmp_path)), oct(_mode(p))) for p in folders if _mode(p) != 0o777 & ~mask]
    assert not wrong, wrong
