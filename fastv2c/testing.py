"""Input makers shared by the tests and the benchmarks (one definition of a workload).

``msra_like_batch`` makes batches (:class:`fastv2c.CropBatch`) of MSRA-like crops: a hand-sized blob of
6,000-12,000 pixels in a roughly 100 x 100 box, smooth whole-millimetre depths at
250-450 mm, zeros around it, as the data set stores pre-segmented hands.
"""

from __future__ import annotations

import numpy as np

from fastv2c.crops import CropBatch
from fastv2c.spec import MSRA_INTRINSICS, Intrinsics

#: The old name of :class:`fastv2c.CropBatch` (a batch with its reference points in ``refs``).
RaggedBatch = CropBatch


def msra_like_crop(rng: np.random.Generator, intrinsics: Intrinsics = MSRA_INTRINSICS):
    """One crop, its box and the 3D centre (mm) of the blob."""
    h = int(rng.integers(100, 130))
    w = int(rng.integers(100, 130))
    left = int(rng.integers(0, intrinsics.width - w))
    top = int(rng.integers(0, intrinsics.height - h))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    cy, cx = (h - 1) / 2, (w - 1) / 2
    fill = rng.uniform(0.85, 0.98)
    ry, rx = h / 2 * fill, w / 2 * fill
    r2 = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2
    # Lumpy outline: a few angular harmonics, so silhouettes are not perfect ellipses.
    ang = np.arctan2(yy - cy, xx - cx)
    wobble = 1 + 0.12 * np.sin(3 * ang + rng.uniform(0, 6.3)) + 0.08 * np.sin(5 * ang + rng.uniform(0, 6.3))
    mask = r2 < wobble ** 2
    centre = rng.uniform(250.0, 450.0)
    bump = 30.0 * np.sqrt(np.clip(1 - r2, 0, None))  # nearer in the middle, like a palm
    tilt = rng.uniform(-0.3, 0.3, size=2)
    depth = centre - bump + tilt[0] * (xx - cx) + tilt[1] * (yy - cy)
    depth = np.where(mask, np.round(depth), 0.0).astype(np.float32)
    box = np.array([left, top, left + w, top + h], dtype=np.int64)
    u, v = left + cx, top + cy
    ref = np.array([(u - intrinsics.cx) * centre / intrinsics.fx, (intrinsics.cy - v) * centre / intrinsics.fy,
                    centre - 15.0])
    return depth, box, ref


def msra_like_batch(n: int, seed: int = 0, dtype=np.float32, intrinsics: Intrinsics = MSRA_INTRINSICS) -> CropBatch:
    """``n`` MSRA-like frames as a :class:`~fastv2c.CropBatch` of ``intrinsics`` (depth dtype float32 or
    uint16), the centre of each blob (mm) in its ``refs``."""
    rng = np.random.default_rng(seed)
    crops, boxes, refs = zip(*(msra_like_crop(rng, intrinsics) for _ in range(n))) if n else ((), (), ())
    offsets = np.zeros(n + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([c.size for c in crops])
    depth = np.concatenate([c.reshape(-1) for c in crops]) if n else np.zeros(0, np.float32)
    return CropBatch(depth.astype(dtype), np.array(boxes, dtype=np.int64).reshape(n, 4), offsets, intrinsics,
                     refs=np.array(refs, dtype=np.float64).reshape(n, 3))


def random_folded_net(grid: int, head: str = "dense", seed: int = 0, fold: bool = True):
    """A BatchNorm-folded FastV2CNet (eval mode) with random, non-trivial weights and BN statistics
    (negative biases too): the paper's tiny init would hide mistakes in the layers that skip empty
    voxels. ``fold=False``: the same network with its BatchNorms."""
    import torch

    from fastv2c.nn.folding import fold_batchnorm
    from fastv2c.nn.model import FastV2CNet

    torch.manual_seed(seed)
    net = FastV2CNet(grid=grid, head=head)
    for m in net.modules():
        if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d, torch.nn.Linear)):
            torch.nn.init.normal_(m.weight, 0.0, 0.15)
            torch.nn.init.normal_(m.bias, 0.0, 0.3)
        elif isinstance(m, torch.nn.BatchNorm3d):
            m.running_mean.normal_(0.0, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0.0, 0.3)
    return fold_batchnorm(net.eval()) if fold else net.eval()


def as_layout_1(state_dict: dict) -> dict:
    """A FastV2CNet state dict under fastv2c 0.1.0's key names (one ``features`` Sequential: the first
    block at 0-6, the trunk from 7): what a 0.1.0 checkpoint holds, for tests of the key map."""
    first = {"conv1": 0, "bn1": 1, "conv2": 3, "bn2": 4}
    out = {}
    for key, value in state_dict.items():
        part, rest = key.split(".", 1)
        if part == "stem":
            name, tail = rest.split(".", 1)
            key = f"features.{first[name]}.{tail}"
        elif part == "trunk":
            i, tail = rest.split(".", 1)
            key = f"features.{int(i) + 7}.{tail}"
        out[key] = value
    return out
