#include "near_tiles.hpp"

#include <algorithm>
#include <atomic>
#include <cstring>
#include <vector>

#include "threads.hpp"

namespace fastv2c {

namespace {

// pooled[(z/2, y/2, x/2)] = 1 for every occupied voxel of one grid.
void mark_pooled(const std::uint8_t* g, int grid, std::uint8_t* pooled) {
  const int s = grid / 2;
  for (int z = 0; z < grid; ++z)
    for (int y = 0; y < grid; ++y) {
      const std::uint8_t* row = g + (static_cast<std::int64_t>(z) * grid + y) * grid;
      std::uint8_t* out = pooled + (static_cast<std::int64_t>(z / 2) * s + y / 2) * s;
      int x = 0;
      for (; x + 8 <= grid; x += 8) {  // occupancy is sparse: skip empty words whole
        std::uint64_t word;
        std::memcpy(&word, row + x, sizeof word);
        if (word == 0) continue;
        for (int k = 0; k < 8; ++k) out[(x + k) / 2] |= row[x + k] != 0;
      }
      for (; x < grid; ++x) out[x / 2] |= row[x] != 0;
    }
}

void mark_pooled(const float* g, int grid, std::uint8_t* pooled) {
  const int s = grid / 2;
  for (int z = 0; z < grid; ++z)
    for (int y = 0; y < grid; ++y) {
      const float* row = g + (static_cast<std::int64_t>(z) * grid + y) * grid;
      std::uint8_t* out = pooled + (static_cast<std::int64_t>(z / 2) * s + y / 2) * s;
      for (int x = 0; x < grid; ++x) out[x / 2] |= row[x] != 0.0f;
    }
}

// Marks the tiles that the 3^3 neighbourhood of pooled output (z, y, x) touches (at most two a side).
inline void mark_tiles(int z, int y, int x, int s, int tile, std::uint8_t* tiles) {
  const int t = s / tile;
  const int z0 = std::max(z - 1, 0) / tile, z1 = std::min(z + 1, s - 1) / tile;
  const int y0 = std::max(y - 1, 0) / tile, y1 = std::min(y + 1, s - 1) / tile;
  const int x0 = std::max(x - 1, 0) / tile, x1 = std::min(x + 1, s - 1) / tile;
  for (int tz = z0; tz <= z1; ++tz)
    for (int ty = y0; ty <= y1; ++ty)
      for (int tx = x0; tx <= x1; ++tx) tiles[(static_cast<std::int64_t>(tz) * t + ty) * t + tx] = 1;
}

std::int64_t count_marked(const std::uint8_t* tiles, std::int64_t size) {
  std::int64_t count = 0;
  for (std::int64_t i = 0; i < size; ++i) count += tiles[i];
  return count;
}

// The tiles near the marked pooled outputs (s^3 bytes, 0 or 1): empty stretches skipped a word at a time.
std::int64_t count_tiles(const std::uint8_t* pooled, int s, int tile, std::uint8_t* tiles) {
  const int t = s / tile;
  const std::int64_t size = static_cast<std::int64_t>(s) * s * s, tiles_size = static_cast<std::int64_t>(t) * t * t;
  std::fill(tiles, tiles + tiles_size, std::uint8_t{0});
  for (std::int64_t i = 0; i < size;) {
    if (i + 8 <= size) {
      std::uint64_t word;
      std::memcpy(&word, pooled + i, sizeof word);
      if (word == 0) {
        i += 8;
        continue;
      }
    }
    const std::int64_t end = std::min(i + 8, size);
    for (; i < end; ++i)
      if (pooled[i]) mark_tiles(static_cast<int>(i / (std::int64_t(s) * s)), static_cast<int>((i / s) % s),
                                static_cast<int>(i % s), s, tile, tiles);
  }
  return count_marked(tiles, tiles_size);
}

}  // namespace

template <class D>
void near_tile_counts(const D* grids, std::int64_t n, int grid, int tile, std::int64_t* counts, unsigned threads) {
  const int s = grid / 2, t = s / tile;
  const std::int64_t voxels = static_cast<std::int64_t>(grid) * grid * grid;
  parallel_slices(static_cast<std::size_t>(n), threads, [&](std::size_t begin, std::size_t end, unsigned) {
    std::vector<std::uint8_t> pooled(static_cast<std::size_t>(s) * s * s), tiles(static_cast<std::size_t>(t) * t * t);
    for (std::size_t i = begin; i < end; ++i) {
      std::fill(pooled.begin(), pooled.end(), std::uint8_t{0});
      mark_pooled(grids + static_cast<std::int64_t>(i) * voxels, grid, pooled.data());
      counts[i] = count_tiles(pooled.data(), s, tile, tiles.data());
    }
  });
}

std::int64_t near_tile_counts_compact(const std::int32_t* indices, const std::int64_t* offsets, std::int64_t n,
                                      int grid, int tile, std::int64_t* counts, unsigned threads) {
  const int s = grid / 2, t = s / tile;
  const std::int64_t voxels = static_cast<std::int64_t>(grid) * grid * grid;
  std::atomic<std::int64_t> bad{-1};
  parallel_slices(static_cast<std::size_t>(n), threads, [&](std::size_t begin, std::size_t end, unsigned) {
    std::vector<std::uint8_t> pooled(static_cast<std::size_t>(s) * s * s), tiles(static_cast<std::size_t>(t) * t * t);
    for (std::size_t i = begin; i < end; ++i) {
      // Each pooled output marks its tiles the first time one of its voxels is listed.
      std::fill(pooled.begin(), pooled.end(), std::uint8_t{0});
      std::fill(tiles.begin(), tiles.end(), std::uint8_t{0});
      for (std::int64_t k = offsets[i]; k < offsets[i + 1]; ++k) {
        const std::int64_t v = indices[k];
        if (v < 0 || v >= voxels) {
          std::int64_t none = -1;
          bad.compare_exchange_strong(none, k);
          return;
        }
        const int x = static_cast<int>(v % grid) / 2, y = static_cast<int>((v / grid) % grid) / 2,
                  z = static_cast<int>(v / (static_cast<std::int64_t>(grid) * grid)) / 2;
        std::uint8_t& seen = pooled[(static_cast<std::int64_t>(z) * s + y) * s + x];
        if (!seen) mark_tiles(z, y, x, s, tile, tiles.data());
        seen = 1;
      }
      counts[i] = count_marked(tiles.data(), static_cast<std::int64_t>(tiles.size()));
    }
  });
  return bad.load();
}

template void near_tile_counts<std::uint8_t>(const std::uint8_t*, std::int64_t, int, int, std::int64_t*, unsigned);
template void near_tile_counts<float>(const float*, std::int64_t, int, int, std::int64_t*, unsigned);

}  // namespace fastv2c
