"""The network on the CPU through other inference engines: ONNX Runtime and OpenVINO beside torch.

On CPUs without bf16 instructions torch's 3D convolutions are far from the best the hardware
allows; the same network exported to ONNX (:mod:`fastv2c.runtime.export`) runs faster under ONNX
Runtime or OpenVINO (figures: docs/benchmarks.md). Each engine is a callable
``(N, 1, G, G, G) float32 occupancy -> (N, J, 3) float32 normalised targets``, built from a
FastV2CNet; the engines are optional (``fastv2c[export]`` has ONNX Runtime, ``fastv2c[openvino]``
OpenVINO) and imported only when asked for.

The ``-sparse`` engines skip most of the dense work of the first two blocks: the first block's two
G^3 convolutions and the first residual block (together about three quarters of the network's
FLOPs, on a grid the hand fills a small part of) run only where the hand changes their outputs
(:class:`fastv2c.runtime.sparse_front.SparseFront`, folded BatchNorm, float32, C++), and the graph
after them (the tail, input ``(1, G/4, G/4, G/4, 32)`` channels last) is exported to the engine. The
joints are the dense network's up to float32 rounding.
"""

from __future__ import annotations

import io
import logging
import warnings

import numpy as np
import torch

ENGINES = ("torch", "torch-sparse", "onnxruntime", "openvino", "onnxruntime-sparse", "openvino-sparse",
           "openvino-sparse-int8")
#: ``"auto"`` takes the first of these that is installed: the order measured fastest on the CPU
#: (docs/results/cpu-2core/bench_live_cpu_engines.json). Float32 only: an int8 engine is asked for by name.
AUTO_ORDER = ("openvino-sparse", "onnxruntime-sparse", "openvino", "onnxruntime", "torch-sparse", "torch")


def package_of(engine: str) -> str:
    """The Python package an engine runs on (``"openvino-sparse-int8"`` -> ``"openvino"``)."""
    return engine.removesuffix("-int8").removesuffix("-sparse")


def needs_calibration(engine: str) -> bool:
    """Whether ``engine`` is quantized (int8), so :func:`make_engine` needs calibration grids."""
    return engine.endswith("-int8")


def installed(engine: str) -> bool:
    """Whether ``engine``'s packages can be imported (an int8 engine also needs NNCF)."""
    import importlib.util

    if engine == "torch":
        return True
    packages = [package_of(engine)] + (["nncf"] if needs_calibration(engine) else [])
    return all(importlib.util.find_spec(p) is not None for p in packages)


def resolve(engine: str) -> str:
    """``"auto"`` -> the fastest installed engine (:data:`AUTO_ORDER`); a named one is checked to exist."""
    if engine == "auto":
        return next(e for e in AUTO_ORDER if installed(e))
    if engine not in ENGINES:
        raise ValueError(f"network engine must be 'auto' or one of {ENGINES}, got {engine!r}")
    if not installed(engine):
        extra = "int8" if needs_calibration(engine) else "export" if package_of(engine) == "onnxruntime" else "openvino"
        raise ImportError(f"network engine {engine!r} is not installed: pip install 'fastv2c[{extra}]'")
    return engine


def onnx_bytes(model: torch.nn.Module, grid: int, example: torch.Tensor | None = None) -> bytes:
    """``model`` as an ONNX graph in memory (the same export as ``fastv2c export``, batch fixed to 1);
    ``example``: its input (default a ``(1, 1, grid, grid, grid)`` occupancy grid)."""
    from fastv2c.runtime.export import INPUT_NAME, MIN_OPSET, OUTPUT_NAME

    buf = io.BytesIO()
    model = model.eval().cpu()
    if example is None:
        example = torch.zeros(1, 1, grid, grid, grid)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(model, (example,), buf, dynamo=False, opset_version=MIN_OPSET,
                          input_names=[INPUT_NAME], output_names=[OUTPUT_NAME])
    return buf.getvalue()


class _TailChannelsLast(torch.nn.Module):
    """FastV2CNet after its first residual block's pool, fed :class:`~fastv2c.runtime.sparse_front.SparseFront`'s
    channels-last ``(N, s, s, s, 32)`` output (the permute is in the graph: the engine reorders the input
    into its own layout anyway)."""

    def __init__(self, trunk: torch.nn.Module, head: torch.nn.Module):
        super().__init__()
        self.trunk, self.head = trunk, head

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(y.permute(0, 4, 1, 2, 3)))


def split_front(model: torch.nn.Module, grid: int, threads: int = 1):
    """``(front, tail)`` of a FastV2CNet with BatchNorm folded: its first block, first residual block and
    pool where the hand changes them (:class:`~fastv2c.runtime.sparse_front.SparseFront`, float32, CPU)
    and the rest, which takes the front's channels-last ``(N, G/4, G/4, G/4, 32)`` output."""
    from fastv2c.nn.folding import fold_batchnorm
    from fastv2c.nn.model import Residual3d
    from fastv2c.runtime.sparse_front import SparseFront

    net = fold_batchnorm(model).cpu().float()
    trunk = getattr(net, "trunk", None)
    if not (all(hasattr(net, a) for a in ("stem", "head")) and isinstance(trunk, torch.nn.Sequential)
            and len(trunk) > 2 and isinstance(trunk[0], Residual3d) and isinstance(trunk[1], torch.nn.MaxPool3d)):
        raise ValueError("a -sparse engine needs a FastV2CNet (stem, trunk starting with a residual block "
                         "and a pool, head)")
    return SparseFront(net.stem, trunk[0], grid, threads=threads), _TailChannelsLast(trunk[2:], net.head).eval()


def _ort_session(graph: bytes, threads: int):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = int(threads), 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Idle intra-op threads would spin between calls on the cores the rest of the frame needs.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])


def _openvino_compiled(graph, threads: int):
    """``graph`` (ONNX bytes or an ``openvino.Model``) compiled for the CPU, float32 where not quantized."""
    import openvino as ov

    core = ov.Core()
    model = core.read_model(model=graph) if isinstance(graph, bytes) else graph
    return core.compile_model(model, "CPU",
                              {"INFERENCE_NUM_THREADS": int(threads), "PERFORMANCE_HINT": "LATENCY",
                               "INFERENCE_PRECISION_HINT": "f32"})


class OnnxRuntimeEngine:
    """The network under ONNX Runtime's CPU execution provider with ``threads`` intra-op threads."""

    name = "onnxruntime"
    precision = "float32"

    def __init__(self, model: torch.nn.Module, grid: int, threads: int = 1):
        from fastv2c.runtime.export import INPUT_NAME, OUTPUT_NAME
        self.session = _ort_session(onnx_bytes(model, grid), threads)
        self._in, self._out = INPUT_NAME, OUTPUT_NAME

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.session.run([self._out], {self._in: np.ascontiguousarray(x, np.float32)})[0]


class OpenVinoEngine:
    """The network compiled by OpenVINO for the CPU (latency hint, float32, ``threads`` threads)."""

    name = "openvino"
    precision = "float32"

    def __init__(self, model: torch.nn.Module, grid: int, threads: int = 1):
        compiled = _openvino_compiled(onnx_bytes(model, grid), threads)
        self._request = compiled.create_infer_request()
        self._output = compiled.output(0)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self._request.infer({0: np.ascontiguousarray(x, np.float32)})[self._output].copy()


#: Tail layers an int8 engine keeps in float32 (ONNX node-name patterns): the 1x1 convolution to the
#: joints' maps and the head (the soft-argmax over them); every other tail convolution is int8. The
#: first blocks, which read the raw occupancy, are float32 in SparseFront.
INT8_FLOAT_LAYERS = (r"/trunk/trunk\.19/.*", r"/head/.*")


def quantized_tail(graph: bytes, inputs: list, keep_float=INT8_FLOAT_LAYERS):
    """The tail's ONNX ``graph`` quantized to int8 by NNCF's post-training quantization (an
    ``openvino.Model``), its activation ranges calibrated on ``inputs`` (the first block's outputs
    of generator frames); the layers matching ``keep_float`` (regular expressions of node names)
    stay float32."""
    import hashlib

    import nncf
    import openvino as ov

    if not inputs:
        raise ValueError("calibration must hold at least one occupancy grid")
    # The same graph, calibration and scope give the same model: quantize once per process
    # (a live pipeline builds an estimator per camera, a benchmark one per run).
    key = hashlib.sha256(graph + repr(tuple(keep_float or ())).encode())
    for x in inputs:
        key.update(np.ascontiguousarray(x).tobytes())
    key = key.hexdigest()
    if key in _QUANTIZED:
        return _QUANTIZED[key].clone()
    model = ov.Core().read_model(model=graph)
    scope = nncf.IgnoredScope(patterns=list(keep_float), validate=False) if keep_float else None
    log = logging.getLogger("nncf")
    level = log.level
    log.setLevel(logging.WARNING)  # NNCF reports every layer it leaves alone and its progress at INFO
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # NNCF's notices about its own optional back ends
            quantized = nncf.quantize(model, nncf.Dataset(inputs), subset_size=len(inputs),
                                      preset=nncf.QuantizationPreset.PERFORMANCE, ignored_scope=scope)
    finally:
        log.setLevel(level)
    while len(_QUANTIZED) >= 4:
        _QUANTIZED.pop(next(iter(_QUANTIZED)))
    _QUANTIZED[key] = quantized
    return quantized.clone()


_QUANTIZED: dict = {}  # sha256 of (graph, scope, calibration) -> quantized openvino.Model


def _torch_runner(tail: torch.nn.Module):
    """The tail eager on torch's CPU threads: channels-last NumPy input -> NumPy output."""
    tail = tail.to(memory_format=torch.channels_last_3d)

    @torch.no_grad()
    def run(x: np.ndarray) -> np.ndarray:
        return tail(torch.from_numpy(x)).numpy()
    return run


class SparseEngine:
    """The first blocks where the hand changes them, the tail under ONNX Runtime or OpenVINO.

    :class:`~fastv2c.runtime.sparse_front.SparseFront` computes the first block and the first residual
    block at the positions the hand changes (C++, ``threads`` threads); the engine runs the dense tail.
    ``package``: ``"onnxruntime"``, ``"openvino"`` or ``"torch"`` (the tail eager in float32, channels
    last, on torch's intra-op threads); ``threads``: the engine's threads too.
    ``calibration``: occupancy grids to quantize the tail to int8 with (OpenVINO only).
    :attr:`last_ms` holds the ``front`` and ``tail`` milliseconds of the last call.
    """

    def __init__(self, model: torch.nn.Module, grid: int, threads: int = 1, package: str = "openvino",
                 calibration=None):
        if package not in ("onnxruntime", "openvino", "torch"):
            raise ValueError(f"package must be 'onnxruntime', 'openvino' or 'torch', got {package!r}")
        if calibration is not None and package != "openvino":
            raise ValueError("an int8 tail (calibration=...) is quantized by NNCF for OpenVINO; "
                             "pass package='openvino'")
        self.name = f"{package}-sparse" + ("-int8" if calibration is not None else "")
        self.precision = "float32" if calibration is None else "int8 tail (first blocks float32)"
        self.front, tail = split_front(model, grid, threads=threads)
        self._tail = _torch_runner(tail) if package == "torch" else self._exported(tail, package, threads, calibration)
        self.last_ms = {}

    def _exported(self, tail: torch.nn.Module, package: str, threads: int, calibration):
        """``tail`` exported to ``package`` (quantized to int8 on the front's outputs of ``calibration``)."""
        s = self.front.grid // 4
        graph = onnx_bytes(tail, self.front.grid, example=torch.zeros(1, s, s, s, tail.trunk[0].body[0].in_channels))
        if calibration is not None:
            graph = quantized_tail(graph, [self.first_blocks(x).copy() for x in calibration])
        return self._runner(package, graph, threads)

    @staticmethod
    def _runner(package: str, graph: bytes, threads: int):
        """A callable running ``graph`` on a NumPy input under ``package``, returning its first output."""
        if package == "openvino":
            compiled = _openvino_compiled(graph, threads)
            request, output = compiled.create_infer_request(), compiled.output(0)
            return lambda x: request.infer([x])[output].copy()
        from fastv2c.runtime.export import INPUT_NAME
        session = _ort_session(graph, threads)
        return lambda x: session.run(None, {INPUT_NAME: x})[0]

    def first_blocks(self, x: np.ndarray) -> np.ndarray:
        """The front's ``(1, G/4, G/4, G/4, 32)`` float32 output (channels last) for occupancy ``x``
        ``(1, 1, G, G, G)`` (reused by the next call)."""
        return self.front(x)[None]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        import time

        g = self.front.grid
        if np.shape(x) != (1, 1, g, g, g):
            raise ValueError(f"a -sparse engine takes one grid of shape (1, 1, {g}, {g}, {g}), got {np.shape(x)}")
        t0 = time.perf_counter()
        y = self.first_blocks(x)
        t1 = time.perf_counter()
        out = self._tail(y)
        self.last_ms = {"front": (t1 - t0) * 1e3, "tail": (time.perf_counter() - t1) * 1e3}
        return out


def make_engine(engine: str, model: torch.nn.Module, grid: int, threads: int = 1, calibration=None):
    """An ONNX Runtime or OpenVINO engine for ``model`` (``engine`` resolved by :func:`resolve`);
    ``None`` for ``"torch"`` (the caller keeps its torch predictor). ``calibration``: ``(1, 1, G, G, G)``
    occupancy grids of generator frames, which an int8 engine (:func:`needs_calibration`) requires."""
    engine = resolve(engine)
    if engine == "torch":
        return None
    if needs_calibration(engine):
        if calibration is None:
            raise ValueError(f"network engine {engine!r} is quantized: pass calibration grids")
        return SparseEngine(model, grid, threads, package=package_of(engine), calibration=list(calibration))
    if engine.endswith("-sparse"):
        return SparseEngine(model, grid, threads, package=package_of(engine))
    return (OnnxRuntimeEngine if engine == "onnxruntime" else OpenVinoEngine)(model, grid, threads)


__all__ = ["ENGINES", "AUTO_ORDER", "installed", "package_of", "needs_calibration", "quantized_tail", "resolve",
           "make_engine", "onnx_bytes", "split_front", "OnnxRuntimeEngine", "OpenVinoEngine", "SparseEngine"]
