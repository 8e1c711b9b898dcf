#include "segment.hpp"

#include <algorithm>
#include <stdexcept>

#include "threads.hpp"

namespace fastv2c {

template <class D>
Segment<D> segment_hand(const D* image, std::int64_t height, std::int64_t width, double cube_mm) {
  if (height <= 0 || width <= 0) throw std::invalid_argument("image must have a positive height and width");
  Segment<D> seg;
  const std::int64_t size = height * width;
  bool any = false;
  D d0{};
  for (std::int64_t i = 0; i < size; ++i) {
    if (invalid_depth(image[i])) {
      seg.bad_pixel = i;
      seg.bad_value = static_cast<double>(image[i]);
      return seg;
    }
    if (image[i] > D(0) && (!any || image[i] < d0)) {
      d0 = image[i];
      any = true;
    }
  }
  if (!any) {
    seg.empty = true;
    return seg;
  }
  const double limit = static_cast<double>(d0) + cube_mm;
  std::vector<std::uint8_t> mask(static_cast<std::size_t>(size));
  for (std::int64_t i = 0; i < size; ++i)
    mask[i] = image[i] > D(0) && image[i] >= d0 && static_cast<double>(image[i]) <= limit;

  // Flood fill in raster order: components are found in the order of their first pixel, so a
  // strict '>' keeps the earliest of equally large ones.
  std::vector<std::int32_t> label(static_cast<std::size_t>(size), 0);
  std::vector<std::int64_t> stack;
  std::int32_t next = 0, best = 0;
  std::int64_t best_count = 0;
  Box best_box{0, 0, 0, 0};
  for (std::int64_t start = 0; start < size; ++start) {
    if (!mask[start] || label[start]) continue;
    const std::int32_t id = ++next;
    std::int64_t count = 0, r0 = height, r1 = -1, c0 = width, c1 = -1;
    label[start] = id;
    stack.assign(1, start);
    while (!stack.empty()) {
      const std::int64_t p = stack.back();
      stack.pop_back();
      ++count;
      const std::int64_t r = p / width, c = p % width;
      r0 = std::min(r0, r), r1 = std::max(r1, r), c0 = std::min(c0, c), c1 = std::max(c1, c);
      for (std::int64_t dr = -1; dr <= 1; ++dr) {
        for (std::int64_t dc = -1; dc <= 1; ++dc) {
          const std::int64_t rr = r + dr, cc = c + dc;
          if (rr < 0 || rr >= height || cc < 0 || cc >= width) continue;
          const std::int64_t q = rr * width + cc;
          if (mask[q] && !label[q]) {
            label[q] = id;
            stack.push_back(q);
          }
        }
      }
    }
    if (count > best_count) {
      best_count = count;
      best = id;
      best_box = {c0, r0, c1 + 1, r1 + 1};
    }
  }
  seg.box = best_box;
  seg.crop.assign(static_cast<std::size_t>(best_box.width() * best_box.height()), D(0));
  for (std::int64_t r = best_box.top; r < best_box.bottom; ++r)
    for (std::int64_t c = best_box.left; c < best_box.right; ++c)
      if (label[r * width + c] == best)
        seg.crop[(r - best_box.top) * best_box.width() + (c - best_box.left)] = image[r * width + c];
  return seg;
}

template <class D>
std::vector<Segment<D>> segment_hands(const D* images, std::int64_t n, std::int64_t height, std::int64_t width,
                                      double cube_mm, unsigned threads) {
  if (n < 0) throw std::invalid_argument("number of images must be non-negative");
  std::vector<Segment<D>> out(static_cast<std::size_t>(n));
  parallel_slices(static_cast<std::size_t>(n), threads, [&](std::size_t begin, std::size_t end, unsigned) {
    for (std::size_t i = begin; i < end; ++i)
      out[i] = segment_hand(images + static_cast<std::int64_t>(i) * height * width, height, width, cube_mm);
  });
  return out;
}

template Segment<float> segment_hand<float>(const float*, std::int64_t, std::int64_t, double);
template Segment<std::uint16_t> segment_hand<std::uint16_t>(const std::uint16_t*, std::int64_t, std::int64_t, double);
template std::vector<Segment<float>> segment_hands<float>(const float*, std::int64_t, std::int64_t, std::int64_t,
                                                          double, unsigned);
template std::vector<Segment<std::uint16_t>> segment_hands<std::uint16_t>(const std::uint16_t*, std::int64_t,
                                                                          std::int64_t, std::int64_t, double,
                                                                          unsigned);

}  // namespace fastv2c
