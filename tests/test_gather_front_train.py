"""gather_front_block (fastv2c.nn.gather_front_train) computes what FastV2CNet's first residual block
and its pool compute, BatchNorm live: the output, the running statistics and every gradient (of the
block's parameters, of the stem's output and of its background values) in float64."""

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from fastv2c.nn.gather import _by_class, _classes
from fastv2c.nn.gather_front_train import gather_front_block
from fastv2c.nn.model import Residual3d


def _block(seed=0, train=True):
    torch.manual_seed(seed)
    res = Residual3d(16, 32).double()
    for m in res.modules():
        if isinstance(m, torch.nn.Conv3d):
            torch.nn.init.normal_(m.weight, 0.0, 0.2)
            torch.nn.init.normal_(m.bias, 0.0, 0.3)
        elif isinstance(m, torch.nn.BatchNorm3d):
            torch.nn.init.normal_(m.weight, 1.0, 0.3)
            torch.nn.init.normal_(m.bias, 0.0, 0.3)
            m.running_mean.normal_(0.0, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    return res.train(train)


def _case(h, n=3, seed=0, density=0.01, faces=True):
    """A stem output: its background by face class (3 kinds a side) plus values at ``near`` positions."""
    rng = np.random.default_rng(seed)
    near = torch.from_numpy((rng.random((n, 1, h, h, h)) < density).astype(np.float64))
    near[0] = 0  # a frame without a hand
    if faces and n > 1:
        near[1, 0, 0, 0, 0] = near[1, 0, -1, h // 2, -1] = near[1, 0, 1, -2, 2] = 1
    bg = torch.from_numpy(rng.normal(size=(16, 3, 3, 3))).requires_grad_()
    delta = torch.from_numpy(rng.normal(size=(n, 16, h, h, h))).requires_grad_()
    return bg, delta, near


def _stem(bg, delta, near):
    h = near.shape[2]
    return _by_class(bg, _classes(h, 1, 3)).unsqueeze(0) + delta * near


def _compare(h, tile, capacity=None, train=True, seed=0, density=0.01):
    res = _block(seed, train)
    ref = copy.deepcopy(res)
    bg, delta, near = _case(h, seed=seed, density=density)
    overflow = torch.zeros(1, dtype=torch.int64)
    got = gather_front_block(_stem(bg, delta, near), bg, near, res, tile, capacity, overflow)
    want = F.max_pool3d(ref(_stem(bg, delta, near)), 2)
    assert got.shape == want.shape == (3, 32, h // 2, h // 2, h // 2)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    for a, b in zip(res.buffers(), ref.buffers()):  # running statistics, batches tracked
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    w = torch.randn_like(want)
    inputs = [bg, delta, *res.parameters()]
    got_g = torch.autograd.grad((got * w).sum(), inputs)
    want_g = torch.autograd.grad((want * w).sum(), [bg, delta, *ref.parameters()])
    names = ["background", "stem output", *(n for n, _ in res.named_parameters())]
    # against the largest gradient of all: the conv biases' (0 with batch statistics) are rounding noise
    scale = max(float(b.abs().max()) for b in want_g)
    for name, a, b in zip(names, got_g, want_g):
        assert (a - b).abs().max() <= 1e-10 * max(1.0, scale), name
    return overflow


@pytest.mark.parametrize("h,tile", [(8, 1), (8, 2), (12, 1), (12, 3), (16, 2), (16, 4)])
@pytest.mark.parametrize("train", [True, False])
def test_matches_the_dense_block_listed(h, tile, train):
    _compare(h, tile, train=train, seed=h + tile)


def test_matches_the_dense_block_on_a_fixed_capacity():
    # 3 frames of (16 / 4)^3 tiles: every tile fits, the unused rows are the scratch frame's
    assert int(_compare(16, 2, capacity=3 * 4 ** 3, density=0.005)) == 0


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2 ** 16), density=st.floats(0.0, 0.05), h=st.sampled_from([8, 12, 16]),
       fixed=st.booleans())
def test_hypothesis_random_hands(seed, density, h, fixed):
    capacity = 3 * (h // 4) ** 3 if fixed else None
    _compare(h, 2, capacity=capacity, seed=seed, density=density)


def test_a_batch_without_a_hand_gives_every_parameter_a_gradient():
    res = _block()
    bg, delta, near = _case(8, density=0.0, faces=False)
    out = gather_front_block(_stem(bg, delta, near), bg, near, res, 2)
    grads = torch.autograd.grad(out.sum(), list(res.parameters()), allow_unused=True)
    assert all(g is not None for g in grads)
    torch.testing.assert_close(out, F.max_pool3d(_block()(_stem(bg, delta, near)), 2), rtol=1e-10, atol=1e-10)


def test_a_tile_that_does_not_divide_and_a_map_too_small_are_named():
    res = _block()
    bg, delta, near = _case(12)
    with pytest.raises(ValueError, match="tile must divide h / 2 = 6"):
        gather_front_block(_stem(bg, delta, near), bg, near, res, 4)
    bg, delta, near = _case(4)  # grid 8: the faces' kinds of position overlap
    with pytest.raises(ValueError, match="at least 8 a side"):
        gather_front_block(_stem(bg, delta, near), bg, near, res, 1)
    from fastv2c.nn.model import FastV2CNet
    with pytest.raises(ValueError, match="grid of at least 16"):
        FastV2CNet(grid=8, gather_block=True, gather_front=True)


def test_the_listed_front_is_left_out_of_torch_compile():
    """As the gather block's listed path: its tile count is data-dependent, so dynamo must not trace it."""
    import torch._dynamo as dynamo
    res = _block()
    bg, delta, near = _case(8)
    stem = _stem(bg, delta, near).detach()
    explained = dynamo.explain(lambda s: gather_front_block(s, bg.detach(), near, res, 2))(stem)
    assert explained.graph_count <= 1 and explained.graph_break_count <= 1, explained


@pytest.mark.parametrize("fixed", [False, True])
def test_after_the_gather_block_the_two_give_the_dense_layers(fixed):
    """The training chain: gather_first_block_parts (the stem on its tiles, its background by class and
    its near mask) into gather_front_block, against the dense first block, residual block and pool."""
    from fastv2c.nn.gather import gather_first_block_parts
    from fastv2c.testing import random_folded_net

    grid = 16
    net = random_folded_net(grid, fold=False).double().train()
    ref = copy.deepcopy(net)
    rng = np.random.default_rng(3)
    x = torch.from_numpy((rng.random((3, 1, grid, grid, grid)) < 0.02).astype(np.float64))
    x[0] = 0
    x[1, 0, 0, 0, 0] = x[1, 0, -1, 5, -1] = 1
    s = net.stem
    capacity = 3 * (grid // 4) ** 3 if fixed else None
    out, bg, near = gather_first_block_parts(x, s.conv1, s.bn1, s.conv2, s.bn2, 2, capacity=capacity)
    got = gather_front_block(out, bg, near, net.trunk[0], 2, capacity=3 * (grid // 8) ** 3 if fixed else None)
    want = ref.trunk[1](ref.trunk[0](ref.stem(x)))
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    mods = [net.stem, net.trunk[0]]
    for a, b in zip((t for m in mods for t in m.buffers()), (t for m in (ref.stem, ref.trunk[0]) for t in m.buffers())):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    w = torch.randn_like(want)
    params = [p for m in mods for p in m.parameters()]
    got_g = torch.autograd.grad((got * w).sum(), params)
    want_g = torch.autograd.grad((want * w).sum(), [p for m in (ref.stem, ref.trunk[0]) for p in m.parameters()])
    scale = max(float(b.abs().max()) for b in want_g)
    for a, b in zip(got_g, want_g):
        assert (a - b).abs().max() <= 1e-10 * max(1.0, scale)


def test_under_bf16_autocast_it_stays_as_close_as_the_dense_block():
    """float32 weights under CPU bf16 autocast (as `fastv2c train --fast` runs): the background and the
    statistics stay in float32, the tiles' convs in bf16; as close to float32 as the dense bf16 block."""
    res32 = _block().float()
    bg, delta, near = _case(16, density=0.02)
    stem = _stem(bg, delta, near).detach().float()
    bg32 = bg.detach().float()
    with torch.no_grad():
        exact = F.max_pool3d(copy.deepcopy(res32)(stem), 2)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = gather_front_block(stem, bg32, near.float(), copy.deepcopy(res32), 2).float()
            dense = F.max_pool3d(copy.deepcopy(res32)(stem), 2).float()
    assert torch.isfinite(got).all()
    assert (got - exact).abs().max() <= 2 * (dense - exact).abs().max() + 1e-2


@pytest.mark.parametrize("fixed", [False, True])
@pytest.mark.parametrize("train", [True, False])
def test_fastv2cnet_with_the_gather_front_is_the_dense_network(fixed, train):
    """FastV2CNet(gather_block=True, gather_front=True): the dense network's output, running statistics
    and gradients (float64, one state dict for both), listed and on capacities fitted to the batch."""
    from fastv2c.nn.model import FastV2CNet
    from fastv2c.testing import random_folded_net

    grid = 16
    dense = random_folded_net(grid, head="integral", fold=False).double().train(train)
    net = FastV2CNet(grid=grid, head="integral", gather_block=True, gather_front=True).double()
    net.load_state_dict(dense.state_dict())
    net.train(train)
    assert net.front is not None and set(net.state_dict()) == set(dense.state_dict())
    rng = np.random.default_rng(4)
    x = torch.from_numpy((rng.random((3, 1, grid, grid, grid)) < 0.02).astype(np.float64))
    x[1, 0, -1, 0, 7] = 1
    if fixed:
        assert net.stem.fit_capacity(x) > 0 and net.front.fit_capacity(x) > 0
    got, want = net(x), dense(x)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    for (name, a), b in zip(net.state_dict().items(), dense.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=name)
    w = torch.randn_like(want)
    got_g = torch.autograd.grad((got * w).sum(), list(net.parameters()))
    want_g = torch.autograd.grad((want * w).sum(), list(dense.parameters()))
    scale = max(float(b.abs().max()) for b in want_g)
    for (name, _), a, b in zip(net.named_parameters(), got_g, want_g):
        assert (a - b).abs().max() <= 1e-10 * max(1.0, scale), name
    if fixed:
        assert int(net.stem.overflow) == 0 and int(net.front.overflow) == 0
    with pytest.raises(ValueError, match="needs gather_block=True"):
        FastV2CNet(grid=grid, gather_front=True)


def test_the_loaders_front_count_is_the_modules():
    from fastv2c.nn.gather_front_train import GatherFrontTiles
    from fastv2c.voxel import near_tile_counts
    rng = np.random.default_rng(5)
    g = (rng.random((4, 1, 24, 24, 24)) < 0.01).astype(np.uint8)
    front = GatherFrontTiles()
    assert int(front.tiles_needed(torch.from_numpy(g).float())) == int(near_tile_counts(g, 4, reach=3).sum())


@pytest.mark.cuda
def test_cuda_gather_front_step_matches_the_dense_one():
    """On the GPU, under bf16 autocast and torch.compile as `fastv2c train --fast --gather-front` runs it:
    the loss and the gradients of one training step as close to the dense network's float32 ones as the
    gather block's own step is."""
    from fastv2c.nn.model import FastV2CNet
    from fastv2c.testing import random_folded_net

    grid, dev = 24, torch.device("cuda")
    dense = random_folded_net(grid, head="integral", fold=False).train().to(dev)
    rng = np.random.default_rng(6)
    x = torch.from_numpy((rng.random((4, 1, grid, grid, grid)) < 0.02).astype(np.float32)).to(dev)
    target = torch.rand(4, 21, 3, device=dev)

    def step(net, autocast=True):
        net.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=autocast):
            loss = F.mse_loss(net(x).float(), target)
        loss.backward()
        return float(loss.detach()), torch.cat([p.grad.flatten().float() for p in net.parameters()])

    exact_loss, exact = step(copy.deepcopy(dense), autocast=False)
    errors = {}
    for front in (False, True):
        net = FastV2CNet(grid=grid, head="integral", gather_block=True, gather_front=front).to(dev)
        net.load_state_dict(dense.state_dict())
        net.train()
        net.stem.fit_capacity(x)
        if front:
            net.front.fit_capacity(x)
        loss, grads = step(torch.compile(net))
        errors[front] = (abs(loss - exact_loss), float((grads - exact).norm() / exact.norm()))
        if front:
            assert int(net.front.overflow) == 0 and int(net.stem.overflow) == 0
    assert errors[True][0] <= 2 * errors[False][0] + 1e-3, errors
    assert errors[True][1] <= 2 * errors[False][1] + 1e-2, errors
