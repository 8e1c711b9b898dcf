#include "reference_point.hpp"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <vector>

#include "threads.hpp"

namespace fastv2c {
namespace {

using Points = std::vector<Eigen::Vector3d>;

// The frame's valid pixels as float64 points; returns the first invalid pixel or -1.
template <class D>
std::int64_t frame_points(const RaggedBatch<D>& batch, std::int64_t i, const Camera& cam, Points& pts) {
  const Box box = batch.box(i);
  const D* crop = batch.depth + batch.offsets[i];
  pts.clear();
  for (std::int64_t r = 0; r < box.height(); ++r) {
    const float rowy = (cam.cy - static_cast<float>(box.top + r)) * cam.ify;
    for (std::int64_t c = 0; c < box.width(); ++c) {
      const D raw = crop[r * box.width() + c];
      if (invalid_depth(raw)) return r * box.width() + c;
      const float d = static_cast<float>(raw);
      if (!(d > 0.0f)) continue;
      const float colx = (static_cast<float>(box.left + c) - cam.cx) * cam.ifx;
      pts.emplace_back(static_cast<double>(colx * d), static_cast<double>(rowy * d), static_cast<double>(d));
    }
  }
  return -1;
}

Eigen::Vector3d refine(const Points& pts, double cube_mm) {
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  for (const auto& p : pts) sum += p;
  Eigen::Vector3d r = sum / static_cast<double>(pts.size());
  const double half = cube_mm / 2.0;
  for (int it = 0; it < kRefineIterations; ++it) {
    sum.setZero();
    std::int64_t count = 0;
    for (const auto& p : pts) {
      if ((p - r).cwiseAbs().maxCoeff() <= half) {
        sum += p;
        ++count;
      }
    }
    if (count == 0) break;
    const Eigen::Vector3d next = sum / static_cast<double>(count);
    const double moved = (next - r).norm();
    r = next;
    if (moved < kRefineToleranceMm) break;
  }
  return r;
}

}  // namespace

template <class D>
ReferenceStatus reference_points_batch(const RaggedBatch<D>& batch, const Camera& cam, double cube_mm, double* out,
                                       unsigned threads) {
  check_ragged(batch.size, batch.boxes, batch.offsets, batch.n);
  std::vector<ReferenceStatus> status(std::max(1u, threads));
  parallel_slices(static_cast<std::size_t>(batch.n), threads, [&](std::size_t begin, std::size_t end, unsigned t) {
    Points pts;
    for (std::size_t i = begin; i < end; ++i) {
      const auto frame = static_cast<std::int64_t>(i);
      const std::int64_t p = frame_points(batch, frame, cam, pts);
      if (p >= 0) {
        status[t].bad.frame = frame;
        status[t].bad.pixel = p;
        status[t].bad.value = static_cast<double>(batch.depth[batch.offsets[frame] + p]);
        return;
      }
      if (pts.empty()) {
        if (status[t].empty_frame < 0) status[t].empty_frame = frame;
        out[3 * i] = out[3 * i + 1] = out[3 * i + 2] = std::nan("");
        continue;  // keep scanning: an invalid depth later in the batch is reported first
      }
      const Eigen::Vector3d r = refine(pts, cube_mm);
      for (int k = 0; k < 3; ++k) out[3 * i + k] = r[k];
    }
  });
  ReferenceStatus result;
  for (const auto& s : status) {
    if (!result.bad.found() && s.bad.found()) result.bad = s.bad;
    if (result.empty_frame < 0 && s.empty_frame >= 0) result.empty_frame = s.empty_frame;
  }
  return result;
}

template ReferenceStatus reference_points_batch<float>(const RaggedBatch<float>&, const Camera&, double, double*,
                                                       unsigned);
template ReferenceStatus reference_points_batch<std::uint16_t>(const RaggedBatch<std::uint16_t>&, const Camera&,
                                                               double, double*, unsigned);

}  // namespace fastv2c
