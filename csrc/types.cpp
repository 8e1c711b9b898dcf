#include "types.hpp"

#include <stdexcept>
#include <string>

namespace fastv2c {

void check_ragged(std::int64_t size, const std::int64_t* boxes, const std::int64_t* offsets, std::int64_t n) {
  if (n < 0) throw std::invalid_argument("batch size must be non-negative");
  if (offsets[0] != 0) throw std::invalid_argument("offsets[0] must be 0");
  for (std::int64_t i = 0; i < n; ++i) {
    const std::int64_t w = boxes[4 * i + 2] - boxes[4 * i], h = boxes[4 * i + 3] - boxes[4 * i + 1];
    if (boxes[4 * i] < 0 || boxes[4 * i + 1] < 0 || w <= 0 || h <= 0)
      throw std::invalid_argument("boxes[" + std::to_string(i) + "] must have 0 <= left < right, 0 <= top < bottom");
    if (offsets[i + 1] - offsets[i] != w * h)
      throw std::invalid_argument("frame " + std::to_string(i) + ": offsets do not match the box area");
  }
  if (offsets[n] != size) throw std::invalid_argument("offsets[-1] must equal the number of depth values");
}

}  // namespace fastv2c
