"""``fastv2c evaluate CHECKPOINT STORE --test-subject K``: accuracy of one fold, or all nine.

One fold: every held-out frame of subject K is predicted (the last partial batch included:
the public code dropped it) with identity augmentation, from the reference points of the
source the network was trained with (its config's ``ref_source``), and mapped back to world mm
by the exact inverse transform. Written to ``--out`` (default ``runs/eval``), each atomically:

* ``fold{K}.json``: mean / median joint error, per-joint error (named by the store's data set),
  success-frame curve (fraction of frames whose maximum joint error is <= D), its AUC over
  0..``auc_max_mm`` mm (default 80; :func:`fastv2c.eval.metrics.auc`, stated under ``auc_definition``), timing;
* ``fold{K}_per_joint.png`` (the paper's Fig. 4) and ``fold{K}_success.png`` (Fig. 5);
* ``fold{K}_skeleton0.png`` ...: skeleton plots of a few frames, best to worst by maximum joint error
  (3 by default: the best, the median and the worst), the prediction over the ground truth;
* ``fold{K}_joints.npy``: the predictions ``(N, J, 3)`` float32 mm, in store order (J: the store's
  data set's joints).

``--results-out FILE`` (one fold only) also writes the predictions in the field's results format
(:mod:`fastv2c.eval.results`: one line of ``u v d`` per frame, with the data set's
``results_camera``), and the matching ground truth beside it as ``FILE`` with ``_gt`` before its
suffix (``results.txt`` -> ``results_gt.txt``), for ``fastv2c score`` or the comparison repository.

``--all-folds``: the 9-fold leave-one-subject-out protocol, one fold at a time. CHECKPOINT is a
pattern with ``{k}`` (e.g. ``runs/fold{k}/model.safetensors``). A fold whose ``fold{k}.json``
exists is not run again, so a killed run resumes. With ``--train``, a fold whose checkpoint is
missing is first trained (``fastv2c train`` with ``--train-args``), after LocalizationNet when
``--localize`` is given. The table of Section 5 (per fold and mean) is printed and saved as
``all_folds.json``.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fastv2c.errors import Hint, with_hints
from fastv2c.eval import metrics
from fastv2c.eval import plots
from fastv2c.files import check_writable, save_npy_atomic, write_json_atomic

N_FOLDS = 9
#: Thresholds (mm) of the success curve reported in the table.
TABLE_THRESHOLDS = (20, 40, 80)



def _pick(indices: np.ndarray, max_frames: int | None) -> np.ndarray:
    """All indices, or ``max_frames`` of them evenly spread over the fold (in store order)."""
    if max_frames is None or max_frames >= indices.size:
        return indices
    if max_frames < 1:
        raise ValueError(f"max_frames must be a positive integer or None, got {max_frames!r}")
    return indices[np.linspace(0, indices.size - 1, max_frames).round().astype(np.int64)]


def store_ref_sources(store_path: Path) -> list | None:
    """The reference sources the store's manifest lists, or None when the manifest cannot be read."""
    from fastv2c.store import MANIFEST
    try:
        sources = json.loads((Path(store_path) / MANIFEST).read_text(encoding="utf-8")).get("ref_sources")
    except (OSError, ValueError, AttributeError):
        return None
    return sorted(sources) if isinstance(sources, dict) else None


def _ranked_frames(max_errors: np.ndarray, n: int) -> list[tuple[int, str]]:
    """``n`` positions into ``max_errors`` with their rank words, from the best frame to the worst,
    evenly spread over the ranks (best, median, worst for 3)."""
    order = np.argsort(max_errors, kind="stable")
    size = order.size
    ranks = sorted(set(np.linspace(0, size - 1, min(n, size)).round().astype(int).tolist())) if n and size else []
    words = {0: "best", size - 1: "worst", (size - 1) // 2: "median"}
    return [(int(order[r]), words.get(r, f"rank {r + 1}") + f" of {size} frames") for r in ranks]


def plot_fold_skeletons(store, chosen, pred, max_errors, out: Path, k: int, n: int, note: str = "") -> list[dict]:
    """Skeleton plots ``fold{k}_skeleton{i}.png`` of ``n`` of the evaluated frames, best to worst.

    ``chosen``: the frames' store indices; ``pred`` their predictions ``(F, J, 3)`` mm;
    ``max_errors`` their maximum joint errors. Each plot shows the prediction over the ground
    truth, titled with the frame's subject (or group), gesture (or sequence) and frame number.
    Returns one ``{"index", "subject", "gesture", "frame", "max_error_mm", "plot"}`` per plot.
    """
    info, gestures = store.dataset, list(store.manifest.get("gestures", ()))
    done = []
    for i, (pos, rank) in enumerate(_ranked_frames(np.asarray(max_errors), n)):
        idx = int(chosen[pos])
        g, subject, frame = int(store.gesture[idx]), info.groups[int(store.subject[idx])], int(store.frame[idx])
        gesture = gestures[g] if g < len(gestures) else str(g)
        caption = f"max joint error {max_errors[pos]:.1f} mm ({rank})" + (f", {note}" if note else "")
        title = plots.frame_title(info, subject=subject, gesture=gesture, frame=frame, note=caption)
        png = plots.plot_skeleton(store.crop(idx), pred[pos], out / f"fold{k}_skeleton{i}.png", box=store.boxes[idx],
                                  gt_mm=store.joints[idx], intrinsics=store.intrinsics, title=title,
                                  edges=info.edges, joint_names=info.joint_names)
        done.append({"index": idx, "subject": subject, "gesture": gesture, "frame": frame,
                     "max_error_mm": float(max_errors[pos]), "plot": str(png)})
    return done


class RefSourceMissing(ValueError):
    """The store lacks the reference source an evaluation asked for.

    Attributes: ``store_path``, ``source`` (the source asked for), ``checkpoint``, ``chosen`` (True
    when the caller chose ``source``, False when it is the one the network trained with) and
    ``problem`` (the store's own words).
    """

    def __init__(self, store_path: Path, source: str, checkpoint: Path, chosen: bool, problem: str):
        self.store_path, self.source, self.checkpoint = Path(store_path), source, Path(checkpoint)
        self.chosen, self.problem = chosen, problem
        super().__init__(f"{problem}. {self._remedy()}")

    def _remedy(self) -> str:
        """What to call, in the library's words (the command line says it in its own)."""
        from fastv2c.nn.localization import ref_source_name
        if any(ref_source_name(k) == self.source for k in range(N_FOLDS)):
            how = "fastv2c.train.localizer.apply_localizer or train_localizer"
        elif self.source == "centers" or self.source.startswith("centers_fold"):
            how = "preprocess(..., centers=..., overwrite=True)"
        else:
            how = "FrameStore.save_refs"
        have = store_ref_sources(self.store_path) or []
        trained = "" if self.chosen else f" (the network trained with {self.source!r} refs, so expect larger errors)"
        return (f"To evaluate, add {self.source!r} to the store ({how}), or evaluate with a source it has: "
                f"{' or '.join(f'refs={s!r}' for s in have)}{trained}")


def results_gt_path(results_out) -> Path:
    """Where ``results_out`` (a file) puts the matching ground truth: ``results.txt`` -> ``results_gt.txt``."""
    path = Path(results_out)
    if not path.name or path.name in (".", ".."):
        name = Hint("results_out")
        raise with_hints(ValueError(f"{name} must name a file, got {str(results_out)!r}"), name)
    return path.with_name(f"{path.stem}_gt{path.suffix}")


def _check_outputs(skeletons, results_out, out_dir) -> Path | None:
    """ValueError for a bad ``skeletons`` or ``results_out``, and the output folders checked writable
    (before the inference, which may take long, not after); the ground truth's path of ``results_out``."""
    if isinstance(skeletons, bool) or not isinstance(skeletons, int) or skeletons < 0:
        raise ValueError(f"skeletons must be a whole number >= 0 of frames to plot, got {skeletons!r}")
    results_gt = None
    if results_out is not None:
        results_gt = results_gt_path(results_out)
        if Path(results_out).is_dir():
            name = Hint("results_out")
            raise with_hints(ValueError(f"{name} must name a file, but {results_out} is a folder"), name)
        check_writable(Path(results_out).parent)
    check_writable(out_dir)
    return results_gt


def _load_for_fold(checkpoint: Path, store_path: Path, test_subject: int, allow_fold_mismatch: bool):
    """``(model, config)`` of ``checkpoint``, refused when it does not fit the store's data set or
    (unless ``allow_fold_mismatch``) was trained with another subject held out."""
    from fastv2c.store import read_manifest
    from fastv2c.datasets import check_model_fits, dataset_of
    from fastv2c.nn.weights import load_model

    model, config = load_model(checkpoint, device="cpu")
    # First the data set, joints and cube: any other complaint (fold, refs) would send the user astray.
    manifest = read_manifest(store_path)
    check_model_fits(config, dataset_of(manifest), float(manifest["cube_mm"]), model=str(checkpoint),
                     data=f"store {store_path}")
    trained_on = config.get("test_subject")
    if trained_on is not None and int(trained_on) != int(test_subject) and not allow_fold_mismatch:
        subject, anyway = Hint(test_subject=int(trained_on)), Hint(allow_fold_mismatch=True)
        raise with_hints(ValueError(
            f"{checkpoint} was trained with subject {trained_on} held out, so subject {test_subject}'s frames were "
            f"training data; evaluate it with {subject} (or pass {anyway} to do it anyway)"), subject, anyway)
    return model, config


def _open_with_refs(store_path: Path, source: str, checkpoint: Path, chosen: bool, verify: bool):
    """The store opened with the reference source ``source``: :class:`RefSourceMissing` when its
    manifest lists other sources only."""
    from fastv2c.store import FrameStore

    try:
        return FrameStore.open(store_path, refs=source, verify=verify)
    except ValueError as exc:
        have = store_ref_sources(store_path)
        if have is None or source in have:
            raise
        raise RefSourceMissing(store_path, source, checkpoint, chosen, str(exc)) from None


@dataclass(frozen=True)
class _FoldFrames:
    """The held-out frames of one fold (store indices): all of them, which of them have a reference
    point, and those evaluated."""

    test_idx: np.ndarray
    valid: np.ndarray
    chosen: np.ndarray

    @property
    def invalid(self) -> int:
        return int((~self.valid).sum())

    @property
    def subset(self) -> bool:
        return bool(self.chosen.size < self.test_idx[self.valid].size)


def _fold_frames(store, test_subject: int, source: str, max_frames: int | None) -> _FoldFrames:
    """Subject ``test_subject``'s frames of ``store``, :func:`_pick` of the valid ones evaluated; a
    warning counts the frames without a reference point."""
    _, test_idx = store.split(test_subject)
    test_idx = np.asarray(test_idx, dtype=np.int64)
    if test_idx.size == 0:
        raise ValueError(f"store {store.path} has no frames of subject {test_subject}")
    valid = store.valid()[test_idx]
    invalid = int((~valid).sum())
    if invalid:
        # A NaN reference point means the source could not place the cube: say so, never drop silently.
        warnings.warn(f"{invalid} of {test_idx.size} frames of subject {test_subject} have no reference point "
                      f"in source {source!r} and cannot be evaluated", stacklevel=3)
    return _FoldFrames(test_idx, valid, _pick(test_idx[valid], max_frames))


def _predict_fold(model, config, store, chosen: np.ndarray, dev, *, backend, batch_size: int, progress: bool,
                  fast: bool) -> tuple[np.ndarray, dict]:
    """``(pred, timing)``: joints ``(F, J, 3)`` float64 mm of the frames ``chosen``, and the JSON's
    timing fields (with ``fast``, the fast predictor's first call is ``warmup_s``, outside ``seconds``)."""
    import torch

    from fastv2c.runtime.estimator import grid_from_config, intrinsics_from_config, predict_crops

    grid, intrinsics = grid_from_config(config), intrinsics_from_config(config)
    pred = np.empty((chosen.size, store.dataset.joints, 3), dtype=np.float64)
    predictor, warmup_s = None, 0.0
    if fast:  # built once; its first call (cuDNN autotuning, compilation) is kept out of the timing
        from fastv2c.runtime.predictor import FastPredictor
        t0 = time.perf_counter()
        predictor = FastPredictor.fastest(model.to(dev), dev)
        predictor(torch.zeros((max(1, min(batch_size, chosen.size)), 1, grid.grid, grid.grid, grid.grid), device=dev))
        warmup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    chunk = 1024  # gather in chunks so memory stays flat on the full data set
    for s in range(0, chosen.size, chunk):
        b = store.gather(chosen[s:s + chunk])
        pred[s:s + chunk] = predict_crops(model, b["depth"], b["boxes"], b["offsets"], b["refs"], grid=grid,
                                          intrinsics=intrinsics, device=dev, backend=backend,
                                          batch_size=batch_size, progress=progress, predictor=predictor)
    seconds = time.perf_counter() - t0
    return pred, {"seconds": seconds, "ms_per_frame": 1000.0 * seconds / max(chosen.size, 1), "device": str(dev),
                  "fast": bool(fast), "warmup_s": warmup_s}


def _fold_result(pred: np.ndarray, gt: np.ndarray, auc_max_mm: float, timing: dict, *, store, config: dict,
                 checkpoint: Path, k: int, frames: _FoldFrames) -> tuple[dict, np.ndarray]:
    """``(result, errors)``: the fold's scores and facts (the JSON, before its files) and the
    per-joint errors ``(F, J)`` mm."""
    from fastv2c.runtime.estimator import grid_from_config

    result = metrics.summary(pred, gt, names=store.dataset.joint_names, auc_max_mm=auc_max_mm)
    errors = metrics.joint_errors(pred, gt)
    grid, trained_on, source = grid_from_config(config), config.get("test_subject"), store.ref_source
    result.update({
        "checkpoint": str(checkpoint), "store": str(store.path), "test_subject": k,
        "trained_test_subject": None if trained_on is None else int(trained_on),
        "dataset": store.dataset.name, "ref_source": source, "ref_source_note": store.manifest["ref_sources"].get(source, {}).get("note", ""),
        "grid": grid.grid, "cube_mm": grid.cube_mm, "head": config.get("head"),
        "frames_in_fold": int(frames.test_idx.size), "frames_invalid_refs": frames.invalid,
        "frames_evaluated": int(frames.chosen.size), "subset": frames.subset,
        "max_joint_error_mm_mean": float(errors.max(axis=1).mean()),
        **timing,
        "success_at_mm": metrics.success_at(pred, gt, TABLE_THRESHOLDS),
    })
    return result, errors


def _write_fold(out: Path, result: dict, pred: np.ndarray, gt: np.ndarray, errors: np.ndarray, store,
                chosen: np.ndarray, *, skeletons: int, auc_max_mm: float, results_out, results_gt) -> None:
    """The fold's files into ``out`` (their paths into ``result["files"]``), the JSON last."""
    t0 = time.perf_counter()
    k, source, grid = result["test_subject"], result["ref_source"], result["grid"]
    out.mkdir(parents=True, exist_ok=True)
    label = f"subject {k}, {chosen.size} frames, refs {source}, grid {grid}"
    plots.plot_per_joint_error(np.array(list(result["per_joint_error_mm"].values())), out / f"fold{k}_per_joint.png",
                               names=list(result["per_joint_error_mm"]), title=f"Mean error per joint ({label})")
    plots.plot_success_curve(np.array(result["success_thresholds_mm"]), np.array(result["success_fraction"]),
                             out / f"fold{k}_success.png", title=f"Success frames ({label})",
                             label=f"mean {result['mean_error_mm']:.1f} mm, AUC{auc_max_mm:g} {result['auc']:.3f}")
    save_npy_atomic(out / f"fold{k}_joints.npy", pred.astype(np.float32))
    result["files"] = {name: str(out / f"fold{k}{suffix}") for name, suffix in
                       (("per_joint_png", "_per_joint.png"), ("success_png", "_success.png"), ("joints_npy", "_joints.npy"))}
    result["skeleton_frames"] = plot_fold_skeletons(store, chosen, pred, errors.max(axis=1), out, k, skeletons,
                                                    note=f"refs {source}, grid {grid}")
    result["files"].update({f"skeleton{i}_png": f["plot"] for i, f in enumerate(result["skeleton_frames"])})
    if results_out is not None:
        from fastv2c.eval.results import write_results
        write_results(results_gt, gt, store.dataset)
        write_results(results_out, pred, store.dataset)
        result["files"].update(results_txt=str(results_out), results_gt_txt=str(results_gt))
        result["results_camera"] = list(store.dataset.results_camera)
    result["write_s"] = time.perf_counter() - t0
    write_json_atomic(out / f"fold{k}.json", result)  # last: its presence marks the fold as done


def evaluate_fold(checkpoint, store, test_subject: int, *, out_dir="runs/eval", refs: str | None = None,
                  device=None, backend: str | None = None, batch_size: int = 32, max_frames: int | None = None,
                  allow_fold_mismatch: bool = False, progress: bool = True, fast: bool = False,
                  results_out=None, auc_max_mm: float = metrics.AUC_MAX_MM, skeletons: int = 3,
                  verify: bool = True) -> dict:
    """Evaluate ``checkpoint`` on subject ``test_subject`` of ``store``; writes the files above, returns the results.

    Args:
        checkpoint: ``.pt`` or ``.safetensors`` from ``fastv2c train``.
        store: store folder (or an open :class:`~fastv2c.store.FrameStore`; it is reopened with
            the right reference source).
        refs: reference source to use; default the network's training source (``config["ref_source"]``).
        max_frames: evaluate at most this many held-out frames, evenly spread (default: all of them).
        allow_fold_mismatch: evaluate even when the network was trained with another subject held out
            (then the "held-out" frames were training data; the JSON says so).
        fast: the fastest inference path (:meth:`fastv2c.runtime.predictor.FastPredictor.fastest`; bf16 on CUDA
            and on CPUs with bf16 instructions, so the errors move by a fraction of a mm); the JSON records it as ``"fast"``, and the
            predictor's first call (compilation) as ``"warmup_s"``, outside ``seconds``. The JSON's
            ``"load_s"`` is the time to load the network and open (and verify) the store, ``"write_s"``
            the time to write the plots and files.
        results_out: also write the predictions to this file in the field's ``u v d`` results format
            (:func:`fastv2c.eval.results.write_results`, the store's data set's camera), and the
            ground truth of the same frames to :func:`results_gt_path` of it.
        auc_max_mm: the range 0..``auc_max_mm`` mm of the success curve whose area the JSON's
            ``"auc"`` is (:func:`fastv2c.eval.metrics.auc`).
        skeletons: skeleton plots of this many evaluated frames (:func:`plot_fold_skeletons`: the
            best, the median and the worst for 3), prediction over ground truth; 0 for none.
        verify: first check the arrays read against the store's checksums
            (:meth:`~fastv2c.store.FrameStore.open`): a damaged or unverifiable store is refused.

    A network of another data set, joint count or cube than the store's is refused before anything
    else is checked (:class:`fastv2c.datasets.ModelDataMismatch`, naming both sides); a store that
    lacks the reference source raises :class:`RefSourceMissing`. Frames whose reference point is
    NaN cannot be evaluated: a UserWarning counts them (and the JSON's ``frames_invalid_refs``).
    """
    import torch

    t0 = time.perf_counter()
    checkpoint, store_path, k = Path(checkpoint), Path(getattr(store, "path", store)), int(test_subject)
    auc_max_mm = metrics.check_max_mm(auc_max_mm)  # bad arguments are named before the network runs
    results_gt = _check_outputs(skeletons, results_out, out_dir)
    model, config = _load_for_fold(checkpoint, store_path, test_subject, allow_fold_mismatch)
    source = refs or str(config.get("ref_source", "com"))
    store = _open_with_refs(store_path, source, checkpoint, refs is not None, verify)
    frames = _fold_frames(store, test_subject, source, max_frames)
    dev = torch.device(device if device else ("cuda" if torch.cuda.is_available() else "cpu"))
    load_s = time.perf_counter() - t0
    pred, timing = _predict_fold(model, config, store, frames.chosen, dev, backend=backend, batch_size=batch_size,
                                 progress=progress, fast=fast)
    timing["load_s"] = load_s
    gt = np.asarray(store.joints[frames.chosen], dtype=np.float64)
    result, errors = _fold_result(pred, gt, auc_max_mm, timing, store=store, config=config, checkpoint=checkpoint,
                                  k=k, frames=frames)
    _write_fold(Path(out_dir), result, pred, gt, errors, store, frames.chosen, skeletons=skeletons,
                auc_max_mm=auc_max_mm, results_out=results_out, results_gt=results_gt)
    return result
