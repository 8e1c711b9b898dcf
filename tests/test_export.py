"""ONNX export: onnxruntime reproduces torch on several batch sizes (dynamic batch), both heads."""

import json
import sys

import numpy as np
import pytest
import torch

from fastv2c.runtime.export import MIN_OPSET, export_onnx

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
torch.set_num_threads(2)


def _random_model(head, grid=16, seed=0):
    """A FastV2CNet whose outputs are O(1): the paper's init (sigma 0.005) would make the check vacuous."""
    from fastv2c.nn.model import FastV2CNet

    torch.manual_seed(seed)
    model = FastV2CNet(grid=grid, head=head)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d, torch.nn.Linear)):
                fan_in = m.weight[0].numel() if not isinstance(m, torch.nn.ConvTranspose3d) else m.weight.shape[0] * 8
                m.weight.normal_(0.0, 1.5 / np.sqrt(fan_in))
                m.bias.normal_(0.0, 0.1)
            elif isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.normal_(0.0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0.0, 0.1)
    return model.eval()


@pytest.mark.parametrize("head", ["dense", "integral"])
def test_onnx_matches_torch(tmp_path, head):
    model = _random_model(head)
    path = export_onnx(model, tmp_path / "m.onnx", config={"grid": 16, "head": head, "ref_source": "com"})
    proto = onnx.load(str(path))
    assert proto.opset_import[0].version >= MIN_OPSET
    meta = {p.key: p.value for p in proto.metadata_props}
    assert json.loads(meta["fastv2c_config"])["head"] == head
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    for batch in (1, 3):
        x = (rng.random((batch, 1, 16, 16, 16)) < 0.1).astype(np.float32)
        got = session.run(None, {"voxels": x})[0]
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        assert got.shape == (batch, 21, 3)
        assert np.std(want) > 1e-3, "outputs too small for a meaningful comparison"
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    assert not list(tmp_path.glob(".*.tmp"))


def test_bad_opset(tmp_path):
    with pytest.raises(ValueError, match="opset"):
        export_onnx(_random_model("dense"), tmp_path / "m.onnx", opset=13)


def test_export_cli(tmp_path, capsys):
    from fastv2c.nn.weights import save_safetensors
    from fastv2c.cli import main
    model = _random_model("dense")
    config = dict(grid=16, cube_mm=200.0, margin=4, joints=21, head="dense",
                  intrinsics=dict(fx=241.42, fy=241.42, cx=160.0, cy=120.0, width=320, height=240),
                  ref_source="com", test_subject=0, augment=None, seed=0)
    save_safetensors(tmp_path / "m.safetensors", model.state_dict(), config)
    assert main(["export", str(tmp_path / "m.safetensors"), str(tmp_path / "m.onnx")]) == 0
    assert "onnxruntime agrees" in capsys.readouterr().out
    session = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    x = (np.random.default_rng(2).random((2, 1, 16, 16, 16)) < 0.1).astype(np.float32)
    with torch.no_grad():
        np.testing.assert_allclose(session.run(None, {"voxels": x})[0], model(torch.from_numpy(x)).numpy(),
                                   rtol=1e-4, atol=1e-5)
    assert main(["export", str(tmp_path / "missing.safetensors"), str(tmp_path / "x.onnx")]) == 2
    assert not (tmp_path / "x.onnx").exists()
    assert "missing.safetensors" in capsys.readouterr().err


def test_missing_onnx_is_explained(tmp_path, capsys, monkeypatch):
    """Without the optional export dependencies the command says what to install."""
    from fastv2c.cli import main
    from fastv2c.cli.demo import DEFAULT_CHECKPOINT
    monkeypatch.setitem(sys.modules, "onnx", None)  # makes `import onnx` raise ImportError
    assert main(["export", str(DEFAULT_CHECKPOINT), str(tmp_path / "m.onnx")]) == 2
    assert "fastv2c[export]" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()
