"""BatchNorm folded into the convolution before it, for inference."""

from __future__ import annotations

import copy
from collections import OrderedDict

from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` (eval mode) with every Conv3d/ConvTranspose3d -> BatchNorm3d pair fused.

    Works on ``nn.Sequential`` children anywhere in the module tree (FastV2CNet's layout); the
    folded BatchNorm becomes ``nn.Identity``. A training-time gather block becomes the plain dense
    block (its BatchNorms are constants now; :class:`fastv2c.nn.gather.GatherStem` is the fast one).
    """
    from fastv2c.nn.gather import GatherFirstBlock

    model = copy.deepcopy(model).eval()
    for name, module in list(model.named_modules()):
        if isinstance(module, GatherFirstBlock):
            parent = model.get_submodule(name.rpartition(".")[0]) if "." in name else model
            setattr(parent, name.rpartition(".")[2], nn.Sequential(OrderedDict(module._modules)))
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
