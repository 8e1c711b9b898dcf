"""The gather front (fastv2c.nn.gather_front) computes what FastV2CNet's dense first block, first
residual block and pool compute: float64 for exactness, float32 through the predictor; the CUDA
variant runs on the GPU machine."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fastv2c.nn.gather import GatherStem
from fastv2c.nn.gather_front import GatherFront, default_front_capacity
from fastv2c.runtime.predictor import FastPredictor
from fastv2c.testing import random_folded_net


def _grids(n, grid, seed=0, density=0.01):
    """Sparse random occupancy, an empty frame, voxels on corners and faces, and a dense frame."""
    rng = np.random.default_rng(seed)
    x = (rng.random((n, 1, grid, grid, grid)) < density).astype(np.float64)
    x[0] = 0
    if n > 2:
        x[1, 0, 0, 0, 0] = x[1, 0, -1, -1, -1] = x[1, 0, 0, grid // 2, -1] = 1
        x[-1] = rng.random((grid, grid, grid)) < 0.5
    return torch.from_numpy(x)


def _front(folded, tile=2, capacity=None, stem_capacity=None):
    stem = GatherStem.from_block(folded.stem, folded.grid, capacity=stem_capacity)
    return GatherFront(stem, folded.trunk[0], tile=tile, capacity=capacity)


def _dense(folded, x):
    with torch.no_grad():
        return folded.trunk[1](folded.trunk[0](folded.stem(x)))


@pytest.mark.parametrize("grid,tile", [(8, 1), (8, 2), (16, 1), (16, 2), (16, 4), (24, 2), (24, 3), (32, 2),
                                       (40, 5), (48, 2), (48, 6)])  # from 40 on the background comes from 16^3
def test_matches_the_dense_layers_in_float64(grid, tile):
    folded = random_folded_net(grid).double()
    x = _grids(4, grid, seed=grid + tile)
    front = _front(folded, tile).double()
    with torch.no_grad():
        got = front(x)
    want = _dense(folded, x)
    assert got.shape == want.shape == (4, 32, grid // 4, grid // 4, grid // 4)
    assert got.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 16), density=st.floats(0.0, 0.08), tile=st.sampled_from([1, 2]),
       grid=st.sampled_from([8, 16, 24]), spare=st.integers(0, 5))
def test_hypothesis_random_grids_listed_and_fixed(seed, density, tile, grid, spare):
    folded = random_folded_net(grid).double()
    x = _grids(3, grid, seed=seed, density=density)
    want = _dense(folded, x)
    front = _front(folded, tile).double()
    with torch.no_grad():
        torch.testing.assert_close(front(x), want, rtol=1e-12, atol=1e-12)
        # Fixed capacities that hold every tile: the same output, nothing left out, no host sync needed.
        front.stem.capacity = int(front.stem.listed_tiles(x).unique(dim=0).shape[0]) + spare
        front.capacity = int(front.tiles_needed(x)) + spare
        torch.testing.assert_close(front(x), want, rtol=1e-12, atol=1e-12)
    assert int(front.overflow) == 0 and int(front.stem.overflow) == 0


def test_only_the_tiles_the_hand_changes_are_computed():
    """A small hand inside a large grid: the front computes a small share of the tiles, and a
    capacity one short of them is reported as overflow."""
    grid = 48
    folded = random_folded_net(grid).double()
    x = torch.zeros(2, 1, grid, grid, grid, dtype=torch.float64)
    x[:, :, 20:26, 22:27, 21:25] = 1
    front = _front(folded)
    needed = int(front.tiles_needed(x))
    assert 0 < needed < 0.2 * 2 * (grid // 8) ** 3
    front.double()
    front.stem.capacity, front.capacity = 4096, needed - 1
    with torch.no_grad():
        front(x)
    assert int(front.overflow) == 1


def test_empty_frames_and_an_empty_batch_give_the_background():
    folded = random_folded_net(16).double()
    front = _front(folded).double()
    zeros = torch.zeros(2, 1, 16, 16, 16, dtype=torch.float64)
    with torch.no_grad():
        assert front(zeros[:0]).shape == (0, 32, 4, 4, 4)
        torch.testing.assert_close(front(zeros), _dense(folded, zeros), rtol=1e-12, atol=1e-12)
    assert int(front.tiles_needed(zeros)) == 0


def test_bad_arguments_are_named():
    folded = random_folded_net(16)
    stem = GatherStem.from_block(folded.stem, 16)
    with pytest.raises(ValueError, match="tile must be a positive divisor of grid / 4 = 4"):
        GatherFront(stem, folded.trunk[0], tile=3)
    with pytest.raises(TypeError, match="GatherStem"):
        GatherFront(folded.stem, folded.trunk[0])
    with pytest.raises(ValueError, match="BatchNorm folded"):
        GatherFront(stem, random_folded_net(16, fold=False).trunk[0])
    with pytest.raises(ValueError, match="16 -> 32 residual block"):
        GatherFront(stem, folded.trunk[2])  # the 32 -> 64 block
    with pytest.raises(ValueError, match="capacity must be None or a positive"):
        GatherFront(stem, folded.trunk[0], capacity=0)
    with pytest.raises(ValueError, match="both have a tile capacity, or neither"):
        GatherFront(stem, folded.trunk[0], capacity=64)(torch.zeros(1, 1, 16, 16, 16))
    with pytest.raises(ValueError, match=r"shape \(N, 1, 16, 16, 16\)"):
        GatherFront(stem, folded.trunk[0])(torch.zeros(1, 1, 16, 16, 8))


@pytest.mark.parametrize("head", ["dense", "integral"])
def test_predictor_with_gather_front_matches_the_gather_stem(head):
    """float32 through FastPredictor: the front's joints are the gather stem's, listed and fixed."""
    folded = random_folded_net(16, head=head)
    x = _grids(3, 16, seed=5).float()
    want = FastPredictor(folded, gather_stem=True)(x)
    listed = FastPredictor(folded, gather_stem=True, gather_front=True)
    assert isinstance(listed.net.stem, GatherFront) and len(listed.net.trunk) == len(folded.trunk) - 2
    torch.testing.assert_close(listed(x.to(torch.uint8)), want, rtol=1e-4, atol=1e-5)
    fixed = FastPredictor(folded, gather_stem=True, gather_front=True, tile_capacity=3 * 4 ** 3,
                          front_capacity=3 * 2 ** 3)  # every tile: the dense frame changes them all
    torch.testing.assert_close(fixed(x), want, rtol=1e-4, atol=1e-5)
    assert fixed.tiles_left_out() == 0


def test_the_predictor_runs_a_call_again_when_the_fronts_tiles_overflow():
    folded = random_folded_net(16)
    x = _grids(3, 16, seed=6, density=0.03).float()
    want = FastPredictor(folded, gather_stem=True)(x)
    pred = FastPredictor(folded, gather_stem=True, gather_front=True, tile_capacity=3 * 4 ** 3, front_capacity=1)
    got = pred(x)
    assert pred.tiles_left_out() > 0  # the last call (the fixed one) left tiles out ...
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)  # ... and the answer came from the re-run
    assert pred.net.stem.capacity == 1 and pred.net.stem.stem.capacity == 3 * 4 ** 3  # restored after it


def test_the_predictor_runs_a_call_again_when_only_the_stems_tiles_overflow():
    folded = random_folded_net(16)
    x = _grids(3, 16, seed=6, density=0.03).float()
    want = FastPredictor(folded, gather_stem=True)(x)
    pred = FastPredictor(folded, gather_stem=True, gather_front=True, tile_capacity=2, front_capacity=3 * 2 ** 3)
    got = pred(x)
    front = pred.net.stem
    assert int(front.stem.overflow) > 0 and int(front.overflow) == 0
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    assert (front.capacity, front.stem.capacity) == (3 * 2 ** 3, 2)
    ctx = pred.all_tiles()  # a context does its work when entered, not when made
    assert front.capacity is not None
    with ctx:
        assert front.capacity is None and front.stem.capacity is None
    assert (front.capacity, front.stem.capacity) == (3 * 2 ** 3, 2)


def test_fixed_path_with_an_empty_batch_and_other_stem_tiles():
    for stem_tile in (1, 4):
        folded = random_folded_net(16).double()
        stem = GatherStem.from_block(folded.stem, 16, tile=stem_tile, capacity=2 * (8 // stem_tile) ** 3)  # every tile
        front = GatherFront(stem, folded.trunk[0], capacity=2 * 2 ** 3).double()
        x = _grids(2, 16, seed=stem_tile, density=0.02)
        with torch.no_grad():
            assert front(x[:0]).shape == (0, 32, 4, 4, 4)
            torch.testing.assert_close(front(x), _dense(folded, x), rtol=1e-12, atol=1e-12)
        assert int(front.overflow) == 0 and int(stem.overflow) == 0


def test_predictor_refuses_inconsistent_front_options():
    folded = random_folded_net(8)
    with pytest.raises(ValueError, match="needs gather_stem=True"):
        FastPredictor(folded, gather_front=True)
    with pytest.raises(ValueError, match="front_capacity exactly when a tile_capacity"):
        FastPredictor(folded, gather_stem=True, gather_front=True, tile_capacity=64)
    with pytest.raises(ValueError, match="front_capacity exactly when a tile_capacity"):
        FastPredictor(folded, gather_stem=True, gather_front=True, front_capacity=64)
    with pytest.raises(ValueError, match="front_capacity is the gather front's"):
        FastPredictor(folded, gather_stem=True, front_capacity=64)
    folded.trunk[1] = torch.nn.Identity()  # no pool after the residual block: not FastV2CNet's trunk
    with pytest.raises(ValueError, match="a residual block, then MaxPool3d"):
        FastPredictor(folded, gather_stem=True, gather_front=True)


def test_default_front_capacity_is_three_eighths_of_the_tiles():
    assert default_front_capacity(88) == -(-3 * 11 ** 3 // 8) and default_front_capacity(88, 64) == 64 * 500
    assert default_front_capacity(88, 4, tile=1) == 4 * 3 * 22 ** 3 // 8


@pytest.mark.cuda
def test_cuda_compiled_fixed_front_in_the_predictors_graph_matches_eager():
    """bf16, the front's and stem's fixed capacities traced with the net, compiled, in the predictor's
    CUDA graph: as close to the float32 network as the dense bf16 path is."""
    folded = random_folded_net(24)
    x = _grids(4, 24, seed=9).float()
    with torch.no_grad():
        want = folded(x)
    # every tile of both: the batch's dense frame changes them all, and the graphed path must be the one timed
    pred = FastPredictor(folded, device="cuda", dtype=torch.bfloat16, channels_last=True, gather_stem=True,
                         gather_front=True, tile_capacity=4 * 6 ** 3, front_capacity=4 * 3 ** 3,
                         compile_mode="max-autotune", cuda_graph=True)
    got = pred(x.cuda().to(torch.uint8)).cpu()
    assert pred.tiles_left_out() == 0, "the fixed path left tiles out: the answer came from the eager re-run"
    got_again = pred(x.cuda().to(torch.uint8)).cpu()  # replayed from the graph
    dense = FastPredictor(folded, device="cuda", dtype=torch.bfloat16, channels_last=True)(x.cuda()).cpu()
    assert torch.equal(got, got_again)
    assert (got - want).abs().max() <= 2 * (dense - want).abs().max() + 0.02
