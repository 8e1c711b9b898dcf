#pragma once
// Plain data shared by the kernels: the camera constants, a frame's box, a bad-pixel report.
#include <cstdint>
#include <cstring>

namespace fastv2c {

// Float32 pixel constants of the spec: cx, cy, ifx = float32(1/fx), ify = float32(1/fy).
struct Camera {
  float cx, cy, ifx, ify;
};

// Half-open crop box in image pixels, MSRA layout.
struct Box {
  std::int64_t left, top, right, bottom;
  std::int64_t width() const { return right - left; }
  std::int64_t height() const { return bottom - top; }
};

// First invalid depth (NaN, inf, negative) of a batch, or first non-finite point (frame = cloud,
// pixel = point index within it); frame < 0 means none.
struct BadPixel {
  std::int64_t frame = -1;
  std::int64_t pixel = -1;
  double value = 0.0;
  bool found() const { return frame >= 0; }
};

// A ragged batch of crops: depth[offsets[i] .. offsets[i+1]) is frame i, row-major in boxes[i].
template <class D>
struct RaggedBatch {
  const D* depth;
  std::int64_t size;           // total number of depth values
  const std::int64_t* boxes;   // (n, 4) left, top, right, bottom
  const std::int64_t* offsets; // (n + 1)
  std::int64_t n;
  Box box(std::int64_t i) const { return {boxes[4 * i], boxes[4 * i + 1], boxes[4 * i + 2], boxes[4 * i + 3]}; }
};

// Throws std::invalid_argument unless boxes and offsets describe `size` values exactly.
void check_ragged(std::int64_t size, const std::int64_t* boxes, const std::int64_t* offsets, std::int64_t n);

// A ragged batch of point clouds: points[3 * offsets[i] .. 3 * offsets[i+1]) are cloud i's points,
// each (x, y, z) float32 mm in camera coordinates, interleaved.
struct PointBatch {
  const float* points;
  std::int64_t size;           // total number of points
  const std::int64_t* offsets; // (n + 1)
  std::int64_t n;
};

// Throws std::invalid_argument unless offsets run from 0 to `size` without falling (empty clouds are fine).
void check_point_offsets(std::int64_t size, const std::int64_t* offsets, std::int64_t n);

// Whether this CPU runs AVX2 (loops compiled twice pick their AVX2 form at run time by it).
bool cpu_has_avx2();

// Farthest depth (mm) a crop may hold; beyond it a full frame's pixel is no data. Equals
// fastv2c.spec.MAX_DEPTH_MM (exported as _core.max_depth_mm; a test compares the two).
constexpr float kMaxDepthMm = 65535.0f;
constexpr std::uint32_t kMaxDepthBits = 0x477fff00u;  // the bits of kMaxDepthMm

// True for a depth no image may hold: NaN, +-inf or negative (-0 is fine: it means no data).
// On the bits, with no branch, so the pixel loops stay vectorisable.
inline bool unreadable_depth(float d) {
  std::uint32_t bits;
  std::memcpy(&bits, &d, sizeof bits);
  return ((bits & 0x7f800000u) == 0x7f800000u) | (bits > 0x80000000u);
}
inline bool unreadable_depth(std::uint16_t) { return false; }

// True for a depth a crop may not hold: unreadable or beyond kMaxDepthMm. |d|'s bits above
// kMaxDepthMm's cover too far, inf and NaN at once; still branch-free.
inline bool invalid_depth(float d) {
  std::uint32_t bits;
  std::memcpy(&bits, &d, sizeof bits);
  return ((bits & 0x7fffffffu) > kMaxDepthBits) | (bits > 0x80000000u);
}
inline bool invalid_depth(std::uint16_t d) { return kMaxDepthMm < 65535.0f && d > kMaxDepthMm; }  // false today

// True for NaN and +-inf, on the bits and branch-free (a point coordinate must be finite).
inline bool nonfinite(float v) {
  std::uint32_t bits;
  std::memcpy(&bits, &v, sizeof bits);
  return (bits & 0x7f800000u) == 0x7f800000u;
}

}  // namespace fastv2c
