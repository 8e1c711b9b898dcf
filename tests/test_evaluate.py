"""Evaluation end to end on a tiny store with a tiny (grid 16) network: every frame, exact mm, files, resume."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fastv2c.eval import evaluate as E
from fastv2c.eval import folds as F
from fastv2c.train import TrainConfig
from fastv2c.eval import metrics
from fastv2c.nn.weights import save_safetensors
from fastv2c.store.build import preprocess
from fastv2c.store.frame_store import FrameStore
from fastv2c.nn.model import FastV2CNet
from fastv2c.voxel.reference import target_to_joints, voxelize_depth
from fastv2c.spec import VoxelGrid
from test_msra_reader import write_tree

torch.set_num_threads(2)
GRID = 16


def tiny_config(test_subject, ref_source="com"):
    return dict(grid=GRID, cube_mm=200.0, margin=4, joints=21, head="dense",
                intrinsics=dict(fx=241.42, fy=241.42, cx=160.0, cy=120.0, width=320, height=240),
                ref_source=ref_source, test_subject=test_subject, augment=None, seed=0)


def tiny_model(seed=0):
    torch.manual_seed(seed)
    model = FastV2CNet(grid=GRID)
    with torch.no_grad():  # outputs of O(0.1), so the mm values are not all the reference point
        for m in model.modules():
            if isinstance(m, (torch.nn.Conv3d, torch.nn.Linear)):
                m.weight.normal_(0.0, 2.0 / np.sqrt(m.weight[0].numel()))
                m.bias.normal_(0.0, 0.2)
    return model.eval()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    base = tmp_path_factory.mktemp("evaluate")
    root = write_tree(base / "MSRA", frames=2, seed=3)
    return preprocess(root, base / "store", workers=1, progress=False)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "fold2" / "model.safetensors"
    save_safetensors(path, tiny_model().state_dict(), tiny_config(2))
    return path


def test_every_test_frame_is_evaluated_in_exact_mm(store, checkpoint, tmp_path):
    # batch 5 over 34 frames: the last batch has 4 frames, and it must be evaluated too.
    r = E.evaluate_fold(checkpoint, store, 2, out_dir=tmp_path, batch_size=5, backend="numpy", progress=False)
    s = FrameStore.open(store)
    _, test_idx = s.split(2)
    assert r["frames_evaluated"] == r["frames_in_fold"] == len(test_idx) == 34
    pred = np.load(tmp_path / "fold2_joints.npy")
    assert pred.shape == (34, 21, 3) and pred.dtype == np.float32
    # Recompute by hand: voxelize (identity), forward, exact inverse transform.
    g = VoxelGrid(grid=GRID)
    b = s.gather(test_idx)
    vox = voxelize_depth(b["depth"], b["boxes"], b["offsets"], b["refs"], grid=g, dtype=np.float32)
    model = tiny_model()
    with torch.no_grad():
        y = model(torch.from_numpy(vox)).double().numpy()
    want = target_to_joints(y, b["refs"], None, grid=g)
    np.testing.assert_allclose(pred, want, rtol=0, atol=1e-3)
    assert np.std(want - b["refs"][:, None, :]) > 1.0  # the network moved the joints off the ref point
    assert r["mean_error_mm"] == pytest.approx(metrics.mean_joint_error(want, s.joints[test_idx]), rel=1e-5)
    saved = json.loads((tmp_path / "fold2.json").read_text())
    assert saved["mean_error_mm"] == pytest.approx(r["mean_error_mm"])
    assert saved["ref_source"] == "com" and saved["grid"] == GRID
    assert all(saved[key] > 0 for key in ("load_s", "seconds", "write_s"))  # where a fold's time went
    assert len(saved["success_fraction"]) == 81 and len(saved["per_joint_error_mm"]) == 21
    for name in ("fold2_per_joint.png", "fold2_success.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert not list(tmp_path.glob(".*tmp*"))


def test_fast_path_gives_the_same_joints_on_the_cpu(store, checkpoint, tmp_path, monkeypatch):
    # float32 here, so the plumbing is checked exactly (this untrained net's large random weights
    # amplify bf16 rounding; bf16 accuracy: test_inference.py and test_shipped_weights.py)
    import fastv2c.runtime.predictor as inference
    monkeypatch.setattr(inference, "cpu_has_bf16", lambda: False)
    exact = E.evaluate_fold(checkpoint, store, 2, out_dir=tmp_path / "exact", backend="numpy", progress=False)
    fast = E.evaluate_fold(checkpoint, store, 2, out_dir=tmp_path / "fast", backend="numpy", progress=False,
                           fast=True)
    assert fast["fast"] and not exact["fast"]
    got, want = (np.load(tmp_path / d / "fold2_joints.npy") for d in ("fast", "exact"))
    err = np.linalg.norm(got - want, axis=-1)
    assert err.max() < 1e-3, (err.max(), err.mean())
    assert fast["mean_error_mm"] == pytest.approx(exact["mean_error_mm"], abs=1e-3)


def test_max_frames_subset(store, checkpoint, tmp_path):
    r = E.evaluate_fold(checkpoint, store, 2, out_dir=tmp_path, max_frames=5, progress=False)
    assert r["frames_evaluated"] == 5 and r["subset"] and r["frames_in_fold"] == 34


def test_fold_mismatch_is_refused(store, checkpoint, tmp_path):
    with pytest.raises(ValueError, match="held out"):
        E.evaluate_fold(checkpoint, store, 3, out_dir=tmp_path, progress=False)


def test_missing_ref_source_is_named(store, tmp_path):
    path = tmp_path / "m.safetensors"
    save_safetensors(path, tiny_model().state_dict(), tiny_config(2, ref_source="loc-fold2"))
    with pytest.raises(ValueError, match="loc-fold2"):
        E.evaluate_fold(path, store, 2, out_dir=tmp_path, progress=False)


def test_missing_files(store, tmp_path):
    with pytest.raises(FileNotFoundError):
        E.evaluate_fold(tmp_path / "nope.safetensors", store, 2, out_dir=tmp_path)
    with pytest.raises(ValueError, match=r"\{k\}"):
        F.evaluate_all_folds("model.safetensors", store, out_dir=tmp_path)


def test_cli_single_fold(store, checkpoint, tmp_path, capsys):
    from fastv2c.cli import main
    assert main(["evaluate", str(checkpoint), str(store), "--test-subject", "2", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "mean joint error" in out and "'com'" in out
    assert not json.loads((tmp_path / "fold2.json").read_text())["fast"]
    assert main(["evaluate", str(checkpoint), str(store), "--test-subject", "2", "--out", str(tmp_path / "fast"),
                 "--no-progress", "--fast"]) == 0
    assert json.loads((tmp_path / "fast" / "fold2.json").read_text())["fast"]


def test_all_folds_resume(store, tmp_path, monkeypatch, capsys):
    pattern = str(tmp_path / "fold{k}" / "model.safetensors")
    for k in range(9):
        save_safetensors(Path(pattern.replace("{k}", str(k))), tiny_model().state_dict(), tiny_config(k))
    out = tmp_path / "eval"
    summary = F.evaluate_all_folds(pattern, store, out_dir=out, max_frames=3, progress=False)
    assert summary["folds"] == list(range(9)) and not summary["missing_folds"]
    table = summary["table"]
    assert table.count("P") >= 9 and "mean" in table
    assert json.loads((out / "all_folds.json").read_text())["mean_error_mm"] == pytest.approx(summary["mean_error_mm"])
    # Resume: finished folds are not run again; a fold whose JSON is gone is.
    (out / "fold4.json").unlink()
    ran = []
    real = F.evaluate_fold
    monkeypatch.setattr(F, "evaluate_fold", lambda ckpt, st, k, **kw: ran.append(k) or real(ckpt, st, k, **kw))
    again = F.evaluate_all_folds(pattern, store, out_dir=out, max_frames=3, progress=False)
    assert ran == [4]
    assert again["mean_error_mm"] == pytest.approx(summary["mean_error_mm"])


def test_all_folds_reports_missing_checkpoints(store, tmp_path):
    pattern = str(tmp_path / "fold{k}" / "model.safetensors")
    save_safetensors(Path(pattern.replace("{k}", "0")), tiny_model().state_dict(), tiny_config(0))
    summary = F.evaluate_all_folds(pattern, store, out_dir=tmp_path / "eval", max_frames=2, progress=False)
    assert summary["folds"] == [0] and summary["missing_folds"] == list(range(1, 9))


def test_train_then_evaluate_with_localizer(store, tmp_path):
    """--train --localize for one fold: LocalizationNet refs are stored, trained with, and evaluated with."""
    local = tmp_path / "store"
    shutil.copytree(store, local)
    pattern = str(tmp_path / "fold{k}" / "model.safetensors")
    recipe = TrainConfig(store=str(local), test_subject=0, grid=GRID, max_steps=2, batch_size=2, eval_frames=0,
                         progress=False)
    summary = F.evaluate_all_folds(pattern, local, out_dir=tmp_path / "eval", folds=[1], train_config=recipe,
                                   localize=True, localize_epochs=1, max_frames=4, progress=False)
    assert summary["folds"] == [1]
    assert "loc-fold1" in FrameStore.open(local).ref_sources
    assert (tmp_path / "fold1" / "loc-fold1.safetensors").is_file()
    result = json.loads((tmp_path / "eval" / "fold1.json").read_text())
    assert result["ref_source"] == "loc-fold1" and "LocalizationNet" in result["ref_source_note"]
    # A fresh store (no loc-fold1 refs) gets them back from the saved localizer, without retraining it.
    fresh = tmp_path / "fresh"
    shutil.copytree(store, fresh)
    before = (tmp_path / "fold1" / "loc-fold1.safetensors").read_bytes()
    (tmp_path / "eval" / "fold1.json").unlink()
    again = F.evaluate_all_folds(pattern, fresh, out_dir=tmp_path / "eval", folds=[1], localize=True, max_frames=4,
                                 progress=False)
    assert again["folds"] == [1] and "loc-fold1" in FrameStore.open(fresh).ref_sources
    assert (tmp_path / "fold1" / "loc-fold1.safetensors").read_bytes() == before
    np.testing.assert_allclose(FrameStore.open(fresh, refs="loc-fold1").refs, FrameStore.open(local, refs="loc-fold1").refs)
