"""fastv2c: FastV2C-HandNet hand pose from one depth image, with fast voxelizers.

depth pixels -> 3D points -> 88^3 occupancy grid -> 3D CNN -> 21 joints (mm).
"""

from .spec import (AUG_FIELDS, DEFAULT_GRID, MSRA_INTRINSICS, PAPER_AUGMENTATION, AugmentRanges, Intrinsics,
                   VoxelGrid, affine_maps, augmentation_params, identity_augmentation)

__version__ = "0.1.0"

__all__ = [
    "AUG_FIELDS", "DEFAULT_GRID", "MSRA_INTRINSICS", "PAPER_AUGMENTATION", "AugmentRanges", "Intrinsics",
    "VoxelGrid", "affine_maps", "augmentation_params", "identity_augmentation", "HandPoseEstimator",
]


def __getattr__(name):
    # Lazy, so `import fastv2c` does not import torch.
    if name == "HandPoseEstimator":
        from .estimator import HandPoseEstimator
        return HandPoseEstimator
    raise AttributeError(f"module 'fastv2c' has no attribute {name!r}")
