"""The frame store: a data set packed into memory-mappable arrays, the jobs that write it, and its readers.

Public names (import them from here, ``from fastv2c.store import ...``):

- the store: :class:`FrameStore` (open, gather, verify), :func:`splits`, :func:`read_manifest`,
  :func:`store_identity`, :func:`verify_checksums` and its statuses, :class:`StoreDamaged`,
  :class:`StoreUnverifiable` (``frame_store.py``);
- building one from a data set tree: :func:`preprocess` (``build.py``, the ``fastv2c preprocess`` job);
- its occupancy grids on disk: :func:`voxelize_store`, :class:`VoxelFile` (``voxelize.py``);
- V2V-PoseNet's center files, read onto its frames and written from it: :func:`read_center_dir`,
  :func:`write_center_dir` (the module :mod:`~fastv2c.store.centers`);
- training batches for torch: :class:`StoreBatches`, :func:`make_loader`, :func:`epoch_order`
  (``torch_dataset.py``; loaded on first use, so the rest of the room stays torch-free).
"""

from fastv2c.store.frame_store import (MANIFEST, MISMATCH, MISSING, UNRECORDED, FrameStore, StoreDamaged,
                                       StoreUnverifiable, check_files, partial_path, read_manifest, reader_files,
                                       record_checksums, splits, store_identity, verify_checksums)
from fastv2c.store.build import preprocess
from fastv2c.store.voxelize import FORMATS as VOXEL_FORMATS
from fastv2c.store.voxelize import VoxelFile, voxelize_store
from fastv2c.store import centers
from fastv2c.store.centers import read_center_dir, read_centers, write_center_dir

_LAZY = {name: "fastv2c.store.torch_dataset" for name in ("StoreBatches", "make_loader", "epoch_order")}

__all__ = [
    "MANIFEST", "MISMATCH", "MISSING", "UNRECORDED", "FrameStore", "StoreDamaged", "StoreUnverifiable",
    "check_files", "partial_path", "read_manifest", "reader_files", "record_checksums", "splits", "store_identity",
    "verify_checksums",
    "preprocess",
    "VOXEL_FORMATS", "VoxelFile", "voxelize_store",
    "centers", "read_center_dir", "read_centers", "write_center_dir",
    "StoreBatches", "make_loader", "epoch_order",
]


def __getattr__(name):
    if name in _LAZY:  # torch-facing: imported on first use
        import importlib
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fastv2c.store' has no attribute {name!r}")
