#pragma once
// The voxel map applied to joints (NOTES §3 step 6): world mm <-> normalised targets, float64.
#include <cstdint>

namespace fastv2c {

// joints (n, j, 3) mm -> targets (n, j, 3), y = (A p + b - G/2) / (G/2), with the frame's
// float32-rounded affine (n, 12) evaluated in float64.
void joints_to_target(const double* joints, std::int64_t n, std::int64_t j, const float* affine, int grid,
                      double* target);

// The exact inverse: p = A^-1 (y * G/2 + G/2 - b).
void target_to_joints(const double* target, std::int64_t n, std::int64_t j, const float* affine, int grid,
                      double* joints);

}  // namespace fastv2c
