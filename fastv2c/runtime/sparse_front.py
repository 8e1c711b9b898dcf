"""FastV2CNet's first block and first residual block on the CPU, computed only where the hand changes them.

Every activation of the network on a grid equals the empty grid's (its response to an all-zero input,
border effects included) except within reach of an occupied voxel: a 3x3x3 convolution widens the
changed region by one voxel, a 2x max-pool halves it. The hand fills a small part of the 88^3 grid
(the first residual block's output changes on about a fifth of its positions), so :class:`SparseFront`
evaluates the first block (conv 1->16, conv 16->16, pool) and the first residual block (conv 16->32,
conv 32->32 + 1x1 skip, pool) at the changed positions only, with the C++ kernel
:func:`fastv2c.voxel.sparse_conv.sparse_conv`, over stored empty-grid activations. Its output is the
dense layers' up to float32 summation order; the engines run the rest of the network on it.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fastv2c.voxel.sparse_conv import conv_taps, conv_weight, copy_rows, dilate, flat_nonzero, max_rows, sparse_conv


def _last(t: torch.Tensor) -> np.ndarray:
    """``(1, C, D, H, W)`` -> float32 ``(D, H, W, C)``, C-contiguous."""
    return np.ascontiguousarray(t[0].permute(1, 2, 3, 0).float().numpy())


def _padded(inner: np.ndarray) -> np.ndarray:
    """``inner`` ``(D, H, W, C)`` inside a ring of zeros one voxel wide (the convolutions' padding)."""
    out = np.zeros(tuple(s + 2 for s in inner.shape[:3]) + inner.shape[3:], np.float32)
    out[1:-1, 1:-1, 1:-1] = inner
    return out


def _split(flat: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(z, y, x)`` of flat indices into a ``side^3`` grid."""
    z, rem = np.divmod(flat, side * side)
    y, x = np.divmod(rem, side)
    return z, y, x


def _padded_rows(flat: np.ndarray, side: int) -> np.ndarray:
    """Rows of a ``(side + 2)^3`` padded volume of the flat indices of its ``side^3`` inside."""
    z, y, x = _split(flat, side)
    p = side + 2
    return (z + 1) * p * p + (y + 1) * p + (x + 1)


def _children_rows(cells: np.ndarray, side: int) -> np.ndarray:
    """Rows ``(n * 8,)`` of a padded ``(2 side + 2)^3`` volume of the 2x2x2 children of ``cells`` (flat
    in ``side^3``), cell by cell."""
    z, y, x = _split(cells, side)
    p = 2 * side + 2
    r = np.arange(2)
    corner = ((2 * z + 1) * p * p + (2 * y + 1) * p + (2 * x + 1))[:, None]
    return (corner + (r[:, None, None] * p * p + r[None, :, None] * p + r[None, None, :]).reshape(1, 8)).reshape(-1)


def _parents(flat: np.ndarray, side: int) -> np.ndarray:
    """Sorted flat indices in a ``(side / 2)^3`` grid of the cells holding ``flat`` (indices in ``side^3``)."""
    z, y, x = _split(flat, side)
    q = side // 2
    mask = np.zeros(q ** 3, bool)
    mask[(z // 2) * q * q + (y // 2) * q + x // 2] = True
    return mask


class SparseFront:
    """``(G, G, G)`` occupancy -> the first residual block's pooled output ``(G/4, G/4, G/4, 32)`` float32,
    channels last (a buffer the next call reuses).

    Args:
        stem: the BatchNorm-folded first block (``conv1``, ``conv2`` children; :func:`fastv2c.nn.folding.fold_batchnorm`).
        residual: the BatchNorm-folded first residual block (``body``: conv3, -, ReLU, conv3, -; ``skip``: conv1).
        grid: the input side G (a multiple of 4).
        threads: threads of the kernel.

    :attr:`changed` holds the fraction of the first block's outputs the last call recomputed.
    """

    def __init__(self, stem: nn.Module, residual: nn.Module, grid: int, threads: int = 1):
        g = int(grid)
        if g < 8 or g % 4:
            raise ValueError(f"grid must be a multiple of 4 (two 2x pools), at least 8, got {grid!r}")
        self.grid, self.threads = g, int(threads)
        self.h = g // 2
        convs = (stem.conv1, stem.conv2, residual.body[0], residual.body[3], residual.skip[0])
        (self._w1, self._b1), (self._w2, self._b2), (self._w3, self._b3), (self._w4, self._b4), (self._ws, self._bs) = \
            (conv_weight(c) for c in convs)
        self._taps_full = conv_taps((g + 2,) * 3)
        self._taps_half = conv_taps((self.h + 2,) * 3)
        self._zero_tap = np.zeros(1, np.int64)
        self._store_backgrounds(stem, residual)
        self._x = np.zeros((g + 2,) * 3 + (1,), np.float32)
        self._last = None  # what the previous call wrote over the backgrounds, to restore
        self.changed = 0.0

    @torch.no_grad()
    def _store_backgrounds(self, stem: nn.Module, residual: nn.Module) -> None:
        """Each layer's empty-grid output, in the padded buffers the calls write over."""
        g = self.grid
        a1 = torch.relu(stem.conv1(torch.zeros(1, 1, g, g, g)))
        a2 = nn.functional.max_pool3d(torch.relu(stem.conv2(a1)), 2)
        a3 = torch.relu(residual.body[0](a2))
        a4 = torch.relu(residual.body[3](a3) + residual.skip[0](a2))
        # conv1 on zeros is its bias everywhere inside the grid; each call rewrites every conv1
        # output conv2 reads, so that buffer needs no restoring.
        self._h1 = _padded(_last(a1))
        self._bg = {"y0": _padded(_last(a2)), "h3": _padded(_last(a3)), "out": _padded(_last(a4)),
                    "pooled": _last(nn.functional.max_pool3d(a4, 2))}
        self._y0, self._h3, self._out = self._bg["y0"].copy(), self._bg["h3"].copy(), self._bg["out"].copy()
        self._pooled = self._bg["pooled"].copy()

    def _restore(self) -> None:
        """The buffers the previous call wrote back to their empty-grid values."""
        if self._last is None:
            return
        occupied, written = self._last
        self._x.reshape(-1)[occupied] = 0.0
        for name, rows in written.items():
            copy_rows(self._bg[name], getattr(self, "_" + name), rows)
        self._last = None

    def _conv(self, volume, rows, taps, weight, bias, **kwargs) -> np.ndarray:
        out = kwargs.pop("out", None)
        if out is None:
            out = np.empty((rows.size, weight.shape[2]), np.float32)
        return sparse_conv(volume, rows, taps, weight, bias, out, threads=self.threads, **kwargs)

    def _first_block(self, x: np.ndarray) -> np.ndarray:
        """Writes the first block's changed outputs into ``_y0``; returns the changed cells' mask ``(h, h, h)``."""
        g, h = self.grid, self.h
        occupied = flat_nonzero(x)
        rows_x = _padded_rows(occupied, g)
        self._x.reshape(-1)[rows_x] = x.reshape(-1)[occupied]
        changed = dilate(_parents(occupied, g).reshape(h, h, h), 1)  # a pooled output sees input two away
        cells0 = np.flatnonzero(changed)
        # conv1's outputs that conv2 reads lie within the children of the cells one beyond `changed`.
        rows1 = _children_rows(np.flatnonzero(dilate(changed, 1)), h)
        self._conv(self._x, rows1, self._taps_full, self._w1, self._b1, out=self._h1, out_rows=rows1, relu=True)
        a2 = self._conv(self._h1, _children_rows(cells0, h), self._taps_full, self._w2, self._b2, relu=True)
        rows0 = _padded_rows(cells0, h)
        max_rows(a2, np.arange(a2.shape[0], dtype=np.int64), 8, self._y0, rows0)
        self._last = (rows_x, {"y0": rows0})
        return changed

    def _residual(self, changed: np.ndarray) -> np.ndarray:
        """The residual block and its pool where ``changed`` reaches; returns the pooled buffer."""
        h = self.h
        grown = dilate(changed, 1)
        rows3 = _padded_rows(np.flatnonzero(grown), h)
        flat4 = np.flatnonzero(dilate(grown, 1))
        rows4 = _padded_rows(flat4, h)
        self._conv(self._y0, rows3, self._taps_half, self._w3, self._b3, out=self._h3, out_rows=rows3, relu=True)
        self._conv(self._y0, rows4, self._zero_tap, self._ws, self._bs, out=self._out, out_rows=rows4)
        self._conv(self._h3, rows4, self._taps_half, self._w4, self._b4, out=self._out, out_rows=rows4,
                   accumulate=True, relu=True)
        cells = np.flatnonzero(_parents(flat4, h))
        max_rows(self._out, _children_rows(cells, h // 2), 8, self._pooled, cells)
        self._last[1].update(h3=rows3, out=rows4, pooled=cells)
        return self._pooled

    def __call__(self, x: np.ndarray) -> np.ndarray:
        g = self.grid
        x = np.asarray(x)
        if x.shape not in ((g, g, g), (1, 1, g, g, g)):
            raise ValueError(f"x must have shape ({g}, {g}, {g}) or (1, 1, {g}, {g}, {g}), got {x.shape}")
        x = np.ascontiguousarray(x.reshape(g, g, g))
        if x.dtype not in (np.float32, np.uint8):
            x = x.astype(np.float32)
        self._restore()
        changed = self._first_block(x)
        self.changed = float(changed.mean())
        return self._residual(changed)


__all__ = ["SparseFront"]
