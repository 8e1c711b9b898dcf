"""HandPoseEstimator: every input form agrees, user centres and LocalizationNet refs, clear input errors; predict CLI."""

import json
import warnings

import numpy as np
import pytest
import torch

from fastv2c.nn.weights import save_safetensors
from fastv2c.datasets.msra_format import write_depth_bin
from fastv2c.runtime.estimator import HandPoseEstimator
from fastv2c.voxel.reference import reference_points
from fastv2c.testing import msra_like_batch
from test_evaluate import tiny_config, tiny_model

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("est") / "model.safetensors"
    save_safetensors(path, tiny_model().state_dict(), tiny_config(0))
    return path


@pytest.fixture(scope="module")
def est(ckpt):
    return HandPoseEstimator.from_checkpoint(ckpt, device="cpu")


@pytest.fixture(scope="module")
def frames():
    b = msra_like_batch(3, seed=11)
    images = np.zeros((3, 240, 320), np.float32)
    for i in range(3):
        left, top, right, bottom = b.boxes[i]
        images[i, top:bottom, left:right] = b.crop(i)
    return b, images


def _tight(b, i):
    """The crop trimmed to the hand's tight box, as segmentation of the full image returns it."""
    crop = b.crop(i)
    rows, cols = np.nonzero(crop)
    left, top = b.boxes[i][:2]
    box = np.array([left + cols.min(), top + rows.min(), left + cols.max() + 1, top + rows.max() + 1])
    return crop[rows.min():rows.max() + 1, cols.min():cols.max() + 1], box


def test_input_forms_agree(est, frames):
    b, images = frames
    one = est.predict(images[0])
    assert one.shape == (1, 21, 3) and one.dtype == np.float32
    batch = est.predict(images)
    assert batch.shape == (3, 21, 3)
    np.testing.assert_allclose(batch[0], one[0], atol=1e-3)
    crop, box = _tight(b, 0)
    np.testing.assert_allclose(est.predict(crop, box), one, atol=1e-3)
    # Zero borders around the hand do not change the points, so the untrimmed MSRA crop agrees too.
    np.testing.assert_allclose(est.predict(b.crop(0), b.boxes[0]), one, atol=1e-3)
    listed = est.predict([b.crop(i) for i in range(3)], b.boxes)
    np.testing.assert_allclose(listed, batch, atol=1e-3)
    np.testing.assert_allclose(est.predict(images[0].astype(np.uint16)), one, atol=1e-3)
    assert np.all(np.abs(one[0] - one[0].mean(0)) < 300)  # joints near the hand, in mm
    assert est.ref_source == "com"


def test_segmentation_removes_the_background(est, frames):
    b, images = frames
    with_wall = images[0].copy()
    with_wall[with_wall == 0] = 900.0  # a wall 450+ mm behind the hand
    np.testing.assert_allclose(est.predict(with_wall), est.predict(images[0]), atol=1e-3)


def test_user_centres(est, frames):
    b, images = frames
    com = reference_points(b.depth, b.boxes, b.offsets)
    np.testing.assert_allclose(est.predict([b.crop(i) for i in range(3)], b.boxes, refs=com),
                               est.predict(images), atol=1e-3)
    moved = est.predict(b.crop(0), b.boxes[0], refs=com[0] + [0.0, 0.0, 30.0])
    assert np.abs(moved - est.predict(images[0])).max() > 1.0
    with pytest.raises(ValueError, match="refs"):
        est.predict(images, refs=com[:2])


@pytest.mark.parametrize("make, error, match", [
    (lambda img: img[:100, :100], ValueError, "240 x 320"),
    (lambda img: np.zeros((240, 320), np.float32), ValueError, "every pixel is 0"),
    (lambda img: np.where(img > 0, np.nan, 0).astype(np.float32), ValueError, "finite"),
    (lambda img: -img, ValueError, "non-negative"),
    (lambda img: np.zeros((0, 0), np.float32), ValueError, "empty|240 x 320"),
    (lambda img: np.zeros((0, 240, 320), np.float32), ValueError, "no frames"),
    (lambda img: img.astype(np.int64), TypeError, "float32 or uint16"),
    (lambda img: img.reshape(-1), ValueError, r"\(H, W\)"),
])
def test_bad_full_images(est, frames, make, error, match):
    with pytest.raises(error, match=match):
        est.predict(make(frames[1][0]))


def test_bad_crops(est, frames):
    b, _ = frames
    with pytest.raises(ValueError, match="for box"):
        est.predict(b.crop(0)[:-1], b.boxes[0])
    with pytest.raises(ValueError, match="box must be"):
        est.predict(b.crop(0), b.boxes[0][:3])
    with pytest.raises(ValueError, match="boxes"):
        est.predict(b.crop(0), [0, 0, 400, 10])
    with pytest.raises(ValueError, match="2 crops but 3 boxes"):
        est.predict([b.crop(0), b.crop(1)], b.boxes)
    with pytest.raises(ValueError, match="every pixel is 0"):
        est.predict(np.zeros_like(b.crop(0)), b.boxes[0])


def test_predict_file(est, frames, tmp_path):
    b, images = frames
    path = tmp_path / "000000_depth.bin"
    write_depth_bin(path, b.crop(1), b.boxes[1])
    np.testing.assert_allclose(est.predict_file(path), est.predict(images[1]), atol=1e-3)
    with pytest.raises(FileNotFoundError, match="missing"):
        est.predict_file(tmp_path / "missing_depth.bin")
    (tmp_path / "bad_depth.bin").write_bytes(b"\x01\x02")
    with pytest.raises(ValueError, match="bad_depth.bin"):
        est.predict_file(tmp_path / "bad_depth.bin")


def test_localizer_refs(frames, tmp_path):
    from fastv2c.nn.localization import LocalizationNet, save_localizer
    b, images = frames
    path = tmp_path / "model.safetensors"
    save_safetensors(path, tiny_model().state_dict(), tiny_config(0, ref_source="loc-fold0"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        plain = HandPoseEstimator.from_checkpoint(path, device="cpu")
    assert plain.ref_source == "com" and any("LocalizationNet" in str(w.message) for w in caught)
    loc = LocalizationNet(32)
    with torch.no_grad():
        loc.head[-1].bias.copy_(torch.tensor([0.1, -0.05, 0.2]))  # a known offset: +10, -5, +20 mm
    save_localizer(tmp_path / "loc-fold0.safetensors", loc, {"cube_mm": 200.0})
    est = HandPoseEstimator.from_checkpoint(path, device="cpu")
    assert est.ref_source == "loc-fold0"
    flat, boxes, offsets = est.to_crops(images)
    com = reference_points(flat, boxes, offsets)
    np.testing.assert_allclose(est.reference_points(flat, boxes, offsets), com + [10.0, -5.0, 20.0], atol=1e-4)
    np.testing.assert_allclose(est.predict(images), plain.predict(images, refs=com + [10.0, -5.0, 20.0]), atol=1e-3)


def test_predict_cli(ckpt, frames, tmp_path, capsys):
    from fastv2c.cli import main
    b, images = frames
    write_depth_bin(tmp_path / "000000_depth.bin", b.crop(0), b.boxes[0])
    np.save(tmp_path / "full.npy", images[2])
    out = tmp_path / "out" / "joints.json"
    assert main(["predict", str(ckpt), str(tmp_path / "000000_depth.bin"), str(tmp_path / "full.npy"),
                 "--out", str(out), "--plot"]) == 0
    data = json.loads(out.read_text())
    assert data["ref_source"] == "com" and len(data["frames"]) == 2
    j = np.array([f["joints_mm"] for f in data["frames"]])
    assert j.shape == (2, 21, 3)
    est = HandPoseEstimator.from_checkpoint(ckpt, device="cpu")
    np.testing.assert_allclose(j, est.predict(images[[0, 2]]), atol=2e-3)
    for name in ("000000_depth.png", "full.png"):
        assert (out.parent / name).stat().st_size > 1000
    assert "plot:" in capsys.readouterr().out
    # The CLI turns the FileNotFoundError into one line naming the file, and exit code 2.
    assert main(["predict", str(ckpt), str(tmp_path / "nope.bin"), "--out", str(out)]) == 2
    assert "nope.bin" in capsys.readouterr().err


def test_warp_voxelizer_path_agrees(ckpt, frames):
    """backend="warp" (the CUDA path's voxelizer, here on Warp's CPU device) gives the C++ path's joints."""
    b, images = frames
    warp = HandPoseEstimator.from_checkpoint(ckpt, device="cpu", backend="warp")
    cpp = HandPoseEstimator.from_checkpoint(ckpt, device="cpu", backend="cpp")
    np.testing.assert_allclose(warp.predict(images), cpp.predict(images), atol=1e-3)


@pytest.mark.gpu
@pytest.mark.cuda
def test_cuda_matches_cpu(ckpt, frames):
    b, images = frames
    gpu = HandPoseEstimator.from_checkpoint(ckpt, device="cuda")
    assert gpu.backend == "warp"
    cpu = HandPoseEstimator.from_checkpoint(ckpt, device="cpu")
    # TF32 convolutions on the card: agreement to a fraction of a millimetre.
    np.testing.assert_allclose(gpu.predict(images), cpu.predict(images), atol=0.5)
    # The C++ voxelizer's grids go to the card as uint8: the same grids as Warp's, so the same joints.
    cpp = HandPoseEstimator.from_checkpoint(ckpt, device="cuda", backend="cpp")
    np.testing.assert_allclose(cpp.predict(images), gpu.predict(images), atol=1e-4)


@pytest.mark.parametrize("batch_size", [1, 2, 3, 4])
def test_predict_crops_batches_land_in_their_rows(ckpt, batch_size):
    """Each batch is voxelized while the one before may still run: every frame's joints, the last
    partial batch's too, are those of predicting it alone (to float32 noise: batch sizes pick
    different convolution kernels; a frame in the wrong row is millimetres off)."""
    from fastv2c.runtime.estimator import predict_crops
    from fastv2c.runtime.pipeline import grid_from_config

    est = HandPoseEstimator.from_checkpoint(ckpt, device="cpu")
    b = msra_like_batch(7, seed=5)
    refs = reference_points(b.depth, b.boxes, b.offsets)
    grid = grid_from_config(est.config)
    alone = np.concatenate([predict_crops(est.model, b[i:i + 1], refs[i:i + 1], grid=grid) for i in range(7)])
    np.testing.assert_allclose(predict_crops(est.model, b, refs, grid=grid, batch_size=batch_size), alone,
                               rtol=0, atol=1e-3)


# ---- one batch of crops, checked once ------------------------------------------------------------

class _Counted:
    """Calls of a function, counted while it runs as before."""

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.fn(*args, **kwargs)


@pytest.fixture
def counted_checks(monkeypatch):
    """The structural check of a batch of crops (boxes, then offsets against them) and the estimator's
    value check of a caller's crops, each counted."""
    from fastv2c import checks
    counters = {name: _Counted(getattr(checks, name)) for name in ("check_boxes", "check_offsets")}
    for name, counter in counters.items():
        monkeypatch.setattr(checks, name, counter)
    counters["_check_frame"] = _Counted(HandPoseEstimator._check_frame)
    monkeypatch.setattr(HandPoseEstimator, "_check_frame", staticmethod(counters["_check_frame"]))
    return counters


def _localized(tmp_path):
    """An estimator with a LocalizationNet, so localize's layer runs too."""
    from fastv2c.nn.localization import LocalizationNet, save_localizer
    path = tmp_path / "model.safetensors"
    save_safetensors(path, tiny_model().state_dict(), tiny_config(0, ref_source="loc-fold0"))
    save_localizer(tmp_path / "loc-fold0.safetensors", LocalizationNet(32), {"cube_mm": 200.0})
    return path


@pytest.mark.parametrize("backend", ["numpy", "cpp", "warp"])
@pytest.mark.parametrize("localizer", [False, True])
def test_one_predict_checks_the_batch_once(ckpt, frames, counted_checks, tmp_path, backend, localizer):
    """Through one predict (segmentation, centre of mass, LocalizationNet, voxelization in batches of 2,
    the network) the crops are checked once, where the batch is made, by any voxelizer; full images are
    value-checked by the segmentation alone, not a second pass of the estimator's."""
    from fastv2c.voxel import available_backends
    if backend not in available_backends():
        pytest.skip(f"backend {backend!r} is not installed here")
    b, images = frames
    est = HandPoseEstimator.from_checkpoint(_localized(tmp_path) if localizer else ckpt, device="cpu",
                                            backend=backend, batch_size=2)
    assert (est.localizer is not None) == localizer
    forms = {"full images": (images,), "crops and boxes": ([b.crop(i) for i in range(3)], b.boxes)}
    for form, args in forms.items():
        for counter in counted_checks.values():
            counter.calls = 0
        est.predict(*args)
        assert counted_checks["check_boxes"].calls == 1, form
        assert counted_checks["check_offsets"].calls <= 1, form
        assert counted_checks["_check_frame"].calls == (0 if form == "full images" else 3), form
    crops = est.crop_batch(images)
    for counter in counted_checks.values():
        counter.calls = 0
    est.predict(crops)  # a batch made before the call is not checked again
    assert counted_checks["check_boxes"].calls == 0 and counted_checks["check_offsets"].calls == 0


def test_full_image_values_are_the_segmentations_errors(est, frames):
    """A NaN in a full image is named by the segmentation (frame, pixel, row and column): the only pass
    over the image's values."""
    images = frames[1].copy()
    images[1, 100, 150] = np.nan
    with pytest.raises(ValueError, match=r"depth must hold finite, non-negative depths .* nan at frame 1, "
                                         r"pixel 32150 \(row 100, column 150\)"):
        est.predict(images)
    with pytest.raises(ValueError, match=r"image 2 has no valid .*\(depth\[2\]\): every pixel is 0"):
        est.predict(np.concatenate([frames[1][:2], np.zeros((1, 240, 320), np.float32)]))


def test_crop_batch_input(est, frames):
    """predict takes a CropBatch as it is (bit-equal to the arrays it holds); crop_batch gives one for any
    input form, and a batch of another camera is refused."""
    from fastv2c import CropBatch
    from fastv2c.spec import Intrinsics
    b, images = frames
    crops = est.crop_batch(images)
    assert isinstance(crops, CropBatch) and len(crops) == 3 and crops.intrinsics == est.intrinsics
    np.testing.assert_array_equal(est.predict(crops), est.predict(images))
    listed = est.crop_batch([b.crop(i) for i in range(3)], b.boxes)
    np.testing.assert_array_equal(est.predict(listed), est.predict([b.crop(i) for i in range(3)], b.boxes))
    np.testing.assert_array_equal(est.reference_points(crops), est.reference_points(*est.to_crops(images)))
    with pytest.raises(ValueError, match="holds its own boxes"):
        est.predict(crops, b.boxes)
    other = CropBatch(crops.depth, crops.boxes, crops.offsets, Intrinsics(fx=300.0, fy=300.0))
    with pytest.raises(ValueError, match="not the model's"):
        est.predict(other)
