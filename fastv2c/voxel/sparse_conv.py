"""Convolutions evaluated at listed positions of a channels-last volume (the C++ kernel
``fastv2c.voxel._core.sparse_conv``), the building block of :class:`fastv2c.runtime.sparse_front.SparseFront`."""

from __future__ import annotations

import numpy as np
from torch import nn

from fastv2c.voxel import _core
from fastv2c.voxel.reference import dilate


def vectorized() -> bool:
    """Whether :func:`sparse_conv` runs its AVX2+FMA kernels on this CPU (else portable loops)."""
    return bool(_core.sparse_conv_vectorized())


def sparse_conv(volume: np.ndarray, rows: np.ndarray, taps: np.ndarray, weight: np.ndarray, bias, out: np.ndarray,
                *, out_rows: np.ndarray | None = None, accumulate: bool = False, relu: bool = False,
                threads: int = 1) -> np.ndarray:
    """``out[o] (+)= bias + sum_t volume[rows[i] + taps[t]] @ weight[t]``, then ReLU if asked; ``o`` is
    ``out_rows[i]`` if given, else ``i``.

    Args:
        volume: float32 C-contiguous, channels last (``(..., C_in)``), read as ``(R, C_in)`` rows:
            a volume padded with zeros so that every tap of a listed row stays inside it.
        rows: int64 ``(M,)`` output positions as row indices of ``volume``.
        taps: int64 ``(K,)`` row offsets of the kernel's taps (:func:`conv_taps`).
        weight: float32 ``(K, C_in, C_out)`` (:func:`conv_weight`); ``bias``: float32 ``(C_out,)`` or None.
        out: float32 ``(M, C_out)``, or with ``out_rows`` (int64 ``(M,)``) any C-contiguous ``(..., C_out)``
            read as rows; written (or added to with ``accumulate``) and returned.

    Raises TypeError/ValueError for another dtype, layout or shape, a tap outside ``volume`` or an
    output row outside ``out``.
    """
    _core.sparse_conv(volume, rows, taps, weight, bias, out, out_rows, bool(accumulate), bool(relu), int(threads))
    return out


def max_rows(src: np.ndarray, rows: np.ndarray, group: int, dst: np.ndarray, dst_rows: np.ndarray) -> None:
    """``dst[dst_rows[i]] = max(src[rows[group * i + j]] for j < group)``: a max-pool over listed rows of
    two float32 C-contiguous channels-last arrays (``rows``, ``dst_rows`` int64)."""
    _core.max_rows(src, rows, int(group), dst, dst_rows)


def copy_rows(src: np.ndarray, dst: np.ndarray, rows: np.ndarray) -> None:
    """``dst[rows] = src[rows]`` for two float32 C-contiguous channels-last arrays of one shape."""
    _core.copy_rows(src, dst, rows)


def flat_nonzero(x: np.ndarray) -> np.ndarray:
    """``np.flatnonzero(x)`` for a C-contiguous float32 or uint8 array, faster on mostly-zero grids."""
    return _core.flat_nonzero(x)


def conv_taps(shape) -> np.ndarray:
    """int64 ``(27,)``: the row offsets of a 3x3x3 kernel's taps in a volume of spatial ``shape``
    ``(D, H, W)``, in the order of a Conv3d weight's ``(kd, kh, kw)``."""
    _, h, w = (int(s) for s in shape)
    r = np.arange(-1, 2, dtype=np.int64)
    return (r[:, None, None] * h * w + r[None, :, None] * w + r[None, None, :]).reshape(-1)


def conv_weight(conv: nn.Conv3d) -> tuple[np.ndarray, np.ndarray | None]:
    """``(weight (K, C_in, C_out), bias (C_out,) or None)``, float32, of a Conv3d for :func:`sparse_conv`."""
    w = conv.weight.detach().float().cpu()
    weight = np.ascontiguousarray(w.permute(2, 3, 4, 1, 0).reshape(-1, w.shape[1], w.shape[0]).numpy())
    bias = None if conv.bias is None else np.ascontiguousarray(conv.bias.detach().float().cpu().numpy())
    return weight, bias


__all__ = ["copy_rows", "flat_nonzero", "max_rows", "conv_taps", "conv_weight", "dilate", "sparse_conv", "vectorized"]
