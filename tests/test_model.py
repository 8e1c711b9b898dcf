"""FastV2CNet: the architecture of docs/design.md §1 (parameter count, shapes, init, shared dense head) and the integral head."""

import numpy as np
import pytest
import torch

from fastv2c.nn.model import FastV2CNet, parameter_count, soft_argmax3d

torch.set_num_threads(2)


def test_parameter_count_at_88_is_the_papers():
    model = FastV2CNet(88)
    count = parameter_count(model)
    print(f"FastV2CNet(88, dense) parameters: {count:,}; integral head: {parameter_count(FastV2CNet(88, head='integral')):,}")
    # Counted by hand from docs/design.md §1: convs/BN 512,453 + dense (10648*44+44) + (44*11+11) + (11*3+3).
    assert count == 512_453 + 468_556 + 495 + 36 == 981_540
    dense = [m for m in model.head if isinstance(m, torch.nn.Linear)]
    assert [tuple(m.weight.shape) for m in dense] == [(44, 10648), (11, 44), (3, 11)]
    assert sum(isinstance(m, torch.nn.Conv3d) and m.kernel_size in ((3, 3, 3),) for m in model.modules()) == 10
    assert 4.0e6 > count * 4 > 3.8e6  # about 4 MB in float32, not the paper's 42 MB


@pytest.mark.parametrize("grid,head", [(16, "dense"), (24, "dense"), (24, "integral"), (32, "integral")])
def test_output_shape(grid, head):
    model = FastV2CNet(grid, head=head).eval()
    x = (torch.rand(3, 1, grid, grid, grid) > 0.97).float()
    with torch.no_grad():
        y = model(x)
    assert y.shape == (3, 21, 3) and y.dtype == torch.float32 and torch.isfinite(y).all()


@pytest.mark.parametrize("gather_block", [False, True], ids=["dense", "gather"])
@pytest.mark.parametrize("head", ["dense", "integral"])
def test_an_empty_batch(head, gather_block):
    """N = 0: an empty result in eval mode (as torch's layers give); in training a ValueError naming it
    (BatchNorm has nothing to learn from), not a reshape error or a division by zero."""
    net = FastV2CNet(grid=16, head=head, gather_block=gather_block).eval()
    with torch.no_grad():
        out = net(torch.zeros(0, 1, 16, 16, 16))
    assert out.shape == (0, 21, 3) and out.dtype == torch.float32
    with pytest.raises(ValueError, match="empty batch"):
        net.train()(torch.zeros(0, 1, 16, 16, 16))


def test_init_is_normal_0005_with_zero_biases():
    torch.manual_seed(0)
    model = FastV2CNet(24)
    weights = torch.cat([m.weight.reshape(-1) for m in model.modules()
                         if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d, torch.nn.Linear))])
    assert abs(weights.std().item() - 0.005) < 2e-4 and abs(weights.mean().item()) < 1e-4
    for m in model.modules():
        if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d, torch.nn.Linear)):
            assert torch.count_nonzero(m.bias) == 0
        if isinstance(m, torch.nn.BatchNorm3d):
            assert torch.all(m.weight == 1) and torch.all(m.bias == 0)


def test_dense_head_weights_are_shared_across_joints():
    model = FastV2CNet(16).eval()
    for p in model.head.parameters():  # make the head non-trivial
        torch.nn.init.normal_(p, 0, 0.3)
    v = torch.randn(1, 1, 64).expand(1, 21, 64).contiguous()
    out = model.head(v)
    assert torch.allclose(out, out[:, :1].expand_as(out))
    # and permuting the joints' feature maps permutes the outputs the same way
    v = torch.randn(2, 21, 64)
    perm = torch.randperm(21)
    assert torch.allclose(model.head(v)[:, perm], model.head(v[:, perm]), atol=1e-6)


def test_integral_head_axis_order_and_coordinates():
    g = 32
    side = g // 4
    coords = ((torch.arange(side) + 0.5) * 4 - g / 2) / (g / 2)
    vol = torch.full((1, 2, side, side, side), -60.0)
    vol[0, 0, 1, 5, 7] = 60.0  # (iz, iy, ix) = (1, 5, 7)
    vol[0, 1, 6, 0, 2] = 60.0
    out = soft_argmax3d(vol, coords)
    expect = torch.tensor([[coords[7], coords[5], coords[1]], [coords[2], coords[0], coords[6]]])
    assert torch.allclose(out[0], expect, atol=1e-5)
    # a uniform volume averages to the grid centre
    assert torch.allclose(soft_argmax3d(torch.zeros(1, 1, side, side, side), coords), torch.zeros(1, 1, 3), atol=1e-6)


def test_integral_head_cell_centre_matches_the_target_of_that_cell():
    # the (G/4)-map voxel c covers G-grid coordinates [4c, 4c + 4); its centre's target is the head's coordinate
    from fastv2c.voxel.reference import joints_to_target, target_to_joints
    from fastv2c.spec import VoxelGrid
    g = VoxelGrid(grid=24)
    model = FastV2CNet(24, head="integral")
    refs = np.array([[10.0, -20.0, 300.0]])
    for c in (0, 3, 5):
        y = np.full((1, 1, 3), model.head.coords[c].item())
        mm = target_to_joints(y, refs, grid=g)
        w = joints_to_target(mm, refs, grid=g)[0, 0] * 12 + 12
        assert np.allclose(w, (c + 0.5) * 4, atol=1e-4)


def test_channels_last_matches_contiguous():
    torch.manual_seed(1)
    model = FastV2CNet(16).eval()
    x = (torch.rand(2, 1, 16, 16, 16) > 0.9).float()
    with torch.no_grad():
        a = model(x)
        b = model.to(memory_format=torch.channels_last_3d)(x.contiguous(memory_format=torch.channels_last_3d))
    assert torch.allclose(a, b, atol=1e-6, rtol=1e-4)


def test_dropout_only_in_train_mode():
    model = FastV2CNet(16)
    x = (torch.rand(2, 1, 16, 16, 16) > 0.9).float()
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(x), model(x))
    model.train()
    for p in model.head.parameters():
        torch.nn.init.normal_(p, 0, 0.3)
    torch.manual_seed(0)
    a = model(x)
    b = model(x)
    assert not torch.equal(a, b)


@pytest.mark.parametrize("kwargs,match", [
    (dict(grid=20), "multiple of 8"), (dict(grid=0), "multiple of 8"), (dict(grid=24.0), "multiple of 8"),
    (dict(grid=24, head="mlp"), "head must be one of"), (dict(grid=24, joints=0), "joints"),
    (dict(grid=24, dropout=1.0), "dropout"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FastV2CNet(**kwargs)


def test_wrong_input_shape_names_the_expected_shape():
    model = FastV2CNet(16)
    with pytest.raises(ValueError, match=r"\(N, 1, 16, 16, 16\)"):
        model(torch.zeros(1, 1, 24, 24, 24))
    with pytest.raises(ValueError, match="expects input"):
        model(torch.zeros(1, 16, 16, 16))


def test_integer_input_is_refused():
    with pytest.raises(TypeError, match="floating-point"):
        FastV2CNet(16)(torch.zeros(1, 1, 16, 16, 16, dtype=torch.uint8))


from hypothesis import given, settings, strategies as st  # noqa: E402
from hypothesis.extra.numpy import arrays  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, (2, 3, 4, 4, 4), elements=st.floats(-20, 20, width=32)))
def test_soft_argmax_matches_numpy(logits):
    coords = np.array([-0.75, -0.25, 0.25, 0.75])
    out = soft_argmax3d(torch.from_numpy(logits), torch.from_numpy(coords).float()).numpy()
    flat = logits.reshape(2, 3, -1).astype(np.float64)
    p = np.exp(flat - flat.max(-1, keepdims=True))
    p = (p / p.sum(-1, keepdims=True)).reshape(2, 3, 4, 4, 4)  # (iz, iy, ix)
    iz, iy, ix = np.meshgrid(coords, coords, coords, indexing="ij")
    expect = np.stack([(p * ix).sum((2, 3, 4)), (p * iy).sum((2, 3, 4)), (p * iz).sum((2, 3, 4))], axis=-1)
    assert np.allclose(out, expect, atol=1e-5)


def test_soft_argmax_stays_float32_under_bf16_autocast():
    """The expectation is a matmul, which autocast would run in bf16 (3.5e-3 off in normalised units)."""
    torch.manual_seed(0)
    vol, coords = torch.randn(2, 21, 11, 11, 11) * 3, torch.linspace(-1, 1, 11)
    want = soft_argmax3d(vol, coords)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = soft_argmax3d(vol.bfloat16(), coords)
    assert got.dtype == torch.float32 and not torch.equal(got, want)  # the bf16 logits did round
    # bf16 logits in, float32 math after: exactly the float32 function of the rounded logits
    assert torch.equal(got, soft_argmax3d(vol.bfloat16().float(), coords))


def test_a_0_1_0_state_dict_loads_through_the_layout_map():
    """0.1.0 files name the layers features.0-19; layout 2 names stem / trunk, with the same tensors."""
    from fastv2c.nn.model import LAYOUT, upgrade_state_dict
    from fastv2c.testing import as_layout_1
    torch.manual_seed(0)
    net = FastV2CNet(16, head="dense")
    old = as_layout_1(net.state_dict())
    assert any(k.startswith("features.26.") for k in old) and not any(k.startswith("stem") for k in old)
    fresh = FastV2CNet(16, head="dense")
    fresh.load_state_dict(upgrade_state_dict(old, 1))
    for (k, a), b in zip(net.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), k
    assert upgrade_state_dict(net.state_dict(), LAYOUT).keys() == net.state_dict().keys()
    with pytest.raises(ValueError, match="layout"):
        upgrade_state_dict(old, 7)
