"""LocalizationNet: the paper's Fig. 2 refinement CNN, from the centre of mass to a better reference point.

The pipeline's reference point comes from one of three sources, always named:

* ``"com"``: the centre of mass refined in a cube (NOTES §3), computed in preprocessing;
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

Training (:func:`train_localizer`) uses the training subjects of one fold only; the refined
points of ALL frames (training and test subjects) are then written with
``store.save_refs(f"loc-fold{k}", refs)``, so the 3D CNN of that fold trains and tests with
reference points of one source. In training the centre is jittered by up to ``jitter_mm`` per
axis, so the network learns to correct a misplaced centre, not just a constant bias.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import _validate as check
from .spec import CUBE_MM, MSRA_INTRINSICS, Intrinsics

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


def localization_crops(depth, boxes, offsets, centres, *, size: int = CROP_SIZE, cube_mm: float = CUBE_MM,
                       intrinsics: Intrinsics = MSRA_INTRINSICS, chunk: int = 1024) -> np.ndarray:
    """Normalised depth crops around each frame's centre, ``(N, 1, size, size)`` float32 in [-1, 1].

    Args:
        depth, boxes, offsets: a ragged batch (flat ``(P,)`` float32/uint16 depth in mm, ``(N, 4)``
            boxes ``(left, top, right, bottom)``, ``(N + 1,)`` offsets), as :mod:`fastv2c.voxelize`.
        centres: ``(N, 3)`` mm, the centre of each cube (normally the centre of mass); z > 0.
        size: output side in pixels.
    """
    depth = check.check_depth("depth", depth)
    if depth.ndim != 1:
        raise ValueError(f"depth must be the flat concatenation of the crops (1-D), got shape {depth.shape}")
    boxes = check.check_boxes(boxes, None, intrinsics)
    offsets = check.check_offsets(offsets, boxes, depth.size)
    n = boxes.shape[0]
    centres = _check_centres(centres, n)
    check.check_depth_values("depth", depth, offsets)
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"size must be a positive integer, got {size!r}")
    half = cube_mm / 2.0
    out = np.empty((n, 1, size, size), dtype=np.float32)
    step = (np.arange(size, dtype=np.float64) + 0.5) / size  # output pixel centres in [0, 1]
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        c, bx, off = centres[s:e], boxes[s:e], offsets[s:e]
        # The cube's x-y square at the centre's depth, projected to the image (v grows downwards).
        u_lo = (c[:, 0] - half) * intrinsics.fx / c[:, 2] + intrinsics.cx
        u_hi = (c[:, 0] + half) * intrinsics.fx / c[:, 2] + intrinsics.cx
        v_lo = intrinsics.cy - (c[:, 1] + half) * intrinsics.fy / c[:, 2]
        v_hi = intrinsics.cy - (c[:, 1] - half) * intrinsics.fy / c[:, 2]
        u = np.floor(u_lo[:, None] + step[None, :] * (u_hi - u_lo)[:, None] + 0.5).astype(np.int64)  # nearest pixel
        v = np.floor(v_lo[:, None] + step[None, :] * (v_hi - v_lo)[:, None] + 0.5).astype(np.int64)
        col = u - bx[:, 0:1]
        row = v - bx[:, 1:2]
        width = (bx[:, 2] - bx[:, 0])[:, None]
        height = (bx[:, 3] - bx[:, 1])[:, None]
        inside = ((row >= 0) & (row < height))[:, :, None] & ((col >= 0) & (col < width))[:, None, :]
        flat = off[:, None, None] + np.clip(row, 0, height - 1)[:, :, None] * width[:, :, None] \
            + np.clip(col, 0, width - 1)[:, None, :]
        d = depth[flat].astype(np.float64)
        z = np.clip((d - c[:, 2, None, None]) / half, -1.0, 1.0)
        out[s:e, 0] = np.where(inside & (d > 0), z, 1.0)
    return out


@dataclass
class LocalizerResult:
    """What :func:`train_localizer` returns: the model, the refined refs of every frame and the history."""

    model: LocalizationNet
    refs: np.ndarray                 # (N, 3) float64 mm, every frame of the store
    source: str                      # reference-source name, "loc-fold{k}"
    test_subject: int
    losses: list = field(default_factory=list)          # mean training loss per epoch
    com_error_mm: dict = field(default_factory=dict)    # {"train": ..., "test": ...}: |com - box centre|
    loc_error_mm: dict = field(default_factory=dict)    # the same for the refined refs
    weights_path: Path | None = None


def _check_centres(centres, n: int) -> np.ndarray:
    c = check.as_array("centres", centres, dtype=np.float64, shape=(n, 3))
    check.check_finite("centres", c)
    if np.any(c[:, 2] <= 0):
        raise ValueError("centres must lie in front of the camera (z > 0)")
    return c


def _device(device) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@torch.no_grad()
def predict_offsets(model: LocalizationNet, crops: np.ndarray, device=None, batch_size: int = 256) -> np.ndarray:
    """Normalised offsets ``(N, 3)`` float64 for ``(N, 1, S, S)`` crops (eval mode, every frame, last batch too)."""
    dev = _device(device)
    was_training = model.training
    model.eval().to(dev)
    out = np.empty((crops.shape[0], 3), dtype=np.float64)
    for s in range(0, crops.shape[0], batch_size):
        x = torch.from_numpy(np.ascontiguousarray(crops[s:s + batch_size])).to(dev)
        out[s:s + batch_size] = model(x).double().cpu().numpy()
    model.train(was_training)
    return out


def refine_refs(model: LocalizationNet, depth, boxes, offsets, centres, *, cube_mm: float = CUBE_MM,
                intrinsics: Intrinsics = MSRA_INTRINSICS, device=None, chunk: int = 4096) -> np.ndarray:
    """Reference points ``(N, 3)`` float64 mm: each centre moved by the network's predicted offset."""
    boxes = check.check_boxes(boxes, None, intrinsics)
    offsets = check.as_array("offsets", offsets, dtype=np.int64, ndim=1)
    centres = _check_centres(centres, boxes.shape[0])
    depth = check.check_depth("depth", depth)
    refs = np.empty_like(centres)
    for s in range(0, boxes.shape[0], chunk):
        e = min(s + chunk, boxes.shape[0])
        lo, hi = int(offsets[s]), int(offsets[e])
        crops = localization_crops(depth[lo:hi], boxes[s:e], offsets[s:e + 1] - lo, centres[s:e],
                                   size=model.crop, cube_mm=cube_mm, intrinsics=intrinsics)
        refs[s:e] = offsets_to_refs(centres[s:e], predict_offsets(model, crops, device), cube_mm)
    return refs


def fit_localizer(depth, boxes, offsets, centres, joints, *, crop: int = CROP_SIZE, epochs: int = 10,
                  batch_size: int = 64, lr: float = 1e-3, jitter_mm: float = 10.0, seed: int = 0,
                  cube_mm: float = CUBE_MM, intrinsics: Intrinsics = MSRA_INTRINSICS, device=None,
                  progress: bool = True) -> tuple[LocalizationNet, list]:
    """Train a LocalizationNet on one ragged batch of training frames; returns ``(model, losses per epoch)``.

    ``centres`` are the centres of mass ``(N, 3)`` mm, ``joints`` the ground truth ``(N, J, 3)`` mm.
    Each epoch re-jitters every centre by ``U[-jitter_mm, jitter_mm]`` per axis (deterministic
    in ``seed``) and re-crops; the loss is the MSE of the normalised offset. Adam, ``lr``.
    """
    from tqdm.auto import tqdm

    boxes = check.check_boxes(boxes, None, intrinsics)
    n = boxes.shape[0]
    if n == 0:
        raise ValueError("fit_localizer needs at least one training frame, got 0")
    centres = _check_centres(centres, n)
    target_centres = joint_box_centres(joints)
    if target_centres.shape[0] != n:
        raise ValueError(f"joints must have one row per frame ({n}), got {target_centres.shape[0]}")
    for name, value in (("epochs", epochs), ("batch_size", batch_size)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not (np.isfinite(jitter_mm) and jitter_mm >= 0):
        raise ValueError(f"jitter_mm must be a finite non-negative number, got {jitter_mm!r}")
    dev = _device(device)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = LocalizationNet(crop).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    half = cube_mm / 2.0
    losses = []
    bar = tqdm(total=epochs * ((n + batch_size - 1) // batch_size), desc="localizer", disable=not progress,
               unit="batch", dynamic_ncols=True)
    for _ in range(epochs):
        jittered = centres + rng.uniform(-jitter_mm, jitter_mm, size=centres.shape)
        crops = localization_crops(depth, boxes, offsets, jittered, size=crop, cube_mm=cube_mm, intrinsics=intrinsics)
        targets = ((target_centres - jittered) / half).astype(np.float32)
        order = rng.permutation(n)
        model.train()
        total, t0 = 0.0, time.perf_counter()
        for s in range(0, n, batch_size):  # the last partial batch trains too
            idx = order[s:s + batch_size]
            x = torch.from_numpy(crops[idx]).to(dev)
            y = torch.from_numpy(targets[idx]).to(dev)
            loss = nn.functional.mse_loss(model(x), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            value = loss.item()
            total += value * idx.size
            bar.update(1)
            bar.set_postfix(loss=f"{value:.4g}", fps=f"{(s + idx.size) / max(time.perf_counter() - t0, 1e-9):.0f}")
        losses.append(total / n)
    bar.close()
    model.eval()
    return model, losses


def save_localizer(path, model: LocalizationNet, meta: dict) -> Path:
    """Write weights + metadata (crop, cube_mm, ...) as safetensors, atomically (temp + rename)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    info = {"format": FORMAT, "crop": int(model.crop), **meta}
    save_file(tensors, str(tmp), metadata={"config": json.dumps(info)})
    os.replace(tmp, path)
    return path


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


def _open_com_store(store):
    """The store opened with the centre-of-mass refs (the localizer's input centres)."""
    if isinstance(store, (str, os.PathLike)):
        from .data.store import FrameStore
        return FrameStore.open(store, refs="com")
    if getattr(store, "ref_source", "com") != "com":
        raise ValueError(f"train_localizer needs the store opened with refs='com' (its input is the centre of mass), "
                         f"got ref_source={store.ref_source!r}; pass the store path instead")
    return store


def _mean_dist(a, b) -> float:
    return float(np.linalg.norm(a - b, axis=1).mean()) if len(a) else float("nan")


def _refine_store(model: LocalizationNet, store, test_subject: int, *, device, **fields) -> LocalizerResult:
    """Every frame's ref refined from its centre of mass, and the mean distance from the joint-box centre
    before and after, per split of fold ``test_subject``; ``fields`` go into the result as they are."""
    cube_mm = float(getattr(store, "cube_mm", CUBE_MM))
    coms = np.asarray(store.refs, dtype=np.float64)
    refs = refine_refs(model, store.depth, store.boxes, store.offsets, coms, cube_mm=cube_mm,
                       intrinsics=getattr(store, "intrinsics", MSRA_INTRINSICS), device=device)
    result = LocalizerResult(model=model, refs=refs, source=ref_source_name(test_subject),
                             test_subject=int(test_subject), **fields)
    target = joint_box_centres(store.joints)
    for split, idx in zip(("train", "test"), store.split(test_subject)):
        idx = np.asarray(idx)
        result.com_error_mm[split] = _mean_dist(coms[idx], target[idx])
        result.loc_error_mm[split] = _mean_dist(refs[idx], target[idx])
    return result


def train_localizer(store, test_subject: int, *, crop: int = CROP_SIZE, epochs: int = 10, batch_size: int = 64,
                    lr: float = 1e-3, jitter_mm: float = 10.0, seed: int = 0, device=None, save: bool = True,
                    weights_path=None, progress: bool = True) -> LocalizerResult:
    """Train LocalizationNet on fold ``test_subject``'s training subjects; refine and store every frame's ref.

    Args:
        store: a :class:`fastv2c.data.store.FrameStore` opened with ``refs="com"``, or its path.
        test_subject: the held-out subject (0..8); its frames are never trained on.
        save: write the refs with ``store.save_refs("loc-fold{k}", refs, note)`` and the weights to
            ``weights_path`` (default ``<store>/loc-fold{k}.safetensors`` when the store has a ``path``).

    Returns:
        :class:`LocalizerResult` with refs ``(len(store), 3)`` float64 mm and the mean distance from
        the joint-box centre before (centre of mass) and after (LocalizationNet), per split.
    """
    store = _open_com_store(store)
    train_idx, test_idx = store.split(test_subject)
    if len(train_idx) == 0:
        raise ValueError(f"fold {test_subject}: no training frames (every frame belongs to subject {test_subject})")
    cube_mm = float(getattr(store, "cube_mm", CUBE_MM))
    intrinsics = getattr(store, "intrinsics", MSRA_INTRINSICS)
    batch = store.gather(np.asarray(train_idx))
    model, losses = fit_localizer(batch["depth"], batch["boxes"], batch["offsets"], batch["refs"], batch["joints"],
                                  crop=crop, epochs=epochs, batch_size=batch_size, lr=lr, jitter_mm=jitter_mm,
                                  seed=seed, cube_mm=cube_mm, intrinsics=intrinsics, device=device, progress=progress)
    result = _refine_store(model, store, test_subject, device=device, losses=losses)
    source, refs = result.source, result.refs
    if save:
        note = (f"LocalizationNet (Fig. 2) trained on every subject except {test_subject} for {epochs} epochs "
                f"(crop {crop}, jitter {jitter_mm} mm, seed {seed}); target = centre of the joints' 3D bounding box; "
                f"mean |ref - box centre| train {result.loc_error_mm['train']:.2f} mm, test {result.loc_error_mm['test']:.2f} mm "
                f"(centre of mass: {result.com_error_mm['train']:.2f} / {result.com_error_mm['test']:.2f} mm)")
        store.save_refs(source, refs, note)
        if weights_path is None and getattr(store, "path", None) is not None:
            weights_path = Path(store.path) / f"{source}.safetensors"
        if weights_path is not None:
            result.weights_path = save_localizer(weights_path, model, {
                "cube_mm": cube_mm, "test_subject": int(test_subject), "source": source,
                "target": "joint bounding-box centre", "epochs": int(epochs), "seed": int(seed)})
    return result


def apply_localizer(store, weights_path, *, test_subject: int | None = None, device=None) -> LocalizerResult:
    """Refine and store every frame's ref with an already trained localizer (no training).

    The refs are saved under the source name of the fold the weights were trained for
    (``loc-fold{k}``, from the file's metadata), so training and testing use the same source.
    A store whose frames differ from the ones the weights saw gives refs that are only as good
    as the network generalises; the printed errors say how good.
    """
    model, meta = load_localizer(weights_path, device=device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if "test_subject" not in meta:
        raise ValueError(f"{weights_path}: localizer metadata has no test_subject, so its fold is unknown")
    if test_subject is not None and int(meta["test_subject"]) != int(test_subject):
        raise ValueError(f"{weights_path} was trained for fold {meta['test_subject']} (subject "
                         f"{meta['test_subject']} held out), not for test subject {test_subject}")
    test_subject = int(meta["test_subject"])
    store = _open_com_store(store)
    cube_mm = float(getattr(store, "cube_mm", CUBE_MM))
    if abs(float(meta.get("cube_mm", cube_mm)) - cube_mm) > 1e-9:
        raise ValueError(f"{weights_path} was trained with cube {meta['cube_mm']} mm, the store uses {cube_mm} mm")
    result = _refine_store(model, store, test_subject, device=next(model.parameters()).device,
                           weights_path=Path(weights_path))
    store.save_refs(result.source, result.refs,
                    f"LocalizationNet weights {Path(weights_path).name} (trained without subject {test_subject}) "
                    f"applied to this store; mean |ref - box centre| test {result.loc_error_mm['test']:.2f} mm")
    return result


# ---- the `fastv2c localize STORE --test-subject K` command ----

def add_arguments(parser) -> None:
    parser.add_argument("store", help="preprocessed store folder (fastv2c preprocess)")
    parser.add_argument("--test-subject", type=int, required=True, help="held-out subject 0..8 (not trained on)")
    parser.add_argument("--weights", default=None,
                        help="apply these trained localizer weights instead of training (must be for this fold)")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--crop", type=int, default=CROP_SIZE, help="input crop side in pixels (multiple of 8)")
    parser.add_argument("--jitter-mm", type=float, default=10.0, help="training jitter of the centre per axis")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default=None, help="torch device (default: cuda if present, else cpu)")


def run(args) -> int:
    if args.weights is not None:
        result = apply_localizer(args.store, args.weights, test_subject=args.test_subject, device=args.device)
    else:
        result = train_localizer(args.store, args.test_subject, crop=args.crop, epochs=args.epochs,
                                 batch_size=args.batch_size, lr=args.lr, jitter_mm=args.jitter_mm, seed=args.seed,
                                 device=args.device)
    print(f"reference source {result.source!r} written to {args.store} (all {len(result.refs)} frames)")
    for split in ("train", "test"):
        print(f"  {split}: mean |ref - joint-box centre| centre of mass {result.com_error_mm[split]:.2f} mm -> "
              f"LocalizationNet {result.loc_error_mm[split]:.2f} mm")
    if result.weights_path:
        print(f"  weights: {result.weights_path}")
    return 0
