"""The fast inference path of FastV2CNet: BatchNorm folded into the convs, bf16, channels_last_3d,
``torch.compile`` and CUDA graphs, each optional so the benchmarks can measure every step.

None of these change what the network computes beyond rounding: ``tests/test_inference.py``
checks the fast path against the eager fp32 model in mm.
"""

from __future__ import annotations

import contextlib
import copy

import torch
from torch import nn

from fastv2c.nn.folding import fold_batchnorm
from fastv2c.nn.gather import GatherStem, default_capacity, listing_every_tile
from fastv2c.nn.gather_front import GatherFront
from fastv2c.nn.model import compile_static


@contextlib.contextmanager
def cudnn_autotune(enabled: bool = True):
    """Within the block, cuDNN times its algorithms per conv shape (``cudnn.benchmark``); other flags kept."""
    if not enabled:
        yield
        return
    cudnn = torch.backends.cudnn
    with cudnn.flags(enabled=cudnn.enabled, benchmark=True, deterministic=cudnn.deterministic,
                     allow_tf32=cudnn.allow_tf32):
        yield


def has_triton() -> bool:
    """Whether torch.compile can generate GPU kernels here (inductor needs Triton); without it
    :meth:`FastPredictor.fastest` stays eager instead of failing on its first call."""
    try:
        from torch.utils._triton import has_triton
        return bool(has_triton())
    except Exception:  # a private probe: any failure means no
        return False


def cpu_has_bf16() -> bool:
    """Whether this CPU runs bf16 convolutions natively (AVX512-BF16 or AMX); without them bf16 is
    emulated and slower than float32."""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # private probes; a torch without them gets float32
        return False


#: The torch.compile modes that make CUDA graphs of their own, and the same without.
_WITHOUT_INDUCTOR_GRAPHS = {"max-autotune": "max-autotune-no-cudagraphs", "reduce-overhead": "default"}


def graph_safe_compile_mode(mode: str | None) -> str | None:
    """``mode`` for code that a CUDA graph of the caller's will hold: the same without inductor's own
    CUDA graphs (they would be captured inside the caller's)."""
    return _WITHOUT_INDUCTOR_GRAPHS.get(mode, mode) if mode else mode


class FastPredictor:
    """Wraps a trained FastV2CNet for fast batched inference.

    Args:
        model: a FastV2CNet (any mode; a folded copy is made, the original is untouched).
        device: where to run.
        dtype: ``torch.float32`` or ``torch.bfloat16`` (weights and activations).
        channels_last: use ``torch.channels_last_3d`` memory format.
        fold_bn: fold BatchNorm into the convolutions.
        compile_mode: ``None`` (eager) or a ``torch.compile`` mode such as ``"max-autotune"`` (with
            the listing gather stem, the layers after it are compiled: the stem is not traced). With
            ``cuda_graph`` the predictor's own graph holds the compiled code, so inductor makes none of
            its own (``"max-autotune"`` runs as ``"max-autotune-no-cudagraphs"``, ``"reduce-overhead"``
            as ``"default"``).
        cuda_graph: capture the forward in a CUDA graph per batch size (CUDA only).
        gather_stem: run the first block (the G^3 layers) only on the tiles near the hand
            (:class:`fastv2c.nn.gather.GatherStem`); needs ``fold_bn``; with ``cuda_graph`` only with
            a ``tile_capacity`` (otherwise it lists the tiles with a host synchronisation).
        tile, first: the gather stem's tile side and conv1 form (``"conv"`` or ``"matmul"``).
        tile_capacity: the gather stem's fixed number of tiles per call (see
            :class:`~fastv2c.nn.gather.GatherStem`), so that a CUDA graph can hold it; a call with more
            tiles near the hand than that is run again without the graph (a host synchronisation
            per call checks).
        gather_front: also run the first residual block and its pool only on the tiles the hand
            changes (:class:`fastv2c.nn.gather_front.GatherFront`); needs ``gather_stem``, and
            ``front_capacity`` (its fixed number of tiles per call) exactly when ``tile_capacity`` is given.
        cudnn_benchmark: let cuDNN time its 3D-conv algorithms on the first call of each shape
            (``torch.backends.cudnn.benchmark``, only for this predictor's calls; the shapes are fixed,
            and the gather stem rounds its conv batch sizes to a few buckets).

    ``predictor(x)`` takes ``(N, 1, G, G, G)`` occupancy on ``device`` (any float/uint8 dtype)
    and returns float32 ``(N, F, 3)`` normalised coordinates.
    """

    def __init__(self, model: nn.Module, device="cpu", dtype=torch.float32, channels_last: bool = False,
                 fold_bn: bool = True, compile_mode: str | None = None, cuda_graph: bool = False,
                 cudnn_benchmark: bool = False, gather_stem: bool = False, tile: int = 2, first: str = "conv",
                 tile_capacity: int | None = None, gather_front: bool = False, front_capacity: int | None = None):
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"dtype must be torch.float32 or torch.bfloat16, got {dtype}")
        self.device = torch.device(device)
        if cuda_graph and self.device.type != "cuda":
            raise ValueError("cuda_graph=True needs a CUDA device")
        if gather_stem and cuda_graph and tile_capacity is None:
            raise ValueError("gather_stem=True cannot be captured in a CUDA graph without a tile_capacity (it "
                             "lists the tiles near the hand with a host synchronisation)")
        if tile_capacity is not None and not gather_stem:
            raise ValueError("tile_capacity is the gather stem's: pass gather_stem=True with it")
        if gather_stem and not fold_bn:
            raise ValueError("gather_stem=True needs fold_bn=True (the stem takes folded convolutions)")
        if gather_front and not gather_stem:
            raise ValueError("gather_front=True needs gather_stem=True (it reads the gather stem's output)")
        if gather_front and (front_capacity is None) != (tile_capacity is None):
            raise ValueError("gather_front=True takes a front_capacity exactly when a tile_capacity is given "
                             f"(got tile_capacity={tile_capacity}, front_capacity={front_capacity})")
        if front_capacity is not None and not gather_front:
            raise ValueError("front_capacity is the gather front's: pass gather_front=True with it")
        net = fold_batchnorm(model) if fold_bn else copy.deepcopy(model).eval()
        self.grid = getattr(model, "grid", None)
        self.memory_format = torch.channels_last_3d if channels_last else torch.contiguous_format
        self.gather_stem = bool(gather_stem)
        if self.gather_stem:
            net.stem = GatherStem.from_block(net.stem, net.grid, tile=tile, first=first, capacity=tile_capacity)
        if gather_front:  # the first residual block and its pool move into the stem
            pool = net.trunk[1]
            if not (isinstance(pool, nn.MaxPool3d) and pool.kernel_size in (2, (2, 2, 2))
                    and pool.stride in (2, (2, 2, 2))):
                raise ValueError(f"gather_front=True needs FastV2CNet's trunk (a residual block, then MaxPool3d(2)); "
                                 f"its second layer is {pool}")
            net.stem = GatherFront(net.stem, net.trunk[0], capacity=front_capacity)
            net.trunk = net.trunk[2:]
        self.net = net.to(self.device, dtype=dtype, memory_format=self.memory_format).eval()
        self.dtype = dtype
        # The listing gather stem is not traced (torch.compiler.disable): compiling the net compiles what
        # follows it. With a tile_capacity the stem has no data-dependent shape and is traced with the rest.
        if cuda_graph:
            compile_mode = graph_safe_compile_mode(compile_mode)
        self.forward = compile_static(self.net, compile_mode) if compile_mode else self.net
        self.compile_mode = compile_mode  # the mode the forward was compiled with (None: eager)
        self.cuda_graph = cuda_graph
        self.cudnn_benchmark = bool(cudnn_benchmark)
        self._graphs: dict[tuple, tuple] = {}

    @classmethod
    def fastest(cls, model: nn.Module, device="cuda", compile: bool = True,
                batch_size: int | None = None) -> "FastPredictor":
        """The fastest batch configuration measured for ``device``'s kind (figures: docs/benchmarks.md).

        CUDA: folded BN, bf16, channels_last_3d, cuDNN autotuning, the gather stem with its first conv
        as a matmul, and (``compile=True``, where Triton is installed) the layers after it under
        ``torch.compile`` max-autotune, which compiles on the first call (and once more, a
        dynamic-shape graph, on the first call of a second batch size). At batch 1 use
        :class:`fastv2c.runtime.realtime.RealtimeEstimator` instead (the gather stem synchronises
        with the host).

        ``batch_size`` (CUDA, compiling): the calls' batch size, known in advance. The stem then
        computes a fixed number of tiles (:func:`fastv2c.nn.gather.default_capacity` for that many
        frames), the whole network is compiled and each input shape replays a CUDA graph; a call whose
        frames are near more tiles runs again eagerly, and a larger batch than ``batch_size`` may
        often do so. Ignored on the CPU and without compiling.

        CPU: channels_last_3d and the gather stem, eager (``compile`` is ignored); bf16 where the CPU
        has bf16 instructions (AVX512-BF16 or AMX), else float32.

        Results differ from eager float32 by bf16 rounding (a fraction of a mm; ``tests/test_inference.py``).
        """
        if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, int)
                                       or batch_size < 1):
            raise ValueError(f"batch_size must be a positive integer or None, got {batch_size!r}")
        device = torch.device(device)
        if device.type == "cuda":
            compiling = compile and has_triton()
            fixed = dict(cuda_graph=True, tile_capacity=default_capacity(model.grid, batch_size)) \
                if compiling and batch_size is not None else {}
            return cls(model, device=device, dtype=torch.bfloat16, channels_last=True, cudnn_benchmark=True,
                       gather_stem=True, first="matmul", compile_mode="max-autotune" if compiling else None, **fixed)
        dtype = torch.bfloat16 if cpu_has_bf16() else torch.float32
        return cls(model, device=device, dtype=dtype, channels_last=True, gather_stem=True)

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        if self.gather_stem:  # the stem reads uint8 or float32 occupancy as it is
            x = x.to(self.device, non_blocking=True)
            return (x if x.dtype in (torch.uint8, torch.float32) else x.float()).contiguous()
        return x.to(self.device, dtype=self.dtype, non_blocking=True).contiguous(memory_format=self.memory_format)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with cudnn_autotune(self.cudnn_benchmark):
            return self._call(x)

    @torch.inference_mode()
    def _call(self, x: torch.Tensor) -> torch.Tensor:
        if not self.cuda_graph:
            x = self._prepare(x)
            return self._all_tiles_if_left_out(x, self.forward(x)).float()
        key = tuple(x.shape)
        if key not in self._graphs:
            self._graphs[key] = self._capture(x)
        graph, static_in, static_out = self._graphs[key]
        static_in.copy_(self._prepare(x))
        graph.replay()
        return self._all_tiles_if_left_out(static_in, static_out).float().clone()

    def _all_tiles_if_left_out(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``y``, or when the fixed-capacity gather stem left tiles out of it, ``x`` run again eagerly
        with every tile."""
        if not self.tiles_left_out():
            return y
        with self.all_tiles():
            return self.net(x)  # eager: compiled code would recompile for the listing stem

    def _gathers(self) -> list[nn.Module]:
        """The gather modules in front of the network (the stem, and the front around it)."""
        stem = self.net.stem
        if isinstance(stem, GatherFront):
            return [stem.stem, stem]
        return [stem] if isinstance(stem, GatherStem) else []

    def tiles_left_out(self) -> int:
        """How many tiles near the hands the last call's fixed-capacity gather modules left out (0 without
        one; a host synchronisation)."""
        counts = [m.overflow for m in self._gathers() if m.capacity is not None]
        return int(torch.stack(counts).sum()) if counts else 0

    @contextlib.contextmanager
    def all_tiles(self):
        """A context: within it the gather modules list every tile near the hands (no fixed capacity)."""
        with contextlib.ExitStack() as stack:
            for m in self._gathers():
                stack.enter_context(listing_every_tile(m))
            yield

    def _capture(self, x: torch.Tensor):
        static_in = self._prepare(x).clone()
        stream = torch.cuda.Stream(self.device)
        stream.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(stream):
            for _ in range(3):  # warm-up: cuDNN picks its algorithms outside the capture
                self.forward(static_in)
        torch.cuda.current_stream(self.device).wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=stream):  # the warm-up's stream: Warp has seen it already
            static_out = self.forward(static_in)
        return graph, static_in, static_out


def flops_per_frame(model: nn.Module, grid: int | None = None) -> int:
    """Forward FLOPs of one frame, counted by torch's FLOP counter on the CPU (2 per MAC)."""
    from torch.utils.flop_counter import FlopCounterMode

    grid = grid or model.grid
    net = copy.deepcopy(model).cpu().eval()
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        net(torch.zeros(1, 1, grid, grid, grid))
    return int(counter.get_total_flops())
