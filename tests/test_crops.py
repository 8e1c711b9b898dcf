"""fastv2c.CropBatch: checked once when built, indexing and slicing, devices, padding; every function of a
batch of crops gives the same bits in its two spellings (a CropBatch, or the arrays) on every CPU back end."""

import copy
import pickle

import numpy as np
import pytest
import torch

import fastv2c
from fastv2c import Crop, CropBatch
from fastv2c.crops import bind_crops
from fastv2c.spec import MSRA_INTRINSICS, Intrinsics, VoxelGrid, augmentation_params
from fastv2c.testing import RaggedBatch, msra_like_batch
from fastv2c.voxel import available_backends

G32 = VoxelGrid(grid=32)


@pytest.fixture(scope="module")
def batch():
    return msra_like_batch(5, seed=7)


def _crop_list(b):
    return [b.crop(i) for i in range(len(b))]


# ---- built and checked once ----------------------------------------------------------------------

def test_built_from_arrays_crops_and_segmentation(batch):
    assert fastv2c.CropBatch is CropBatch and RaggedBatch is CropBatch  # the old name still works
    assert len(batch) == batch.n == 5 and batch.pixels == batch.depth.size and batch.device is None
    listed = CropBatch.from_crops(_crop_list(batch), batch.boxes)
    np.testing.assert_array_equal(listed.depth, batch.depth)
    np.testing.assert_array_equal(listed.offsets, batch.offsets)
    images = np.zeros((2, 240, 320), np.float32)
    for i in range(2):
        left, top, right, bottom = batch.boxes[i]
        images[i, top:bottom, left:right] = batch.crop(i)
    segmented = CropBatch(*fastv2c.voxel.segment_hands(images), MSRA_INTRINSICS)
    assert len(segmented) == 2 and segmented.intrinsics == MSRA_INTRINSICS
    mixed = CropBatch.from_crops([batch.crop(0).astype(np.uint16), batch.crop(1)], batch.boxes[:2])
    assert mixed.dtype == np.float32  # uint16 widens exactly
    assert CropBatch.from_crops([batch.crop(0).astype(np.uint16)], batch.boxes[:1]).dtype == np.uint16


@pytest.mark.parametrize("make, error, match", [
    (lambda b: (b.depth.astype(np.int32), b.boxes, b.offsets), TypeError, "depth must be float32 or uint16"),
    (lambda b: (b.depth.reshape(1, -1), b.boxes, b.offsets), ValueError, "flat concatenation"),
    (lambda b: (b.depth, b.boxes[:, :3], b.offsets), ValueError, r"boxes must have shape \(N, 4\)"),
    (lambda b: (b.depth, b.boxes + [300, 0, 300, 0], b.offsets), ValueError, r"boxes\[0\] = .* must satisfy"),
    (lambda b: (b.depth, b.boxes, b.offsets[:-1]), ValueError, r"offsets must have shape \(N \+ 1,\)"),
    (lambda b: (b.depth, b.boxes, b.offsets + 1), ValueError, r"offsets\[0\] must be 0"),
    (lambda b: (b.depth[:-1], b.boxes, b.offsets), ValueError, r"offsets\[-1\] must equal depth.size"),
    (lambda b: (b.depth, b.boxes[::-1].copy(), b.offsets), ValueError, "frame 0: offsets give"),
    (lambda b: (b.depth, None, b.offsets), TypeError, "boxes is required"),
])
def test_bad_batches_name_the_argument(batch, make, error, match):
    with pytest.raises(error, match=match):
        CropBatch(*make(batch))
    with pytest.raises(error, match=match):  # the array spelling of a function makes the same batch
        fastv2c.voxelize_depth(*make(batch), batch.refs, grid=G32)


def test_bad_crops_and_refs(batch):
    with pytest.raises(ValueError, match=r"crops\[1\] must have shape \(\d+, \d+\) for box"):
        CropBatch.from_crops([batch.crop(0), batch.crop(1).T], batch.boxes[:2])
    with pytest.raises(ValueError, match="got 2 crops but 3 boxes"):
        CropBatch.from_crops(_crop_list(batch)[:2], batch.boxes[:3])
    with pytest.raises(ValueError, match=r"refs must have shape \(5, 3\)"):
        CropBatch(batch.depth, batch.boxes, batch.offsets, refs=np.zeros((4, 3)))
    with pytest.raises(TypeError, match="intrinsics must be a fastv2c.spec.Intrinsics"):
        CropBatch(batch.depth, batch.boxes, batch.offsets, (241.42, 241.42, 160, 120))


def test_bad_tensor_batches(batch):
    """A torch depth is checked by its metadata (no copy): dtype, shape, one device for all."""
    depth = torch.from_numpy(batch.depth.copy())
    with pytest.raises(TypeError, match="depth must have dtype float32 or uint16, got torch.int32"):
        CropBatch(depth.to(torch.int32), batch.boxes, batch.offsets)
    with pytest.raises(ValueError, match="flat concatenation"):
        CropBatch(depth.view(1, -1), batch.boxes, batch.offsets)
    with pytest.raises(ValueError, match="boxes is on meta but depth is on cpu"):
        CropBatch(depth, torch.zeros((5, 4), dtype=torch.int64, device="meta"), batch.offsets)
    with pytest.raises(ValueError, match=r"offsets\[-1\] must equal depth.size"):
        CropBatch(depth[:-1], batch.boxes, batch.offsets)
    ok = CropBatch(depth, torch.from_numpy(batch.boxes.copy()), torch.from_numpy(batch.offsets.copy()))
    assert isinstance(ok.boxes, np.ndarray) and ok.device == torch.device("cpu")


def test_a_batch_does_not_change_once_built(batch):
    boxes = batch.boxes.copy()
    b = CropBatch(batch.depth, boxes, batch.offsets)
    boxes[0] = [0, 0, 400, 400]  # the caller's array, not the batch's
    np.testing.assert_array_equal(b.boxes, batch.boxes)
    assert not b.boxes.flags.writeable and not b.offsets.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        b.offsets[1] = 0
    with pytest.raises(AttributeError, match="does not change once built"):
        b.boxes = boxes
    again = pickle.loads(pickle.dumps(b))
    np.testing.assert_array_equal(again.depth, b.depth)
    assert not again.boxes.flags.writeable and copy.deepcopy(b).intrinsics == b.intrinsics


# ---- indexing, slicing, devices, padding ---------------------------------------------------------

def test_indexing_and_slicing(batch):
    crop, box = batch[1]
    assert isinstance(batch[1], Crop)
    np.testing.assert_array_equal(crop, batch.crop(1))
    np.testing.assert_array_equal(box, batch.boxes[1])
    np.testing.assert_array_equal(batch[-1].depth, batch.crop(4))
    with pytest.raises(IndexError, match="out of range"):
        batch[5]
    with pytest.raises(TypeError, match="integer"):
        batch[1.0]
    part = batch[1:4]  # views, not copies
    assert len(part) == 3 and np.shares_memory(part.depth, batch.depth)
    assert part.offsets[0] == 0 and part.offsets[-1] == part.depth.size
    np.testing.assert_array_equal(part.refs, batch.refs[1:4])
    for i in range(3):
        np.testing.assert_array_equal(part.crop(i), batch.crop(i + 1))
    picked = batch[np.array([4, 0, 2])]
    stepped = batch[::2]
    masked = batch[np.array([True, False, True, False, True])]
    for sub, order in ((picked, [4, 0, 2]), (stepped, [0, 2, 4]), (masked, [0, 2, 4]), (batch[[3]], [3])):
        assert len(sub) == len(order)
        for k, i in enumerate(order):
            np.testing.assert_array_equal(sub.crop(k), batch.crop(i))
            np.testing.assert_array_equal(sub.refs[k], batch.refs[i])
    assert len(batch[3:1]) == 0 and len(batch[np.array([], np.int64)]) == 0
    assert [c.box.tolist() for c in batch] == batch.boxes.tolist()


def test_to_device_and_back(batch):
    on_cpu = batch.to("cpu")
    assert isinstance(on_cpu.depth, torch.Tensor) and on_cpu.device == torch.device("cpu")
    assert on_cpu.to("cpu") is on_cpu and batch.numpy() is batch
    np.testing.assert_array_equal(on_cpu.numpy().depth, batch.depth)
    assert on_cpu.boxes is batch.boxes  # the small arrays stay on the host
    np.testing.assert_array_equal(on_cpu[1:3].depth.numpy(), batch[1:3].depth)
    np.testing.assert_array_equal(on_cpu[[2, 0]].depth.numpy(), batch[[2, 0]].depth)
    u16 = msra_like_batch(2, seed=1, dtype=np.uint16).to("cpu")
    assert u16.dtype == torch.uint16


def test_padded(batch):
    depth, mask = batch.padded()
    h, w = batch.shapes.max(axis=0)
    assert depth.shape == mask.shape == (5, h, w) and depth.dtype == batch.dtype
    assert int(mask.sum()) == batch.pixels
    for i, (ch, cw) in enumerate(batch.shapes):
        np.testing.assert_array_equal(depth[i, :ch, :cw], batch.crop(i))
        assert not depth[i][~mask[i]].any()
    t_depth, t_mask = batch.to("cpu").padded()
    np.testing.assert_array_equal(t_depth.numpy(), depth)
    np.testing.assert_array_equal(t_mask.numpy(), mask)
    assert batch[3:3].padded()[0].shape == (0, 0, 0)


# ---- the two spellings: the same bits -------------------------------------------------------------

def _spellings():
    """``(name, backend, how the batch travels)`` of every back end that runs on the CPU here."""
    found = available_backends()
    cases = [("numpy", "numpy", "numpy"), ("cpp", "cpp", "numpy")]
    if "warp" in found:
        cases += [("warp-cpu", "warp", "numpy"), ("warp-cpu-tensors", "warp", "torch")]
    return [pytest.param(*c, id=c[0]) for c in cases if c[1] in found]


def _as_given(b, how):
    """The batch and its arrays as the caller hands them over (torch CPU tensors for ``"torch"``)."""
    if how == "torch":
        return b.to("cpu"), torch.from_numpy(b.depth.copy())
    return b, b.depth


def _np(x):
    return x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
@pytest.mark.parametrize("name, backend, how", _spellings())
def test_both_spellings_give_the_same_bits(name, backend, how, dtype):
    b = msra_like_batch(4, seed=21, dtype=dtype)
    aug = augmentation_params(5, 1, np.arange(4))
    crops, depth = _as_given(b, how)
    grid = dict(grid=G32, backend=backend)
    pairs = {
        "voxelize_depth": (fastv2c.voxelize_depth(crops, b.refs, aug, **grid),
                           fastv2c.voxelize_depth(depth, b.boxes, b.offsets, b.refs, aug, **grid)),
        "reference_points": (fastv2c.reference_points(crops, backend=backend),
                             fastv2c.reference_points(depth, b.boxes, b.offsets, backend=backend)),
        "occupied_indices": (fastv2c.occupied_indices(crops, b.refs, aug, **grid),
                             fastv2c.occupied_indices(depth, b.boxes, b.offsets, b.refs, aug, **grid)),
    }
    for what, (with_batch, with_arrays) in pairs.items():
        with_batch = with_batch if isinstance(with_batch, tuple) else (with_batch,)
        with_arrays = with_arrays if isinstance(with_arrays, tuple) else (with_arrays,)
        for x, y in zip(with_batch, with_arrays):
            assert type(x) is type(y), what
            np.testing.assert_array_equal(_np(x), _np(y), err_msg=f"{what} on {name}")
    # Keywords and a caller's out work in the batch spelling too.
    out = np.zeros((4, 1, 32, 32, 32), np.uint8) if how == "numpy" else torch.zeros((4, 1, 32, 32, 32), dtype=torch.uint8)
    got = fastv2c.voxelize_depth(crops, refs=b.refs, aug=aug, out=out, **grid)
    assert got is out
    np.testing.assert_array_equal(_np(out), _np(pairs["voxelize_depth"][0]))


@pytest.mark.skipif("warp" not in available_backends(), reason="warp-lang is not installed")
def test_padded_spellings_match_the_batch():
    """The padded layout (.padded()) through voxelize_depth_padded and the torch custom op gives the
    CropBatch's grid."""
    from fastv2c.voxel import voxelize_depth_padded
    from fastv2c.voxel.torch_ops import voxelize_padded
    b = msra_like_batch(3, seed=5)
    aug = augmentation_params(2, 0, np.arange(3))
    want = fastv2c.voxelize_depth(b, b.refs, aug, grid=G32, backend="warp")
    padded, _ = b.padded()
    np.testing.assert_array_equal(voxelize_depth_padded(padded, b.boxes, b.refs, aug, grid=G32, backend="warp"), want)
    t = b.to("cpu")
    t_padded, _ = t.padded()
    got = voxelize_padded(t_padded, torch.from_numpy(b.boxes.copy()), torch.from_numpy(b.refs.copy()),
                          torch.from_numpy(aug), grid=G32, dtype=torch.uint8)
    np.testing.assert_array_equal(got.numpy(), want)


def test_localizer_and_predict_crops_spellings(batch):
    from fastv2c.nn.localization import LocalizationNet, localization_crops, refine_refs
    from fastv2c.runtime.estimator import predict_crops
    from test_evaluate import tiny_model
    centres = fastv2c.reference_points(batch)
    np.testing.assert_array_equal(localization_crops(batch, centres, size=16),
                                  localization_crops(batch.depth, batch.boxes, batch.offsets, centres, size=16))
    torch.manual_seed(0)
    loc = LocalizationNet(16).eval()
    np.testing.assert_array_equal(refine_refs(loc, batch, centres, chunk=2),
                                  refine_refs(loc, batch.depth, batch.boxes, batch.offsets, centres))
    model, grid = tiny_model(), VoxelGrid(grid=16)
    np.testing.assert_array_equal(predict_crops(model, batch, centres, grid=grid, batch_size=2),
                                  predict_crops(model, batch.depth, batch.boxes, batch.offsets, centres, grid=grid,
                                                intrinsics=MSRA_INTRINSICS, batch_size=2))


def test_binding_the_batch_spelling(batch):
    with pytest.raises(TypeError, match="holds its own boxes"):
        fastv2c.voxelize_depth(batch, boxes=batch.boxes, refs=batch.refs)
    with pytest.raises(TypeError, match="multiple values for argument 'refs'"):
        fastv2c.voxelize_depth(batch, batch.refs, refs=batch.refs)
    with pytest.raises(TypeError, match="at most 4 positional"):
        fastv2c.voxelize_depth(batch, batch.refs, None, None, None)
    with pytest.raises(TypeError, match="refs is required"):
        fastv2c.voxelize_depth(batch)
    with pytest.raises(ValueError, match="differs from the CropBatch's camera"):
        fastv2c.reference_points(batch, intrinsics=Intrinsics(fx=300.0, fy=300.0))
    same = fastv2c.reference_points(batch, intrinsics=MSRA_INTRINSICS)  # its own camera is fine
    np.testing.assert_array_equal(same, fastv2c.reference_points(batch))
    crops, (refs, aug) = bind_crops("f", batch.depth, (batch.boxes, batch.offsets, batch.refs), {}, ("refs", "aug"))
    assert isinstance(crops, CropBatch) and refs is batch.refs and aug is None


# ---- the store speaks it ---------------------------------------------------------------------------

def test_store_slice(tiny_store):
    from fastv2c.store import FrameStore
    with FrameStore.open(tiny_store) as store:
        idx = np.array([5, 0, 17])
        crops = store.crops(idx)
        arrays = store.gather(idx)
        assert len(crops) == 3 and crops.intrinsics == store.intrinsics and crops.dtype == store.depth.dtype
        for key in ("depth", "boxes", "offsets", "refs"):
            np.testing.assert_array_equal(getattr(crops, key), arrays[key])
        grid = VoxelGrid(cube_mm=store.cube_mm, grid=32)
        np.testing.assert_array_equal(
            fastv2c.voxelize_depth(crops, crops.refs, grid=grid),
            fastv2c.voxelize_depth(arrays["depth"], arrays["boxes"], arrays["offsets"], arrays["refs"], grid=grid,
                                   intrinsics=store.intrinsics))
        with pytest.raises(IndexError, match="indices must lie in"):
            store.crops([len(store)])


def test_the_0_3_check_batch_still_checks_loose_arrays():
    """fastv2c.checks.check_batch (0.3's array check) is kept: it normalises good arrays and names a bad box."""
    from fastv2c.checks import check_batch
    from fastv2c.spec import MSRA_INTRINSICS
    aug = np.array([[1.0, 0, 0, 0, 0]])
    depth, boxes, offsets, refs, aug_out = check_batch(np.ones(4, np.float32), np.array([[0, 0, 2, 2]]), np.array([0, 4]),
                                                       np.zeros((1, 3)), aug, MSRA_INTRINSICS)
    assert depth.shape == (4,) and boxes.shape == (1, 4) and offsets.tolist() == [0, 4] and refs.shape == (1, 3)
    with pytest.raises(ValueError, match=r"boxes\[0\]"):
        check_batch(np.ones(4, np.float32), np.array([[0, 2, 0, 2]]), np.array([0, 4]), np.zeros((1, 3)), aug,
                    MSRA_INTRINSICS)
