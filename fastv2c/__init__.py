"""fastv2c: FastV2C-HandNet hand pose from one depth image, with fast voxelizers.

depth pixels -> 3D points -> 88^3 occupancy grid -> 3D CNN -> 21 joints (mm).

The public API, layer by layer (``import fastv2c`` loads NumPy only; the torch-facing names load
torch on first use)::

    the spec        VoxelGrid, Intrinsics, augmentation_params, affine_maps   (fastv2c.spec)
    crops           CropBatch: a batch of depth crops, checked once            (fastv2c.crops)
    voxels          voxelize_depth, voxelize_points, reference_points,        (fastv2c.voxel)
                    available_backends
    the network     FastV2CNet, load_model                                     (fastv2c.nn)
    prediction      HandPoseEstimator (batches), RealtimeEstimator (one frame) (fastv2c.runtime)
"""

from fastv2c.spec import (AUG_FIELDS, DEFAULT_GRID, MSRA_INTRINSICS, PAPER_AUGMENTATION, AugmentRanges, Intrinsics,
                          VoxelGrid, affine_maps, augmentation_params, identity_augmentation)
from fastv2c.crops import Crop, CropBatch
from fastv2c.voxel import available_backends, occupied_indices, reference_points, voxelize_depth, voxelize_points

__version__ = "0.3.0"

__all__ = [
    "AUG_FIELDS", "DEFAULT_GRID", "MSRA_INTRINSICS", "PAPER_AUGMENTATION", "AugmentRanges", "Intrinsics",
    "VoxelGrid", "affine_maps", "augmentation_params", "identity_augmentation", "Crop", "CropBatch",
    "voxelize_depth", "voxelize_points", "reference_points", "occupied_indices", "available_backends",
    "FastV2CNet", "load_model", "HandPoseEstimator", "RealtimeEstimator",
]

_LAZY = {  # torch-facing names: imported on first use, so `import fastv2c` stays torch-free
    "FastV2CNet": "fastv2c.nn.model",
    "load_model": "fastv2c.nn.weights",
    "HandPoseEstimator": "fastv2c.runtime.estimator",
    "RealtimeEstimator": "fastv2c.runtime.realtime",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fastv2c' has no attribute {name!r}")
