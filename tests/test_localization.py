"""LocalizationNet: architecture, the input crop, training that shrinks the reference-point error, storage."""

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fastv2c.nn import localization as L
from fastv2c.train import localizer as TL
from fastv2c.voxel.reference import reference_points
from fastv2c.testing import msra_like_batch

torch.set_num_threads(2)


def _ragged(crops, boxes):
    offsets = np.zeros(len(crops) + 1, np.int64)
    offsets[1:] = np.cumsum([c.size for c in crops])
    return np.concatenate([c.reshape(-1) for c in crops]).astype(np.float32), np.asarray(boxes, np.int64), offsets


def test_architecture_is_fig2():
    net = L.LocalizationNet(64)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size) for c in convs] == [(8, (5, 5)), (8, (3, 3)), (8, (3, 3))]
    pools = [m.kernel_size for m in net.modules() if isinstance(m, torch.nn.MaxPool2d)]
    assert pools == [4, 2]
    fcs = [(m.in_features, m.out_features) for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert fcs == [(8 * 8 * 8, 1024), (1024, 1024), (1024, 3)]
    drops = [m.p for m in net.modules() if isinstance(m, torch.nn.Dropout)]
    assert drops == [0.3, 0.3]
    out = net(torch.zeros(2, 1, 64, 64))
    assert out.shape == (2, 3)
    assert torch.all(out == 0)  # starts at "no correction" of the centre of mass


def test_bad_network_arguments():
    with pytest.raises(ValueError, match="multiple of 8"):
        L.LocalizationNet(60)
    with pytest.raises(ValueError, match=r"\(N, 1, 32, 32\)"):
        L.LocalizationNet(32)(torch.zeros(1, 1, 64, 64))


def test_crop_of_a_flat_wall():
    """A wall at 350 mm filling the image, centre at 300 mm: every crop pixel reads (350 - 300) / 100."""
    img = np.full((240, 320), 350.0, np.float32)
    depth, boxes, offsets = _ragged([img], [(0, 0, 320, 240)])
    crops = L.localization_crops(depth, boxes, offsets, [[0.0, 0.0, 300.0]], size=16)
    assert crops.shape == (1, 1, 16, 16) and crops.dtype == np.float32
    np.testing.assert_allclose(crops, 0.5)
    far = L.localization_crops(depth * 3, boxes, offsets, [[0.0, 0.0, 300.0]], size=16)
    np.testing.assert_allclose(far, 1.0)  # clipped at the back of the cube


def test_crop_places_a_pixel_where_the_cube_projects_it():
    """One pixel at the centre's projection lands in the middle of the crop; the rest is background (+1)."""
    centre = np.array([20.0, -10.0, 300.0])
    fx, cx, cy = 241.42, 160.0, 120.0
    u = int(round(centre[0] * fx / centre[2] + cx))
    v = int(round(cy - centre[1] * fx / centre[2]))
    img = np.zeros((240, 320), np.float32)
    img[v, u] = 280.0
    box = (u - 30, v - 30, u + 31, v + 31)
    crop_img = img[box[1]:box[3], box[0]:box[2]]
    depth, boxes, offsets = _ragged([crop_img], [box])
    size = 161  # about one output pixel per image pixel at 300 mm (200 mm * fx / 300 = 161 px)
    crops = L.localization_crops(depth, boxes, offsets, [centre], size=size)[0, 0]
    hit = np.argwhere(crops < 1.0)
    assert hit.shape[0] >= 1
    assert np.all(np.abs(hit - size // 2) <= 1)
    np.testing.assert_allclose(crops[tuple(hit[0])], (280.0 - 300.0) / 100.0, rtol=1e-6)
    assert np.sum(crops < 1.0) <= 4


def test_crop_input_errors():
    b = msra_like_batch(2, seed=0)
    with pytest.raises(ValueError, match="centres"):
        L.localization_crops(b.depth, b.boxes, b.offsets, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="in front of the camera"):
        L.localization_crops(b.depth, b.boxes, b.offsets, np.zeros((2, 3)))
    bad = b.depth.copy()
    bad[int(np.flatnonzero(bad)[0])] = np.nan
    with pytest.raises(ValueError, match="finite"):
        L.localization_crops(bad, b.boxes, b.offsets, b.refs)
    with pytest.raises(ValueError, match="centres must be finite"):
        L.localization_crops(b.depth, b.boxes, b.offsets, b.refs * np.nan)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(1, 9), size=st.sampled_from([8, 16, 64, 97]),
       jitter=st.floats(0.0, 120.0), uint16=st.booleans(), chunk=st.integers(1, 5))
def test_tensor_crops_equal_the_numpy_crops(seed, n, size, jitter, uint16, chunk):
    """The crops of a tensor batch (the localizer's device path) equal the NumPy ones bit for bit, for centres
    far enough off that the cube leaves the crop, uint16 and float32 depth, any chunking."""
    b = msra_like_batch(n, seed=seed, dtype=np.uint16 if uint16 else np.float32)
    centres = b.refs + np.random.default_rng(seed).uniform(-jitter, jitter, size=b.refs.shape)
    centres[:, 2] = np.maximum(centres[:, 2], 50.0)
    want = L.localization_crops(b, centres, size=size)
    for device in DEVICES:
        got = L.localization_crops(b.to(device), centres, size=size, chunk=chunk)
        assert isinstance(got, torch.Tensor) and got.device.type == device and got.dtype == torch.float32
        np.testing.assert_array_equal(got.cpu().numpy(), want)
        # The unchecked twin (the real-time estimator's, in NumPy on the CPU, in torch on CUDA).
        t = b.to(device)
        args = [torch.tensor(a, device=device) for a in (b.boxes, b.offsets[:-1], centres)]
        raw = L.localization_crops_unchecked(t.depth, *args, size=size)
        np.testing.assert_array_equal(raw.float().cpu().numpy(), want[:, 0])
    raw = L.localization_crops_unchecked(b.depth, b.boxes, b.offsets[:-1], centres, size=size)
    np.testing.assert_array_equal(raw.astype(np.float32), want[:, 0])


def test_tensor_crops_name_a_bad_depth():
    b = msra_like_batch(2, seed=0)
    bad = b.depth.copy()
    bad[int(np.flatnonzero(bad)[-1])] = np.nan
    with pytest.raises(ValueError, match="finite"):
        L.localization_crops(type(b)(bad, b.boxes, b.offsets, b.intrinsics).to("cpu"), b.refs)


def test_joint_box_centre_target():
    joints = np.array([[[0.0, 0.0, 300.0], [10.0, 40.0, 320.0], [-30.0, 10.0, 310.0]]])
    np.testing.assert_allclose(L.joint_box_centres(joints), [[-10.0, 20.0, 310.0]])
    np.testing.assert_allclose(L.offsets_to_refs([[0, 0, 300.0]], [[0.1, -0.2, 0.0]]), [[10.0, -20.0, 300.0]])


def _tiny_set(n, seed):
    """MSRA-like blobs whose joints' box centre sits at a fixed offset from the blob centre."""
    b = msra_like_batch(n, seed=seed)
    com = reference_points(b.depth, b.boxes, b.offsets)
    pattern = np.random.default_rng(7).normal(size=(21, 3)) * 30
    pattern -= (pattern.min(0) + pattern.max(0)) / 2
    joints = b.refs[:, None, :] + pattern + np.array([0.0, 25.0, 10.0])
    return b, com, joints


def test_training_reduces_the_reference_point_error():
    b, com, joints = _tiny_set(64, seed=1)
    model, losses = TL.fit_localizer(b.depth, b.boxes, b.offsets, com, joints, crop=32, epochs=25, batch_size=16,
                                    jitter_mm=10.0, progress=False)
    assert losses[-1] < 0.5 * losses[0]
    # Held-out frames, with centres misplaced by up to 10 mm per axis: the net must look at the image.
    t, t_com, t_joints = _tiny_set(32, seed=2)
    start = t_com + np.random.default_rng(3).uniform(-10, 10, size=t_com.shape)
    target = L.joint_box_centres(t_joints)
    before = np.linalg.norm(start - target, axis=1).mean()
    refs = L.refine_refs(model, t.depth, t.boxes, t.offsets, start)
    after = np.linalg.norm(refs - target, axis=1).mean()
    print(f"held-out |ref - joint-box centre|: start {before:.1f} mm -> LocalizationNet {after:.1f} mm")
    assert after < 0.5 * before


def test_save_and_load_roundtrip(tmp_path):
    b, com, joints = _tiny_set(8, seed=4)
    model, _ = TL.fit_localizer(b.depth, b.boxes, b.offsets, com, joints, crop=16, epochs=1, batch_size=8, progress=False)
    path = L.save_localizer(tmp_path / "loc.safetensors", model, {"cube_mm": 200.0, "test_subject": 3})
    loaded, meta = L.load_localizer(path)
    assert meta["crop"] == 16 and meta["test_subject"] == 3
    np.testing.assert_array_equal(L.refine_refs(loaded, b.depth, b.boxes, b.offsets, com),
                                  L.refine_refs(model, b.depth, b.boxes, b.offsets, com))
    with pytest.raises(FileNotFoundError, match="localizer"):
        L.load_localizer(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(ValueError, match="junk.safetensors"):
        L.load_localizer(tmp_path / "junk.safetensors")


def test_fit_argument_errors():
    b, com, joints = _tiny_set(2, seed=5)
    with pytest.raises(ValueError, match="one row per frame"):
        TL.fit_localizer(b.depth, b.boxes, b.offsets, com, joints[:1], crop=16, epochs=1, progress=False)
    with pytest.raises(ValueError, match="epochs"):
        TL.fit_localizer(b.depth, b.boxes, b.offsets, com, joints, crop=16, epochs=0, progress=False)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    from fastv2c.store.build import preprocess
    from test_msra_reader import write_tree
    base = tmp_path_factory.mktemp("loc_store")
    return preprocess(write_tree(base / "MSRA", frames=1, seed=5), base / "store", workers=1, progress=False)


def test_train_localizer_on_a_store(tiny_store, tmp_path, monkeypatch):
    """Trained on the training subjects only; refs of every frame stored under loc-fold{k} with a note."""
    import shutil
    from fastv2c.store.frame_store import FrameStore
    local = tmp_path / "store"
    shutil.copytree(tiny_store, local)
    seen = {}
    real_fit = TL.fit_localizer

    def spy(depth, boxes, offsets, centres, joints, **kw):
        seen["boxes"], seen["joints"] = np.array(boxes), np.array(joints)
        return real_fit(depth, boxes, offsets, centres, joints, **kw)

    monkeypatch.setattr(TL, "fit_localizer", spy)
    result = TL.train_localizer(local, 4, crop=16, epochs=2, batch_size=32, progress=False)
    store = FrameStore.open(local)
    train_idx, test_idx = store.split(4)
    np.testing.assert_array_equal(seen["boxes"], store.boxes[train_idx])  # subject 4 never seen
    np.testing.assert_array_equal(seen["joints"], store.joints[train_idx])
    assert result.source == "loc-fold4" and result.refs.shape == (len(store), 3)
    again = FrameStore.open(local, refs="loc-fold4")
    np.testing.assert_array_equal(again.refs, result.refs)
    assert "LocalizationNet" in again.manifest["ref_sources"]["loc-fold4"]["note"]
    assert result.weights_path == local / "loc-fold4.safetensors" and result.weights_path.is_file()
    assert set(result.loc_error_mm) == {"train", "test"}
    assert len(result.losses) == 2
    with pytest.raises(ValueError, match="refs='com'"):
        TL.train_localizer(again, 4, epochs=1, progress=False)


def test_localize_cli(tiny_store, tmp_path, capsys):
    import shutil
    from fastv2c.cli import main
    local = tmp_path / "store"
    shutil.copytree(tiny_store, local)
    assert main(["localize", str(local), "--test-subject", "0", "--epochs", "1", "--crop", "16"]) == 0
    out = capsys.readouterr().out
    assert "loc-fold0" in out
    # Where the command's time went, part by part.
    seconds = next(line for line in out.splitlines() if line.strip().startswith("seconds:"))
    assert [part.split()[0] for part in seconds.split(":", 1)[1].split(",")] == ["open", "gather", "fit", "refine", "save"]


def test_localize_cli_applies_existing_weights(tiny_store, tmp_path, capsys):
    """--weights refines with a trained localizer (no training): same refs as the run that trained it."""
    import shutil
    from fastv2c.cli import main
    from fastv2c.store.frame_store import FrameStore
    trained, applied = tmp_path / "a", tmp_path / "b"
    shutil.copytree(tiny_store, trained)
    shutil.copytree(tiny_store, applied)
    result = TL.train_localizer(trained, 2, crop=16, epochs=1, batch_size=32, progress=False)
    assert main(["localize", str(applied), "--test-subject", "2", "--weights", str(result.weights_path)]) == 0
    assert "loc-fold2" in capsys.readouterr().out
    np.testing.assert_allclose(FrameStore.open(applied, refs="loc-fold2").refs, result.refs, atol=1e-6)
    # Weights of another fold are refused before anything is written.
    assert main(["localize", str(applied), "--test-subject", "5", "--weights", str(result.weights_path)]) == 2
    assert "fold 2" in capsys.readouterr().err
    assert "loc-fold5" not in FrameStore.open(applied).manifest["ref_sources"]


@pytest.mark.cuda
def test_a_graphed_training_step_is_the_eager_step():
    """Without dropout the graph's steps are the eager ones: the same weights after a run of steps
    (the first ones eager, then a capture and replays, then a batch of another size eagerly)."""
    from fastv2c.train.graphed_step import WARMUP_STEPS, GraphedStep, train_step

    torch.manual_seed(0)
    nets = [L.LocalizationNet(16, dropout=0.0).cuda() for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    opts = [torch.optim.Adam(m.parameters(), lr=1e-3, fused=True, capturable=True) for m in nets]
    graphed = GraphedStep(nets[1], opts[1])
    g = torch.Generator(device="cuda").manual_seed(1)
    for k in range(WARMUP_STEPS + 6):
        b = 8 if k < WARMUP_STEPS + 5 else 5
        x = torch.rand((b, 1, 16, 16), device="cuda", generator=g)
        y = torch.rand((b, 3), device="cuda", generator=g)
        want = train_step(nets[0], opts[0], x, y)
        got = graphed(x, y)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert graphed.graph is not None and not graphed.failed
    for a, b in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_the_cuda_graph_option_is_ignored_on_the_cpu():
    """``cuda_graph`` changes nothing on the CPU (the step is eager there): the same weights."""
    b = msra_like_batch(6, seed=2)
    joints = np.repeat(b.refs[:, None, :], 21, axis=1) + np.linspace(-30, 30, 21)[None, :, None]
    runs = [TL.fit_localizer(b.depth, b.boxes, b.offsets, b.refs, joints, crop=16, epochs=2, batch_size=4,
                          device="cpu", progress=False, cuda_graph=flag)[0] for flag in (False, True)]
    for p, q in zip(runs[0].parameters(), runs[1].parameters()):
        assert torch.equal(p, q)


def test_localize_replays_the_step_from_a_cuda_graph_unless_told_not_to():
    """``fastv2c localize`` graphs the step by default (the fit's measured win on CUDA); ``--no-cuda-graph``
    turns it off, and the library's default is the CLI's."""
    import inspect

    from fastv2c import cli

    def parsed(*flags):
        return cli.build_parser("localize").parse_args(["localize", "STORE", "--test-subject", "0", *flags])

    assert parsed().cuda_graph is True and parsed("--cuda-graph").cuda_graph is True
    assert parsed("--no-cuda-graph").cuda_graph is False
    for fn in (TL.fit_localizer, TL.train_localizer):
        assert inspect.signature(fn).parameters["cuda_graph"].default is True
