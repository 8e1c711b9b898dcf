"""RealtimeEstimator agrees with HandPoseEstimator.predict on full synthetic frames (fp32 within 1e-3 mm,
bf16 within 2 mm), its host kernels equal the library's, and bad input gets clear errors."""

import numpy as np
import pytest
import torch

from fastv2c.voxel import reference as R
from fastv2c.nn.weights import save_safetensors
from fastv2c.synth import generator as synth
from fastv2c.runtime.estimator import HandPoseEstimator
from fastv2c.nn.localization import LocalizationNet, localization_crops
from fastv2c.runtime.realtime import STAGES, RealtimeEstimator
from test_evaluate import tiny_config, tiny_model
from test_inference import trained_like

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def images():
    """Three full 320 x 240 synthetic frames: hand, forearm and a wall or table behind."""
    out = []
    for subject, gesture in ((0, 0), (3, 7), (8, 16)):
        plan = synth.plan_sequence(5, subject, gesture, 10)
        out.append(synth.render_frame(plan, 5, subject, gesture, 4, full_frame=True).crop)
    return out


@pytest.fixture(scope="module")
def model_cfg():
    return tiny_model(), tiny_config(0)


def _spread(joints):
    return float(np.linalg.norm(joints - joints.mean(0), axis=-1).mean())


@pytest.mark.parametrize("voxelizer", ["cpp", "warp"])
def test_fp32_matches_the_general_path(images, model_cfg, voxelizer):
    model, cfg = model_cfg
    general = HandPoseEstimator(model, cfg, device="cpu")
    rt = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, voxelizer=voxelizer)
    for img in images:
        want = general.predict(img)[0]
        got = rt.predict(img)
        assert got.shape == (21, 3) and got.dtype == np.float32
        assert _spread(want) > 1.0, "the joints must differ, or the comparison says little"
        assert np.abs(got - want).max() < 1e-3, np.abs(got - want).max()
    # uint16 images go the same way (the depths are whole millimetres).
    img16 = images[0].astype(np.uint16)
    np.testing.assert_allclose(rt.predict(img16), general.predict(img16)[0], atol=1e-3)
    assert rt.ref_source == "com"


@pytest.mark.parametrize("voxelizer,channels_last", [("cpp", False), ("warp", True)])
def test_bf16_within_stated_tolerance(images, voxelizer, channels_last):
    """bf16 network (8-bit mantissa) on a trained-like model: 2 mm max, 0.5 mm mean, as tests/test_inference.py.
    ``("warp", True)`` is the CUDA layout (a bf16 channels_last_3d grid written by Warp), on the CPU."""
    model = trained_like()
    cfg = dict(tiny_config(0), grid=24)
    general = HandPoseEstimator(model, cfg, device="cpu")
    rt = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.bfloat16, voxelizer=voxelizer,
                           channels_last=channels_last)
    if voxelizer == "warp":
        assert rt._vox.dtype == torch.bfloat16
    errs = []
    for img in images:
        want = general.predict(img)[0]
        assert _spread(want) > 1.0
        errs.append(np.linalg.norm(rt.predict(img) - want, axis=-1))
    errs = np.concatenate(errs)
    assert errs.max() < 2.0 and errs.mean() < 0.5, (errs.max(), errs.mean())


def _responsive_localizer(crop: int) -> LocalizationNet:
    """A LocalizationNet whose offset depends on its crop (non-trivial weights) and has a known bias."""
    loc = LocalizationNet(crop)
    with torch.no_grad():
        for m in loc.modules():
            if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)):
                m.weight.normal_(0.0, 0.5 / np.sqrt(m.weight[0].numel()))
        loc.head[-1].bias.copy_(torch.tensor([0.1, -0.05, 0.2]))
    return loc


def test_localizer_refs_match(images, model_cfg):
    model, _ = model_cfg
    cfg = tiny_config(0, ref_source="loc-fold0")
    loc = _responsive_localizer(32)
    general = HandPoseEstimator(model, cfg, device="cpu", localizer=loc)
    rt = RealtimeEstimator(model, cfg, localizer=loc, device="cpu", dtype=torch.float32, voxelizer="warp")
    assert rt.ref_source == "loc-fold0"
    with pytest.warns(UserWarning, match="localizer") as caught:
        plain = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32)
    assert caught[0].filename == __file__, "the warning points at the caller's line"
    for img in images:
        want = general.predict(img)[0]
        assert np.abs(rt.predict(img) - want).max() < 1e-3
        assert np.abs(plain.predict(img) - want).max() > 1.0, "the localizer must move the reference point"


def test_localization_crop_is_the_library_one(images, model_cfg):
    model, cfg = model_cfg
    loc = _responsive_localizer(48)
    rt = RealtimeEstimator(model, cfg, localizer=loc, device="cpu")
    for img in images:
        for dtype in (np.float32, np.uint16):
            flat, box = rt._segment(img.astype(dtype))
            com = rt._centre(flat, box)
            np.testing.assert_allclose(com, R.reference_points(flat, box[None], np.array([0, flat.size]))[0],
                                       rtol=0, atol=1e-9)
            rt._stage_host(flat, box)
            rt._h_com[:] = com + np.array([7.3, -11.1, 4.0])  # off-centre, so the window leaves the box
            with torch.no_grad():  # as predict runs it
                rt._localize()  # the crop is made in the device stage, from the staged depth
                # The torch form (CUDA's, from the staged tensors) gives the NumPy form's point to the bit.
                torch_refs = rt._localizer_refs(rt._depth, rt._boxes[:1], rt._offsets[:1], rt._com)
            want = localization_crops(flat, box[None], np.array([0, flat.size]), rt._h_com[None], size=48)[0, 0]
            np.testing.assert_array_equal(rt._loc_in[0, 0].numpy(), want)
            np.testing.assert_array_equal(torch_refs.numpy(), rt._refs.numpy())


def test_timings_and_checkpoint(images, model_cfg, tmp_path):
    model, cfg = model_cfg
    path = tmp_path / "m.safetensors"
    save_safetensors(path, model.state_dict(), cfg)
    rt = RealtimeEstimator.from_checkpoint(path, device="cpu", dtype=torch.float32)
    t = {}
    got = rt.predict(images[1], timings=t)
    assert set(t) == set(STAGES) | {"total"}
    assert all(v >= 0 for v in t.values())
    assert sum(t[s] for s in STAGES) <= t["total"] * 1.01
    np.testing.assert_allclose(got, HandPoseEstimator(model, cfg, device="cpu").predict(images[1])[0], atol=1e-3)


def test_bad_input(images, model_cfg):
    model, cfg = model_cfg
    rt = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32)
    with pytest.raises(ValueError, match="240 x 320"):
        rt.predict(images[0][:100])
    with pytest.raises(ValueError, match="240 x 320"):
        rt.predict(np.stack([images[0], images[1]]))
    with pytest.raises(TypeError, match="float32 or uint16"):
        rt.predict(images[0].astype(np.int32))
    with pytest.raises(TypeError, match="float32"):
        rt.predict(images[0].astype(np.float64) + 0.1)
    bad = images[0].copy()
    bad[17, 33] = np.nan
    with pytest.raises(ValueError, match=r"finite.*row 17, column 33"):
        rt.predict(bad)
    bad[17, 33] = -5.0
    with pytest.raises(ValueError, match="non-negative"):
        rt.predict(bad)
    with pytest.raises(ValueError, match="every pixel is 0"):
        rt.predict(np.zeros((240, 320), np.float32))
    with pytest.raises(ValueError, match="voxelizer"):
        RealtimeEstimator(model, cfg, device="cpu", voxelizer="numpy")
    with pytest.raises(ValueError, match="device"):
        RealtimeEstimator(model, cfg, device="meta")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            RealtimeEstimator(model, cfg, device="cuda")
    # After errors the estimator still works (buffers were not left half-written).
    np.testing.assert_allclose(rt.predict(images[0]), HandPoseEstimator(model, cfg, device="cpu").predict(images[0])[0],
                               atol=1e-3)


def test_a_fixed_tile_capacity_gives_the_listed_stems_joints(images, model_cfg):
    """The gather stem with a fixed number of tiles (the form a CUDA graph holds): the listed stem's
    joints when the tiles fit, and again when they do not (the network stage runs once more with all
    of them)."""
    model, cfg = model_cfg
    listed = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True)
    roomy = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True, tile_capacity=216)
    tight = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True, tile_capacity=3)
    for img in images:
        want = listed.predict(img)
        np.testing.assert_allclose(roomy.predict(img), want, atol=1e-4)
        assert int(roomy.predictor.net.stem.overflow) == 0
        np.testing.assert_allclose(tight.predict(img), want, atol=1e-4)
        assert int(tight.predictor.net.stem.overflow) > 0 and tight.predictor.net.stem.capacity == 3
    with pytest.raises(ValueError, match="tile_capacity is the gather stem's"):
        RealtimeEstimator(model, cfg, device="cpu", gather_stem=False, tile_capacity=8)


def test_the_gather_front_gives_the_gather_stems_joints(images, model_cfg):
    """gather_front: the first residual block on the tiles the hand changes, listed and on fixed
    capacities (the form a CUDA graph holds); a frame that needs more tiles runs its stage again."""
    model, cfg = model_cfg
    stem = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True)
    listed = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True, gather_front=True)
    fixed = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True, gather_front=True,
                              tile_capacity=216)
    front = fixed.predictor.net.stem
    assert front.capacity == -(-(cfg["grid"] // 8) ** 3 // 2)  # half of the front's tiles
    for img in images:
        want = stem.predict(img)
        # float32 summed in another order: joints of ~100 mm agree to ~1e-6 of their size
        np.testing.assert_allclose(listed.predict(img), want, atol=1e-3)
        np.testing.assert_allclose(fixed.predict(img), want, atol=1e-3)
        # the fixed stage's counters say what it left out; the result came from all tiles either way
        assert fixed._res_left_out.item() == 0 and int(front.stem.overflow) == 0
    with pytest.raises(ValueError, match="needs gather_stem=True"):
        RealtimeEstimator(model, cfg, device="cpu", gather_stem=False, gather_front=True)


def test_a_compiled_network_stage_gives_the_eager_joints_and_reruns_eagerly(images, model_cfg):
    """compile_mode: the network stage compiled gives the eager joints (tiles that fit); a frame whose
    tiles overflow the fixed capacity runs the stage again with the eager network, compiling nothing
    more (the listing stem is not traced)."""
    from torch._dynamo.utils import counters
    model, cfg = model_cfg
    eager = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True)
    roomy = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True, tile_capacity=216,
                              compile_mode="default")
    tight = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, gather_stem=True, tile_capacity=3,
                              compile_mode="default")
    assert roomy.predictor.forward is not roomy.predictor.net
    for img in images[:2]:
        want = eager.predict(img)
        np.testing.assert_allclose(roomy.predict(img), want, atol=1e-4)
        assert int(roomy.predictor.net.stem.overflow) == 0
        tight.predict(img)  # compiled on the first frame
        graphs = counters["stats"]["unique_graphs"]
        np.testing.assert_allclose(tight.predict(img), want, atol=1e-4)
        assert int(tight.predictor.net.stem.overflow) > 0
        assert counters["stats"]["unique_graphs"] == graphs
    with pytest.raises(ValueError, match="compile_mode is the torch network's"):
        RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, network="openvino-sparse",
                          compile_mode="default")


def test_the_centre_on_the_device_gives_the_hosts_bits(images, model_cfg):
    """centre="device" on Warp's CPU device: the C++ core's centre of mass to the bit, so the same joints;
    largest frame first (the kernel must not read the staging area's stale tail); the same timings."""
    model, cfg = model_cfg
    loc = LocalizationNet(48)
    host = RealtimeEstimator(model, cfg, localizer=loc, device="cpu", dtype=torch.float32, voxelizer="warp")
    assert host.centre == "host", "the CPU's default"
    dev = RealtimeEstimator(model, cfg, localizer=loc, device="cpu", dtype=torch.float32, voxelizer="warp",
                            centre="device")
    sizes = [host._segment(img)[0].size for img in images]
    for i in np.argsort(sizes)[::-1]:
        t = {}
        got = dev.predict(images[i], timings=t)
        np.testing.assert_array_equal(got, host.predict(images[i]))
        np.testing.assert_array_equal(dev._h_com, host._h_com)
        assert set(t) == set(STAGES) | {"total"} and all(v >= 0 for v in t.values())
    with pytest.raises(ValueError, match="voxelizer='warp'"):
        RealtimeEstimator(model, cfg, device="cpu", voxelizer="cpp", centre="device")
    with pytest.raises(ValueError, match="centre must be"):
        RealtimeEstimator(model, cfg, device="cpu", centre="gpu")


@pytest.mark.cuda
def test_cuda_gather_front_in_the_graphs_matches(images):
    """The gather front on fixed capacities in the device stages' CUDA graphs: the float32 path's bound."""
    model = trained_like()
    cfg = dict(tiny_config(0), grid=24)
    general = HandPoseEstimator(model, cfg, device="cpu")
    front = RealtimeEstimator(model, cfg, device="cuda", dtype=torch.bfloat16, cuda_graph=True, gather_stem=True,
                              gather_front=True)
    assert front.graphs, "the gather front with fixed tile counts must be captured"
    errs = np.concatenate([np.linalg.norm(front.predict(img) - general.predict(img)[0], axis=-1)
                           for img in images + images])
    assert errs.max() < 2.0 and errs.mean() < 0.5, (errs.max(), errs.mean())


@pytest.mark.cuda
def test_cuda_graph_path_matches(images):
    model = trained_like()
    cfg = dict(tiny_config(0), grid=24)
    general = HandPoseEstimator(model, cfg, device="cpu")
    fast = RealtimeEstimator(model, cfg, device="cuda", dtype=torch.bfloat16, cuda_graph=True)
    eager = RealtimeEstimator(model, cfg, device="cuda", dtype=torch.bfloat16, cuda_graph=False)
    assert fast.graphs and fast._whole is not None, "the device stages must be captured in CUDA graphs"
    errs = []
    for img in images + images:  # twice: graph replays reuse the buffers
        want = general.predict(img)[0]
        t = {}
        got = fast.predict(img, timings=t)
        assert set(t) == set(STAGES) | {"total"}
        # Untimed frames replay one graph of every stage; timed ones the stages' graphs: the same work.
        np.testing.assert_array_equal(fast.predict(img), got)
        np.testing.assert_allclose(got, eager.predict(img), atol=0.05)
        errs.append(np.linalg.norm(got - want, axis=-1))
    errs = np.concatenate(errs)
    assert errs.max() < 2.0 and errs.mean() < 0.5, (errs.max(), errs.mean())
    fp32 = RealtimeEstimator(model, cfg, device="cuda", dtype=torch.float32, cuda_graph=True)
    for img in images:  # cuDNN may use TF32 for float32 convolutions: a looser bound than on the CPU
        assert np.abs(fp32.predict(img) - general.predict(img)[0]).max() < 0.5
    # The gather stem in the graph (a fixed tile count), and with too few tiles (run again eagerly).
    for capacity in (None, 3):
        gather = RealtimeEstimator(model, cfg, device="cuda", dtype=torch.bfloat16, cuda_graph=True,
                                   gather_stem=True, tile_capacity=capacity)
        assert gather.graphs, "the gather stem with a fixed tile count must be captured"
        errs = np.concatenate([np.linalg.norm(gather.predict(img) - general.predict(img)[0], axis=-1)
                               for img in images + images])
        assert errs.max() < 2.0 and errs.mean() < 0.5, (capacity, errs.max(), errs.mean())
    # The network compiled into the stages' graphs (inductor makes none of its own there).
    compiled = RealtimeEstimator(model, cfg, device="cuda", dtype=torch.bfloat16, cuda_graph=True, gather_stem=True,
                                 compile_mode="max-autotune")
    assert compiled.graphs, "the compiled network with the fixed-tile stem must be captured"
    for img in images:
        np.testing.assert_allclose(compiled.predict(img), gather.predict(img), atol=0.05)
    # With a LocalizationNet: compile_mode compiles its stage too (the same point up to rounding). A point
    # moved by 1e-6 mm can move a voxel of the grid, so the bf16 joints are held to the float32 path's
    # bound (on an H200 both bf16 paths' largest coordinate difference from the float32 one was 0.5-0.8 mm),
    # not to each other's.
    loc_cfg, loc = dict(cfg, ref_source="loc-fold0"), _responsive_localizer(32)
    plain_loc = RealtimeEstimator(model, loc_cfg, localizer=loc, device="cuda", dtype=torch.bfloat16)
    compiled_loc = RealtimeEstimator(model, loc_cfg, localizer=loc, device="cuda", dtype=torch.bfloat16,
                                     compile_mode="max-autotune")
    fp32_loc = RealtimeEstimator(model, loc_cfg, localizer=loc, device="cuda", dtype=torch.float32, cuda_graph=False)
    assert compiled_loc.graphs and compiled_loc._localize_refs is not compiled_loc._localizer_refs
    for img in images:
        want = fp32_loc.predict(img)
        for est in (compiled_loc, plain_loc):
            errs = np.linalg.norm(est.predict(img) - want, axis=-1)
            assert errs.max() < 2.0 and errs.mean() < 0.5, (errs.max(), errs.mean())
        np.testing.assert_allclose(compiled_loc._h_result[-4:-1].numpy(), plain_loc._h_result[-4:-1].numpy(),
                                   rtol=0, atol=1e-3)
    # The centre of mass in the graphs (its float64 sums in another order: the same point to 1e-9 mm).
    # (CUDA's default; the host's C++ centre asked for by name.)
    hosted = RealtimeEstimator(model, cfg, device="cuda", dtype=torch.bfloat16, cuda_graph=True, centre="host")
    assert fast.centre == "device" and hosted.centre == "host" and hosted.graphs
    for img in images + images:
        got = hosted.predict(img)
        np.testing.assert_allclose(got, fast.predict(img), atol=0.05)
        np.testing.assert_allclose(hosted._h_result[-4:-1].numpy(), fast._h_result[-4:-1].numpy(), rtol=0, atol=1e-9)



@pytest.mark.parametrize("voxelizer", ["cpp", "warp"])
def test_grid_is_the_reference_grid_after_a_larger_frame(images, model_cfg, voxelizer):
    """The device kernel runs over the whole staging area; a smaller frame after a larger one must
    not see the larger frame's stale pixels (they belong to the empty dummy frame)."""
    model, cfg = model_cfg
    rt = RealtimeEstimator(model, cfg, device="cpu", dtype=torch.float32, voxelizer=voxelizer)
    sizes = [rt._segment(img)[0].size for img in images]
    order = np.argsort(sizes)[::-1]  # largest first
    assert sizes[order[0]] > sizes[order[-1]]
    for i in order:
        rt.predict(images[i])
        flat, box = rt._segment(images[i])
        want = R.voxelize_depth(flat, box[None], np.array([0, flat.size]), rt._refs.numpy(), grid=rt.grid,
                                dtype=np.float32)
        np.testing.assert_array_equal(rt._vox.float().numpy(), want)


