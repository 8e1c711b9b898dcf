"""The pretrained pair loads from the installed package, from any working directory, and a damaged or
missing file is a named error, not a model with wrong weights."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fastv2c.nn import weights as W

ROOT = Path(__file__).resolve().parent.parent


def test_the_shipped_files_match_their_listed_sha256():
    model, localizer = W.shipped_weights()
    assert (model, localizer) == (W.SHIPPED_MODEL, W.SHIPPED_LOCALIZER)
    listed = W._read_sums(W.SHIPPED_SUMS)
    assert set(listed) == {p.name for p in W.SHIPPED_WEIGHTS_DIR.glob("*.safetensors")}


@pytest.fixture
def copied_weights(tmp_path, monkeypatch):
    """The shipped folder copied, and the package pointed at the copy (to damage it safely)."""
    folder = Path(shutil.copytree(W.SHIPPED_WEIGHTS_DIR, tmp_path / "weights"))
    monkeypatch.setattr(W, "SHIPPED_MODEL", folder / W.SHIPPED_MODEL.name)
    monkeypatch.setattr(W, "SHIPPED_LOCALIZER", folder / W.SHIPPED_LOCALIZER.name)
    monkeypatch.setattr(W, "SHIPPED_SUMS", folder / W.SHIPPED_SUMS.name)
    return folder


def test_a_flipped_byte_is_a_named_error(copied_weights):
    from fastv2c.runtime.estimator import HandPoseEstimator
    path = copied_weights / "model.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(W.DamagedWeights, match=r"model\.safetensors are damaged: sha256 .* reinstall"):
        HandPoseEstimator.from_pretrained(device="cpu")


def test_a_missing_file_or_checksum_list_is_a_named_error(copied_weights):
    (copied_weights / "loc-fold3.safetensors").unlink()
    with pytest.raises(W.DamagedWeights, match=r"loc-fold3\.safetensors are missing"):
        W.shipped_weights()
    (copied_weights / "SHA256SUMS").write_text("not a checksum line\n")
    with pytest.raises(W.DamagedWeights, match="not a sha256sum line"):
        W.shipped_weights()
    (copied_weights / "SHA256SUMS").unlink()
    with pytest.raises(W.DamagedWeights, match="cannot read the shipped weights' checksums"):
        W.shipped_weights()


def test_from_pretrained_in_a_folder_outside_the_repository(tmp_path):
    """A child process whose working directory is not the checkout: the pair loads with its localizer."""
    code = ("import fastv2c; e = fastv2c.HandPoseEstimator.from_pretrained(device='cpu'); "
            "print(e.ref_source, e.grid.grid, e.config['test_subject'])")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["loc-fold3", "88", "3"]


def test_predict_without_a_checkpoint_uses_the_pretrained_pair(tiny_store, tmp_path):
    from fastv2c.cli import main
    from fastv2c.store.frame_store import FrameStore
    store = FrameStore.open(tiny_store)
    i = int(np.flatnonzero(np.asarray(store.subject) == 3)[0])
    left, top, right, bottom = (int(v) for v in np.asarray(store.boxes)[i])
    full = np.zeros((240, 320), np.float32)
    full[top:bottom, left:right] = np.asarray(store.crop(i))
    np.save(tmp_path / "frame.npy", full)
    out = tmp_path / "joints.json"
    assert main(["predict", str(tmp_path / "frame.npy"), "--out", str(out), "--device", "cpu"]) == 0
    saved = json.loads(out.read_text())
    assert saved["checkpoint"] == str(W.SHIPPED_MODEL)
    err = np.linalg.norm(np.asarray(saved["frames"][0]["joints_mm"]) - np.asarray(store.joints)[i], axis=-1).mean()
    assert err < 20.0, err


def test_predict_with_only_a_checkpoint_says_the_files_are_missing(capsys):
    from fastv2c.cli import main
    assert main(["predict", str(W.SHIPPED_MODEL)]) == 2
    assert "no depth files given after the checkpoint" in capsys.readouterr().err
