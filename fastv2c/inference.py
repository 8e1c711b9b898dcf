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
from torch.nn.utils.fusion import fuse_conv_bn_eval


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` (eval mode) with every Conv3d/ConvTranspose3d -> BatchNorm3d pair fused.

    Works on ``nn.Sequential`` children anywhere in the module tree (FastV2CNet's layout);
    the folded BatchNorm is replaced by ``nn.Identity``.
    """
    model = copy.deepcopy(model).eval()
    for module in model.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules.keys())
        for a, b in zip(names, names[1:]):
            conv, bn = module._modules[a], module._modules[b]
            if isinstance(bn, nn.BatchNorm3d) and isinstance(conv, (nn.Conv3d, nn.ConvTranspose3d)):
                module._modules[a] = fuse_conv_bn_eval(conv, bn, transpose=isinstance(conv, nn.ConvTranspose3d))
                module._modules[b] = nn.Identity()
    return model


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


def _has_triton() -> bool:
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


class FastPredictor:
    """Wraps a trained FastV2CNet for fast batched inference.

    Args:
        model: a FastV2CNet (any mode; a folded copy is made, the original is untouched).
        device: where to run.
        dtype: ``torch.float32`` or ``torch.bfloat16`` (weights and activations).
        channels_last: use ``torch.channels_last_3d`` memory format.
        fold_bn: fold BatchNorm into the convolutions.
        compile_mode: ``None`` (eager) or a ``torch.compile`` mode such as ``"max-autotune"`` (with a
            sparse stem, the layers after the stem are compiled).
        cuda_graph: capture the forward in a CUDA graph per batch size (CUDA only).
        sparse_input: compute the first conv from the occupied voxels only
            (:class:`fastv2c.occupancy_conv.OccupancyConv3d`, plain torch); not with ``cuda_graph``.
        sparse_stem: compute the first block (the 88^3 layers) only near the hand; needs ``fold_bn``,
            the rest runs as above. ``True`` or ``"warp"``: Warp kernels (:mod:`fastv2c.sparse_stem`);
            ``"gather"``: torch convs on the gathered patches near the hand (:mod:`fastv2c.gather_stem`,
            not with ``cuda_graph``).
        stem_options: options of the stem (``mode``; ``tile``, ``first``), see
            :class:`fastv2c.sparse_stem.SparseStemNet`.
        cudnn_benchmark: let cuDNN time its 3D-conv algorithms on the first call of each shape
            (``torch.backends.cudnn.benchmark``, only for this predictor's calls; the shapes are fixed,
            and the gather stem rounds its conv batch sizes to a few buckets).

    ``predictor(x)`` takes ``(N, 1, G, G, G)`` occupancy on ``device`` (any float/uint8 dtype)
    and returns float32 ``(N, F, 3)`` normalised coordinates.
    """

    def __init__(self, model: nn.Module, device="cpu", dtype=torch.float32, channels_last: bool = False,
                 fold_bn: bool = True, compile_mode: str | None = None, cuda_graph: bool = False,
                 cudnn_benchmark: bool = False, sparse_stem: bool | str = False, sparse_input: bool = False,
                 stem_options: dict | None = None):
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"dtype must be torch.float32 or torch.bfloat16, got {dtype}")
        self.device = torch.device(device)
        if cuda_graph and self.device.type != "cuda":
            raise ValueError("cuda_graph=True needs a CUDA device")
        if sparse_input and (cuda_graph or sparse_stem):
            raise ValueError("sparse_input=True cannot be captured in a CUDA graph (it finds the occupied voxels "
                             "on the host) and is an alternative to sparse_stem")
        stem = "warp" if sparse_stem is True else sparse_stem or None
        if stem not in (None, "warp", "gather"):
            raise ValueError(f"sparse_stem must be False, True, 'warp' or 'gather', got {sparse_stem!r}")
        if stem == "gather" and cuda_graph:
            raise ValueError("sparse_stem='gather' cannot be captured in a CUDA graph (it lists the tiles near "
                             "the hand with a host synchronisation); use sparse_stem='warp'")
        if sparse_stem and not fold_bn:
            raise ValueError("sparse_stem=True needs fold_bn=True (the stem kernels take folded convolutions)")
        net = fold_batchnorm(model) if fold_bn else copy.deepcopy(model).eval()
        self.grid = getattr(model, "grid", None)
        self.memory_format = torch.channels_last_3d if channels_last else torch.contiguous_format
        self.sparse_stem = stem
        if sparse_input:
            from .occupancy_conv import OccupancyConv3d
            if not isinstance(net.features[0], OccupancyConv3d):
                net.features[0] = OccupancyConv3d.from_conv(net.features[0])
        if self.sparse_stem:
            from .sparse_stem import SparseStemNet
            # The Warp stem keeps float32 weights; the gather stem and the tail follow dtype/format below.
            net = SparseStemNet(net, stem, **(stem_options or {}))
        self.net = net.to(self.device, dtype=dtype, memory_format=self.memory_format).eval()
        self.dtype = dtype
        if compile_mode and self.sparse_stem:
            # The stems stay eager (Warp launches; a data-dependent tile list): compile the layers after them.
            self.net.tail = torch.compile(self.net.tail, mode=compile_mode)
            self.forward = self.net
        else:
            self.forward = torch.compile(self.net, mode=compile_mode) if compile_mode else self.net
        self.cuda_graph = cuda_graph
        self.cudnn_benchmark = bool(cudnn_benchmark)
        self._graphs: dict[tuple, tuple] = {}

    @classmethod
    def fastest(cls, model: nn.Module, device="cuda", compile: bool = True) -> "FastPredictor":
        """The fastest batch configuration measured for ``device``'s kind (docs/benchmarks.md).

        CUDA: folded BN, bf16, channels_last_3d, cuDNN autotuning, the gather stem with its first conv
        as a matmul, and (``compile=True``, where Triton is installed) the layers after it under
        ``torch.compile`` max-autotune:
        0.181 ms a frame at batch 64 on an H100, against 0.822 eager fp32; about 8 s of compilation on
        the first call, and once more (a dynamic-shape graph) on the first call of a second batch size. Results differ from fp32 by bf16 rounding (a fraction of a mm;
        ``tests/test_inference.py``). At batch 1 use
        :class:`fastv2c.realtime.RealtimeEstimator` instead (the gather stem synchronises with the host).

        CPU: channels_last_3d and the gather stem, eager (``compile`` is ignored); bf16 where the CPU
        has bf16 instructions (AVX512-BF16 or AMX), else float32. On 2 cores of a Xeon with AMX, batch 4
        at 88^3: about 31 ms a frame in bf16, 105 in float32, against 230-280 for the eager float32
        model (docs/benchmarks.md).
        """
        device = torch.device(device)
        if device.type == "cuda":
            return cls(model, device=device, dtype=torch.bfloat16, channels_last=True, cudnn_benchmark=True,
                       sparse_stem="gather", stem_options={"first": "matmul"},
                       compile_mode="max-autotune" if compile and _has_triton() else None)
        dtype = torch.bfloat16 if cpu_has_bf16() else torch.float32
        return cls(model, device=device, dtype=dtype, channels_last=True, sparse_stem="gather")

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        if self.sparse_stem:  # the stems read uint8 or float32 occupancy as it is
            x = x.to(self.device, non_blocking=True)
            return (x if x.dtype in (torch.uint8, torch.float32) else x.float()).contiguous()
        return x.to(self.device, dtype=self.dtype, non_blocking=True).contiguous(memory_format=self.memory_format)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with cudnn_autotune(self.cudnn_benchmark):
            return self._call(x)

    @torch.inference_mode()
    def _call(self, x: torch.Tensor) -> torch.Tensor:
        if not self.cuda_graph:
            return self.forward(self._prepare(x)).float()
        key = tuple(x.shape)
        if key not in self._graphs:
            self._graphs[key] = self._capture(x)
        graph, static_in, static_out = self._graphs[key]
        static_in.copy_(self._prepare(x))
        graph.replay()
        return static_out.float().clone()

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
