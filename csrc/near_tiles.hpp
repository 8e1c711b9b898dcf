#pragma once
// The first block's tiles near the hand, counted on the host (fastv2c.nn.gather.tiles_needed per
// frame): a pooled output (2^3 voxels) is near when an occupied voxel lies in its (2 reach + 1)^3
// pooled neighbourhood (clipped to the grid; reach 1 for the first block, 3 for the gather front's
// tiles), and a tile (tile^3 pooled outputs) is listed when it holds a near output. A loader worker
// counts its batch's tiles so the training step need not ask the GPU.
#include <cstdint>

namespace fastv2c {

// counts[i]: the listed tiles of grid i of n (grid^3 values each, nonzero = occupied; grid even,
// tile dividing grid / 2), on `threads` threads.
template <class D>
void near_tile_counts(const D* grids, std::int64_t n, int grid, int tile, int reach, std::int64_t* counts,
                      unsigned threads);

// The same from compact grids: frame i's occupied voxels are the linear indices (iz * grid + iy) * grid
// + ix in indices[offsets[i]:offsets[i + 1]]. Returns -1, or the position in indices of the first index
// outside [0, grid^3) (counts are then not all written).
std::int64_t near_tile_counts_compact(const std::int32_t* indices, const std::int64_t* offsets, std::int64_t n,
                                      int grid, int tile, int reach, std::int64_t* counts, unsigned threads);

}  // namespace fastv2c
