"""The gather stem (fastv2c.nn.gather) computes the same function as FastV2CNet's dense first block.

Plain torch, so it runs here on the CPU (float64 for exactness, float32 for the whole network);
the CUDA variant runs on the GPU machine.
"""

import copy

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fastv2c.nn.gather import GatherStem
from fastv2c.runtime.predictor import FastPredictor
from fastv2c.testing import random_folded_net


_net = random_folded_net


def _grids(n, grid, seed=0, density=0.01):
    """Sparse random occupancy with voxels on corners and faces, an empty frame and a dense one."""
    rng = np.random.default_rng(seed)
    x = (rng.random((n, 1, grid, grid, grid)) < density).astype(np.float64)
    x[0] = 0
    x[1, 0, 0, 0, 0] = x[1, 0, -1, -1, -1] = x[1, 0, 0, grid // 2, -1] = 1
    x[-1] = rng.random((grid, grid, grid)) < 0.5
    return torch.from_numpy(x)


def _dense_block(folded):
    return folded.stem


@pytest.mark.parametrize("grid,tile", [(8, 1), (8, 2), (8, 4), (16, 2), (24, 1), (24, 2), (24, 3), (24, 4)])
@pytest.mark.parametrize("first", GatherStem.FIRST)
def test_matches_the_dense_block_in_float64(grid, tile, first):
    folded = _net(grid).double()
    c1, c2 = folded.stem.conv1, folded.stem.conv2
    x = _grids(4, grid, seed=grid + tile)
    stem = GatherStem(c1, c2, grid, tile=tile, first=first).double()
    with torch.no_grad():
        got, want = stem(x), _dense_block(folded)(x)
    assert got.shape == want.shape == (4, 16, grid // 2, grid // 2, grid // 2)
    assert got.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_hand_inside_the_cube_lists_no_face_tile_and_still_matches(monkeypatch):
    """The usual case: occupancy well inside the grid, so no listed tile touches a face and the
    outside-the-grid masking is skipped; the output must still be the dense one."""
    grid = 40
    folded = _net(grid).double()
    c1, c2 = folded.stem.conv1, folded.stem.conv2
    rng = np.random.default_rng(4)
    x = np.zeros((2, 1, grid, grid, grid))
    x[:, :, 14:26, 14:26, 15:25] = rng.random((2, 1, 12, 12, 10)) < 0.1
    x = torch.from_numpy(x)
    stem = GatherStem(c1, c2, grid, tile=2).double()
    tiles = stem.listed_tiles(x)
    assert tiles.shape[0] and not ((tiles[:, 1:] == 0) | (tiles[:, 1:] == grid // 4 - 1)).any()
    import fastv2c.nn.gather as gs
    monkeypatch.setattr(gs, "_edge_mask", lambda *a: pytest.fail("masked a batch with no tile at a face"))
    with torch.no_grad():
        got, want = stem(x), _dense_block(folded)(x)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), density=st.sampled_from([0.0, 0.002, 0.02, 0.2]),
       tile=st.sampled_from([1, 2, 4]), value=st.sampled_from([1.0, 0.5, 3.0]))
def test_hypothesis_random_grids(seed, density, tile, value):
    folded = _net(16, seed=seed % 7).double()
    c1, c2 = folded.stem.conv1, folded.stem.conv2
    rng = np.random.default_rng(seed)
    x = torch.from_numpy((rng.random((2, 1, 16, 16, 16)) < density) * value)
    with torch.no_grad():
        got = GatherStem(c1, c2, 16, tile=tile).double()(x)
        want = _dense_block(folded)(x)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), density=st.sampled_from([0.0, 0.002, 0.02, 0.2]),
       tile=st.sampled_from([1, 2, 4]), first=st.sampled_from(GatherStem.FIRST), spare=st.integers(0, 40))
def test_a_fixed_capacity_gives_the_dense_block_when_the_tiles_fit(seed, density, tile, first, spare):
    """The graph-friendly path (no host synchronisation): as many rows as ``capacity``, the unused
    ones on a scratch frame; the same output as the dense block, and no overflow."""
    folded = _net(16, seed=seed % 7).double()
    c1, c2 = folded.stem.conv1, folded.stem.conv2
    rng = np.random.default_rng(seed)
    x = torch.from_numpy((rng.random((3, 1, 16, 16, 16)) < density) * 1.0)
    x[1, 0, 0, 0, 0] = 1.0  # a tile at a grid face
    listed = int(GatherStem(c1, c2, 16, tile=tile).listed_tiles(x).unique(dim=0).shape[0])
    stem = GatherStem(c1, c2, 16, tile=tile, first=first, capacity=listed + spare).double()
    with torch.no_grad():
        got, want = stem(x), _dense_block(folded)(x)
    assert got.shape == want.shape and got.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert int(stem.overflow) == 0


def test_a_fixed_capacity_reports_the_tiles_it_left_out():
    folded = _net(16).double()
    c1, c2 = folded.stem.conv1, folded.stem.conv2
    x = _grids(2, 16, seed=3, density=0.05)
    listed = int(GatherStem(c1, c2, 16, tile=2).listed_tiles(x).unique(dim=0).shape[0])
    stem = GatherStem(c1, c2, 16, tile=2, capacity=listed - 5).double()
    with torch.no_grad():
        stem(x)
    assert int(stem.overflow) == 5
    stem.capacity = None  # the caller's way out: list them all
    with torch.no_grad():
        torch.testing.assert_close(stem(x), _dense_block(folded)(x), rtol=1e-12, atol=1e-12)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="capacity"):
            GatherStem(c1, c2, 16, tile=1, capacity=bad)


def test_only_tiles_near_the_hand_are_listed():
    folded = _net(16)
    c1, c2 = folded.stem.conv1, folded.stem.conv2
    x = torch.zeros(2, 16, 16, 16)
    x[1, 8, 8, 8] = 1  # pooled (4, 4, 4): reach 1 in pooled coordinates -> pooled 3..5 -> tiles of 2: 1..2
    stem = GatherStem(c1, c2, 16, tile=2)
    idx = stem.listed_tiles(x)
    assert sorted(map(tuple, idx.tolist())) == [(1, z, y, xx) for z in (1, 2) for y in (1, 2) for xx in (1, 2)]
    listed = GatherStem(c1, c2, 16, tile=1).listed_tiles(x)
    assert len(set(map(tuple, listed.tolist()))) == 27 and listed.shape[0] == 28  # 27 rounded up to a bucket
    assert (listed[27] == listed[0]).all()  # the padding repeats the first tile


def test_batch_sizes_of_the_convs_come_in_few_buckets():
    from fastv2c.nn.gather import _tiles_of
    sizes = set()
    for b in range(1, 3000):
        near = torch.zeros(1, 1, 64, 64, 64)
        near.view(-1)[:b] = 1
        got = _tiles_of(near, 1)
        assert len(set(map(tuple, got.tolist()))) == b and b <= got.shape[0] <= max(16, 1.25 * b)
        sizes.add(got.shape[0])
    assert len(sizes) < 16 + 4 * 8  # up to 16 exact sizes, then four an octave


@pytest.mark.parametrize("channels_last", [False, True])
def test_single_frames_one_after_another(channels_last):
    """Batch 1 must not write into the stored background (an output once aliased it)."""
    folded = _net(16)
    x = _grids(3, 16, seed=4).float()
    pred = FastPredictor(folded, gather_stem=True, channels_last=channels_last)
    dense = FastPredictor(folded, channels_last=channels_last)
    with torch.no_grad():
        exact = copy.deepcopy(folded).double()(x.double()).float()
    bound = 4 * (dense(x) - exact).abs().max() + 1e-5  # float32 rounding of the dense path

    def close(got, i):
        return (got - exact[i:i + 1]).abs().max() <= bound

    first = pred(x[1:2])
    for i in (2, 0, 1):
        assert close(pred(x[i:i + 1]), i)
    assert close(first, 1)  # the first result was not changed by the later calls


def test_empty_batch_and_empty_frames_give_the_background():
    folded = _net(8)
    c1, c2 = folded.stem.conv1, folded.stem.conv2
    stem = GatherStem(c1, c2, 8)
    with torch.no_grad():
        assert stem(torch.zeros(0, 1, 8, 8, 8)).shape == (0, 16, 4, 4, 4)
        torch.testing.assert_close(stem(torch.zeros(2, 1, 8, 8, 8)), _dense_block(folded)(torch.zeros(2, 1, 8, 8, 8)))


def test_bad_arguments_are_named():
    folded = _net(8)
    c1, c2 = folded.stem.conv1, folded.stem.conv2
    with pytest.raises(ValueError, match="tile"):
        GatherStem(c1, c2, 8, tile=3)
    with pytest.raises(ValueError, match="grid"):
        GatherStem(c1, c2, 12)
    with pytest.raises(ValueError, match="first"):
        GatherStem(c1, c2, 8, first="fft")
    with pytest.raises(ValueError, match=r"shape \(N, 1, 8, 8, 8\)"):
        GatherStem(c1, c2, 8)(torch.zeros(1, 1, 8, 8, 4))
    with pytest.raises(ValueError, match="BatchNorm folded"):
        GatherStem.from_block(_net(8, fold=False).stem, 8)


@pytest.mark.parametrize("head", ["dense", "integral"])
@pytest.mark.parametrize("channels_last", [False, True])
def test_predictor_with_gather_stem_matches_the_folded_network(head, channels_last):
    """float32: the gather path is as close to the float64 network as the dense float32 path is."""
    folded = _net(16, head=head)
    x = _grids(3, 16, seed=5).float()
    with torch.no_grad():
        exact = copy.deepcopy(folded).double()(x.double()).float()
    pred = FastPredictor(folded, gather_stem=True, channels_last=channels_last, tile=2)
    got = pred(x.to(torch.uint8))
    dense = FastPredictor(folded, channels_last=channels_last)(x)
    assert (got - exact).abs().max() <= 4 * (dense - exact).abs().max() + 1e-5
    assert pred.gather_stem and isinstance(pred.net.stem, GatherStem)


def test_predictor_refuses_gather_stem_in_a_cuda_graph_and_unknown_stems():
    folded = _net(8)
    with pytest.raises(ValueError, match="CUDA graph"):
        FastPredictor(folded, device="cuda", gather_stem=True, cuda_graph=True)
    with pytest.raises(ValueError, match="first must be one of"):
        FastPredictor(folded, gather_stem=True, first="fft")


@pytest.mark.cuda
def test_cuda_gather_stem_bf16_matches_eager():
    folded = _net(24)
    x = _grids(4, 24, seed=9).float()
    with torch.no_grad():
        want = folded(x)
    pred = FastPredictor(folded, device="cuda", dtype=torch.bfloat16, channels_last=True, cudnn_benchmark=True,
                         gather_stem=True)
    got = pred(x.cuda().to(torch.uint8)).cpu()
    dense = FastPredictor(folded, device="cuda", dtype=torch.bfloat16, channels_last=True)(x.cuda()).cpu()
    # bf16 rounding differs between the two paths; both stay as close to the float32 network.
    assert (got - want).abs().max() <= 2 * (dense - want).abs().max() + 0.02


@pytest.mark.cuda
def test_cuda_compiled_fixed_stem_in_the_predictors_graph_matches_eager():
    """compile_mode="max-autotune" with the predictor's own CUDA graph: inductor makes no graphs of
    its own inside it, and the fixed-tile stem traced with the net gives the eager values."""
    folded = _net(24)
    x = _grids(4, 24, seed=9).float()
    with torch.no_grad():
        want = folded(x)
    capacity = 4 * (24 // 4) ** 3
    pred = FastPredictor(folded, device="cuda", dtype=torch.bfloat16, channels_last=True, gather_stem=True,
                         tile_capacity=capacity, compile_mode="max-autotune", cuda_graph=True)
    got = pred(x.cuda().to(torch.uint8)).cpu()
    got_again = pred(x.cuda().to(torch.uint8)).cpu()  # replayed from the graph
    dense = FastPredictor(folded, device="cuda", dtype=torch.bfloat16, channels_last=True)(x.cuda()).cpu()
    assert torch.equal(got, got_again)
    assert (got - want).abs().max() <= 2 * (dense - want).abs().max() + 0.02


def test_compiled_tail_after_the_gather_stem():
    """compile_mode with the gather stem compiles the net around it (the stem is not traced); same values."""
    folded = _net(8)
    x = _grids(2, 8, seed=3).float()
    eager = FastPredictor(folded, gather_stem=True)
    compiled = FastPredictor(folded, gather_stem=True, compile_mode="default")
    assert compiled.forward is not compiled.net and hasattr(compiled.forward, "_orig_mod")
    torch.testing.assert_close(compiled(x), eager(x), rtol=1e-4, atol=1e-5)


def test_the_predictor_runs_a_call_again_when_its_tiles_overflow():
    """FastPredictor with a fixed tile count: a call with more tiles than that gives the listed stem's
    output all the same (it is run again with every tile)."""
    from test_inference import trained_like

    model = trained_like()
    x = _grids(3, model.grid, seed=5, density=0.02).float()
    listed = FastPredictor(model, gather_stem=True)
    want = listed(x)
    tiles = int(listed.net.stem.listed_tiles(x).unique(dim=0).shape[0])
    for capacity in (3, tiles + 7):
        pred = FastPredictor(model, gather_stem=True, tile_capacity=capacity)
        got = pred(x)
        assert (pred.tiles_left_out() > 0) == (capacity == 3)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="tile_capacity is the gather stem's"):
        FastPredictor(model, tile_capacity=8)
