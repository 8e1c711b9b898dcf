#include "segment.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <stdexcept>

#include "threads.hpp"

namespace fastv2c {

namespace {

// The nearest depth is found as a min over integer keys (positive floats order like their bit
// patterns), branch-free so the loop vectorises.
constexpr std::int32_t kNoDepth = 0x7f800000;  // +inf's bits: above every positive finite float

inline float depth_of_key(std::int32_t key, float) {
  float v;
  std::memcpy(&v, &key, sizeof v);
  return v;
}
inline std::uint16_t depth_of_key(std::int32_t key, std::uint16_t) { return static_cast<std::uint16_t>(key); }

// The key of the largest D <= limit, so `depth_key(v) <= key_limit(limit)` is exactly
// `0 < double(v) <= limit` for a valid v. Comparing keys (not floats) keeps the mask consistent
// with the integer min that found d0, also where the FPU treats subnormals as zero (DAZ).
inline std::int32_t key_limit(double limit, float) {
  const double top = std::numeric_limits<float>::max();
  float f = static_cast<float>(limit < top ? limit : top);  // (the cast of a larger double is undefined)
  if (static_cast<double>(f) > limit) f = std::nextafter(f, -std::numeric_limits<float>::infinity());
  std::int32_t bits;
  std::memcpy(&bits, &f, sizeof bits);
  return bits;
}
inline std::int32_t key_limit(double limit, std::uint16_t) {
  return limit >= 65535.0 ? 65535 : static_cast<std::int32_t>(std::floor(limit));
}

// A valid depth's key: its bits for a float (positive floats order like their bit patterns),
// its value for a uint16; 0 and -0.0 map to values <= 0.
inline std::int32_t depth_key(float v) {
  std::int32_t bits;
  std::memcpy(&bits, &v, sizeof bits);
  return bits;
}
inline std::int32_t depth_key(std::uint16_t v) { return v; }

// Sets key to the least depth in (0, far] (as a key; beyond `far` is no data) and says whether any
// depth is unreadable (NaN, inf, negative).
// Invalid floats show in the min and max of their bits as signed integers: NaN and inf at or above
// +inf's bits, negative values below 0 (except -0.0, INT32_MIN, a valid 0).
[[gnu::always_inline]] inline bool scan_depths(const float* image, std::int64_t size, std::int32_t far,
                                               std::int32_t& key) {
  std::int32_t k = kNoDepth, hi = 0, lo = 0;
  for (std::int64_t i = 0; i < size; ++i) {
    std::int32_t s;
    std::memcpy(&s, image + i, sizeof s);
    const std::int32_t cand = s > 0 && s <= far ? s : kNoDepth;
    const std::int32_t neg = s == std::numeric_limits<std::int32_t>::min() ? 0 : s;
    k = cand < k ? cand : k;
    hi = s > hi ? s : hi;
    lo = neg < lo ? neg : lo;
  }
  key = k;
  return hi >= kNoDepth || lo < 0;
}
[[gnu::always_inline]] inline bool scan_depths(const std::uint16_t* image, std::int64_t size, std::int32_t far,
                                               std::int32_t& key) {
  std::int32_t k = kNoDepth;
  for (std::int64_t i = 0; i < size; ++i) {
    const std::int32_t cand = image[i] && image[i] <= far ? std::int32_t(image[i]) : kNoDepth;
    k = cand < k ? cand : k;
  }
  key = k;
  return false;
}

// mask[i] = 1 for a depth in (0, limit] (as keys), else 0.
template <class D>
[[gnu::always_inline]] inline void band_mask(const D* image, std::int64_t size, std::int32_t limit,
                                             std::uint8_t* mask) {
  for (std::int64_t i = 0; i < size; ++i) {
    const std::int32_t k = depth_key(image[i]);
    mask[i] = (k > 0) & (k <= limit);
  }
}

// The two full-image passes compiled for AVX2 (chosen at run time when the CPU has it: SSE2 has no
// 32-bit integer min or max, which the scan is made of) and for the baseline ISA. Integer work
// only, so both give the same result.
template <class D>
__attribute__((target("avx2"))) bool scan_depths_avx2(const D* image, std::int64_t size, std::int32_t far,
                                                      std::int32_t& key) {
  return scan_depths(image, size, far, key);
}
template <class D>
bool scan_depths_base(const D* image, std::int64_t size, std::int32_t far, std::int32_t& key) {
  return scan_depths(image, size, far, key);
}
template <class D>
__attribute__((target("avx2"))) void band_mask_avx2(const D* image, std::int64_t size, std::int32_t limit,
                                                    std::uint8_t* mask) {
  band_mask(image, size, limit, mask);
}
template <class D>
void band_mask_base(const D* image, std::int64_t size, std::int32_t limit, std::uint8_t* mask) {
  band_mask(image, size, limit, mask);
}

// A horizontal run [c0, c1) of masked pixels in one row, and its union-find parent (a run index).
struct Run {
  std::int64_t row, c0, c1, parent;
};

std::int64_t find_root(std::vector<Run>& runs, std::size_t i) {
  std::int64_t root = static_cast<std::int64_t>(i);
  while (runs[root].parent != root) root = runs[root].parent;
  for (std::int64_t j = static_cast<std::int64_t>(i); runs[j].parent != root;) {  // path compression
    const std::int64_t next = runs[j].parent;
    runs[j].parent = root;
    j = next;
  }
  return root;
}

void unite(std::vector<Run>& runs, std::int64_t a, std::int64_t b) {
  const std::int64_t ra = find_root(runs, a), rb = find_root(runs, b);
  if (ra < rb) runs[rb].parent = ra;
  else if (rb < ra) runs[ra].parent = rb;
}

}  // namespace

template <class D>
Segment<D> segment_hand(const D* image, std::int64_t height, std::int64_t width, double cube_mm) {
  if (height <= 0 || width <= 0) throw std::invalid_argument("image must have a positive height and width");
  Segment<D> seg;
  const std::int64_t size = height * width;
  // Validity and the nearest depth in one branch-free pass (it vectorises); the first bad pixel
  // is looked for only when there is one.
  std::int32_t key = kNoDepth;
  const std::int32_t far = key_limit(kMaxDepthMm, D{});  // a full frame's far background is no data
  const bool bad = cpu_has_avx2() ? scan_depths_avx2(image, size, far, key) : scan_depths_base(image, size, far, key);
  if (bad) {
    for (std::int64_t i = 0; i < size; ++i)
      if (unreadable_depth(image[i])) {
        seg.bad_pixel = i;
        seg.bad_value = static_cast<double>(image[i]);
        return seg;
      }
  }
  if (key == kNoDepth) {
    seg.empty = true;
    return seg;
  }
  const D d0 = depth_of_key(key, D{});
  // d0 is the least valid depth, so every valid depth is >= d0: the mask is 0 < d <= min(d0 + C, far).
  const std::int32_t limit = key_limit(std::min(static_cast<double>(d0) + cube_mm, double(kMaxDepthMm)), D{});
  std::vector<std::uint8_t> mask(static_cast<std::size_t>(size));
  if (cpu_has_avx2()) band_mask_avx2(image, size, limit, mask.data());
  else band_mask_base(image, size, limit, mask.data());

  // 8-connected components over runs of masked pixels (runs are few: tens a row at most).
  // Runs are made in raster order and a union keeps the smaller index as the root, so each root
  // is its component's first pixel in raster order, and a strict '>' over roots in index order
  // keeps the earliest of equally large components.
  std::vector<Run> runs;
  std::int64_t prev_begin = 0, prev_end = 0;
  for (std::int64_t r = 0; r < height; ++r) {
    const std::uint8_t* row = mask.data() + r * width;
    const std::int64_t row_begin = static_cast<std::int64_t>(runs.size());
    for (std::int64_t c = 0; c < width;) {
      const void* one = std::memchr(row + c, 1, static_cast<std::size_t>(width - c));
      if (!one) break;
      const std::int64_t c0 = static_cast<const std::uint8_t*>(one) - row;
      const void* zero = std::memchr(row + c0, 0, static_cast<std::size_t>(width - c0));
      const std::int64_t c1 = zero ? static_cast<const std::uint8_t*>(zero) - row : width;
      runs.push_back(Run{r, c0, c1, static_cast<std::int64_t>(runs.size())});
      c = c1;
    }
    // Join each run with the runs of the row above that touch it, diagonals included:
    // above.c0 <= run.c1 and above.c1 >= run.c0 (half-open [c0, c1)).
    std::int64_t k = prev_begin;
    for (std::int64_t i = row_begin; i < static_cast<std::int64_t>(runs.size()); ++i) {
      while (k < prev_end && runs[k].c1 < runs[i].c0) ++k;
      for (std::int64_t j = k; j < prev_end && runs[j].c0 <= runs[i].c1; ++j) unite(runs, i, j);
    }
    prev_begin = row_begin, prev_end = static_cast<std::int64_t>(runs.size());
  }
  std::vector<std::int64_t> count(runs.size(), 0);
  for (std::size_t i = 0; i < runs.size(); ++i) count[find_root(runs, i)] += runs[i].c1 - runs[i].c0;
  // (find_root compressed every path: each run's parent is now its root.)
  std::int64_t best = -1, best_count = 0;
  for (std::size_t i = 0; i < runs.size(); ++i)
    if (count[i] > best_count) best_count = count[i], best = static_cast<std::int64_t>(i);
  if (best < 0) {  // cannot happen (d0's own pixel is masked); a guard against a silent garbage box
    seg.empty = true;
    return seg;
  }
  Box box{width, height, -1, -1};
  for (std::size_t i = 0; i < runs.size(); ++i) {
    if (runs[i].parent != best) continue;
    box.left = std::min(box.left, runs[i].c0), box.right = std::max(box.right, runs[i].c1);
    box.top = std::min(box.top, runs[i].row), box.bottom = std::max(box.bottom, runs[i].row + 1);
  }
  seg.box = box;
  const std::int64_t bw = box.width();
  seg.crop.assign(static_cast<std::size_t>(bw * box.height()), D(0));
  for (std::size_t i = 0; i < runs.size(); ++i) {
    if (runs[i].parent != best) continue;
    const Run& run = runs[i];
    std::memcpy(seg.crop.data() + (run.row - box.top) * bw + (run.c0 - box.left), image + run.row * width + run.c0,
                static_cast<std::size_t>(run.c1 - run.c0) * sizeof(D));
  }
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
