#include "types.hpp"

#include <stdexcept>
#include <string>

namespace fastv2c {

constexpr std::int64_t kMaxExtent = std::int64_t(1) << 24;

bool cpu_has_avx2() {
  static const bool has = [] {
    __builtin_cpu_init();  // callers may run from static initialisers, before libgcc's own
    return __builtin_cpu_supports("avx2") != 0;
  }();
  return has;
}

void check_ragged(std::int64_t size, const std::int64_t* boxes, const std::int64_t* offsets, std::int64_t n) {
  if (n < 0) throw std::invalid_argument("batch size must be non-negative");
  if (offsets[0] != 0) throw std::invalid_argument("offsets[0] must be 0");
  for (std::int64_t i = 0; i < n; ++i) {
    const std::int64_t left = boxes[4 * i], top = boxes[4 * i + 1], right = boxes[4 * i + 2],
                       bottom = boxes[4 * i + 3];
    // The extent bound keeps w * h (and left + column) from overflowing: no image is 2^24 wide.
    if (left < 0 || top < 0 || right > kMaxExtent || bottom > kMaxExtent || right <= left || bottom <= top)
      throw std::invalid_argument("boxes[" + std::to_string(i) + "] must have 0 <= left < right <= 2^24 and "
                                  "0 <= top < bottom <= 2^24");
    // Bounded first (offsets[i] already is, from offsets[0] = 0), so the difference cannot overflow:
    // areas summing past 2^64 must not wrap around to a plausible offsets[n].
    if (offsets[i + 1] < offsets[i] || offsets[i + 1] > size)
      throw std::invalid_argument("offsets must be non-decreasing and at most the number of depth values");
    const std::int64_t w = right - left, h = bottom - top;
    if (offsets[i + 1] - offsets[i] != w * h)
      throw std::invalid_argument("frame " + std::to_string(i) + ": offsets do not match the box area");
  }
  if (offsets[n] != size) throw std::invalid_argument("offsets[-1] must equal the number of depth values");
}

void check_point_offsets(std::int64_t size, const std::int64_t* offsets, std::int64_t n) {
  if (n < 0) throw std::invalid_argument("batch size must be non-negative");
  if (offsets[0] != 0) throw std::invalid_argument("offsets[0] must be 0");
  for (std::int64_t i = 0; i < n; ++i)
    if (offsets[i + 1] < offsets[i] || offsets[i + 1] > size)
      throw std::invalid_argument("offsets must be non-decreasing and at most the number of points");
  if (offsets[n] != size) throw std::invalid_argument("offsets[-1] must equal the number of points");
}

}  // namespace fastv2c
