#include "joints.hpp"

#include <Eigen/Dense>
#include <stdexcept>

namespace fastv2c {
namespace {

void unpack(const float* m, Eigen::Matrix3d& A, Eigen::Vector3d& b) {
  for (int k = 0; k < 3; ++k) {
    for (int c = 0; c < 3; ++c) A(k, c) = static_cast<double>(m[4 * k + c]);
    b[k] = static_cast<double>(m[4 * k + 3]);
  }
}

}  // namespace

void joints_to_target(const double* joints, std::int64_t n, std::int64_t j, const float* affine, int grid,
                      double* target) {
  if (grid < 1) throw std::invalid_argument("grid must be positive");
  const double half = grid / 2.0;
  Eigen::Matrix3d A;
  Eigen::Vector3d b;
  for (std::int64_t i = 0; i < n; ++i) {
    unpack(affine + 12 * i, A, b);
    for (std::int64_t k = 0; k < j; ++k) {
      const Eigen::Map<const Eigen::Vector3d> p(joints + 3 * (i * j + k));
      Eigen::Map<Eigen::Vector3d> y(target + 3 * (i * j + k));
      y = ((A * p + b).array() - half) / half;
    }
  }
}

void target_to_joints(const double* target, std::int64_t n, std::int64_t j, const float* affine, int grid,
                      double* joints) {
  if (grid < 1) throw std::invalid_argument("grid must be positive");
  const double half = grid / 2.0;
  Eigen::Matrix3d A;
  Eigen::Vector3d b;
  for (std::int64_t i = 0; i < n; ++i) {
    unpack(affine + 12 * i, A, b);
    const Eigen::Matrix3d inv = A.inverse();
    for (std::int64_t k = 0; k < j; ++k) {
      const Eigen::Map<const Eigen::Vector3d> y(target + 3 * (i * j + k));
      Eigen::Map<Eigen::Vector3d> p(joints + 3 * (i * j + k));
      p = inv * ((y.array() * half + half).matrix() - b);
    }
  }
}

}  // namespace fastv2c
