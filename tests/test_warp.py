"""backend="warp" against the NumPy reference, on Warp's CPU device always and on CUDA when present."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import assert_grids_near
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fastv2c.voxel import warp as _warp
from fastv2c.voxel import reference
from fastv2c import voxel as dispatcher
from fastv2c.spec import VoxelGrid, augmentation_params
from fastv2c.testing import msra_like_batch

G88 = VoxelGrid()
SMALL = VoxelGrid(cube_mm=200.0, grid=16, margin=2)


@pytest.fixture
def device(warp_device):
    """The Warp back end's device (conftest.warp_device: CPU, and CUDA when present)."""
    return warp_device


def _grid_np(out):
    return out.float().cpu().numpy() if isinstance(out, torch.Tensor) else np.asarray(out, np.float32)


def _run(batch, aug, grid, device, dtype=torch.uint8, **kw):
    depth = torch.from_numpy(batch.depth).to(device)
    return _warp.voxelize_depth(depth, batch.boxes, batch.offsets, batch.refs, aug, grid=grid, dtype=dtype, **kw)


def _check(out, batch, aug, grid, **kw):
    expected = reference.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, grid=grid)
    assert_grids_near(_grid_np(out), expected, batch.depth, batch.boxes, batch.offsets, batch.refs, aug, grid, **kw)
    return expected


@pytest.fixture(scope="module")
def batch():
    return msra_like_batch(5, seed=3)


@pytest.fixture(scope="module")
def aug(batch):
    return augmentation_params(7, 1, np.arange(batch.n))


# ------------------------------------------------------------------------------------- voxelizer

@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32, torch.bfloat16])
def test_msra_like_augmented_matches_reference(device, batch, aug, dtype):
    out = _run(batch, aug, G88, device, dtype)
    assert out.shape == (batch.n, 1, 88, 88, 88) and out.dtype == dtype and out.device.type == device.type
    expected = _check(out, batch, aug, G88)
    assert expected.sum() > 10_000  # the batch really occupies voxels
    values = torch.unique(out.float()).cpu().tolist()
    assert values == [0.0, 1.0]


def test_bit_exact_without_contraction(device, batch, aug):
    """The kernels are built with fuse_fp=False (no FMA), so they should match the reference exactly;
    the near-face tolerance of the other tests is the fallback the issue allows, this is the goal."""
    out = _run(batch, aug, G88, device)
    expected = reference.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, grid=G88)
    differ = int((out.cpu().numpy() != expected).sum())
    assert differ == 0, f"{differ} voxels differ from the reference: FMA contraction is not off on {device}"


def test_identity_and_uint16_depth(device, batch):
    b16 = msra_like_batch(3, seed=9, dtype=np.uint16)
    out = _warp.voxelize_depth(torch.from_numpy(b16.depth.astype(np.int32)).to(torch.uint16).to(device),
                               b16.boxes, b16.offsets, b16.refs, None, grid=G88)
    _check(out, b16, None, G88)


def test_padded_equals_ragged(device, batch, aug):
    hmax = int((batch.boxes[:, 3] - batch.boxes[:, 1]).max())
    wmax = int((batch.boxes[:, 2] - batch.boxes[:, 0]).max())
    padded = np.full((batch.n, hmax, wmax), np.nan, np.float32)  # NaN padding must never be read
    for i in range(batch.n):
        crop = batch.crop(i)
        padded[i, :crop.shape[0], :crop.shape[1]] = crop
    out = _warp.voxelize_depth_padded(torch.from_numpy(padded).to(device), torch.from_numpy(batch.boxes.copy()).to(device),
                                      torch.from_numpy(batch.refs.copy()).to(device), torch.from_numpy(aug).to(device),
                                      grid=G88, dtype=torch.float32)
    ragged = _run(batch, aug, G88, device, torch.float32)
    if device.type == "cpu":
        assert torch.equal(out, ragged)
    _check(out, batch, aug, G88)


def test_out_reused_and_numpy_out(batch, aug):
    out = np.full((batch.n, 88, 88, 88), 7, np.uint8)  # stale values must be cleared
    got = _warp.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, out, grid=G88)
    assert got is out
    _check(out, batch, aug, G88)


def test_dispatcher_routes_to_warp(batch, aug):
    out = dispatcher.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, grid=G88, backend="warp")
    assert isinstance(out, np.ndarray)  # NumPy in, NumPy out
    _check(out, batch, aug, G88)
    idx, offs = dispatcher.occupied_indices(torch.from_numpy(batch.depth), batch.boxes, batch.offsets, batch.refs, aug,
                                            grid=G88, backend="warp")
    ridx, roffs = reference.occupied_indices(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, grid=G88)
    assert idx.dtype == torch.int32 and offs.dtype == torch.int64
    np.testing.assert_array_equal(offs.numpy(), roffs)
    np.testing.assert_array_equal(idx.numpy(), ridx)


def _face_frame():
    """One 6 x 8 crop whose pixels land on and around voxel faces and the grid's edges (grid 8)."""
    depth = np.array([
        [300, 300, 0, 250, 350, 300.5, 299.5, 1e-3],
        [100, 400, 500, 300, 300, 0, 60000, 65535],  # far, up to MAX_DEPTH_MM
        [225, 275, 325, 375, 200, 300, 300, 300],
        [300.0001, 299.9999, 312.5, 287.5, 300, 300, 300, 300],
        [0, 0, 0, 0, 0, 0, 0, 1],
        [300, 300, 300, 300, 300, 300, 300, 300],
    ], dtype=np.float32)
    box = np.array([[156, 117, 164, 123]], dtype=np.int64)  # around the principal point
    return depth, box


@pytest.mark.parametrize("aug_row", [(1, 0, 0, 0, 0), (1, 0, 0.5, -0.5, 0.25), (1.25, np.pi / 2, 0, 0, 0), (0.5, 0.3, 3, -3, 1)])
def test_faces_and_edges(device, aug_row):
    depth, box = _face_frame()
    grid = VoxelGrid(cube_mm=200.0, grid=8, margin=0)
    refs = np.array([[0.0, 0.0, 300.0]])
    aug = np.array([aug_row], dtype=np.float64)
    flat = depth.reshape(-1)
    offsets = np.array([0, flat.size])
    out = _warp.voxelize_depth(torch.from_numpy(flat).to(device), box, offsets, refs, aug, grid=grid)
    expected = reference.voxelize_depth(flat, box, offsets, refs, aug, grid=grid)
    assert_grids_near(_grid_np(out), expected, flat, box, offsets, refs, aug, grid, max_fraction=None)


def test_empty_frames_and_empty_batch(device):
    depth = np.zeros(12, np.float32)
    boxes = np.array([[0, 0, 3, 2], [10, 10, 12, 13]])
    out = _warp.voxelize_depth(torch.from_numpy(depth).to(device), boxes, [0, 6, 12], np.zeros((2, 3)), grid=SMALL)
    assert out.shape == (2, 1, 16, 16, 16) and int(out.sum()) == 0
    none = _warp.voxelize_depth(torch.zeros(0, device=device), np.zeros((0, 4), np.int64), [0], np.zeros((0, 3)),
                                grid=SMALL)
    assert none.shape == (0, 1, 16, 16, 16)


@st.composite
def ragged_batches(draw):
    n = draw(st.integers(1, 4))
    g = draw(st.integers(1, 12))
    crops, boxes = [], []
    for _ in range(n):
        h, w = draw(st.integers(1, 9)), draw(st.integers(1, 9))
        left, top = draw(st.integers(0, 320 - w)), draw(st.integers(0, 240 - h))
        values = draw(st.lists(st.one_of(st.just(0.0), st.floats(150, 600, width=32), st.integers(150, 600).map(float)),
                               min_size=h * w, max_size=h * w))
        crops.append(np.array(values, np.float32))
        boxes.append([left, top, left + w, top + h])
    depth = np.concatenate(crops)
    offsets = np.concatenate([[0], np.cumsum([c.size for c in crops])])
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    cube = draw(st.sampled_from([100.0, 200.0, 400.0]))
    # Centre each cube near its frame's points (most examples then occupy voxels), off by up to a quarter cube.
    refs = np.empty((n, 3))
    for i, (crop, box) in enumerate(zip(crops, boxes)):
        pts = reference.depth_to_points(crop.reshape(box[3] - box[1], box[2] - box[0]), box)
        centre = pts.mean(axis=0) if len(pts) else np.array([0.0, 0.0, 300.0])
        refs[i] = centre + rng.uniform(-cube / 4, cube / 4, 3)
    aug = np.stack([rng.uniform(0.5, 1.5, n), rng.uniform(-np.pi, np.pi, n), *rng.uniform(-3, 3, (3, n))], axis=1)
    return depth, np.array(boxes, np.int64), offsets, refs, aug, VoxelGrid(cube_mm=cube, grid=g, margin=2)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ragged_batches())
def test_hypothesis_small_grids(device, case):
    depth, boxes, offsets, refs, aug, grid = case
    out = _warp.voxelize_depth(torch.from_numpy(depth).to(device), boxes, offsets, refs, aug, grid=grid)
    expected = reference.voxelize_depth(depth, boxes, offsets, refs, aug, grid=grid)
    assert_grids_near(_grid_np(out), expected, depth, boxes, offsets, refs, aug, grid, max_fraction=None)


# ----------------------------------------------------------------------------- reference points

def test_reference_points_match_reference(device, batch):
    depth = torch.from_numpy(batch.depth).to(device)
    got = _warp.reference_points(depth, batch.boxes, batch.offsets)
    expected = reference.reference_points(batch.depth, batch.boxes, batch.offsets)
    assert got.dtype == torch.float64 and got.shape == (batch.n, 3)
    np.testing.assert_allclose(got.cpu().numpy(), expected, rtol=0, atol=1e-3)
    again = _warp.reference_points(depth, batch.boxes, batch.offsets)
    assert torch.equal(got, again)  # a fixed reduction order: bit-identical runs


def test_reference_points_cube_refinement(device):
    """A far outlier moves the plain mean; the cube iterations must drop it as the reference does."""
    depth = np.full((10, 10), 300.0, np.float32)
    depth[0, 0] = 900.0
    depth[9, 9] = 0.0
    boxes = np.array([[100, 100, 110, 110]])
    offsets = [0, 100]
    got = _warp.reference_points(torch.from_numpy(depth.reshape(-1)).to(device), boxes, offsets, cube_mm=150.0)
    expected = reference.reference_points(depth.reshape(-1), boxes, offsets, cube_mm=150.0)
    np.testing.assert_allclose(got.cpu().numpy(), expected, atol=1e-3)
    assert abs(expected[0, 2] - 300.0) < 1e-6  # the outlier really was dropped


def test_reference_points_empty_frame_raises(device):
    depth = torch.zeros(8, device=device)
    depth[:4] = 300.0
    with pytest.raises(ValueError, match="frame 1 has no valid"):
        _warp.reference_points(depth, [[0, 0, 2, 2], [5, 5, 7, 7]], [0, 4, 8])
    unchecked = _warp.reference_points(depth, [[0, 0, 2, 2], [5, 5, 7, 7]], [0, 4, 8], check_values=False)
    assert torch.isnan(unchecked[1]).all() and torch.isfinite(unchecked[0]).all()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ragged_batches())
def test_hypothesis_reference_points_cpu_equal_the_cpp_core(case):
    """On Warp's CPU device a block is one lane, so its sums run in raster order as the C++ core's do:
    the same bits (frames with no valid pixel skipped: both refuse them)."""
    pytest.importorskip("fastv2c.voxel._core", reason="the C++ core is not built")
    from fastv2c.voxel import cpp
    depth, boxes, offsets, _, _, grid = case
    keep = [i for i in range(boxes.shape[0]) if np.any(depth[offsets[i]:offsets[i + 1]] > 0)]
    if not keep:
        return
    depth = np.concatenate([depth[offsets[i]:offsets[i + 1]] for i in keep])
    boxes = boxes[keep]
    offsets = np.concatenate([[0], np.cumsum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))])
    got = _warp.reference_points(depth, boxes, offsets, cube_mm=grid.cube_mm)
    want = cpp.reference_points(depth, boxes, offsets, cube_mm=grid.cube_mm, threads=1)
    np.testing.assert_array_equal(got, want)


def test_launch_refine_leaves_unused_outputs_and_stays_inside(device, batch):
    """The graph form: no checks, offsets past the depth clamp to it, an empty frame is NaN and flagged."""
    depth = torch.from_numpy(batch.depth).to(device)
    boxes = torch.from_numpy(batch.boxes[:2].astype(np.int32)).to(device)
    offsets = torch.tensor([0, int(batch.offsets[1]), int(batch.offsets[1])], dtype=torch.int32, device=device)
    refs = torch.zeros((2, 3), dtype=torch.float64, device=device)
    empty = torch.full((1,), 2**31 - 1, dtype=torch.int32, device=device)
    _warp.launch_refine(depth, offsets, boxes, reference.MSRA_INTRINSICS, 200.0, refs, empty)
    want = reference.reference_points(batch.depth[:batch.offsets[1]], batch.boxes[:1], batch.offsets[:2])
    np.testing.assert_allclose(refs[0].cpu().numpy(), want[0], rtol=0, atol=1e-9)
    assert torch.isnan(refs[1]).all() and int(empty.item()) == 1
    # An end offset past the depth reads up to its end only: the same as the frame that ends there.
    whole = torch.tensor([0, depth.numel()], dtype=torch.int32, device=device)
    past = torch.tensor([0, depth.numel() + 500], dtype=torch.int32, device=device)
    _warp.launch_refine(depth, whole, boxes[:1], reference.MSRA_INTRINSICS, 200.0, refs[:1], empty)
    _warp.launch_refine(depth, past, boxes[:1], reference.MSRA_INTRINSICS, 200.0, refs[1:], empty)
    assert torch.isfinite(refs).all() and torch.equal(refs[0], refs[1])


def _refine_passes(points: np.ndarray, cube_mm: float) -> int:
    """How many in-cube passes :func:`reference.reference_point` makes on ``points`` (at most 10)."""
    r, half = points.mean(axis=0), cube_mm / 2.0
    for k in range(1, reference.REFINE_ITERATIONS + 1):
        inside = np.max(np.abs(points - r), axis=1) <= half
        if not inside.any():
            return k
        new = points[inside].mean(axis=0)
        moved, r = float(np.linalg.norm(new - r)), new
        if moved < reference.REFINE_TOLERANCE_MM:
            return k
    return reference.REFINE_ITERATIONS


def test_reference_points_cpu_equal_the_cpp_core_on_full_frames():
    """Segmented generator frames, some of which take every one of the 10 passes (the last pass must
    count): Warp's CPU device gives the C++ core's bits."""
    pytest.importorskip("fastv2c.voxel._core", reason="the C++ core is not built")
    from fastv2c import synth
    from fastv2c.voxel import cpp
    images = []
    for k in range(12):
        plan = synth.plan_sequence(2, k % 9, k % 17, 10)
        images.append(synth.render_frame(plan, 2, k % 9, k % 17, k % 10, full_frame=True).crop)
    depth, boxes, offsets = cpp.segment_hands(np.stack(images))
    passes = [_refine_passes(reference.depth_to_points(depth[offsets[i]:offsets[i + 1]].reshape(
        b[3] - b[1], b[2] - b[0]), b).astype(np.float64), 200.0) for i, b in enumerate(boxes)]
    assert max(passes) == reference.REFINE_ITERATIONS and min(passes) < reference.REFINE_ITERATIONS, passes
    got = _warp.reference_points(depth, boxes, offsets, cube_mm=200.0)
    np.testing.assert_array_equal(got, cpp.reference_points(depth, boxes, offsets, cube_mm=200.0, threads=1))


# ------------------------------------------------------------------------------ joint transform

# ------------------------------------------------------------------------------------ bad input

def test_bad_depth_values_name_the_pixel(device, batch):
    depth = torch.from_numpy(batch.depth.copy()).to(device)
    bad = int(batch.offsets[2]) + 17
    for value in (float("nan"), float("inf"), -1.0):
        d = depth.clone()
        d[bad] = value
        with pytest.raises(ValueError, match=r"frame 2, pixel 17"):
            _warp.voxelize_depth(d, batch.boxes, batch.offsets, batch.refs, grid=SMALL)
        with pytest.raises(ValueError, match=r"frame 2, pixel 17"):
            _warp.reference_points(d, batch.boxes, batch.offsets)


def test_check_values_false_skips_bad_pixels(device, batch):
    depth = batch.depth.copy()
    depth[5] = np.nan
    out = _warp.voxelize_depth(torch.from_numpy(depth).to(device), batch.boxes, batch.offsets, batch.refs, grid=SMALL,
                               check_values=False)
    depth[5] = 0
    expected = reference.voxelize_depth(depth, batch.boxes, batch.offsets, batch.refs, grid=SMALL)
    assert_grids_near(_grid_np(out), expected, depth, batch.boxes, batch.offsets, batch.refs, None, SMALL)


def test_public_function_passes_check_values(device, batch):
    from fastv2c.voxel import voxelize_depth
    depth = batch.depth.copy()
    depth[5] = np.nan
    d = torch.from_numpy(depth).to(device)
    with pytest.raises(ValueError, match="pixel"):
        voxelize_depth(d, batch.boxes, batch.offsets, batch.refs, grid=SMALL, backend="warp")
    unchecked = voxelize_depth(d, batch.boxes, batch.offsets, batch.refs, grid=SMALL, backend="warp",
                               check_values=False)  # the kernel skips the bad pixel
    depth[5] = 0
    want = voxelize_depth(torch.from_numpy(depth).to(device), batch.boxes, batch.offsets, batch.refs, grid=SMALL,
                          backend="warp")
    assert torch.equal(unchecked, want)
    with pytest.raises(ValueError, match="backend='warp' option"):
        voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, grid=SMALL, backend="numpy",
                       check_values=False)


def test_bad_arguments(batch):
    d = torch.from_numpy(batch.depth)
    args = (batch.boxes, batch.offsets, batch.refs)
    with pytest.raises(TypeError, match="depth must"):
        _warp.voxelize_depth(d.to(torch.int32), *args)
    with pytest.raises(TypeError, match="depth must"):
        _warp.voxelize_depth(batch.depth.astype(np.int64), *args)
    with pytest.raises(ValueError, match="flat concatenation"):
        _warp.voxelize_depth(d[None], *args)
    with pytest.raises(ValueError, match="contiguous"):
        _warp.voxelize_depth(torch.stack([d, d], 1)[:, 0], *args)
    with pytest.raises(ValueError, match="put all inputs on one device"):
        _warp.voxelize_depth(d, torch.from_numpy(batch.boxes.copy()).to("meta"), batch.offsets, batch.refs)
    with pytest.raises(ValueError, match="offsets"):
        _warp.voxelize_depth(d, batch.boxes, batch.offsets + 1, batch.refs)
    with pytest.raises(ValueError, match="offsets"):
        _warp.voxelize_depth(d, batch.boxes, batch.offsets[:-1], batch.refs)
    with pytest.raises(ValueError, match="boxes"):
        _warp.voxelize_depth(d, batch.boxes[:, :3], batch.offsets, batch.refs)
    refs = batch.refs.copy()
    refs[1, 2] = np.nan
    with pytest.raises(ValueError, match="refs must be finite"):
        _warp.voxelize_depth(d, batch.boxes, batch.offsets, refs)
    with pytest.raises(ValueError, match="aug"):
        _warp.voxelize_depth(d, *args, np.ones((batch.n, 4)))
    with pytest.raises(TypeError, match="dtype must be"):
        _warp.voxelize_depth(d, *args, dtype=np.int64)
    with pytest.raises(TypeError, match="out must"):
        _warp.voxelize_depth(d, *args, out=torch.zeros((batch.n, 1, 16, 16, 16), dtype=torch.int64), grid=SMALL)
    with pytest.raises(ValueError, match="out must have shape"):
        _warp.voxelize_depth(d, *args, out=torch.zeros((batch.n, 1, 8, 16, 16), dtype=torch.uint8), grid=SMALL)
    with pytest.raises(ValueError, match="does not fit the padded depth"):
        _warp.voxelize_depth_padded(torch.zeros((batch.n, 10, 10)), batch.boxes, batch.refs, grid=SMALL)



def _padded(batch):
    hmax = int((batch.boxes[:, 3] - batch.boxes[:, 1]).max())
    wmax = int((batch.boxes[:, 2] - batch.boxes[:, 0]).max())
    padded = np.zeros((batch.n, hmax, wmax), np.float32)
    for i in range(batch.n):
        crop = batch.crop(i)
        padded[i, :crop.shape[0], :crop.shape[1]] = crop
    return torch.from_numpy(padded)


def test_every_launch_path_checks_the_cell_limit(monkeypatch, batch):
    """The int32 cell limit is checked where the launches share their setup, not only when the
    public functions build ``out``: a caller's ``out`` to launch_ragged / launch_padded and the torch
    custom ops are refused too. The limit is lowered (monkeypatch) so a normal-size grid is over it."""
    from fastv2c.voxel import torch_ops
    from fastv2c.spec import MSRA_INTRINSICS
    g = SMALL.grid
    depth = torch.from_numpy(batch.depth)
    padded = _padded(batch)
    boxes_t, offsets_t, affine_t, n = _warp._frame_inputs(depth, batch.boxes, batch.offsets, batch.refs, None,
                                                          check_values=True, intrinsics=MSRA_INTRINSICS, grid=SMALL)
    cam = MSRA_INTRINSICS.pixel_constants()
    out = torch.full((n, 1, g, g, g), 7, dtype=torch.uint8)
    monkeypatch.setattr(_warp, "_MAX_CELLS", n * g ** 3)  # exactly at the limit: allowed
    _warp.launch_ragged(depth, offsets_t, boxes_t, affine_t, out, g, cam, _warp._bad_flag(depth.device))
    assert out.max() == 1
    monkeypatch.setattr(_warp, "_MAX_CELLS", n * g ** 3 - 1)
    message = r"cells\) exceeds 2\*\*31-1 .*; split the batch"
    out.fill_(7)
    with pytest.raises(ValueError, match=message):
        _warp.launch_ragged(depth, offsets_t, boxes_t, affine_t, out, g, cam, _warp._bad_flag(depth.device))
    with pytest.raises(ValueError, match=message):
        _warp.launch_padded(padded, boxes_t, affine_t, out, g, cam, _warp._bad_flag(depth.device))
    assert (out == 7).all()  # refused before anything was zeroed or written
    with pytest.raises(ValueError, match=message):  # the torch custom ops allocate their own out
        torch_ops.voxelize_padded(padded, torch.from_numpy(batch.boxes.copy()), torch.from_numpy(batch.refs.copy()), grid=SMALL)
    with pytest.raises(ValueError, match=message):
        torch.ops.fastv2c.voxelize_ragged(depth, offsets_t, boxes_t, affine_t, g, list(cam), torch.uint8)
    with pytest.raises(ValueError, match=message):
        _warp.voxelize_depth(depth, batch.boxes, batch.offsets, batch.refs, out=out, grid=SMALL, check_values=False)


def test_nan_reference_point_gives_an_empty_frame(batch, aug):
    """A NaN reference point (what unchecked reference_points gives an empty frame) must write no
    voxel: every comparison with NaN is false, so voxel_of tests "inside" rather than "outside".

    On Warp's CPU device the public functions always check values (a NaN ref is refused), so the
    unchecked paths reached here are torch_ops.voxelize_padded (the custom op, never checked) and
    launch_ragged with a hand-made map that is NaN on one axis only. CUDA converts NaN to 0 (a
    spurious voxel); x86 converts it to INT_MIN, which for a NaN y or z wraps (INT_MIN * 88 = 0 in
    int32) onto a real voxel, so the single-axis loop catches the old "outside" test on CPU too."""
    from fastv2c.voxel import torch_ops
    from fastv2c.spec import MSRA_INTRINSICS
    k = 2
    padded = _padded(batch)
    checked = _warp.voxelize_depth_padded(padded, batch.boxes, batch.refs, aug, grid=G88)
    assert checked[k].sum() > 1000
    refs = torch.from_numpy(batch.refs.copy())
    refs[k] = float("nan")
    got = torch_ops.voxelize_padded(padded, torch.from_numpy(batch.boxes.copy()), refs, torch.from_numpy(aug),
                                    grid=G88, dtype=torch.uint8)
    assert got[k].sum() == 0
    keep = [i for i in range(batch.n) if i != k]
    assert torch.equal(got[keep], checked[keep])

    depth = torch.from_numpy(batch.depth)
    boxes_t, offsets_t, affine_t, n = _warp._frame_inputs(depth, batch.boxes, batch.offsets, batch.refs, aug,
                                                          check_values=True, intrinsics=MSRA_INTRINSICS, grid=G88)
    ragged = _warp.voxelize_depth(depth, batch.boxes, batch.offsets, batch.refs, aug, grid=G88)
    assert torch.equal(ragged, checked)
    for axis in range(3):  # one NaN coordinate, the other two inside the grid
        bad = affine_t.clone()
        bad[k, 4 * axis + 3] = float("nan")
        out = torch.full_like(ragged, 7)
        _warp.launch_ragged(depth, offsets_t, boxes_t, bad, out, G88.grid, MSRA_INTRINSICS,
                            _warp._bad_flag(depth.device))
        assert out[k].sum() == 0, f"axis {axis}"
        assert torch.equal(out[keep], ragged[keep])


# --------------------------------------------------------------------------------- import / GPU

def test_import_does_not_load_warp():
    code = ("import sys, fastv2c, fastv2c.voxel, fastv2c.voxel.torch_ops; "
            "assert 'warp' not in sys.modules, 'warp imported eagerly'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cache_dir_follows_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("FASTV2C_CACHE", str(tmp_path))
    assert _warp.cache_dir() == tmp_path / "warp"


def _cuda_only(device):
    if device.type != "cuda":
        pytest.skip("CUDA-only behaviour (streams, graphs, unchecked garbage on the GPU)")


def test_cuda_side_stream_and_graph_capture(device, batch, aug):
    _cuda_only(device)
    hmax = int((batch.boxes[:, 3] - batch.boxes[:, 1]).max())
    wmax = int((batch.boxes[:, 2] - batch.boxes[:, 0]).max())
    padded = torch.zeros((batch.n, hmax, wmax), device=device)
    for i in range(batch.n):
        crop = torch.from_numpy(batch.crop(i))
        padded[i, :crop.shape[0], :crop.shape[1]] = crop
    boxes = torch.from_numpy(batch.boxes.copy()).to(device)
    refs, augt = torch.from_numpy(batch.refs.copy()).to(device), torch.from_numpy(aug).to(device)
    out = torch.empty((batch.n, 1, 88, 88, 88), device=device)
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        _warp.voxelize_depth_padded(padded, boxes, refs, augt, out, grid=G88, check_values=False)
    torch.cuda.current_stream().wait_stream(side)
    _check(out, batch, aug, G88)
    expected = out.clone()
    # Graph capture: warm up on the capture stream (Warp loads its module there), then capture.
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.stream(side):
        _warp.voxelize_depth_padded(padded, boxes, refs, augt, out, grid=G88, check_values=False)
    torch.cuda.synchronize()
    with torch.cuda.graph(graph, stream=side):
        _warp.voxelize_depth_padded(padded, boxes, refs, augt, out, grid=G88, check_values=False)
    out.fill_(5)
    torch.cuda.synchronize()
    graph.replay()
    torch.cuda.synchronize()
    assert torch.equal(out, expected)


def test_cuda_unchecked_garbage_does_not_crash(device, batch):
    _cuda_only(device)
    depth = torch.from_numpy(batch.depth).to(device)
    boxes = torch.from_numpy(batch.boxes.copy()).to(device)
    boxes[1] = torch.tensor([300, 200, 5, 7])  # inverted box
    offsets = torch.from_numpy(batch.offsets.copy()).to(device)
    offsets[2] = 10**9  # far past the end
    refs = torch.from_numpy(batch.refs.copy()).to(device)
    _warp.voxelize_depth(depth, boxes, offsets, refs, grid=G88, check_values=False)
    _warp.reference_points(depth, boxes, offsets, check_values=False)
    torch.cuda.synchronize()  # an out-of-bounds access would surface here


def test_near_face_check_catches_a_wrong_voxel(batch, aug):
    """The tolerance of assert_grids_near is narrow: one voxel flipped far from any face fails it."""
    expected = reference.voxelize_depth(batch.depth, batch.boxes, batch.offsets, batch.refs, aug, grid=G88)
    wrong = expected.copy()
    wrong[0, 0, 0, 0, 0] ^= 1
    with pytest.raises(AssertionError, match="no pixel lies within"):
        assert_grids_near(wrong, expected, batch.depth, batch.boxes, batch.offsets, batch.refs, aug, G88)


def test_cuda_inputs_on_two_devices_are_refused(device, batch):
    _cuda_only(device)
    depth = torch.from_numpy(batch.depth).to(device)
    with pytest.raises(ValueError, match="put all inputs on one device"):
        _warp.voxelize_depth(depth, torch.from_numpy(batch.boxes.copy()), batch.offsets, batch.refs)
    with pytest.raises(ValueError, match="put all inputs on one device"):
        _warp.voxelize_depth(depth, batch.boxes, batch.offsets, batch.refs,
                             out=torch.zeros((batch.n, 1, 16, 16, 16), dtype=torch.uint8), grid=SMALL)
