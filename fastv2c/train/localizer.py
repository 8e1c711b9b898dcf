"""Training LocalizationNet (:mod:`fastv2c.nn.localization`) on one fold of a store, and writing the
refined reference points of every frame back into the store as ``loc-fold{k}``."""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from fastv2c.crops import CropBatch
from fastv2c.errors import Hint, with_hints
from fastv2c.nn.localization import (CROP_SIZE, LocalizationNet, check_centres, default_device,
                                     joint_box_centres, load_localizer, localization_crops, ref_source_name,
                                     refine_refs, save_localizer)
from fastv2c.spec import CUBE_MM, MSRA_INTRINSICS, Intrinsics
from fastv2c.train.graphed_step import GraphedStep, train_step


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
    seconds: dict = field(default_factory=dict)         # train_localizer's parts: open, gather, fit, refine, save


def fit_localizer(depth, boxes, offsets, centres, joints, *, crop: int = CROP_SIZE, epochs: int = 10,
                  batch_size: int = 64, lr: float = 1e-3, jitter_mm: float = 10.0, seed: int = 0,
                  cube_mm: float = CUBE_MM, intrinsics: Intrinsics = MSRA_INTRINSICS, device=None,
                  progress: bool = True, cuda_graph: bool = True) -> tuple[LocalizationNet, list]:
    """Train a LocalizationNet on one ragged batch of training frames; returns ``(model, losses per epoch)``.

    ``centres`` are the centres of mass ``(N, 3)`` mm, ``joints`` the ground truth ``(N, J, 3)`` mm.
    Each epoch re-jitters every centre by ``U[-jitter_mm, jitter_mm]`` per axis (deterministic
    in ``seed``) and re-crops; the loss is the MSE of the normalised offset. Adam, ``lr``.
    ``cuda_graph``: on CUDA, replay each full batch's step from a CUDA graph
    (:class:`fastv2c.train.graphed_step.GraphedStep`; ignored on the CPU); False runs every step
    eagerly (the same math; a small network's step is mostly kernel launches, so eager is slower).
    """
    from tqdm.auto import tqdm

    from fastv2c.progress import bar_options

    frames = CropBatch(depth, boxes, offsets, intrinsics)  # checked once, here
    n = len(frames)
    if n == 0:
        raise ValueError("fit_localizer needs at least one training frame, got 0")
    centres = check_centres(centres, n)
    target_centres = joint_box_centres(joints)
    if target_centres.shape[0] != n:
        raise ValueError(f"joints must have one row per frame ({n}), got {target_centres.shape[0]}")
    for name, value in (("epochs", epochs), ("batch_size", batch_size)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not (np.isfinite(jitter_mm) and jitter_mm >= 0):
        raise ValueError(f"jitter_mm must be a finite non-negative number, got {jitter_mm!r}")
    dev = default_device(device)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = LocalizationNet(crop).to(dev)
    # One fused kernel for the update on CUDA (the per-parameter loop is launch-bound at this size).
    graphed = bool(cuda_graph) and dev.type == "cuda"
    opt = torch.optim.Adam(model.parameters(), lr=lr,
                           **({"fused": True, "capturable": graphed} if dev.type == "cuda" else {}))
    step = GraphedStep(model, opt) if graphed else functools.partial(train_step, model, opt)
    if dev.type != "cpu":  # the pixels travel once; each epoch's crops are made on the device
        frames = frames.to(dev)
    half = cube_mm / 2.0
    losses = []
    bar = tqdm(total=epochs * ((n + batch_size - 1) // batch_size), desc="localizer", unit="batch",
               dynamic_ncols=True, **bar_options(progress))
    for _ in range(epochs):
        jittered = centres + rng.uniform(-jitter_mm, jitter_mm, size=centres.shape)
        inputs = torch.as_tensor(localization_crops(frames, jittered, size=crop, cube_mm=cube_mm,
                                                    chunk=1024 if dev.type == "cpu" else 8192))
        targets = torch.from_numpy(((target_centres - jittered) / half).astype(np.float32)).to(dev)
        order = torch.from_numpy(rng.permutation(n)).to(dev)
        losses.append(_train_epoch(model, step, inputs, targets, order, batch_size, bar))
    bar.close()
    model.eval()
    return model, losses


def _train_epoch(model, step, inputs, targets, order, batch_size: int, bar, show_every: int = 50) -> float:
    """One pass over ``order`` (the last partial batch trains too) with ``step(x, y) -> loss``; the
    epoch's mean loss. The losses add up on the device: the host waits for it only when the bar shows
    a value."""
    model.train()
    n = int(order.numel())
    total = torch.zeros((), dtype=torch.float64, device=inputs.device)
    t0 = time.perf_counter()
    for k, s in enumerate(range(0, n, batch_size)):
        idx = order[s:s + batch_size]
        loss = step(inputs.index_select(0, idx), targets.index_select(0, idx))
        total += loss.double() * idx.numel()
        bar.update(1)
        if k % show_every == 0:
            done = s + idx.numel()
            bar.set_postfix(loss=f"{float(loss.detach()):.4g}", fps=f"{done / max(time.perf_counter() - t0, 1e-9):.0f}")
    return float(total) / n


def _open_com_store(store, verify: bool = True):
    """The store opened with the centre-of-mass refs (the localizer's input centres), its arrays
    checked against their checksums first unless ``verify`` is False."""
    if isinstance(store, (str, os.PathLike)):
        from fastv2c.store import FrameStore
        return FrameStore.open(store, refs="com", verify=verify)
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


def _check_outputs_writable(store, weights_path) -> None:
    """Before training: the store (its refs and manifest, and the manifest lock beside it) and the
    weights' folder must take files, or the error would come only once the training is done."""
    from fastv2c.files import check_writable
    folders = []
    if getattr(store, "path", None) is not None:
        folders += [Path(store.path), Path(store.path).resolve().parent]
    if weights_path is not None:
        folders.append(Path(weights_path).parent)
    for folder in folders:
        check_writable(folder)


class RefsExist(FileExistsError):
    """The store already holds the reference source a localizer would write (or its weights file
    exists), and ``overwrite`` was not asked: a trained LocalizationNet's refs are never replaced unasked."""


def _refuse_replacing(store, source: str, weights_path, overwrite: bool) -> None:
    """:class:`RefsExist` unless ``overwrite``, when ``store`` holds ``source`` or ``weights_path`` exists."""
    if overwrite:
        return
    has_refs = source in getattr(store, "ref_sources", ())
    has_weights = weights_path is not None and Path(weights_path).exists()
    where = getattr(store, "path", None) or "the store"
    hint = Hint(overwrite=True)
    if has_weights and not has_refs:  # weights that gave the store no refs yet: applying them is the likelier wish
        apply = Hint(weights=str(weights_path))
        raise with_hints(RefsExist(f"{where}: the weights {weights_path} exist already; apply them with {apply}, "
                                   f"or retrain and replace them with {hint}"), apply, hint)
    if has_refs:
        held = f"reference source {source!r}" + (f" and the weights {weights_path}" if has_weights else "")
        raise with_hints(RefsExist(f"{where} already holds {held}; {hint} replaces them"), hint)


def train_localizer(store, test_subject: int, *, crop: int = CROP_SIZE, epochs: int = 10, batch_size: int = 64,
                    lr: float = 1e-3, jitter_mm: float = 10.0, seed: int = 0, device=None, save: bool = True,
                    weights_path=None, progress: bool = True, verify: bool = True,
                    cuda_graph: bool = True, overwrite: bool = False) -> LocalizerResult:
    """Train LocalizationNet on fold ``test_subject``'s training subjects; refine and store every frame's ref.

    Args:
        store: a :class:`fastv2c.store.FrameStore` opened with ``refs="com"``, or its path (opened
            and, unless ``verify`` is False, checked against its checksums first).
        test_subject: the held-out subject (0..8); its frames are never trained on.
        save: write the refs with ``store.save_refs("loc-fold{k}", refs, note)`` and the weights to
            ``weights_path`` (default ``<store>/loc-fold{k}.safetensors`` when the store has a ``path``).
        cuda_graph: see :func:`fit_localizer`.
        overwrite: replace refs ``loc-fold{k}`` (and weights) the store already holds; otherwise
            :class:`RefsExist` before any training.

    Returns:
        :class:`LocalizerResult` with refs ``(len(store), 3)`` float64 mm and the mean distance from
        the joint-box centre before (centre of mass) and after (LocalizationNet), per split.
    """
    clock, seconds = time.perf_counter(), {}

    def lap(part: str) -> None:
        nonlocal clock
        seconds[part], clock = time.perf_counter() - clock, time.perf_counter()

    store = _open_com_store(store, verify)
    train_idx, test_idx = store.split(test_subject)
    if len(train_idx) == 0:
        raise ValueError(f"fold {test_subject}: no training frames (every frame belongs to subject {test_subject})")
    if save:
        if weights_path is None and getattr(store, "path", None) is not None:
            weights_path = Path(store.path) / f"{ref_source_name(test_subject)}.safetensors"
        _refuse_replacing(store, ref_source_name(test_subject), weights_path, overwrite)
        _check_outputs_writable(store, weights_path)
    cube_mm = float(getattr(store, "cube_mm", CUBE_MM))
    intrinsics = getattr(store, "intrinsics", MSRA_INTRINSICS)
    lap("open")
    batch = store.gather(np.asarray(train_idx))
    lap("gather")
    model, losses = fit_localizer(batch["depth"], batch["boxes"], batch["offsets"], batch["refs"], batch["joints"],
                                  crop=crop, epochs=epochs, batch_size=batch_size, lr=lr, jitter_mm=jitter_mm,
                                  seed=seed, cube_mm=cube_mm, intrinsics=intrinsics, device=device, progress=progress,
                                  cuda_graph=cuda_graph)
    lap("fit")
    result = _refine_store(model, store, test_subject, device=device, losses=losses, seconds=seconds)
    lap("refine")
    source, refs = result.source, result.refs
    if save:
        note = (f"LocalizationNet (Fig. 2) trained on every subject except {test_subject} for {epochs} epochs "
                f"(crop {crop}, jitter {jitter_mm} mm, seed {seed}); target = centre of the joints' 3D bounding box; "
                f"mean |ref - box centre| train {result.loc_error_mm['train']:.2f} mm, test {result.loc_error_mm['test']:.2f} mm "
                f"(centre of mass: {result.com_error_mm['train']:.2f} / {result.com_error_mm['test']:.2f} mm)")
        store.save_refs(source, refs, note)
        if weights_path is not None:
            result.weights_path = save_localizer(weights_path, model, {
                "cube_mm": cube_mm, "test_subject": int(test_subject), "source": source,
                "target": "joint bounding-box centre", "epochs": int(epochs), "seed": int(seed)})
        lap("save")
    return result


def apply_localizer(store, weights_path, *, test_subject: int | None = None, device=None,
                    verify: bool = True, overwrite: bool = False) -> LocalizerResult:
    """Refine and store every frame's ref with an already trained localizer (no training).

    The refs are saved under the source name of the fold the weights were trained for
    (``loc-fold{k}``, from the file's metadata), so training and testing use the same source.
    A store whose frames differ from the ones the weights saw gives refs that are only as good
    as the network generalises; the printed errors say how good. A store path is checked against its
    checksums first unless ``verify`` is False. Refs of that name already in the store are replaced
    only with ``overwrite`` (else :class:`RefsExist`).
    """
    model, meta = load_localizer(weights_path, device=device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if "test_subject" not in meta:
        raise ValueError(f"{weights_path}: localizer metadata has no test_subject, so its fold is unknown")
    if test_subject is not None and int(meta["test_subject"]) != int(test_subject):
        raise ValueError(f"{weights_path} was trained for fold {meta['test_subject']} (subject "
                         f"{meta['test_subject']} held out), not for test subject {test_subject}")
    test_subject = int(meta["test_subject"])
    store = _open_com_store(store, verify)
    _refuse_replacing(store, ref_source_name(test_subject), None, overwrite)
    cube_mm = float(getattr(store, "cube_mm", CUBE_MM))
    if abs(float(meta.get("cube_mm", cube_mm)) - cube_mm) > 1e-9:
        raise ValueError(f"{weights_path} was trained with cube {meta['cube_mm']} mm, the store uses {cube_mm} mm")
    result = _refine_store(model, store, test_subject, device=next(model.parameters()).device,
                           weights_path=Path(weights_path))
    store.save_refs(result.source, result.refs,
                    f"LocalizationNet weights {Path(weights_path).name} (trained without subject {test_subject}) "
                    f"applied to this store; mean |ref - box centre| test {result.loc_error_mm['test']:.2f} mm")
    return result
