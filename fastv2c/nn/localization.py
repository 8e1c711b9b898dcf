"""LocalizationNet: the paper's Fig. 2 refinement CNN, from the centre of mass to a better reference point.

The pipeline's reference point comes from one of three sources, always named:

* ``"com"``: the centre of mass refined in a cube (docs/design.md §3), computed in preprocessing;
* ``"loc-fold{k}"``: this module's LocalizationNet, trained on fold k's training subjects;
* ``"centers"``: reference points read from the user's center files.

The network sees a fixed-size normalised depth crop around the centre of mass and predicts
the offset from it to the **target reference point**, defined here as the centre of the
3D axis-aligned bounding box of the 21 ground-truth joints (per axis ``(min + max) / 2``),
normalised by half the cube side::

    offset = (box_centre(joints) - com) / (cube_mm / 2)
    ref    = com + net(crop) * (cube_mm / 2)

The input crop (:func:`localization_crops`): the cube of side ``cube_mm`` around the centre of
mass is projected into the image (its x-y square at the depth of the centre), that window is
resampled to ``size x size`` pixels by nearest neighbour (zeros must not blend into the hand),
and depth becomes ``clip((d - com_z) / (cube_mm / 2), -1, 1)``; pixels without data (0) or
outside the crop read as +1, far background.

Training (:func:`fastv2c.train.localizer.train_localizer`) uses the training subjects of one fold only; the refined
points of ALL frames (training and test subjects) are then written with
``store.save_refs(f"loc-fold{k}", refs)``, so the 3D CNN of that fold trains and tests with
reference points of one source. In training the centre is jittered by up to ``jitter_mm`` per
axis, so the network learns to correct a misplaced centre, not just a constant bias.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fastv2c import checks as check
from fastv2c.crops import bind_crops
from fastv2c.files import write_bytes_atomic
from fastv2c.spec import CUBE_MM, MSRA_INTRINSICS, Intrinsics

#: Side (pixels) of the network's input crop by default; must be a multiple of 8.
CROP_SIZE = 64
#: Format tag of a saved localizer (safetensors metadata).
FORMAT = "fastv2c-localizer-1"


def ref_source_name(test_subject: int) -> str:
    """Name of the reference points LocalizationNet writes for the fold holding out ``test_subject``."""
    return f"loc-fold{int(test_subject)}"


class LocalizationNet(nn.Module):
    """The Fig. 2 2D CNN: crop ``(N, 1, S, S)`` in [-1, 1] -> normalised offset ``(N, 3)``.

    5x5 conv 8 + ReLU, max-pool 4, 3x3 conv 8 + ReLU, max-pool 2, 3x3 conv 8 + ReLU,
    FC 1024 + ReLU + dropout 0.3, FC 1024 + ReLU + dropout 0.3, FC 3. Convolutions are padded
    ("same"), so the flattened features are ``8 * (S / 8)**2``.
    """

    def __init__(self, crop: int = CROP_SIZE, dropout: float = 0.3):
        super().__init__()
        if isinstance(crop, bool) or not isinstance(crop, (int, np.integer)) or crop < 8 or crop % 8:
            raise ValueError(f"crop must be a positive multiple of 8 (pools of 4 and 2), got {crop!r}")
        self.crop = int(crop)
        side = self.crop // 8
        self.features = nn.Sequential(
            nn.Conv2d(1, 8, 5, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(4),
            nn.Conv2d(8, 8, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2),
            nn.Conv2d(8, 8, 3, padding=1), nn.ReLU(inplace=True),
        )
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(8 * side * side, 1024), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(1024, 1024), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(1024, 3),
        )
        # Start at "no correction": the centre of mass is a good first guess.
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 1 or x.shape[2] != self.crop or x.shape[3] != self.crop:
            raise ValueError(f"LocalizationNet input must have shape (N, 1, {self.crop}, {self.crop}), got {tuple(x.shape)}")
        return self.head(self.features(x))


def joint_box_centres(joints) -> np.ndarray:
    """Centre of each frame's 3D joint bounding box, ``(N, 3)`` float64 mm: the target reference point."""
    j = check.as_array("joints", joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[2] != 3 or j.shape[1] == 0:
        raise ValueError(f"joints must have shape (N, J, 3), got {j.shape}")
    check.check_finite("joints", j)
    return (j.min(axis=1) + j.max(axis=1)) / 2.0


def offsets_to_refs(centres, offsets, cube_mm: float = CUBE_MM) -> np.ndarray:
    """``centre + offset * cube_mm / 2``: the network's normalised offsets -> reference points in mm."""
    return np.asarray(centres, np.float64) + np.asarray(offsets, np.float64) * (cube_mm / 2.0)


def localization_crops(depth, *args, size: int = CROP_SIZE, cube_mm: float = CUBE_MM,
                       intrinsics: Intrinsics | None = None, chunk: int = 1024, **named):
    """Normalised depth crops around each frame's centre, ``(N, 1, size, size)`` float32 in [-1, 1].

    ``localization_crops(crops, centres)`` of a :class:`fastv2c.CropBatch`, or
    ``localization_crops(depth, boxes, offsets, centres, intrinsics=...)`` of its arrays. A batch
    whose depth is a torch tensor (``crops.to("cuda")``) gives a tensor on its device, computed there
    by the same float64 operations (so the same values); otherwise a NumPy array.

    Args:
        crops, or depth, boxes, offsets: a ragged batch (flat ``(P,)`` float32/uint16 depth in mm,
            ``(N, 4)`` boxes ``(left, top, right, bottom)``, ``(N + 1,)`` offsets), as :mod:`fastv2c.voxel`.
        centres: ``(N, 3)`` mm, the centre of each cube (normally the centre of mass); z > 0.
        size: output side in pixels.
    """
    crops, (centres,) = bind_crops("localization_crops", depth, args, named, ("centres",), intrinsics)
    n = len(crops)
    centres = check_centres(centres, n)
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"size must be a positive integer, got {size!r}")
    depth = crops.depth
    check.check_depth_values("depth", depth, crops.offsets)
    if isinstance(depth, np.ndarray):
        return _crops_in(depth, np, crops, centres, size, cube_mm / 2.0, chunk)
    return _crops_in(depth, torch, crops, torch.tensor(centres, device=depth.device), size, cube_mm / 2.0, chunk)


def localization_crops_unchecked(depth, boxes, starts, centres, size: int, cube_mm: float = CUBE_MM,
                                 intrinsics: Intrinsics | None = None):
    """:func:`localization_crops` without its checks, ``(N, size, size)`` float64: NumPy arrays, or
    tensors on one device (no host synchronisation, so a CUDA graph can hold it), for callers whose
    inputs are checked already (:class:`fastv2c.runtime.realtime.RealtimeEstimator`). ``depth`` flat
    mm, ``boxes`` ``(N, 4)`` and ``starts`` ``(N,)`` (each crop's first pixel) int64, ``centres``
    ``(N, 3)`` float64."""
    xp = np if isinstance(depth, np.ndarray) else torch
    return _crop_chunk(depth, xp, centres, boxes, starts, _pixel_centres(size, depth), cube_mm / 2.0,
                       intrinsics or MSRA_INTRINSICS)


def _pixel_centres(size: int, like) -> np.ndarray | torch.Tensor:
    """The output pixels' centres in [0, 1], float64, an array or a tensor on the device of ``like``."""
    if isinstance(like, np.ndarray):
        return (np.arange(size, dtype=np.float64) + 0.5) / size
    return (torch.arange(size, dtype=torch.float64, device=like.device) + 0.5) / size


def _crops_in(depth, xp, crops, centres, size: int, half: float, chunk: int):
    """The crops of every frame, ``chunk`` frames at a time, with ``xp`` NumPy or torch (arrays of its kind)."""
    n, intrinsics = len(crops), crops.intrinsics
    if xp is np:
        boxes, offsets = crops.boxes, crops.offsets
        out = np.empty((n, 1, size, size), dtype=np.float32)
    else:
        boxes, offsets = (torch.tensor(a, device=depth.device) for a in (crops.boxes, crops.offsets))
        out = torch.empty((n, 1, size, size), dtype=torch.float32, device=depth.device)
    step = _pixel_centres(size, depth)
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        out[s:e, 0] = _crop_chunk(depth, xp, centres[s:e], boxes[s:e], offsets[s:e], step, half, intrinsics)
    return out


def _pixels(depth, index):
    """``depth[index]``; a uint16 tensor is read through its int16 view (CUDA indexes no uint16) and
    widened back to the unsigned values."""
    if isinstance(depth, torch.Tensor) and depth.dtype == torch.uint16:
        return depth.view(torch.int16)[index].to(torch.int32).bitwise_and_(0xFFFF)
    return depth[index]


def _crop_chunk(depth, xp, c, bx, off, step, half: float, intrinsics: Intrinsics):
    """``(n, size, size)`` float64 crops of one chunk: the same float64 operations in NumPy or torch."""
    as_int = (lambda a: a.astype(np.int64)) if xp is np else (lambda a: a.to(torch.int64))
    as_f64 = (lambda a: a.astype(np.float64)) if xp is np else (lambda a: a.to(torch.float64))
    # The cube's x-y square at the centre's depth, projected to the image (v grows downwards).
    u_lo = (c[:, 0] - half) * intrinsics.fx / c[:, 2] + intrinsics.cx
    u_hi = (c[:, 0] + half) * intrinsics.fx / c[:, 2] + intrinsics.cx
    v_lo = intrinsics.cy - (c[:, 1] + half) * intrinsics.fy / c[:, 2]
    v_hi = intrinsics.cy - (c[:, 1] - half) * intrinsics.fy / c[:, 2]
    u = as_int(xp.floor(u_lo[:, None] + step[None, :] * (u_hi - u_lo)[:, None] + 0.5))  # nearest pixel
    v = as_int(xp.floor(v_lo[:, None] + step[None, :] * (v_hi - v_lo)[:, None] + 0.5))
    col = u - bx[:, 0:1]
    row = v - bx[:, 1:2]
    width = (bx[:, 2] - bx[:, 0])[:, None]
    height = (bx[:, 3] - bx[:, 1])[:, None]
    inside = ((row >= 0) & (row < height))[:, :, None] & ((col >= 0) & (col < width))[:, None, :]
    row = xp.minimum(xp.maximum(row, 0 * row), height - 1)  # (0 * row: torch's maximum takes no scalar)
    col = xp.minimum(xp.maximum(col, 0 * col), width - 1)
    flat = off[:, None, None] + row[:, :, None] * width[:, :, None] + col[:, None, :]
    d = as_f64(_pixels(depth, flat))
    z = xp.clip((d - c[:, 2, None, None]) / half, -1.0, 1.0)
    ones = xp.ones_like(z)
    return xp.where(inside & (d > 0), z, ones)


def check_centres(centres, n: int) -> np.ndarray:
    c = check.as_array("centres", centres, dtype=np.float64, shape=(n, 3))
    check.check_finite("centres", c)
    if np.any(c[:, 2] <= 0):
        raise ValueError("centres must lie in front of the camera (z > 0)")
    return c


def default_device(device) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@torch.no_grad()
def predict_offsets(model: LocalizationNet, crops, device=None, batch_size: int = 256) -> np.ndarray:
    """Normalised offsets ``(N, 3)`` float64 for ``(N, 1, S, S)`` crops, a NumPy array or a tensor
    (eval mode, every frame, last batch too)."""
    dev = default_device(device)
    was_training = model.training
    model.eval().to(dev)
    crops = torch.as_tensor(crops)
    outs = [model(crops[s:s + batch_size].to(dev)).double() for s in range(0, crops.shape[0], batch_size)]
    model.train(was_training)
    return torch.cat(outs).cpu().numpy() if outs else np.empty((0, 3), dtype=np.float64)


def refine_refs(model: LocalizationNet, depth, *args, cube_mm: float = CUBE_MM, intrinsics: Intrinsics | None = None,
                device=None, chunk: int = 4096, **named) -> np.ndarray:
    """Reference points ``(N, 3)`` float64 mm: each centre moved by the network's predicted offset.

    ``refine_refs(model, crops, centres)`` of a :class:`fastv2c.CropBatch`, or
    ``refine_refs(model, depth, boxes, offsets, centres, intrinsics=...)`` of its arrays. On a GPU the
    crops are made there, ``chunk`` frames at a time.
    """
    crops, (centres,) = bind_crops("refine_refs", depth, args, named, ("centres",), intrinsics)
    centres = check_centres(centres, len(crops))
    dev = default_device(device)
    refs = np.empty_like(centres)
    for s in range(0, len(crops), chunk):
        e = min(s + chunk, len(crops))
        part = crops[s:e] if dev.type == "cpu" else crops[s:e].to(dev)
        inputs = localization_crops(part, centres[s:e], size=model.crop, cube_mm=cube_mm)
        refs[s:e] = offsets_to_refs(centres[s:e], predict_offsets(model, inputs, dev), cube_mm)
    return refs


def save_localizer(path, model: LocalizationNet, meta: dict) -> Path:
    """Write weights + metadata (crop, cube_mm, ...) as safetensors, atomically (temp + rename); the same
    weights and metadata give the same bytes."""
    from safetensors.torch import save

    from fastv2c.nn.weights import canonical_safetensors

    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    info = {"format": FORMAT, "crop": int(model.crop), **meta}
    # In memory first, then write(): a full disk is an OSError naming the file, not a SafetensorError.
    data = canonical_safetensors(save(tensors, metadata={"config": json.dumps(info, sort_keys=True)}))
    return write_bytes_atomic(path, data)


def load_localizer(path, device="cpu") -> tuple[LocalizationNet, dict]:
    """Read a :func:`save_localizer` file -> ``(model in eval mode, metadata dict)``."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"localizer weights not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads((f.metadata() or {}).get("config", "{}"))
        tensors = load_file(str(path))
    except Exception as exc:
        raise ValueError(f"{path} is not a readable safetensors localizer file: {exc}") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a fastv2c localizer (format {meta.get('format')!r}, expected {FORMAT!r})")
    model = LocalizationNet(int(meta["crop"]))
    # Files may store float16 (the shipped one does, to halve its size); the model computes in float32.
    model.load_state_dict({k: v.float() for k, v in tensors.items()})
    return model.to(device).eval(), meta
