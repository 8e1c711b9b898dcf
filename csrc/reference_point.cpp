#include "reference_point.hpp"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "threads.hpp"

namespace fastv2c {
namespace {

// A frame's valid pixels as float64 points, one array per axis (the refinement's passes stream them).
struct Points {
  std::vector<double> x, y, z;
  void clear() { x.clear(); y.clear(); z.clear(); }
  bool empty() const { return z.empty(); }
  std::size_t size() const { return z.size(); }
};

// The frame's valid pixels as points; returns the first invalid pixel or -1.
template <class D>
std::int64_t frame_points(const RaggedBatch<D>& batch, std::int64_t i, const Camera& cam, Points& pts) {
  const Box box = batch.box(i);
  const D* crop = batch.depth + batch.offsets[i];
  pts.clear();
  const auto pixels = static_cast<std::size_t>(box.height() * box.width());
  pts.x.reserve(pixels);
  pts.y.reserve(pixels);
  pts.z.reserve(pixels);
  for (std::int64_t r = 0; r < box.height(); ++r) {
    const float rowy = (cam.cy - static_cast<float>(box.top + r)) * cam.ify;
    for (std::int64_t c = 0; c < box.width(); ++c) {
      const D raw = crop[r * box.width() + c];
      if (invalid_depth(raw)) return r * box.width() + c;
      const float d = static_cast<float>(raw);
      if (!(d > 0.0f)) continue;
      const float colx = (static_cast<float>(box.left + c) - cam.cx) * cam.ifx;
      pts.x.push_back(static_cast<double>(colx * d));
      pts.y.push_back(static_cast<double>(rowy * d));
      pts.z.push_back(static_cast<double>(d));
    }
  }
  return -1;
}

// Sum (in raster order) and count of the points within `half` of r per axis (all of them when
// `half` is infinite). Branch-free: a point outside adds +0.0, which leaves a sum unchanged.
std::int64_t sum_within(const Points& pts, const Eigen::Vector3d& r, double half, Eigen::Vector3d& sum) {
  double sx = 0.0, sy = 0.0, sz = 0.0;
  std::int64_t count = 0;
  const std::size_t n = pts.size();
  const double* px = pts.x.data();
  const double* py = pts.y.data();
  const double* pz = pts.z.data();
  for (std::size_t k = 0; k < n; ++k) {
    const bool in = std::fabs(px[k] - r[0]) <= half && std::fabs(py[k] - r[1]) <= half &&
                    std::fabs(pz[k] - r[2]) <= half;
    sx += in ? px[k] : 0.0;
    sy += in ? py[k] : 0.0;
    sz += in ? pz[k] : 0.0;
    count += in;
  }
  sum = Eigen::Vector3d(sx, sy, sz);
  return count;
}

Eigen::Vector3d refine(const Points& pts, double cube_mm) {
  Eigen::Vector3d sum;
  sum_within(pts, Eigen::Vector3d::Zero(), std::numeric_limits<double>::infinity(), sum);
  Eigen::Vector3d r = sum / static_cast<double>(pts.size());
  const double half = cube_mm / 2.0;
  for (int it = 0; it < kRefineIterations; ++it) {
    const std::int64_t count = sum_within(pts, r, half, sum);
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
