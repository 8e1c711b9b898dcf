"""fastv2c.voxel.torch_ops: the custom op (eager, fake, torch.compile) and the torch joint transform."""

import numpy as np
import pytest
import torch
from conftest import assert_grids_near

from fastv2c.voxel import reference
from fastv2c.voxel import torch_ops, torch_spec
from fastv2c.spec import MSRA_INTRINSICS, VoxelGrid, affine_maps, augmentation_params, identity_augmentation
from fastv2c.testing import msra_like_batch

GRID = VoxelGrid(cube_mm=200.0, grid=32, margin=2)


@pytest.fixture
def device(warp_device):
    """The Warp back end's device (conftest.warp_device: CPU, and CUDA when present)."""
    return warp_device


@pytest.fixture(scope="module")
def batch():
    return msra_like_batch(4, seed=11)


@pytest.fixture(scope="module")
def aug(batch):
    return augmentation_params(3, 2, np.arange(batch.n))


def _padded(batch, device):
    hmax = int((batch.boxes[:, 3] - batch.boxes[:, 1]).max())
    wmax = int((batch.boxes[:, 2] - batch.boxes[:, 0]).max())
    padded = torch.zeros((batch.n, hmax, wmax))
    for i in range(batch.n):
        crop = torch.from_numpy(batch.crop(i))
        padded[i, :crop.shape[0], :crop.shape[1]] = crop
    return padded.to(device), torch.from_numpy(batch.boxes.copy()).to(device)


def test_affine_maps_torch_matches_spec(device):
    rng = np.random.default_rng(0)
    refs = rng.uniform(-300, 300, (64, 3))
    aug = augmentation_params(1, 0, np.arange(64))
    A, b = torch_spec.affine_maps_torch(torch.from_numpy(refs).to(device), torch.from_numpy(aug).to(device), GRID)
    A_ref, b_ref = affine_maps(refs, aug, GRID)
    # float64 then float32: equal, bar a rare 1-ulp tie from a different cos/sin.
    np.testing.assert_array_max_ulp(A.cpu().numpy(), A_ref, maxulp=1)
    np.testing.assert_array_max_ulp(b.cpu().numpy(), b_ref, maxulp=1)
    if device.type == "cpu":
        assert np.mean(A.numpy() == A_ref) > 0.99 and np.mean(b.numpy() == b_ref) > 0.99
    A0, b0 = torch_spec.affine_maps_torch(torch.from_numpy(refs).to(device), None, GRID)
    A0_ref, b0_ref = affine_maps(refs, identity_augmentation(64), GRID)
    np.testing.assert_array_max_ulp(A0.cpu().numpy(), A0_ref, maxulp=0)
    np.testing.assert_array_max_ulp(b0.cpu().numpy(), b0_ref, maxulp=1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.uint8])
def test_custom_op_matches_reference(device, batch, aug, dtype):
    depth, boxes = _padded(batch, device)
    out = torch_ops.voxelize_padded(depth, boxes, torch.from_numpy(batch.refs.copy()).to(device),
                                    torch.from_numpy(aug).to(device), grid=GRID, dtype=dtype)
    assert out.shape == (batch.n, 1, 32, 32, 32) and out.dtype == dtype
    expected = reference.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, grid=GRID)
    assert expected.sum() > 1000
    assert_grids_near(out.float().cpu().numpy(), expected, batch.depth, batch.boxes, batch.offsets, batch.refs, aug, GRID)


def test_opcheck_schema_and_fake(batch, aug):
    """torch.library.opcheck: schema, fake (meta) kernel and dispatch registrations agree with the real op."""
    depth, boxes = _padded(batch, "cpu")
    A, b = affine_maps(batch.refs, aug, GRID)
    affine = torch_spec.pack_affine_torch(torch.from_numpy(A), torch.from_numpy(b))
    cam = [float(c) for c in MSRA_INTRINSICS.pixel_constants()]
    torch.library.opcheck(torch.ops.fastv2c.voxelize_padded.default,
                          (depth, boxes.to(torch.int32), affine, GRID.grid, cam, torch.float32),
                          test_utils=("test_schema", "test_faketensor"))
    offsets = torch.from_numpy(batch.offsets.astype(np.int32))
    torch.library.opcheck(torch.ops.fastv2c.voxelize_ragged.default,
                          (torch.from_numpy(batch.depth), offsets, boxes.to(torch.int32), affine, GRID.grid, cam,
                           torch.uint8), test_utils=("test_schema", "test_faketensor"))


class _TinyNet(torch.nn.Module):
    """Voxelizes inside forward, then a conv and a pooled head, as a model would."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv3d(1, 2, 3, padding=1)

    def forward(self, depth, boxes, refs, aug):
        grid = torch_ops.voxelize_padded(depth, boxes, refs, aug, grid=GRID, dtype=torch.float32)
        return self.conv(grid).mean(dim=(2, 3, 4)), grid


def test_torch_compile_traces_the_op(batch, aug):
    depth, boxes = _padded(batch, "cpu")
    args = (depth, boxes, torch.from_numpy(batch.refs.copy()), torch.from_numpy(aug))
    net = _TinyNet()
    eager_y, eager_grid = net(*args)
    compiled = torch.compile(net, backend="aot_eager", fullgraph=True)
    y, grid = compiled(*args)
    assert torch.equal(grid, eager_grid)
    torch.testing.assert_close(y, eager_y)
    assert eager_grid.sum() > 1000


def test_joint_transform_torch_matches_reference(device, batch, aug):
    rng = np.random.default_rng(2)
    joints = batch.refs[:, None, :] + rng.normal(0, 40, (batch.n, 21, 3))
    jt = torch.from_numpy(joints).to(device).requires_grad_(True)
    target = torch_spec.joints_to_target(jt, torch.from_numpy(batch.refs.copy()).to(device), torch.from_numpy(aug).to(device),
                                        grid=GRID)
    np.testing.assert_allclose(target.detach().cpu().numpy(), reference.joints_to_target(joints, batch.refs, aug, grid=GRID),
                               atol=1e-4, rtol=0)
    target.sum().backward()
    assert jt.grad is not None and torch.isfinite(jt.grad).all()
    back = torch_spec.target_to_joints(target.detach().float(), batch.refs, aug, grid=GRID)
    assert back.dtype == torch.float32
    np.testing.assert_allclose(back.cpu().numpy(), joints, atol=1e-3, rtol=0)
    np.testing.assert_allclose(
        torch_spec.target_to_joints(target.detach(), batch.refs, aug, grid=GRID).cpu().numpy(),
        reference.target_to_joints(target.detach().cpu().numpy(), batch.refs, aug, grid=GRID), atol=1e-9, rtol=0)


def test_bad_arguments(batch, aug):
    depth, boxes = _padded(batch, "cpu")
    refs = torch.from_numpy(batch.refs.copy())
    with pytest.raises(TypeError, match="depth must have dtype"):
        torch_ops.voxelize_padded(depth.double(), boxes, refs, grid=GRID)
    with pytest.raises(ValueError, match="boxes must have shape"):
        torch_ops.voxelize_padded(depth, boxes[:, :3], refs, grid=GRID)
    with pytest.raises(ValueError, match="one device"):
        torch_ops.voxelize_padded(depth, boxes, refs.to("meta"), grid=GRID)
    with pytest.raises(ValueError, match="contiguous"):
        torch_ops.voxelize_padded(depth.transpose(1, 2), boxes, refs, grid=GRID)
    with pytest.raises(TypeError, match="dtype must be"):
        torch_ops.voxelize_padded(depth, boxes, refs, grid=GRID, dtype=torch.int32)
    with pytest.raises(ValueError, match="joints must have shape"):
        torch_spec.joints_to_target(torch.zeros(batch.n, 21), refs)
    with pytest.raises(TypeError, match="floating-point"):
        torch_spec.joints_to_target(torch.zeros(batch.n, 21, 3, dtype=torch.int64), refs)
    with pytest.raises(ValueError, match="refs must have shape"):
        torch_spec.joints_to_target(torch.zeros(batch.n, 21, 3), refs[:2])
