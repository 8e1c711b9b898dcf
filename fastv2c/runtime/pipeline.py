"""The pipeline of one or many frames as plain functions, in the order they run::

    segment -> centre_of_mass -> localize -> voxelize (fastv2c.voxel) -> network -> to_millimetres

The crops travel between the steps as one :class:`fastv2c.CropBatch`, checked once where it is made
(:func:`segment_crops`, or the estimator from the caller's crops), never again by a later step.

:class:`fastv2c.runtime.estimator.HandPoseEstimator` (batches) and
:class:`fastv2c.runtime.realtime.RealtimeEstimator` (one frame, CUDA graphs) both call these, so each
step has one implementation. :func:`load_trained` reads a network, its config and its
LocalizationNet the same way for both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fastv2c import checks as check
from fastv2c.crops import CropBatch
from fastv2c.datasets import geometry_of
from fastv2c.spec import Geometry, Intrinsics, VoxelGrid, identity_inverse
from fastv2c.voxel import default_backend, reference_points, segment_hands


def geometry_from_config(config: dict) -> Geometry:
    """The :class:`~fastv2c.spec.Geometry` (camera, cube, grid, margin) a checkpoint was trained with;
    what its config lacks is its data set's (:func:`fastv2c.datasets.geometry_of`)."""
    return geometry_of(config)


def grid_from_config(config: dict) -> VoxelGrid:
    """The :class:`VoxelGrid` a checkpoint was trained with (:func:`geometry_from_config`'s grid)."""
    return geometry_from_config(config).grid


def intrinsics_from_config(config: dict) -> Intrinsics:
    """The camera a checkpoint was trained with (:func:`geometry_from_config`'s; its data set's when the
    config has none)."""
    return geometry_from_config(config).intrinsics


def segment(images: np.ndarray, cube_mm: float, *, threads: int | None = None):
    """Full ``(N, H, W)`` depth images -> the segmented hands as a ragged batch ``(depth, boxes, offsets)``
    (docs/design.md §3; :func:`fastv2c.voxel.segment_hands` on the host back end, even when Warp voxelizes)."""
    return segment_hands(images, cube_mm=cube_mm, backend=default_backend(), threads=threads)


def segment_crops(images: np.ndarray, intrinsics: Intrinsics, cube_mm: float, *, threads: int | None = None,
                  name: str = "images") -> CropBatch:
    """Full ``(N, H, W)`` depth images of camera ``intrinsics`` -> the segmented hands as one
    :class:`~fastv2c.crops.CropBatch` (:func:`segment`, which checks the images' values, then the batch
    checked once; errors call the images ``name``)."""
    flat, boxes, offsets = segment_hands(images, cube_mm=cube_mm, backend=default_backend(), threads=threads,
                                         name=name)
    return CropBatch(flat, boxes, offsets, intrinsics)


def centre_of_mass(crops, *args, threads: int | None = None) -> np.ndarray:
    """``(N, 3)`` float64 mm: each crop's centre of mass refined in the cube (docs/design.md §3).

    ``centre_of_mass(crops, cube_mm)`` of a :class:`~fastv2c.crops.CropBatch`; the array spelling
    ``centre_of_mass(depth, boxes, offsets, intrinsics, cube_mm)`` makes the arrays into one first.
    """
    if isinstance(crops, CropBatch):
        (cube_mm,) = args
        return reference_points(crops, cube_mm=cube_mm, backend=default_backend(), threads=threads)
    boxes, offsets, intrinsics, cube_mm = args  # the back end checks the arrays (natively, when it can)
    check.check_intrinsics(intrinsics)  # the back end would take None for MSRA's camera
    return reference_points(crops, boxes, offsets, intrinsics=intrinsics, cube_mm=cube_mm, backend=default_backend(),
                            threads=threads)


def localize(localizer, crops: CropBatch, com: np.ndarray, cube_mm: float, device) -> np.ndarray:
    """The reference points ``(N, 3)`` float64 mm of ``crops``: ``com`` moved by LocalizationNet, or
    ``com`` itself when ``localizer`` is ``None``."""
    if localizer is None:
        return com
    from fastv2c.nn.localization import refine_refs
    return refine_refs(localizer, crops, com, cube_mm=cube_mm, device=device)


def to_millimetres(y: np.ndarray, refs: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """The network's normalised ``(N, J, 3)`` output -> joints in mm, float64 (the exact inverse map,
    :func:`fastv2c.voxel.reference.target_to_joints` with no augmentation, to the bit)."""
    y = check.as_array("network output", y, dtype=np.float64)
    if y.ndim != 3 or y.shape[2] != 3:
        raise ValueError(f"network output must have shape (N, J, 3), got {y.shape}")
    check.check_finite("network output", y)
    return identity_inverse(y, check.check_refs(refs, y.shape[0]), check.check_grid(grid))


def find_localizer(checkpoint, config: dict) -> Path | None:
    """Where the LocalizationNet of a network trained with ``loc-fold{k}`` refs lies: the config's
    ``localizer`` path, beside the checkpoint, or in the training store's folder (``None``: not found)."""
    source = str(config.get("ref_source", "com"))
    if not source.startswith("loc-"):
        return None
    candidates = [Path(p) for p in [config.get("localizer")] if p] + [Path(checkpoint).parent / f"{source}.safetensors"]
    if config.get("store"):
        candidates.append(Path(config["store"]) / f"{source}.safetensors")
    return next((p for p in candidates if p.is_file()), None)


def load_trained(path, localizer="auto"):
    """``(model, config, localizer)`` of a trained network on the CPU.

    ``localizer``: a LocalizationNet weights file, ``None`` (centre of mass), or ``"auto"``
    (:func:`find_localizer`; ``None`` when not found).
    """
    from fastv2c.nn.localization import load_localizer
    from fastv2c.nn.weights import load_model

    model, config = load_model(path, device="cpu")
    if localizer == "auto":
        localizer = find_localizer(path, config)
    loc = load_localizer(localizer)[0] if localizer is not None else None
    return model, config, loc
