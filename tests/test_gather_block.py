"""fastv2c.nn.gather: the first block with BatchNorm in training mode on the tiles near the hand
equals the dense layers: output, running statistics and every gradient (float64 here)."""

import copy

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fastv2c.nn.gather import GatherFirstBlock, capacity_rung, gather_first_block, tiles_needed
from fastv2c.nn.model import FastV2CNet


def _net(grid, seed=0):
    torch.manual_seed(seed)
    net = FastV2CNet(grid=grid).double()
    for m in net.modules():
        if isinstance(m, torch.nn.Conv3d):
            torch.nn.init.normal_(m.weight, 0.0, 0.3)
            torch.nn.init.normal_(m.bias, 0.0, 0.3)
        elif isinstance(m, torch.nn.BatchNorm3d):
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0.0, 0.3)
    return net


def _grids(n, grid, seed=0, density=0.03):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, 1, grid, grid, grid, generator=g, dtype=torch.float64) < density).double()
    x[0] = 0                                     # an empty frame
    if n > 1:
        x[1, 0, 0, 0, 0] = x[1, 0, -1, -1, -1] = 2.0  # corners, a value other than 1
    return x


def _compare(dense_net, gather_net, x, tile, stat_rtol=1e-10, first="conv"):
    f, f2 = dense_net.stem, gather_net.stem
    want = f(x)
    got = gather_first_block(x, f2.conv1, f2.bn1, f2.conv2, f2.bn2, tile, first)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    for a, b in ((f.bn1, f2.bn1), (f.bn2, f2.bn2)):
        torch.testing.assert_close(b.running_mean, a.running_mean, rtol=stat_rtol, atol=1e-12)
        torch.testing.assert_close(b.running_var, a.running_var, rtol=stat_rtol, atol=1e-12)
        assert int(b.num_batches_tracked) == int(a.num_batches_tracked)
    return got, want


@pytest.mark.parametrize("grid,tile", [(8, 1), (8, 2), (8, 4), (16, 2), (24, 3), (24, 4)])
@pytest.mark.parametrize("first", ["conv", "matmul"])
def test_training_mode_output_statistics_and_gradients(grid, tile, first):
    dense = _net(grid).train()
    gather = copy.deepcopy(dense)
    x = _grids(3, grid, seed=grid * 10 + tile)
    got, want = _compare(dense, gather, x, tile, first=first)
    weights = torch.randn_like(want)
    (want * weights).sum().backward()
    (got * weights).sum().backward()
    for (name, p), q in zip(dense.named_parameters(), gather.parameters()):
        if p.grad is None:
            continue
        # The conv biases feed a training-mode BatchNorm: their true gradient is 0 (both are rounding).
        atol = 1e-9 * max(1.0, float(p.grad.abs().max()))
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-8, atol=atol, msg=name)


def test_hand_inside_the_cube_skips_the_face_mask_and_still_matches(monkeypatch):
    """No listed tile at a grid face (the usual frame): the outside-the-grid mask is skipped; output,
    statistics and gradients are still the dense layers'."""
    grid = 40
    dense = _net(grid).train()
    gather = copy.deepcopy(dense)
    g = torch.Generator().manual_seed(5)
    x = torch.zeros(2, 1, grid, grid, grid, dtype=torch.float64)
    x[:, :, 14:26, 12:28, 15:25] = (torch.rand(2, 1, 12, 16, 10, generator=g, dtype=torch.float64) < 0.1).double()
    import fastv2c.nn.gather as gb
    monkeypatch.setattr(gb, "_edge_mask", lambda *a: pytest.fail("masked a batch with no tile at a face"))
    # 2 x 40^3 positions a channel: the dense BatchNorm's running update (a per-element streaming
    # mean) carries a relative error of order N * eps there, above the 1e-10 of the small grids.
    got, want = _compare(dense, gather, x, 2, stat_rtol=1e-9)
    weights = torch.randn_like(want)
    (want * weights).sum().backward()
    (got * weights).sum().backward()
    # The conv biases' true gradient is 0 (a training-mode BatchNorm follows): the gathered one is exactly
    # 0, the dense one rounding of the size of the other gradients times eps times N (2.7e-8 here).
    scale = max(float(p.grad.abs().max()) for p in dense.parameters() if p.grad is not None)
    for (name, p), q in zip(dense.named_parameters(), gather.parameters()):
        if p.grad is not None:
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-8, atol=1e-9 * scale, msg=name)


def test_eval_mode_uses_the_running_statistics():
    dense = _net(16).train()
    with torch.no_grad():
        dense(_grids(2, 16, seed=1))  # some running statistics
    dense.eval()
    gather = copy.deepcopy(dense)
    _compare(dense, gather, _grids(3, 16, seed=2), 2)


def test_all_empty_batch_and_several_steps():
    dense = _net(8).train()
    gather = copy.deepcopy(dense)
    got, _ = _compare(dense, gather, torch.zeros(2, 1, 8, 8, 8, dtype=torch.float64), 2)
    got.sum().backward()  # every parameter gets a gradient (DDP wants them all), zero for the convs' weights
    assert all(p.grad is not None for p in gather.stem.parameters())
    assert torch.count_nonzero(gather.stem.conv1.weight.grad) == 0
    gather.zero_grad(set_to_none=True)
    for seed in range(3):  # running statistics stay in step over several updates
        _compare(dense, gather, _grids(2, 8, seed=seed), 2)


def test_model_option_trains_like_the_dense_model():
    torch.manual_seed(0)
    dense = FastV2CNet(grid=16, dropout=0.0).double()  # no dropout: the two nets would draw different masks
    gather = copy.deepcopy(dense)
    gather.stem = GatherFirstBlock(gather.stem, 2)
    # SGD, not Adam: Adam's g / sqrt(v) turns the rounding noise in the (truly zero) gradients of
    # the conv biases in front of BatchNorm into full-size steps of random sign.
    opt_d = torch.optim.SGD(dense.parameters(), lr=1e-2)
    opt_g = torch.optim.SGD(gather.parameters(), lr=1e-2)
    target = torch.randn(2, 21, 3, dtype=torch.float64)
    for seed in range(3):
        x = _grids(2, 16, seed=seed, density=0.02)
        losses = []
        for net, opt in ((dense, opt_d), (gather, opt_g)):
            opt.zero_grad()
            loss = torch.nn.functional.mse_loss(net(x), target)
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert losses[1] == pytest.approx(losses[0], rel=1e-9)
    for p, q in zip(dense.parameters(), gather.parameters()):
        torch.testing.assert_close(q, p, rtol=1e-7, atol=1e-9)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="gather_tile"):
        FastV2CNet(grid=16, gather_block=True, gather_tile=3)
    net = _net(8)
    f = net.stem
    with pytest.raises(ValueError, match="shape"):
        gather_first_block(torch.zeros(1, 2, 8, 8, 8, dtype=torch.float64), f.conv1, f.bn1, f.conv2, f.bn2)
    with pytest.raises(ValueError, match="first must be one of"):
        GatherFirstBlock(net.stem, first="fft")


@pytest.mark.parametrize("first", ["conv", "matmul"])
def test_cpu_bfloat16_autocast_stays_close(first):
    dense = FastV2CNet(grid=16, dropout=0.0).train()
    gather = copy.deepcopy(dense)
    gather.stem = GatherFirstBlock(gather.stem, first=first)
    x = _grids(2, 16, seed=4).float()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        want, got = dense(x), gather(x)
    assert got.dtype == want.dtype
    assert (got.float() - want.float()).abs().max() <= 0.05 * want.float().abs().max() + 1e-3


def test_batchnorm_variants_track_running_stats_off_and_no_affine():
    for kw in (dict(track_running_stats=False), dict(affine=False)):
        dense = _net(8).train()
        for name in ("bn1", "bn2"):
            setattr(dense.stem, name, torch.nn.BatchNorm3d(16, **kw).double())
        gather = copy.deepcopy(dense)
        x = _grids(2, 8, seed=7)
        for mode in ("train", "eval"):
            getattr(dense, mode)(), getattr(gather, mode)()
            f, f2 = dense.stem, gather.stem
            want = f(x)
            got = gather_first_block(x, f2.conv1, f2.bn1, f2.conv2, f2.bn2, 2)
            torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)


def test_float32_error_is_like_the_dense_path_also_when_dense():
    # Mostly occupied grids: the batch mean is far from the empty positions' value (two-pass variance).
    for density in (0.05, 1.0):
        net64 = _net(24).train()
        x = _grids(2, 24, seed=3, density=density)
        x[0] = 1.0 if density == 1.0 else x[0]
        with torch.no_grad():
            exact = copy.deepcopy(net64).stem(x)
            net32 = copy.deepcopy(net64).float()
            f = net32.stem
            dense = copy.deepcopy(net32).stem(x.float())
            got = gather_first_block(x.float(), f.conv1, f.bn1, f.conv2, f.bn2, 2)
        dense_err = (dense.double() - exact).abs().max()
        assert (got.double() - exact).abs().max() <= 10 * dense_err + 1e-6, density


def test_conv_bias_gradients_are_exactly_zero_and_input_gradients_refused():
    net = _net(8).train()
    f = net.stem
    gather_first_block(_grids(2, 8, seed=1), f.conv1, f.bn1, f.conv2, f.bn2, 2).sum().backward()
    assert torch.count_nonzero(f.conv1.bias.grad) == 0 and torch.count_nonzero(f.conv2.bias.grad) == 0
    assert f.conv1.weight.grad.abs().max() > 0
    with pytest.raises(ValueError, match="requires? grad"):
        gather_first_block(_grids(1, 8).requires_grad_(), f.conv1, f.bn1, f.conv2, f.bn2, 2)


@pytest.mark.parametrize("grid,tile", [(8, 1), (8, 2), (16, 2), (24, 3), (24, 4)])
@pytest.mark.parametrize("first", ["conv", "matmul"])
@pytest.mark.parametrize("spare", [0, 5])
def test_fixed_capacity_equals_the_dense_block(grid, tile, first, spare):
    """A fixed tile capacity (no host sync; unused rows on a scratch frame): output, running
    statistics and gradients are still the dense layers' (the spare rows count for nothing)."""
    dense = _net(grid).train()
    gather = copy.deepcopy(dense)
    x = _grids(3, grid, seed=grid * 10 + tile)
    capacity = int(tiles_needed(x, tile)) + spare
    f, f2 = dense.stem, gather.stem
    overflow = torch.full((1,), 7, dtype=torch.int64)
    want = f(x)
    got = gather_first_block(x, f2.conv1, f2.bn1, f2.conv2, f2.bn2, tile, first, capacity=capacity,
                             overflow=overflow)
    assert int(overflow) == 0
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    for a, b in ((f.bn1, f2.bn1), (f.bn2, f2.bn2)):
        torch.testing.assert_close(b.running_mean, a.running_mean, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(b.running_var, a.running_var, rtol=1e-10, atol=1e-12)
    weights = torch.randn_like(want)
    (want * weights).sum().backward()
    (got * weights).sum().backward()
    for (name, p), q in zip(dense.named_parameters(), gather.parameters()):
        if p.grad is not None:
            atol = 1e-9 * max(1.0, float(p.grad.abs().max()))
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-8, atol=atol, msg=name)


def test_fixed_capacity_counts_the_tiles_it_leaves_out():
    net = _net(16).train()
    f = net.stem
    x = _grids(3, 16, seed=4)
    needed = int(tiles_needed(x, 2))
    overflow = torch.zeros(1, dtype=torch.int64)
    gather_first_block(x, f.conv1, f.bn1, f.conv2, f.bn2, 2, capacity=needed - 3, overflow=overflow)
    assert int(overflow) == 3
    with pytest.raises(ValueError, match="capacity"):
        gather_first_block(x, f.conv1, f.bn1, f.conv2, f.bn2, 2, capacity=0)


def test_fit_capacity_grows_with_headroom_and_never_shrinks():
    block = FastV2CNet(grid=16, gather_block=True).stem
    sparse, dense = _grids(4, 16, seed=1, density=0.01), _grids(4, 16, seed=2, density=0.2)
    assert block.capacity is None
    needed = block.fit_capacity(sparse)
    assert needed == int(tiles_needed(sparse)) and block.capacity >= needed
    first = block.capacity
    block.fit_capacity(sparse)
    assert block.capacity == first  # the same batch: no new shape
    more = block.fit_capacity(dense)
    assert block.capacity >= more * (1 + block.HEADROOM) and block.capacity % block.CAPACITY_STEP == 0
    grown = block.capacity
    block.fit_capacity(sparse)
    assert block.capacity == grown
    with pytest.raises(ValueError, match="capacity"):
        block.capacity = -1


@settings(max_examples=200, deadline=None)
@given(tiles=st.integers(0, 10**7), step=st.sampled_from([1, 64, 1024]), rungs=st.sampled_from([1, 2, 8, 16]))
def test_capacity_rung_is_the_next_rung_of_its_ladder(tiles, step, rungs):
    c = capacity_rung(tiles, step, rungs)
    assert c >= max(tiles, step) and c % step == 0
    m = c
    while m >= 2 * rungs and m % 2 == 0:
        m //= 2
    if tiles >= rungs:
        assert rungs <= m < 2 * rungs, "not of the form m * 2**e"
    else:  # below the ladder's first rung: the count itself, a multiple of the step
        assert c == max(step, -(-tiles // step) * step)
    if tiles >= 16 * step * rungs:  # far above the step: at most one rung over
        assert c <= tiles * (1 + 1 / rungs)
    assert capacity_rung(c, step, rungs) == c, "a rung is its own rung"


def test_capacity_rung_gives_nearby_counts_one_shape():
    # Two folds' first batches (54,000 and 56,500 tiles with the block's headroom) once got 68,608
    # and 70,656, two compiles; on the ladder they share one.
    block = GatherFirstBlock.HEADROOM
    assert capacity_rung(int(54000 * (1 + block))) == capacity_rung(int(56500 * (1 + block))) == 73728
    assert capacity_rung(65536) == 65536 and capacity_rung(65537) == 73728
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="tiles"):
            capacity_rung(bad)
    with pytest.raises(ValueError, match="power of two"):
        capacity_rung(100, 1, 3)
    with pytest.raises(ValueError, match="step"):
        capacity_rung(100, 0)


def test_fit_capacity_takes_a_count_made_elsewhere_without_counting():
    block = FastV2CNet(grid=16, gather_block=True).stem
    x = _grids(2, 16, seed=3)
    assert block.fit_capacity(x, needed=5000) == 5000 and block.capacity >= 5000 * (1 + block.HEADROOM)
    assert block.capacity == capacity_rung(int(5000 * (1 + block.HEADROOM)), block.CAPACITY_STEP, block.RUNGS_PER_OCTAVE)
    for bad in (-1, 2.0, True, "3"):
        with pytest.raises(ValueError, match="needed"):
            block.fit_capacity(x, needed=bad)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31), half=st.sampled_from([2, 4, 6, 8, 12]), n=st.integers(1, 3),
       density=st.sampled_from([0.0, 0.002, 0.03, 0.3]), dtype=st.sampled_from([np.uint8, np.float32]),
       channel=st.booleans(), data=st.data())
def test_host_tile_counts_equal_the_devices(seed, half, n, density, dtype, channel, data):
    """fastv2c.voxel.near_tile_counts (C++ and NumPy), per frame, is tiles_needed of that frame."""
    from fastv2c.voxel import near_tile_counts
    grid = 2 * half
    tile = data.draw(st.sampled_from([t for t in range(1, half + 1) if half % t == 0]))
    rng = np.random.default_rng(seed)
    g = (rng.random((n, 1, grid, grid, grid)) < density).astype(dtype)
    if n > 1:
        g[1, 0, 0, 0, 0] = g[1, 0, -1, -1, -1] = 1  # the grid's corners: clipped neighbourhoods
    g = g if channel else g[:, 0]
    want = [int(tiles_needed(torch.from_numpy(g[i:i + 1].reshape(1, 1, grid, grid, grid)).float(), tile))
            for i in range(n)]
    from fastv2c.voxel import near_tile_counts_compact
    flat = g.reshape(n, -1)
    indices = np.concatenate([np.flatnonzero(f) for f in flat]).astype(np.int32)
    offsets = np.concatenate([[0], np.cumsum([np.count_nonzero(f) for f in flat])]).astype(np.int64)
    for backend in ("cpp", "numpy"):
        got = near_tile_counts(g, tile, backend=backend)
        assert got.dtype == np.int64 and got.tolist() == want, backend
        got = near_tile_counts_compact(indices, offsets, grid, tile, backend=backend)
        assert got.dtype == np.int64 and got.tolist() == want, ("compact", backend)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31), grid=st.sampled_from([8, 16, 24, 40, 48]), n=st.integers(1, 3),
       density=st.sampled_from([0.0, 0.002, 0.02]), data=st.data())
def test_host_front_tile_counts_equal_the_fronts(seed, grid, n, density, data):
    """near_tile_counts with reach 3 and tiles of 2 t stem outputs is GatherFront.tiles_needed (t-sided
    tiles of the block's pooled output) of each frame, so a loader can size the front's capacity."""
    from fastv2c.nn.gather import GatherStem
    from fastv2c.nn.gather_front import GatherFront
    from fastv2c.testing import random_folded_net
    from fastv2c.voxel import near_tile_counts, near_tile_counts_compact
    side = grid // 4
    tile = data.draw(st.sampled_from([t for t in range(1, side + 1) if side % t == 0]))
    rng = np.random.default_rng(seed)
    g = (rng.random((n, 1, grid, grid, grid)) < density).astype(np.uint8)
    if n > 1:
        g[1, 0, 0, 0, 0] = g[1, 0, -1, -1, -1] = g[1, 0, 5, -2, 1] = 1
    folded = random_folded_net(grid)
    front = GatherFront(GatherStem.from_block(folded.stem, grid), folded.trunk[0], tile=tile)
    want = [int(front.tiles_needed(torch.from_numpy(g[i:i + 1]).float())) for i in range(n)]
    flat = g.reshape(n, -1)
    indices = np.concatenate([np.flatnonzero(f) for f in flat]).astype(np.int32)
    offsets = np.concatenate([[0], np.cumsum([np.count_nonzero(f) for f in flat])]).astype(np.int64)
    for backend in ("cpp", "numpy"):
        assert near_tile_counts(g, 2 * tile, reach=3, backend=backend).tolist() == want, backend
        assert near_tile_counts_compact(indices, offsets, grid, 2 * tile, reach=3, backend=backend).tolist() == want


def test_host_tile_counts_refuse_what_they_cannot_count():
    from fastv2c.voxel import near_tile_counts
    from fastv2c.voxel._core import near_tile_counts as native
    g = np.zeros((2, 1, 8, 8, 8), np.uint8)
    for bad, err, match in ((g.astype(np.int16), TypeError, "uint8 or float32"),
                            (np.zeros((2, 2, 8, 8, 8), np.uint8), ValueError, "shape"),
                            (np.zeros((2, 8, 8, 6), np.uint8), ValueError, "shape"),
                            (np.zeros((2, 7, 7, 7), np.uint8), ValueError, "G even"),
                            (np.zeros((8, 8, 8), np.uint8), ValueError, "shape")):
        with pytest.raises(err, match=match):
            near_tile_counts(bad)
    for tile in (0, 3, 2.0, True):
        with pytest.raises(ValueError, match="tile"):
            near_tile_counts(g, tile)
    with pytest.raises(ValueError, match="backend"):
        near_tile_counts(g, backend="warp")
    for reach in (-1, 1.5, True):
        with pytest.raises(ValueError, match="reach must be a non-negative integer"):
            near_tile_counts(g, reach=reach)
    with pytest.raises(ValueError, match="reach must be >= 0"):
        native(g, 2, -1, 1)
    assert near_tile_counts(np.zeros((0, 8, 8, 8), np.float32)).tolist() == []
    # The native function guards itself too (a direct caller gets an exception, not a crash).
    for bad, match in ((np.zeros((2, 7, 7, 7), np.uint8), "even"), (g[:, :, ::2], "C-contiguous"),
                       (np.zeros((2, 3), np.uint8), "shape")):
        with pytest.raises(ValueError, match=match):
            native(bad, 2, 1, 1)
    with pytest.raises(ValueError, match="tile"):
        native(g, 3, 1, 1)
    with pytest.raises(TypeError, match="uint8"):
        native(g.astype(np.float64), 2, 1, 1)
    # The compact form: indices in the grid, offsets from 0 to len(indices), never decreasing.
    from fastv2c.voxel import near_tile_counts_compact
    from fastv2c.voxel._core import near_tile_counts_compact as native_compact
    idx, off = np.array([0, 511, 3], np.int32), np.array([0, 2, 3], np.int64)
    # frame 0: the two far corners, a tile each; frame 1: voxel x = 3, whose pooled output (1, 0, 0) reaches both x tiles
    assert near_tile_counts_compact(idx, off, 8).tolist() == [2, 2]
    assert near_tile_counts_compact(idx, off, 8, backend="numpy").tolist() == [2, 2]
    for bad_idx, bad_off, match in ((np.array([512], np.int32), np.array([0, 1]), "indices must lie in"),
                                    (idx, np.array([0, 3, 1, 3]), "non-decreasing"),
                                    (idx, np.array([1, 3]), r"index_offsets\[0\]"),
                                    (idx, np.array([0, 2]), "len\\(indices\\)")):
        with pytest.raises(ValueError, match=match):
            near_tile_counts_compact(bad_idx, bad_off, 8)
    for grid, tile in ((7, 2), (8, 3)):
        with pytest.raises(ValueError, match="grid|tile"):
            near_tile_counts_compact(idx, off, grid, tile)
    for bad_idx, bad_off, match in ((np.array([512], np.int32), np.array([0, 1], np.int64), "outside the grid"),
                                    (idx, np.array([0, 3, 1, 3], np.int64), "non-decreasing"),
                                    (idx, np.array([0, 2], np.int64), "offsets\\[-1\\] must equal"),
                                    (idx, np.zeros(0, np.int64), "N \\+ 1")):
        with pytest.raises(ValueError, match=match):
            native_compact(bad_idx, bad_off, 8, 2, 1, 1)
    with pytest.raises(TypeError, match="int32"):
        native_compact(idx.astype(np.int64), off, 8, 2, 1, 1)


def test_compiled_model_traces_the_fixed_block_in_one_graph():
    """With a fixed capacity the block is traced with the network: one graph, no break, the eager
    model's values and gradients."""
    import torch._dynamo as dynamo
    torch.manual_seed(0)
    eager = FastV2CNet(grid=16, dropout=0.0, gather_block=True).train()
    net = copy.deepcopy(eager)
    x = _grids(4, 16, seed=3).float()
    net.stem.fit_capacity(x)
    explained = dynamo.explain(net)(x)
    assert explained.graph_count == 1 and explained.graph_break_count == 0, explained.break_reasons
    dynamo.reset()
    got = torch.compile(net)(x)
    want = eager(x)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    got.sum().backward()
    want.sum().backward()
    for (name, p), q in zip(eager.named_parameters(), net.parameters()):
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-3, atol=1e-5, msg=name)


_TWO_BATCH_SIZES = """
import sys, copy, torch
sys.path.insert(0, {tests!r})
from test_gather_block import _grids
from fastv2c.nn.model import FastV2CNet, compile_static
torch.manual_seed(0)
eager = FastV2CNet(grid=16, dropout=0.0, gather_block=True).train()
net = copy.deepcopy(eager)
x = _grids(4, 16, seed=3).float()
net.stem.fit_capacity(x)
compiled = compile_static(net)
for n in (2, 4):
    got, want = compiled(x[:n]), eager(x[:n])
    got.sum().backward()
    assert int(net.stem.overflow) == 0
    print(n, float((got - want).abs().max() / want.abs().max()))
"""


def test_compiled_fixed_block_takes_a_second_batch_size():
    """The fixed block compiled as the trainer and the predictor compile it (``compile_static``), fed
    a second batch size: a graph of its own, the eager values. (With a symbolic batch, inductor's CPU
    code for this block corrupted the heap and glibc aborted the process: hence a child process.)"""
    import subprocess
    import sys
    from pathlib import Path

    code = _TWO_BATCH_SIZES.format(tests=str(Path(__file__).parent))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    sizes = [line.split() for line in run.stdout.splitlines()]
    assert [n for n, _ in sizes] == ["2", "4"]
    assert all(float(error) < 1e-4 for _, error in sizes), sizes


@pytest.mark.cuda
@pytest.mark.parametrize("first", ["conv", "matmul"])
@pytest.mark.parametrize("fixed", [False, True])
def test_cuda_training_step_matches_the_dense_block(first, fixed):
    dense = _net(24).float().cuda().train()
    gather = copy.deepcopy(dense)
    x = _grids(4, 24, seed=11).float().cuda()
    f, f2 = dense.stem, gather.stem
    capacity = int(tiles_needed(x)) + 3 if fixed else None
    with torch.autocast("cuda", dtype=torch.bfloat16):
        want = f(x)
        got = gather_first_block(x, f2.conv1, f2.bn1, f2.conv2, f2.bn2, 2, first, capacity=capacity)
    assert got.dtype == want.dtype and got.is_cuda
    assert (got.float() - want.float()).abs().max() <= 0.05 * want.float().abs().max() + 1e-2
    (got.float().sum() + want.float().sum()).backward()
    torch.testing.assert_close(f2.conv1.weight.grad, f.conv1.weight.grad, rtol=0.05, atol=0.05 * f.conv1.weight.grad.abs().max())


def test_compiled_model_runs_the_block_eagerly_without_recompiling():
    """torch.compile of FastV2CNet(gather_block=True): the block is not traced (its tile count changes
    every batch), so new counts cost no recompiles, and the values are the eager model's."""
    from torch._dynamo.utils import counters
    torch._dynamo.reset()
    counters.clear()
    torch.manual_seed(0)
    eager = FastV2CNet(grid=16, dropout=0.0, gather_block=True).train()
    compiled = torch.compile(copy.deepcopy(eager))
    for seed in range(6):
        x = _grids(4, 16, seed=seed, density=0.01 + 0.02 * seed).float()
        torch.testing.assert_close(compiled(x), eager(x), rtol=1e-4, atol=1e-5)
    # Traced, the block gave 5 graphs over these batches (recompiles for new tile counts).
    assert counters["stats"]["unique_graphs"] <= 2, dict(counters["stats"])


def _bf16_step_against_float32(gather_block: bool):
    """The --fast step's forward and backward under torch.compile (bf16 autocast, channels_last_3d)
    against the eager float32 model: the joints' largest error relative to their scale, and the
    cosine of the joints and of the first block's two weight gradients. The untrained net's joints
    are about 1e-6 (the paper's small init), so the loss is linear in them (a square would make
    every gradient about 1e-12, all rounding)."""
    torch.manual_seed(0)
    eager = FastV2CNet(grid=24, dropout=0.0, gather_block=gather_block).cuda().train()
    net = copy.deepcopy(eager).to(memory_format=torch.channels_last_3d)
    x = _grids(8, 24, seed=12).float().cuda()
    if gather_block:
        net.stem.fit_capacity(x)
    with torch.autocast("cuda", dtype=torch.bfloat16):
        got = torch.compile(net)(x.contiguous(memory_format=torch.channels_last_3d)).float()
    want = eager(x)
    if gather_block:
        assert int(net.stem.overflow) == 0
    weights = torch.randn(want.shape, generator=torch.Generator().manual_seed(1)).cuda()
    (got * weights).sum().backward()
    (want * weights).sum().backward()
    cosine = torch.nn.functional.cosine_similarity
    grads = [cosine(getattr(net.stem, n).weight.grad.flatten(), getattr(eager.stem, n).weight.grad.flatten(), dim=0)
             for n in ("conv1", "conv2")]
    got, want = got.detach(), want.detach()
    error = float((got - want).abs().max() / want.abs().max())
    return error, float(cosine(got.flatten(), want.flatten(), dim=0)), grads


@pytest.mark.cuda
def test_cuda_compiled_fixed_block_matches_eager_float32():
    """The fixed block compiled into the bf16 step is as close to eager float32 as the dense block's
    bf16 step is: bf16 alone moves the first block's weight gradients to a cosine of about 0.93."""
    error, joints, grads = _bf16_step_against_float32(gather_block=True)
    dense_error, _, dense_grads = _bf16_step_against_float32(gather_block=False)
    assert error <= max(0.1, 2 * dense_error) and joints > 0.99
    for name, got, floor in zip(("conv1", "conv2"), grads, dense_grads):
        assert got > min(0.8, float(floor) - 0.05), (name, float(got), float(floor))


@pytest.mark.parametrize("front", [False, True], ids=["block", "block+front"])
@pytest.mark.parametrize("first", ["conv", "matmul"])
@pytest.mark.parametrize("training", [True, False], ids=["train", "eval"])
def test_the_fixed_block_makes_no_host_tensor(monkeypatch, training, first, front):
    """The fixed-capacity block (with --fast's matmul first layer, and with the training front) builds
    every tensor on its input's device: a host tensor copied to a GPU inside the step makes the host
    wait for the stream. Run on the meta device, where any op that returns a CPU tensor is a host
    tensor made inside the step (autocast, which has no meta dtype, is left out)."""
    import contextlib

    from torch.utils._python_dispatch import TorchDispatchMode

    class HostTensors(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.ops = set()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            for t in out if isinstance(out, (tuple, list)) else (out,):
                if isinstance(t, torch.Tensor) and t.device.type == "cpu":
                    self.ops.add(str(func))
            return out

    monkeypatch.setattr(torch, "autocast", lambda *args, **kwargs: contextlib.nullcontext())
    monkeypatch.setattr(torch, "is_autocast_enabled", lambda *args: False)
    torch.manual_seed(0)
    net = FastV2CNet(grid=16, gather_block=True, gather_front=front).train(training)
    net.stem.first = first
    x = (torch.rand(2, 1, 16, 16, 16) > 0.9).float()
    net.stem.fit_capacity(x)
    if front:
        net.front.fit_capacity(x)
    net = net.to("meta")
    with HostTensors() as host:
        y = net(x.to("meta"))
        if training:
            y.sum().backward()
    assert y.device.type == "meta" and host.ops == set()
