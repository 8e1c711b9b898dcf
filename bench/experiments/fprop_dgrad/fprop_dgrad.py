"""A 3^3 convolution (stride 1, padding 1) whose input gradient is computed as a forward convolution.

For such a layer ``y = conv3d(x, W, b, padding=1)``, the gradient with respect to ``x`` is the
forward convolution of the output gradient with the weights flipped in space and with their in and
out channels swapped: ``dx = conv3d(dy, W.flip(2, 3, 4).transpose(0, 1), padding=1)``. cuDNN runs
that on its forward kernels instead of its data-gradient ones, which for the first residual block
at 44^3 were the step's slowest (a 3.0 ms kernel a step on an H200); inductor can also time its own
Triton forward kernels for it. The weight and bias gradients stay cuDNN's.

An experiment: :func:`swap_convs` puts :class:`FpropGradConv3d` in place of a network's eligible
``nn.Conv3d`` layers (same parameters, same state dict); ``bench_fprop_dgrad.py`` times both forms
layer by layer, ``test_fprop_dgrad.py`` checks the gradients.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class _FpropGradConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return F.conv3d(x, weight, bias, padding=1)

    @staticmethod
    def backward(ctx, dy):
        x, weight = ctx.saved_tensors
        dx = dw = db = None
        if ctx.needs_input_grad[0]:
            flipped = weight.flip(2, 3, 4).transpose(0, 1)
            if dy.is_contiguous(memory_format=torch.channels_last_3d):
                flipped = flipped.contiguous(memory_format=torch.channels_last_3d)
            dx = F.conv3d(dy, flipped, None, padding=1)
        if ctx.needs_input_grad[1] or (ctx.has_bias and ctx.needs_input_grad[2]):
            _, dw, db = torch.ops.aten.convolution_backward(
                dy, x, weight, [weight.shape[0]] if ctx.has_bias else None, [1, 1, 1], [1, 1, 1], [1, 1, 1],
                False, [0, 0, 0], 1, [False, bool(ctx.needs_input_grad[1]), bool(ctx.has_bias and ctx.needs_input_grad[2])])
        return dx, dw, db


class FpropGradConv3d(nn.Conv3d):
    """``nn.Conv3d(k=3, stride=1, padding=1)`` whose backward gets its input gradient from a forward convolution."""

    def forward(self, x):
        return _FpropGradConv.apply(x, self.weight, self.bias)


def eligible(conv: nn.Module) -> bool:
    """A plain 3^3, stride-1, padding-1, ungrouped, undilated ``nn.Conv3d`` (zero padding)."""
    return (type(conv) is nn.Conv3d and conv.kernel_size == (3, 3, 3) and conv.stride == (1, 1, 1)
            and conv.padding == (1, 1, 1) and conv.dilation == (1, 1, 1) and conv.groups == 1
            and conv.padding_mode == "zeros")


def swap_convs(module: nn.Module, where=lambda name, conv: True) -> list[str]:
    """Turn the eligible ``nn.Conv3d`` layers of ``module`` (those ``where(name, conv)`` accepts) into
    :class:`FpropGradConv3d` in place (their parameters are kept); returns their names."""
    swapped = []
    for name, conv in list(module.named_modules()):
        if eligible(conv) and where(name, conv):
            conv.__class__ = FpropGradConv3d
            swapped.append(name)
    return swapped
