"""The network on the CPU through other inference engines: ONNX Runtime and OpenVINO beside torch.

On CPUs without bf16 instructions torch's 3D convolutions are far from the best the hardware
allows; the same network exported to ONNX (:mod:`fastv2c.runtime.export`) runs faster under ONNX
Runtime or OpenVINO (figures: docs/benchmarks.md). Each engine is a callable
``(N, 1, G, G, G) float32 occupancy -> (N, J, 3) float32 normalised targets``, built from a
FastV2CNet; the engines are optional (``fastv2c[export]`` has ONNX Runtime, ``fastv2c[openvino]``
OpenVINO) and imported only when asked for.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch

ENGINES = ("torch", "onnxruntime", "openvino")
#: ``"auto"`` takes the first of these that is installed: the order measured fastest on the CPU.
AUTO_ORDER = ("openvino", "onnxruntime", "torch")


def installed(engine: str) -> bool:
    """Whether ``engine``'s package can be imported."""
    import importlib.util

    if engine == "torch":
        return True
    return importlib.util.find_spec(engine) is not None


def resolve(engine: str) -> str:
    """``"auto"`` -> the fastest installed engine (:data:`AUTO_ORDER`); a named one is checked to exist."""
    if engine == "auto":
        return next(e for e in AUTO_ORDER if installed(e))
    if engine not in ENGINES:
        raise ValueError(f"network engine must be 'auto' or one of {ENGINES}, got {engine!r}")
    if not installed(engine):
        extra = "export" if engine == "onnxruntime" else "openvino"
        raise ImportError(f"network engine {engine!r} is not installed: pip install 'fastv2c[{extra}]'")
    return engine


def onnx_bytes(model: torch.nn.Module, grid: int) -> bytes:
    """``model`` as an ONNX graph in memory (the same export as ``fastv2c export``, batch fixed to 1)."""
    from fastv2c.runtime.export import INPUT_NAME, MIN_OPSET, OUTPUT_NAME

    buf = io.BytesIO()
    model = model.eval().cpu()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(model, (torch.zeros(1, 1, grid, grid, grid),), buf, dynamo=False, opset_version=MIN_OPSET,
                          input_names=[INPUT_NAME], output_names=[OUTPUT_NAME])
    return buf.getvalue()


class OnnxRuntimeEngine:
    """The network under ONNX Runtime's CPU execution provider with ``threads`` intra-op threads."""

    name = "onnxruntime"

    def __init__(self, model: torch.nn.Module, grid: int, threads: int = 1):
        import onnxruntime as ort

        from fastv2c.runtime.export import INPUT_NAME, OUTPUT_NAME
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = int(threads), 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(onnx_bytes(model, grid), options, providers=["CPUExecutionProvider"])
        self._in, self._out = INPUT_NAME, OUTPUT_NAME

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.session.run([self._out], {self._in: np.ascontiguousarray(x, np.float32)})[0]


class OpenVinoEngine:
    """The network compiled by OpenVINO for the CPU (latency hint, float32, ``threads`` threads)."""

    name = "openvino"

    def __init__(self, model: torch.nn.Module, grid: int, threads: int = 1):
        import openvino as ov

        core = ov.Core()
        compiled = core.compile_model(core.read_model(model=onnx_bytes(model, grid)), "CPU",
                                      {"INFERENCE_NUM_THREADS": int(threads), "PERFORMANCE_HINT": "LATENCY",
                                       "INFERENCE_PRECISION_HINT": "f32"})
        self._request = compiled.create_infer_request()
        self._output = compiled.output(0)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self._request.infer({0: np.ascontiguousarray(x, np.float32)})[self._output].copy()


def make_engine(engine: str, model: torch.nn.Module, grid: int, threads: int = 1):
    """An ONNX Runtime or OpenVINO engine for ``model`` (``engine`` resolved by :func:`resolve`);
    ``None`` for ``"torch"`` (the caller keeps its torch predictor)."""
    engine = resolve(engine)
    if engine == "torch":
        return None
    return (OnnxRuntimeEngine if engine == "onnxruntime" else OpenVinoEngine)(model, grid, threads)


__all__ = ["ENGINES", "AUTO_ORDER", "installed", "resolve", "make_engine", "onnx_bytes", "OnnxRuntimeEngine",
           "OpenVinoEngine"]
