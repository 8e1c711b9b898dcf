"""The fast inference path agrees with the eager fp32 model, in mm, on real voxelized inputs."""

import numpy as np
import pytest
import torch
from torch import nn

from fastv2c.voxel import reference as R
from fastv2c import spec
from fastv2c.runtime.predictor import FastPredictor, flops_per_frame, fold_batchnorm
from fastv2c.nn.model import FastV2CNet
from fastv2c.testing import msra_like_batch

GRID = spec.VoxelGrid(grid=24)


def trained_like(head="dense", seed=0):
    """A FastV2CNet whose weights and BatchNorm statistics are far from the init, like a trained one."""
    torch.manual_seed(seed)
    model = FastV2CNet(grid=GRID.grid, head=head)
    for m in model.modules():
        if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            nn.init.uniform_(m.bias, -0.05, 0.05)
        elif isinstance(m, nn.BatchNorm3d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            nn.init.uniform_(m.weight, 0.5, 1.5)
            nn.init.uniform_(m.bias, -0.1, 0.1)
    if head == "dense":
        with torch.no_grad():  # a trained model's joints lie inside the cube: |y| of order 0.5
            model.head[-1].weight.mul_(0.3)
    return model.eval()


@pytest.fixture(scope="module")
def voxels_and_refs():
    b = msra_like_batch(4, seed=21)
    aug = spec.augmentation_params(0, 0, np.arange(4))
    grids = R.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, aug, grid=GRID, dtype=np.float32)
    return torch.from_numpy(grids), b.refs


def to_mm(y, refs):
    return R.target_to_joints(y.detach().double().numpy(), refs, grid=GRID)


@pytest.mark.parametrize("head", ["dense", "integral"])
def test_folded_batchnorm_matches_eager_within_a_micron(head, voxels_and_refs):
    x, refs = voxels_and_refs
    model = trained_like(head)
    with torch.no_grad():
        expected = to_mm(model(x), refs)
    got = to_mm(FastPredictor(model, fold_bn=True)(x), refs)
    assert np.abs(got - expected).max() < 1e-3
    # Folding really removed every BatchNorm from the compute.
    assert not any(isinstance(m, nn.BatchNorm3d) for m in fold_batchnorm(model).modules())


@pytest.mark.parametrize("head", ["dense", "integral"])
def test_bf16_channels_last_within_stated_tolerance(head, voxels_and_refs):
    """bf16 keeps 8 bits of mantissa: we state 2 mm max, 0.5 mm mean on joints spread over a 200 mm cube."""
    x, refs = voxels_and_refs
    model = trained_like(head)
    with torch.no_grad():
        expected = to_mm(model(x), refs)
    got = to_mm(FastPredictor(model, dtype=torch.bfloat16, channels_last=True)(x), refs)
    err = np.linalg.norm(got - expected, axis=-1)
    spread = np.linalg.norm(expected - expected.mean(axis=1, keepdims=True), axis=-1).mean()
    assert np.abs(expected - refs[:, None]).max() < spec.CUBE_MM, "joints must lie in the cube, as trained ones do"
    assert spread > 1.0, "the test model must produce joints that differ, or the comparison is empty"
    assert err.max() < 2.0 and err.mean() < 0.5, (err.max(), err.mean())


def test_original_model_is_untouched_and_bad_options_refused(voxels_and_refs):
    model = trained_like()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    FastPredictor(model, dtype=torch.bfloat16)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k
    with pytest.raises(ValueError, match="dtype"):
        FastPredictor(model, dtype=torch.float16)
    with pytest.raises(ValueError, match="CUDA"):
        FastPredictor(model, cuda_graph=True)


def test_flop_count_matches_the_design_document():
    """docs/design.md §1: about 11.3 GMAC (22.6 GFLOP) per frame at 88^3."""
    flops = flops_per_frame(FastV2CNet(grid=88))
    assert 22.0e9 < flops < 23.2e9


@pytest.mark.cuda
@pytest.mark.parametrize("compile_mode,graph,stem,first", [
    (None, True, False, "conv"), ("max-autotune-no-cudagraphs", False, False, "conv"),
    # the fastest batch path (docs/benchmarks.md): gather stem, matmul first conv, compiled tail
    ("max-autotune", False, True, "matmul"), (None, False, True, "conv")])
def test_cuda_fast_paths_match_eager(compile_mode, graph, stem, first, voxels_and_refs):
    x, refs = voxels_and_refs
    model = trained_like()
    with torch.no_grad():
        expected = to_mm(model(x), refs)
    pred = FastPredictor(model, device="cuda", dtype=torch.bfloat16, channels_last=True,
                         compile_mode=compile_mode, cuda_graph=graph, gather_stem=stem, first=first)
    got = to_mm(pred(x.cuda()).cpu(), refs)
    err = np.linalg.norm(got - expected, axis=-1)
    assert err.max() < 2.0 and err.mean() < 0.5, (err.max(), err.mean())


@pytest.mark.parametrize("head", ["dense", "integral"])
@pytest.mark.parametrize("bf16", [False, True])
def test_fastest_on_the_cpu_is_the_gather_stem(head, bf16, voxels_and_refs, monkeypatch):
    """bf16 where the CPU has bf16 instructions (bf16 rounding), else float32 (float32 rounding only)."""
    import fastv2c.runtime.predictor as inference
    monkeypatch.setattr(inference, "cpu_has_bf16", lambda: bf16)
    x, refs = voxels_and_refs
    model = trained_like(head)
    with torch.no_grad():
        expected = to_mm(model(x), refs)
    pred = FastPredictor.fastest(model, "cpu")
    assert pred.gather_stem and pred.forward is pred.net
    assert pred.dtype == (torch.bfloat16 if bf16 else torch.float32)
    err = np.linalg.norm(to_mm(pred(x), refs) - expected, axis=-1)
    if bf16:
        assert err.max() < 2.0 and err.mean() < 0.5, (err.max(), err.mean())
    else:
        assert err.max() < 1e-3


@pytest.mark.cuda
def test_cuda_fastest_matches_eager(voxels_and_refs):
    x, refs = voxels_and_refs
    model = trained_like()
    with torch.no_grad():
        expected = to_mm(model(x), refs)
    pred = FastPredictor.fastest(model, "cuda")
    from fastv2c.runtime.predictor import has_triton
    assert pred.gather_stem and pred.dtype == torch.bfloat16
    assert hasattr(pred.forward, "_orig_mod") == has_triton()  # compiled where inductor can
    err = np.linalg.norm(to_mm(pred(x.cuda()).cpu(), refs) - expected, axis=-1)
    assert err.max() < 2.0 and err.mean() < 0.5, (err.max(), err.mean())
    # A known batch size: fixed tiles, the whole network compiled, a CUDA graph per input shape; a
    # batch near more tiles than that (one frame's capacity for all of them) is run again eagerly.
    sized = FastPredictor.fastest(model, "cuda", batch_size=x.shape[0])
    assert sized.cuda_graph == has_triton()
    for batch in (x, x[:1]):
        err = np.linalg.norm(to_mm(sized(batch.cuda()).cpu(), refs[:batch.shape[0]]) - expected[:batch.shape[0]],
                             axis=-1)
        assert err.max() < 2.0 and err.mean() < 0.5, (err.max(), err.mean())
    small = FastPredictor.fastest(model, "cuda", batch_size=1)
    err = np.linalg.norm(to_mm(small(x.cuda()).cpu(), refs) - expected, axis=-1)
    assert err.max() < 2.0 and err.mean() < 0.5, (err.max(), err.mean())


def test_fastest_batch_size_is_checked_and_the_cpu_ignores_it(voxels_and_refs):
    model = trained_like()
    for bad in (0, -3, 2.0, True, "64"):
        with pytest.raises(ValueError, match="batch_size must be a positive integer"):
            FastPredictor.fastest(model, "cpu", batch_size=bad)
    pred = FastPredictor.fastest(model, "cpu", batch_size=8)
    assert pred.gather_stem and not pred.cuda_graph and pred.net.stem.capacity is None
