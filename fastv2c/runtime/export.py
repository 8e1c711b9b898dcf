"""``fastv2c export CHECKPOINT model.onnx``: the network as ONNX (opset 17+, dynamic batch).

The ONNX graph is the network alone: input ``voxels`` ``(N, 1, G, G, G)`` float32 occupancy,
output ``target`` ``(N, 21, 3)`` in the normalised target space of :mod:`fastv2c.spec`. Map it
to millimetres with :func:`fastv2c.voxel.reference.target_to_joints` (identity augmentation) and the
frame's reference point; the checkpoint's config (grid, cube, reference source, ...) is stored in
the model's ``metadata_props`` under ``fastv2c_config`` so the ONNX file is self-describing.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from fastv2c.files import check_file_target, writing

MIN_OPSET = 17
INPUT_NAME = "voxels"
OUTPUT_NAME = "target"


def _require(module: str):
    """Import an optional export dependency, or say how to install it."""
    import importlib
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"fastv2c export needs {module}: pip install 'fastv2c[export]' (onnx and onnxruntime)") from None


def export_onnx(model: torch.nn.Module, path, *, grid: int | None = None, opset: int = MIN_OPSET,
                config: dict | None = None, verify: bool = True, atol: float = 1e-4) -> Path:
    """Write ``model`` (a FastV2CNet) to ``path`` as ONNX with a dynamic batch axis; returns the path.

    Args:
        grid: input side G (default ``model.grid``).
        opset: ONNX opset, at least 17.
        config: JSON-able dict stored in the ONNX metadata (``fastv2c_config``).
        verify: run the file with onnxruntime on a batch of 2 and compare with torch (within ``atol``).
    """
    onnx = _require("onnx")

    if isinstance(opset, bool) or not isinstance(opset, int) or opset < MIN_OPSET:
        raise ValueError(f"opset must be an integer >= {MIN_OPSET}, got {opset!r}")
    g = int(grid if grid is not None else getattr(model, "grid"))
    path = check_file_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    model = model.eval().cpu()
    example = torch.zeros(1, 1, g, g, g)
    try:
        with writing(path, rename=True):  # a full or read-only disk names the file, not its temp copy
            with warnings.catch_warnings():
                # The TorchScript exporter is deprecated in favour of dynamo, which needs onnxscript (not a dependency).
                warnings.simplefilter("ignore")
                torch.onnx.export(model, (example,), str(tmp), dynamo=False, opset_version=opset,
                                  input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                                  dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}})
            proto = onnx.load(str(tmp))
            if config is not None:
                entry = proto.metadata_props.add()
                entry.key, entry.value = "fastv2c_config", json.dumps(config, default=str)
            onnx.checker.check_model(proto)
            onnx.save(proto, str(tmp))
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    if verify:
        max_diff = compare_with_torch(model, tmp, batch=2)
        if not max_diff <= atol:
            tmp.unlink(missing_ok=True)
            raise RuntimeError(f"ONNX export disagrees with torch: max |difference| {max_diff:.3g} > {atol}")
    os.replace(tmp, path)
    return path


def compare_with_torch(model: torch.nn.Module, onnx_path, batch: int = 2, seed: int = 0) -> float:
    """Max absolute difference between onnxruntime and torch on a random occupancy batch."""
    ort = _require("onnxruntime")

    g = int(model.grid)
    rng = np.random.default_rng(seed)
    x = (rng.random((batch, 1, g, g, g)) < 0.05).astype(np.float32)
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
    with torch.no_grad():
        want = model.eval().cpu()(torch.from_numpy(x)).numpy()
    if got.shape != want.shape:
        raise RuntimeError(f"ONNX output shape {got.shape} differs from torch {want.shape}")
    return float(np.max(np.abs(got - want)))
