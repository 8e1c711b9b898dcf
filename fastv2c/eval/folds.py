"""The paper's protocol: nine leave-one-subject-out folds, each trained (optionally with its own
LocalizationNet), evaluated on every held-out frame, and tabulated; resumable fold by fold."""

from __future__ import annotations

import dataclasses
import json
import logging
import warnings
from pathlib import Path

import numpy as np

from fastv2c.eval import metrics
from fastv2c.eval.evaluate import TABLE_THRESHOLDS, evaluate_fold
from fastv2c.files import remove_stale_temps, write_json_atomic
from fastv2c.jobs import ArgumentRefused, ResumableJob
from fastv2c.nn.localization import ref_source_name
from fastv2c.train.config import TrainConfig



#: The settings file of an all-folds run, in its output folder beside the fold results.
SETTINGS = "all_folds.job.json"

log = logging.getLogger(__name__)


class MissingLocalizer(FileNotFoundError):
    """A fold's LocalizationNet refs are neither in the store nor in a saved localizer, and
    ``train_missing`` is False."""


def fold_checkpoint(pattern: str, k: int) -> Path:
    """Fold ``k``'s checkpoint: ``pattern`` with ``{k}`` replaced (ArgumentRefused naming ``pattern`` without it)."""
    if "{k}" not in pattern:
        raise ArgumentRefused("pattern", f"must contain {{k}} where the fold's number goes "
                                         f"(e.g. runs/fold{{k}}/model.safetensors), got {pattern!r}")
    return Path(pattern.replace("{k}", str(k)))


def localizer_refs(store, k: int, folder: Path, *, device: str = "auto", epochs: int = 10,
                   train_missing: bool = True, verify: bool = True) -> str:
    """Make sure ``store`` holds fold ``k``'s LocalizationNet refs ``loc-fold{k}``; returns that name.

    When the store lacks them they come from ``folder/loc-fold{k}.safetensors`` if it exists (no
    retraining); otherwise, with ``train_missing``, a LocalizationNet is trained for the fold and saved
    there, and without it ``FileNotFoundError`` says what is missing.
    """
    from fastv2c.store import FrameStore
    from fastv2c.train.localizer import apply_localizer, train_localizer

    source = ref_source_name(k)
    if source in FrameStore.open(store).ref_sources:
        return source
    weights = Path(folder) / f"{source}.safetensors"
    dev = None if device == "auto" else device
    if weights.is_file():
        print(f"fold {k}: reference points {source!r} from {weights}")
        apply_localizer(store, weights, test_subject=k, device=dev, verify=verify)
    elif train_missing:
        print(f"fold {k}: training LocalizationNet -> {weights}")
        train_localizer(store, k, epochs=epochs, device=dev, weights_path=weights, verify=verify)
    else:
        raise MissingLocalizer(f"fold {k}: the store has no {source!r} refs and {weights} does not exist "
                               "(train_missing is False)")
    return source


def train_fold(config: TrainConfig, k: int, checkpoint: Path, *, localize: bool = False,
               localize_epochs: int = 10) -> None:
    """Train fold ``k`` into ``checkpoint``'s folder with ``config`` (its store, recipe and device;
    test subject, output folder and resume set here), resuming a killed run.

    ``localize``: train with LocalizationNet refs ``loc-fold{k}`` (:func:`localizer_refs`).
    """
    out = checkpoint.parent
    resume = (out / "checkpoint.pt").is_file()
    changes = dict(test_subject=k, out=str(out), resume=resume)
    if localize:
        changes["ref_source"] = localizer_refs(config.store, k, out, device=config.device, epochs=localize_epochs,
                                               verify=config.verify)
    # Without a checkpoint there is nothing to resume: a killed run's log alone is started afresh. A
    # folder with weights but no checkpoint is not this protocol's, and train refuses it.
    fresh_over_log = not resume and not (out / "model.safetensors").exists()
    from fastv2c.train.trainer import train

    result = train(dataclasses.replace(config, **changes), overwrite=fresh_over_log)
    if Path(result.weights) != checkpoint and not checkpoint.is_file():
        raise FileNotFoundError(f"training fold {k} wrote {result.weights}, not the expected {checkpoint}")


def _auc_range(rows: list[dict]):
    """The AUC range (mm) all ``rows`` share, or None when a row has no AUC or they differ."""
    ranges = {r.get("auc_max_mm") if r.get("auc") is not None else None for r in rows}
    return ranges.pop() if len(ranges) == 1 else None


def format_table(rows: list[dict]) -> str:
    """The per-fold table (paper Section 5) with a mean row; ``rows`` are fold results.

    The AUC column (:func:`fastv2c.eval.metrics.auc`) is headed with its range, e.g. ``AUC80``; when
    a fold's JSON predates the AUC, or the folds used different ranges, the column shows ``-``.
    """
    shared = _auc_range(rows)
    auc_head = f"AUC{shared:g}" if shared is not None else "AUC"
    head = (f"{'fold':>4}  {'test':>4}  {'frames':>7}  {'mean mm':>8}  {'median':>7}  {auc_head:>6}  "
            + "  ".join(f"{'<=' + str(d) + 'mm':>6}" for d in TABLE_THRESHOLDS) + f"  {'ms/frame':>8}  refs")
    lines = [head, "-" * len(head)]
    for r in rows:
        auc = "-" if shared is None else f"{r['auc']:.3f}"
        lines.append(f"{r['test_subject']:>4}  P{r['test_subject']:<3}  {r['frames_evaluated']:>7}  "
                     f"{r['mean_error_mm']:>8.2f}  {r['median_error_mm']:>7.2f}  {auc:>6}  "
                     + "  ".join(f"{100 * r['success_at_mm'][str(d)]:>5.1f}%" for d in TABLE_THRESHOLDS)
                     + f"  {r['ms_per_frame']:>8.2f}  {r['ref_source']}")
    if rows:
        frames = sum(r["frames_evaluated"] for r in rows)
        fold_mean = float(np.mean([r["mean_error_mm"] for r in rows]))
        frame_mean = sum(r["mean_error_mm"] * r["frames_evaluated"] for r in rows) / frames
        succ = {d: sum(r["success_at_mm"][str(d)] * r["frames_evaluated"] for r in rows) / frames for d in TABLE_THRESHOLDS}
        auc = "-" if shared is None else f"{_overall_auc(rows)['auc']:.3f}"
        lines.append("-" * len(head))
        lines.append(f"{'mean':>4}  {len(rows):>3}f  {frames:>7}  {fold_mean:>8.2f}  {'':>7}  {auc:>6}  "
                     + "  ".join(f"{100 * succ[d]:>5.1f}%" for d in TABLE_THRESHOLDS)
                     + f"  {'':>8}  (mean of fold means; over all frames {frame_mean:.2f} mm)")
    return "\n".join(lines)


def evaluate_all_folds(pattern: str, store, *, out_dir="runs/eval", folds=None,
                       train_config: TrainConfig | None = None, localize: bool = False, localize_epochs: int = 10,
                       **fold_kwargs) -> dict:
    """Run the leave-one-subject-out protocol fold by fold, skipping folds already done; returns the summary.

    ``folds``: default every fold the store's data set has (MSRA's nine subjects; the one test split
    of NYU, ICVL and HANDS2017).

    ``pattern``: the checkpoint path with ``{k}`` for the fold. ``train_config``: train the folds whose
    checkpoint is missing with this recipe (see :func:`train_fold`); ``None``: report them missing.
    ``fold_kwargs`` go to :func:`fastv2c.eval.evaluate.evaluate_fold`. The run holds an exclusive
    lock on ``out_dir`` (:func:`fastv2c.files.folder_lock`): a second run into it raises
    :class:`fastv2c.files.FolderLocked` naming the holder.

    The run records what decides the folds' numbers in ``out_dir/all_folds.job.json`` (the pattern, the
    store's manifest, refs, localize, max_frames, fast, allow_fold_mismatch, the AUC range): a later
    run into the same folder with other settings would mix its folds with these, and is refused with
    :class:`fastv2c.jobs.SettingsMismatch` naming each setting that differs. A refused run, or one
    that fails before its first fold is written, leaves nothing behind.
    """
    if folds is None:
        from fastv2c.store import read_manifest
        from fastv2c.datasets import dataset_of
        folds = dataset_of(read_manifest(store)).test_groups
    job = ResumableJob(out_dir, what="evaluate_all_folds", staged=False, settings_file=SETTINGS,
                       holding="fold results evaluated with other settings", argument="out_dir")
    with job:
        return _evaluate_all_folds_locked(job, pattern, store, folds, train_config, localize, localize_epochs,
                                          fold_kwargs)


def _warn_other_auc_range(row: dict, path: Path, max_mm) -> None:
    """Warn when a fold evaluated earlier has no AUC, or one over another range than ``max_mm``."""
    if row.get("auc") is None or row.get("auc_max_mm") != metrics.check_max_mm(max_mm):
        got = "no AUC" if row.get("auc") is None else f"its AUC over 0..{row.get('auc_max_mm'):g} mm"
        warnings.warn(f"{path} was evaluated earlier with {got}, not over 0..{float(max_mm):g} mm; the fold is "
                      "not evaluated again while that file exists, and the table shows no AUC", stacklevel=3)


def _overall_auc(rows: list[dict]) -> dict:
    """``auc`` over all frames of ``rows`` (with its range and definition), when they share a range.

    The AUC is a mean over frames, so the folds' AUCs weighted by their frames give all frames' AUC.
    """
    shared = _auc_range(rows)
    if not rows or shared is None:
        return {}
    frames = sum(r["frames_evaluated"] for r in rows)
    return {"auc": sum(r["auc"] * r["frames_evaluated"] for r in rows) / frames, "auc_max_mm": shared,
            "auc_definition": metrics.auc_definition(shared)}


def _evaluate_all_folds_locked(job: ResumableJob, pattern: str, store, folds, train_config, localize: bool,
                               localize_epochs: int, fold_kwargs: dict) -> dict:
    """:func:`evaluate_all_folds` once ``out``'s lock is held: settings, then each fold, then the summary."""
    out = job.out
    fold_checkpoint(pattern, 0)  # a pattern without {k} is refused before anything is written
    job.start(_run_settings(pattern, store, localize, fold_kwargs))
    stale = remove_stale_temps(out)  # a killed run's half-written files, never taken for results
    if stale:
        print(f"removed {len(stale)} temp file(s) a killed run left in {out}")
    rows, missing = [], []
    for k in folds:
        row = _fold_result(k, out, pattern, store, train_config, localize, localize_epochs, fold_kwargs)
        if row is None:
            missing.append(k)
        else:
            rows.append(row)
    summary = {"folds": [r["test_subject"] for r in rows], "missing_folds": missing,
               "mean_error_mm_per_fold": {str(r["test_subject"]): r["mean_error_mm"] for r in rows},
               "mean_error_mm": float(np.mean([r["mean_error_mm"] for r in rows])) if rows else None,
               "table": format_table(rows), **_overall_auc(rows)}
    write_json_atomic(out / "all_folds.json", summary)
    return summary


def _run_settings(pattern: str, store, localize: bool, fold_kwargs: dict) -> dict:
    """What decides a fold's numbers: the checkpoints, the store (by its manifest: a copy is the same
    store), the reference points, the frames, the inference path and the AUC range."""
    from fastv2c.store import read_manifest

    manifest = read_manifest(Path(getattr(store, "path", store)))
    return {"checkpoint": str(Path(pattern).absolute()),
            "store": {"dataset": manifest.get("dataset", "msra"), "created": manifest.get("created"),
                      "frames": manifest.get("frames")},
            "refs": fold_kwargs.get("refs"), "localize": bool(localize), "max_frames": fold_kwargs.get("max_frames"),
            "fast": bool(fold_kwargs.get("fast", False)),
            "allow_fold_mismatch": bool(fold_kwargs.get("allow_fold_mismatch", False)),
            "auc_max_mm": metrics.check_max_mm(fold_kwargs.get("auc_max_mm", metrics.AUC_MAX_MM))}


def _fold_result(k: int, out: Path, pattern: str, store, train_config, localize: bool, localize_epochs: int,
                 fold_kwargs: dict) -> dict | None:
    """Fold ``k``'s results: read back when done, else evaluated (trained first when its checkpoint is
    missing and ``train_config`` is given); ``None`` for a fold without a checkpoint."""
    done = out / f"fold{k}.json"
    if done.is_file():
        print(f"fold {k}: already evaluated ({done}), not run again")
        row = json.loads(done.read_text(encoding="utf-8"))
        _warn_other_auc_range(row, done, fold_kwargs.get("auc_max_mm", metrics.AUC_MAX_MM))
        return row
    ckpt = fold_checkpoint(pattern, k)
    if not ckpt.is_file():
        if train_config is None:
            log.warning("fold %s: no checkpoint %s, and no train_config to train it", k, ckpt)
            return None
        print(f"fold {k}: training into {ckpt.parent}")
        train_fold(dataclasses.replace(train_config, store=str(store)), k, ckpt, localize=localize,
                   localize_epochs=localize_epochs)
    elif localize:  # a trained fold on a store that lacks its refs: from its saved localizer
        localizer_refs(store, k, ckpt.parent, device=fold_kwargs.get("device") or "auto", train_missing=False,
                       verify=fold_kwargs.get("verify", True))
    print(f"fold {k}: evaluating {ckpt}")
    return evaluate_fold(ckpt, store, k, out_dir=out, **fold_kwargs)
