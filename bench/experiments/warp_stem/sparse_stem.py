"""FastV2CNet inference with a sparse first block: the 88^3 layers computed only near the hand.

An experiment, outside the package (it was ``fastv2c.sparse_stem``): ``bench_warp_stem.py`` beside it
times it on a GPU and ``test_sparse_stem.py`` checks it (``pytest bench/experiments/warp_stem``). Its
kernels are the sibling module ``stem_kernels``; importing this module puts its folder on ``sys.path``.

FastV2CNet spends most of its forward time in its first block (two 3x3x3 convs at 88^3 and the
first max-pool: about 75% on an H100 with cuDNN), yet almost every voxel there is empty: an
MSRA-like frame occupies about 0.6% of the grid. :class:`SparseStemNet` replaces that block (the
network's ``stem``) with two Warp kernels (:mod:`stem_kernels`): a 2x2x2 occupancy pre-pass, then one
thread per pooled voxel that either reads a tabulated constant (no occupied voxel within reach: the
value is the biases passed through the layers, which depends only on the grid faces it touches) or
computes the two convolutions in float32. The ``trunk`` and ``head`` run unchanged in torch.

Inference only (no gradients), BatchNorm folded (eval mode). ``SparseStemNet(net)(x)`` equals
``net(x)`` up to float32 rounding; ``test_sparse_stem.py`` checks both against each other. The
package's own fast first block is :class:`fastv2c.nn.gather.GatherStem` (plain torch).
"""

from __future__ import annotations

import os
import sys
import threading

import torch
from torch import nn

# stem_kernels is a sibling module, not part of the package: make it importable however this one was found.
_HERE = os.path.dirname(os.path.abspath(__file__))
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

_lock = threading.Lock()
_stem = None
_streams: dict = {}


def stem_kernels():
    """The stem kernel module (imports and initialises Warp, with the project's kernel cache)."""
    global _stem
    if _stem is None:
        from fastv2c.voxel.warp import kernels
        kernels()  # Warp imported and initialised with fastv2c's cache folder and log level
        with _lock:
            if _stem is None:
                import warp as wp
                import stem_kernels as k
                for dtype in (wp.uint8, wp.float32):
                    wp.overload(k.coarse_occupancy, {"x": wp.array4d(dtype=dtype)})
                    wp.overload(k.stem_forward, {"x": wp.array4d(dtype=dtype)})
                    wp.overload(k.stem_work, {"x": wp.array4d(dtype=dtype)})
                    wp.overload(k.stem_voxels, {"x": wp.array4d(dtype=dtype)})
                _stem = k
    return _stem


def _wp(t: torch.Tensor, dtype=None):
    """A Warp view of a torch tensor (no copy)."""
    import warp as wp
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


def _device_and_stream(device: torch.device):
    """The Warp device for a torch device, and on CUDA the Warp view of torch's current stream
    (cached per stream, so that a CUDA graph capture finds the one its warm-up created)."""
    import warp as wp
    if device.type == "cpu":
        return "cpu", None
    if device.type != "cuda":
        raise ValueError(f"the Warp stem runs on CPU or CUDA tensors, got device {device}")
    ts = torch.cuda.current_stream(device)
    key = (device.index, ts.cuda_stream)
    if key not in _streams:
        _streams[key] = wp.stream_from_torch(ts)
    stream = _streams[key]
    return stream.device, stream


def stem_convs(stem: nn.Module):
    """``(conv1, conv2)`` of a folded FastV2CNet's ``stem``, checked layer by layer.

    ``stem`` is the dense first block (children ``conv1 bn1 relu1 conv2 bn2 relu2 pool``) after
    :func:`fastv2c.nn.folding.fold_batchnorm`, which replaces the BatchNorms by ``nn.Identity``.
    """
    layers = [m for m in stem.children() if not isinstance(m, nn.Identity)] if isinstance(stem, nn.Sequential) else []
    kinds = [type(m) for m in layers]
    if kinds != [nn.Conv3d, nn.ReLU, nn.Conv3d, nn.ReLU, nn.MaxPool3d] or not hasattr(stem, "conv1"):
        raise ValueError("SparseStemNet needs a FastV2CNet with BatchNorm folded (fastv2c.nn.folding.fold_batchnorm); "
                         f"its stem is {[k.__name__ for k in kinds] or type(stem).__name__}")
    c1, c2, pool = stem.conv1, stem.conv2, stem.pool
    if c1.in_channels != 1 or c1.out_channels != 16 or c2.in_channels != 16 or c2.out_channels != 16:
        raise ValueError("SparseStemNet supports the 1 -> 16 -> 16 first block of FastV2CNet")
    for c in (c1, c2):
        if c.kernel_size != (3, 3, 3) or c.padding != (1, 1, 1) or c.stride != (1, 1, 1) or c.bias is None:
            raise ValueError("SparseStemNet expects 3x3x3 convolutions with padding 1, stride 1 and a bias")
    if pool.kernel_size not in (2, (2, 2, 2)) or pool.stride not in (2, (2, 2, 2)):
        raise ValueError("SparseStemNet expects a 2x2x2 max-pool with stride 2")
    return c1, c2


class SparseStem:
    """The first block as Warp kernels: ``(N, 1, G, G, G)`` occupancy -> ``(N, 16, G/2, G/2, G/2)``.

    The output is float32 in ``channels_last_3d`` memory order. Weights are copied (float32) from
    the folded convs at construction and to each device on its first call. Not traced by
    ``torch.compile`` (Warp launches): a compiled network runs it eagerly and compiles what follows.
    """

    #: ``"voxel"``: empty blocks written by one kernel that also lists the others, which a second
    #: kernel computes with a thread per voxel (8 a block, pooled by atomic max); ``"compact"``: the
    #: same list, a thread per block; ``"simple"``: one kernel, near and empty blocks sharing warps.
    #: All three give the same values (float32, fixed summation order per voxel).
    MODES = ("voxel", "compact", "simple")

    def __init__(self, conv1: nn.Conv3d, conv2: nn.Conv3d, grid: int, mode: str = "voxel"):
        if mode not in self.MODES:
            raise ValueError(f"mode must be one of {self.MODES}, got {mode!r}")
        self.mode = mode
        self.grid = int(grid)
        if self.grid % 2:
            raise ValueError(f"grid must be even for the 2x2x2 pool, got {grid}")
        with torch.no_grad():
            w1 = conv1.weight.detach().float().cpu()          # (16, 1, 3, 3, 3)
            b1 = conv1.bias.detach().float().cpu().clone()  # copies: later edits of the convs do not leak in
            w2 = conv2.weight.detach().float().cpu()          # (16, 16, 3, 3, 3)
            b2 = conv2.bias.detach().float().cpu().clone()
        # Tap k = (kz * 3 + ky) * 3 + kx, offsets (kz - 1, ky - 1, kx - 1) on (z, y, x), as Conv3d.
        self.w1 = w1.reshape(16, 27).t().contiguous()                    # (27, 16)
        self.w2 = w2.permute(2, 3, 4, 0, 1).reshape(27, 16, 16).contiguous()  # (27, out, in)
        self.b1, self.b2 = b1.contiguous(), b2.contiguous()
        self.table = self._face_table()
        self._dev = {}

    def _face_table(self) -> torch.Tensor:
        """``(27, 16)``: the block's output at an empty voxel, per (z, y, x) face class (low, inside, high).

        The three classes along each axis are exactly the voxels of a 3-voxel grid: conv2 with zero
        padding over a 3^3 volume holding ReLU(b1) everywhere gives all 27 (in float64).
        """
        h1 = torch.relu(self.b1).double().reshape(1, 16, 1, 1, 1).expand(1, 16, 3, 3, 3)
        w2 = self.w2.double().reshape(3, 3, 3, 16, 16).permute(3, 4, 0, 1, 2)  # back to (out, in, kD, kH, kW)
        table = torch.relu(torch.nn.functional.conv3d(h1, w2, self.b2.double(), padding=1))
        return table[0].permute(1, 2, 3, 0).reshape(27, 16).float().contiguous()

    def _weights_on(self, device: torch.device):
        key = (device.type, device.index)
        if key not in self._dev:
            self._dev[key] = tuple(t.to(device) for t in (self.w1, self.w2, self.table))
        return self._dev[key]

    @classmethod
    def from_block(cls, stem: nn.Module, grid: int, mode: str = "voxel") -> "SparseStem":
        """The Warp stem of a folded FastV2CNet's ``stem`` (see :func:`stem_convs`)."""
        return cls(*stem_convs(stem), grid, mode=mode)

    @torch.compiler.disable
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        import warp as wp
        k = stem_kernels()
        g = self.grid
        if not isinstance(x, torch.Tensor) or x.dtype not in (torch.uint8, torch.float32):
            raise TypeError(f"x must be a uint8 or float32 torch.Tensor, got "
                            f"{getattr(x, 'dtype', type(x).__name__)}")
        if x.dim() == 5 and x.shape[1] == 1:
            x = x[:, 0]
        if x.dim() != 4 or tuple(x.shape[1:]) != (g, g, g):
            raise ValueError(f"x must have shape (N, 1, {g}, {g}, {g}) or (N, {g}, {g}, {g}), got {tuple(x.shape)}")
        x = x.contiguous()
        n, h = x.shape[0], g // 2
        if 8 * n * h ** 3 > 2 ** 31 - 1:  # Warp thread and element indices are int32
            raise ValueError(f"{n} frames of {g}^3 are too many for one stem launch (int32 indices); split the batch")
        out = torch.empty((n, h, h, h, 16), dtype=torch.float32, device=x.device)
        if n:
            w1, w2, table = self._weights_on(x.device)
            coarse = torch.empty((n, h, h, h), dtype=torch.uint8, device=x.device)
            device, stream = _device_and_stream(x.device)
            wx = _wp(x)
            wp.launch(k.coarse_occupancy, dim=(n, h, h, h), device=device, stream=stream, inputs=[wx, _wp(coarse)])
            ww1, ww2, wt = _wp(w1, k.vec16), _wp(w2, k.mat16), _wp(table, k.vec16)
            b1, b2, wout = k.vec16(*self.b1.tolist()), k.vec16(*self.b2.tolist()), _wp(out.view(-1, 16), k.vec16)
            if self.mode == "simple":
                wp.launch(k.stem_forward, dim=(n, h, h, h), device=device, stream=stream,
                          inputs=[wx, _wp(coarse), ww1, b1, ww2, b2, wt, g, wout])
            else:
                count = torch.zeros(1, dtype=torch.int32, device=x.device)
                work = torch.empty(n * h ** 3, dtype=torch.int32, device=x.device)
                wcount, wwork = _wp(count), _wp(work)
                wp.launch(k.stem_split, dim=(n, h, h, h), device=device, stream=stream,
                          inputs=[_wp(coarse), wt, g, wout, wcount, wwork])
                if self.mode == "compact":
                    wp.launch(k.stem_work, dim=n * h ** 3, device=device, stream=stream,
                              inputs=[wx, ww1, b1, ww2, b2, g, wcount, wwork, wout])
                else:
                    wp.launch(k.stem_voxels, dim=8 * n * h ** 3, device=device, stream=stream,
                              inputs=[wx, ww1, b1, ww2, b2, g, wcount, wwork, _wp(out.view(-1))])
        return out.permute(0, 4, 1, 2, 3)  # (N, 16, h, h, h), channels_last_3d strides


class SparseStemNet(nn.Module):
    """A folded FastV2CNet whose ``stem`` is the Warp stem (:class:`SparseStem`); same input and output.

    Args:
        folded: a FastV2CNet with BatchNorm folded (:func:`fastv2c.nn.folding.fold_batchnorm`); its
            ``trunk`` and ``head`` are shared, not copied.
        mode: the Warp stem's kernel layout (:attr:`SparseStem.MODES`).

    ``forward(x)``: ``x`` ``(N, 1, G, G, G)`` uint8 or float occupancy (values other than 0 count
    as their value, as in the dense conv) -> ``(N, F, 3)`` in the dtype of the network's weights.
    The stem computes in float32 (its weights stay float32 whatever the module is moved to); the
    trunk and head run in the dtype and memory format the network was moved to. Capturable in a
    CUDA graph (no host synchronisation).
    """

    def __init__(self, folded: nn.Module, mode: str = "voxel"):
        super().__init__()
        self.grid, self.joints, self.head_kind = folded.grid, folded.joints, folded.head_kind
        self.stem = SparseStem.from_block(folded.stem, folded.grid, mode=mode)  # not a Module: .to() leaves it float32
        self.trunk = folded.trunk
        self.head = folded.head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.is_floating_point() and x.dtype != torch.float32:
            x = x.float()
        ref = next(self.trunk.parameters())
        fmt = torch.channels_last_3d if ref.dim() == 5 and ref.is_contiguous(memory_format=torch.channels_last_3d) \
            and not ref.is_contiguous() else torch.contiguous_format
        y = self.stem(x).to(ref.dtype, memory_format=fmt)
        return self.head(self.trunk(y))
