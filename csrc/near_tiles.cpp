#include "near_tiles.hpp"

#include <algorithm>
#include <atomic>
#include <cstring>
#include <type_traits>
#include <vector>

#include "threads.hpp"

namespace fastv2c {

namespace {

// One frame's pooled outputs holding an occupied voxel, then the tiles within `reach` of them (their
// (2 reach + 1)^3 neighbourhoods, clipped to the grid), counted.
class NearTiles {
 public:
  NearTiles(int grid, int tile, int reach)
      : s_(grid / 2), tile_(tile), t_(s_ / tile), reach_(reach), pooled_(static_cast<std::size_t>(s_) * s_ * s_),
        tiles_(static_cast<std::size_t>(t_) * t_ * t_) {}

  void reset() { std::fill(pooled_.begin(), pooled_.end(), std::uint8_t{0}); }

  // The voxel at (z, y, x) of the grid, if `occupied` (branch-free: a dense row passes every voxel).
  void add(int z, int y, int x, bool occupied = true) {
    pooled_[(static_cast<std::int64_t>(z / 2) * s_ + y / 2) * s_ + x / 2] |= static_cast<std::uint8_t>(occupied);
  }

  // The tiles near the pooled outputs added since the last reset (empty stretches skipped a word at a time).
  std::int64_t count() {
    std::fill(tiles_.begin(), tiles_.end(), std::uint8_t{0});
    const std::int64_t size = static_cast<std::int64_t>(pooled_.size());
    for (std::int64_t i = 0; i < size;) {
      if (i + 8 <= size) {
        std::uint64_t word;
        std::memcpy(&word, pooled_.data() + i, sizeof word);
        if (word == 0) {
          i += 8;
          continue;
        }
      }
      for (const std::int64_t end = std::min(i + 8, size); i < end; ++i)
        if (pooled_[i]) mark(static_cast<int>(i / (std::int64_t(s_) * s_)), static_cast<int>((i / s_) % s_),
                             static_cast<int>(i % s_));
    }
    std::int64_t n = 0;
    for (std::uint8_t v : tiles_) n += v;
    return n;
  }

 private:
  void mark(int z, int y, int x) {
    const int r = reach_;
    const int z0 = std::max(z - r, 0) / tile_, z1 = std::min(z + r, s_ - 1) / tile_;
    const int y0 = std::max(y - r, 0) / tile_, y1 = std::min(y + r, s_ - 1) / tile_;
    const int x0 = std::max(x - r, 0) / tile_, x1 = std::min(x + r, s_ - 1) / tile_;
    for (int tz = z0; tz <= z1; ++tz)
      for (int ty = y0; ty <= y1; ++ty)
        for (int tx = x0; tx <= x1; ++tx) tiles_[(static_cast<std::int64_t>(tz) * t_ + ty) * t_ + tx] = 1;
  }

  int s_, tile_, t_, reach_;
  std::vector<std::uint8_t> pooled_, tiles_;
};

// Every occupied voxel of one dense grid into `near` (uint8 rows skip their empty words whole:
// occupancy is sparse).
template <class D>
void add_grid(const D* g, int grid, NearTiles& near) {
  for (int z = 0; z < grid; ++z)
    for (int y = 0; y < grid; ++y) {
      const D* row = g + (static_cast<std::int64_t>(z) * grid + y) * grid;
      int x = 0;
      if constexpr (std::is_same_v<D, std::uint8_t>) {
        for (; x + 8 <= grid; x += 8) {
          std::uint64_t word;
          std::memcpy(&word, row + x, sizeof word);
          if (word == 0) continue;
          for (int k = 0; k < 8; ++k) near.add(z, y, x + k, row[x + k] != 0);
        }
      }
      for (; x < grid; ++x) near.add(z, y, x, row[x] != 0);
    }
}

}  // namespace

template <class D>
void near_tile_counts(const D* grids, std::int64_t n, int grid, int tile, int reach, std::int64_t* counts,
                      unsigned threads) {
  const std::int64_t voxels = static_cast<std::int64_t>(grid) * grid * grid;
  parallel_slices(static_cast<std::size_t>(n), threads, [&](std::size_t begin, std::size_t end, unsigned) {
    NearTiles near(grid, tile, reach);
    for (std::size_t i = begin; i < end; ++i) {
      near.reset();
      add_grid(grids + static_cast<std::int64_t>(i) * voxels, grid, near);
      counts[i] = near.count();
    }
  });
}

std::int64_t near_tile_counts_compact(const std::int32_t* indices, const std::int64_t* offsets, std::int64_t n,
                                      int grid, int tile, int reach, std::int64_t* counts, unsigned threads) {
  const std::int64_t plane = static_cast<std::int64_t>(grid) * grid, voxels = plane * grid;
  std::atomic<std::int64_t> bad{-1};
  parallel_slices(static_cast<std::size_t>(n), threads, [&](std::size_t begin, std::size_t end, unsigned) {
    NearTiles near(grid, tile, reach);
    for (std::size_t i = begin; i < end; ++i) {
      near.reset();
      for (std::int64_t k = offsets[i]; k < offsets[i + 1]; ++k) {
        const std::int64_t v = indices[k];
        if (v < 0 || v >= voxels) {
          std::int64_t none = -1;
          bad.compare_exchange_strong(none, k);
          return;
        }
        near.add(static_cast<int>(v / plane), static_cast<int>((v / grid) % grid), static_cast<int>(v % grid));
      }
      counts[i] = near.count();
    }
  });
  return bad.load();
}

template void near_tile_counts<std::uint8_t>(const std::uint8_t*, std::int64_t, int, int, int, std::int64_t*,
                                             unsigned);
template void near_tile_counts<float>(const float*, std::int64_t, int, int, int, std::int64_t*, unsigned);

}  // namespace fastv2c
