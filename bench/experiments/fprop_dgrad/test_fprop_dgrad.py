"""FpropGradConv3d (fprop_dgrad, beside this file) gives F.conv3d's output and gradients.

Not part of the package's suite: ``pytest bench/experiments/fprop_dgrad`` (pytest puts this folder on
``sys.path``). On the CPU in float64; on CUDA in bf16, channels_last, against float64.
"""

import copy

import pytest
import torch
from torch import nn

from fprop_dgrad import FpropGradConv3d, eligible, swap_convs  # noqa: E402
from fastv2c.nn.model import FastV2CNet, Residual3d  # noqa: E402


def _grads(module, x):
    x = x.clone().requires_grad_(True)
    y = module(x)
    g = torch.randn_like(y, generator=torch.Generator(device="cpu").manual_seed(1)) if y.device.type == "cpu" \
        else torch.randn(y.shape, device=y.device, dtype=y.dtype, generator=torch.Generator(device=y.device).manual_seed(1))
    y.backward(g)
    return y.detach(), x.grad, {n: p.grad for n, p in module.named_parameters()}


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("channels", [(1, 16), (16, 32), (32, 32), (5, 3)])
@pytest.mark.parametrize("channels_last", [False, True])
def test_output_and_every_gradient_equal_conv3ds_in_float64(bias, channels, channels_last):
    torch.manual_seed(0)
    plain = nn.Conv3d(*channels, 3, padding=1, bias=bias).double()
    swapped = copy.deepcopy(plain)
    assert swap_convs(swapped) == [""] and type(swapped) is FpropGradConv3d
    x = torch.randn(2, channels[0], 7, 6, 5, dtype=torch.float64)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    for a, b in zip(_grads(plain, x)[:2], _grads(swapped, x)[:2]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    ga, gb = _grads(plain, x)[2], _grads(swapped, x)[2]
    assert ga.keys() == gb.keys()
    for name in ga:
        torch.testing.assert_close(ga[name], gb[name], rtol=1e-10, atol=1e-10, msg=name)


def test_only_plain_3cubed_stride1_padding1_convolutions_are_swapped():
    assert eligible(nn.Conv3d(4, 4, 3, padding=1))
    for other in (nn.Conv3d(4, 4, 3, padding=1, stride=2), nn.Conv3d(4, 4, 1), nn.Conv3d(4, 4, 3, padding=2, dilation=2),
                  nn.Conv3d(4, 4, 3, padding=1, groups=2), nn.Conv3d(4, 4, 3, padding=1, padding_mode="reflect"),
                  nn.ConvTranspose3d(4, 4, 3, padding=1)):
        assert not eligible(other)


def test_a_residual_block_and_the_network_keep_their_state_dicts_and_gradients():
    torch.manual_seed(0)
    net = FastV2CNet(grid=16, head="integral", dropout=0.0).double()
    swapped = copy.deepcopy(net)
    names = swap_convs(swapped.trunk, lambda name, conv: True)
    assert names and all(isinstance(dict(swapped.trunk.named_modules())[n], FpropGradConv3d) for n in names)
    assert swapped.state_dict().keys() == net.state_dict().keys()
    x = (torch.rand(2, 1, 16, 16, 16) < 0.1).double()
    net.train(), swapped.train()
    ya, _, ga = _grads(net, x)
    yb, _, gb = _grads(swapped, x)
    torch.testing.assert_close(ya, yb, rtol=1e-9, atol=1e-9)
    for name in ga:
        torch.testing.assert_close(ga[name], gb[name], rtol=1e-8, atol=1e-9, msg=name)
    assert any(isinstance(m, Residual3d) for m in swapped.trunk.modules())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("channels", [(16, 32), (32, 32)])
def test_cuda_bf16_channels_last_gradients_within_conv3ds_own_error(channels):
    """On cuDNN in bf16 both forms differ from float64; the swapped form may not differ more than 1.5x."""
    torch.manual_seed(0)
    ref = nn.Conv3d(*channels, 3, padding=1).double().cuda()
    x64 = torch.randn(4, channels[0], 22, 22, 22, dtype=torch.float64, device="cuda")
    want = _grads(ref, x64)
    errors = []
    for swap in (False, True):
        m = copy.deepcopy(ref).to(torch.bfloat16).to(memory_format=torch.channels_last_3d)
        if swap:
            swap_convs(m)
        got = _grads(m, x64.to(torch.bfloat16).contiguous(memory_format=torch.channels_last_3d))
        errors.append([float((g.double() - w).abs().max() / w.abs().max()) for g, w in
                       zip([got[0], got[1], got[2]["weight"]], [want[0], want[1], want[2]["weight"]])])
    for plain_err, swapped_err in zip(*errors):
        assert swapped_err <= 1.5 * plain_err + 1e-3, errors
