"""The checkpoint that ships in the package loads and predicts hands it never saw (subject 3 held out)."""

from pathlib import Path

import numpy as np
import pytest

from fastv2c.nn.weights import SHIPPED_MODEL as DEFAULT_CHECKPOINT
from fastv2c.nn.weights import SHIPPED_WEIGHTS_DIR as WEIGHTS_DIR


def test_shipped_files_are_there():
    assert DEFAULT_CHECKPOINT.is_file(), "fastv2c/weights/model.safetensors is missing from the package"
    assert (WEIGHTS_DIR / "loc-fold3.safetensors").is_file()


@pytest.fixture(scope="module")
def estimator():
    from fastv2c.runtime.estimator import HandPoseEstimator
    return HandPoseEstimator.from_checkpoint(DEFAULT_CHECKPOINT, device="cpu")


def test_config_is_the_full_size_fold_3_network(estimator):
    assert estimator.grid.grid == 88 and estimator.config["test_subject"] == 3
    assert estimator.ref_source == "loc-fold3"  # its LocalizationNet was found beside it


V1_FRAMES = Path(__file__).parent / "data" / "generator_v1_subject3.npz"


def _v1_frames():
    """Six held-out subject-3 frames of synthetic generator version 1 (``synth.render_sequence(11, 3, g, 1)``
    for gestures 0-5 at fastv2c 0.2.0)."""
    f = np.load(V1_FRAMES)
    ends = np.cumsum([h * w for h, w in f["shapes"]])
    crops = [c.reshape(h, w).astype(np.float32) for c, (h, w) in zip(np.split(f["depth"], ends[:-1]), f["shapes"])]
    return crops, f["boxes"], f["joints"]


def _errors(estimator, crops, boxes, truth):
    joints = estimator.predict(crops, boxes)
    refs = np.asarray(estimator.reference_points(*estimator.to_crops(crops, boxes)))
    assert joints.shape == (len(crops), 21, 3) and joints.dtype == np.float32
    return (float(np.linalg.norm(joints - truth, axis=-1).mean()),
            float(np.linalg.norm(refs[:, None, :] - truth, axis=-1).mean()))


def test_predicts_held_out_frames_far_better_than_the_reference_point(estimator, tiny_store):
    """On held-out subject 3 of the current generator (version 2, what the shipped weights were trained
    on) the network must beat 'every joint at the reference point' by a wide margin.

    The shipped network (integral head) measured 4.26 mm mean error on all 8,498 held-out frames of the
    full synthetic set on a GPU, 4.85 mm on `make demo`'s 100 frames on a CPU; a broken loader, config or
    transform gives errors of 40-100 mm (the reference-point baseline is about 45-50 mm).
    """
    from fastv2c.store.frame_store import FrameStore
    store = FrameStore.open(tiny_store)
    idx = np.flatnonzero(np.asarray(store.subject) == 3)[:6]
    crops = [np.asarray(store.crop(i)) for i in idx]
    err, baseline = _errors(estimator, crops, np.asarray(store.boxes)[idx], np.asarray(store.joints)[idx])
    assert err < 15.0 and err < 0.3 * baseline, (err, baseline)


def test_on_the_older_generator_it_still_beats_the_reference_point(estimator):
    """Generator version 1 (no forearm, no time-of-flight effects) is data the shipped weights never saw:
    they must still work there, far better than the reference point (12.8 mm against 51 mm measured)."""
    err, baseline = _errors(estimator, *_v1_frames())
    assert err < 0.5 * baseline, (err, baseline)


@pytest.mark.parametrize("bf16", [False, True])
def test_fastest_cpu_path_moves_the_trained_networks_joints_by_a_fraction_of_a_mm(bf16, monkeypatch):
    """FastPredictor.fastest on the CPU (gather stem; bf16 where the CPU has bf16 instructions) against
    the eager float32 model, on the trained network and voxelized MSRA-like frames."""
    import torch

    import fastv2c.runtime.predictor as inference
    from fastv2c.voxel import reference as R
    from fastv2c import spec
    from fastv2c.nn.weights import load_model
    from fastv2c.testing import msra_like_batch
    monkeypatch.setattr(inference, "cpu_has_bf16", lambda: bf16)
    model, _ = load_model(DEFAULT_CHECKPOINT)
    grid = spec.VoxelGrid(grid=88)
    b = msra_like_batch(4, seed=5)
    x = torch.from_numpy(R.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, spec.augmentation_params(0, 0, np.arange(4)),
                                          grid=grid, dtype=np.float32))
    with torch.no_grad():
        want = R.target_to_joints(model(x).double().numpy(), b.refs, grid=grid)
    pred = inference.FastPredictor.fastest(model, "cpu")
    assert pred.dtype == (torch.bfloat16 if bf16 else torch.float32)
    err = np.linalg.norm(R.target_to_joints(pred(x).double().numpy(), b.refs, grid=grid) - want, axis=-1)
    assert (err.max() < 2.0 and err.mean() < 0.5) if bf16 else err.max() < 1e-3, (err.max(), err.mean())


def test_fast_estimator_and_predict_cli_agree_with_the_exact_one(estimator, tiny_store, tmp_path):
    """HandPoseEstimator(fast=True) and `fastv2c predict --fast`: the same joints up to bf16 rounding."""
    from fastv2c.cli import main
    from fastv2c.store.frame_store import FrameStore
    from fastv2c.runtime.estimator import HandPoseEstimator
    store = FrameStore.open(tiny_store)
    idx = np.flatnonzero(np.asarray(store.subject) == 3)[:4]
    crops, boxes = [np.asarray(store.crop(i)) for i in idx], np.asarray(store.boxes)[idx]
    fast = HandPoseEstimator.from_checkpoint(DEFAULT_CHECKPOINT, device="cpu", fast=True)
    got, want = fast.predict(crops, boxes), estimator.predict(crops, boxes)
    err = np.linalg.norm(got - want, axis=-1)
    assert fast._predictor is not None and err.max() < 2.0 and err.mean() < 0.5, (err.max(), err.mean())
    image = tmp_path / "frame.npy"
    full = np.zeros((240, 320), np.float32)
    left, top, right, bottom = (int(v) for v in boxes[0])
    full[top:bottom, left:right] = crops[0]
    np.save(image, full)
    out = tmp_path / "joints.json"
    assert main(["predict", str(DEFAULT_CHECKPOINT), str(image), "--out", str(out), "--fast", "--device", "cpu"]) == 0
    import json
    saved = json.loads(out.read_text())
    assert saved["fast"] is True and np.asarray(saved["frames"][0]["joints_mm"]).shape == (21, 3)
