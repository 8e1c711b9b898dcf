#include "voxelize.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>

#include "threads.hpp"

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace fastv2c {
namespace {

void check_grid(int grid) {
  if (grid < 1 || grid > 1024) throw std::invalid_argument("grid must be in [1, 1024]");
}

// Frame-invariant data of one frame's map, hoisted out of the pixel loop.
struct FrameMap {
  float a[3][3], b[3], g;
  std::int32_t G, sentinel;
  explicit FrameMap(const float* m, int grid) {
    for (int k = 0; k < 3; ++k) {
      for (int j = 0; j < 3; ++j) a[k][j] = m[4 * k + j];
      b[k] = m[4 * k + 3];
    }
    g = static_cast<float>(grid);
    G = grid;
    sentinel = grid * grid * grid;  // "no voxel": one past the last index
  }
};

// The spec's per-point arithmetic and grid test, the one copy for depth crops and point clouds:
// w_k = ((A_k0 * x + A_k1 * y) + A_k2 * z) + b_k in float32 (no FMA), and the linear voxel index
// (iz*G + iy)*G + ix of floor(w) when 0 <= w < G on every axis and `keep`, else `map.sentinel`.
// Branch-free so the loops that call it vectorise. Planar: the map rotates about z only
// (A02 = A12 = A20 = A21 = 0) and x, y, z are finite; the zero terms are then dropped, which
// changes at most the sign of a zero w, never a voxel.
template <bool Planar>
[[gnu::always_inline]] inline std::int32_t voxel_index(float x, float y, float z, bool keep, const FrameMap& m) {
  float w0, w1, w2;
  if constexpr (Planar) {
    w0 = (m.a[0][0] * x + m.a[0][1] * y) + m.b[0];
    w1 = (m.a[1][0] * x + m.a[1][1] * y) + m.b[1];
    w2 = m.a[2][2] * z + m.b[2];
  } else {
    w0 = ((m.a[0][0] * x + m.a[0][1] * y) + m.a[0][2] * z) + m.b[0];
    w1 = ((m.a[1][0] * x + m.a[1][1] * y) + m.a[1][2] * z) + m.b[1];
    w2 = ((m.a[2][0] * x + m.a[2][1] * y) + m.a[2][2] * z) + m.b[2];
  }
  // 0 <= floor(w) < G  <=>  0 <= w < G, and then floor(w) == int(w); NaN fails both.
  const float g = m.g;
  const bool ok = keep & (w0 >= 0.0f) & (w0 < g) & (w1 >= 0.0f) & (w1 < g) & (w2 >= 0.0f) & (w2 < g);
  const std::int32_t i0 = static_cast<std::int32_t>(ok ? w0 : 0.0f);
  const std::int32_t i1 = static_cast<std::int32_t>(ok ? w1 : 0.0f);
  const std::int32_t i2 = static_cast<std::int32_t>(ok ? w2 : 0.0f);
  return ok ? (i2 * m.G + i1) * m.G + i0 : m.sentinel;
}

// One row of a crop -> linear voxel index per pixel, `map.sentinel` where the pixel is empty or
// falls outside the grid. The float32 order is the spec's: x = colx * d with colx = (u - cx) * ifx
// precomputed per column, y = rowy * d, z = d. Planar (see voxel_index) needs x, y finite.
// Returns true when the row holds an invalid depth.
template <bool Planar, class D>
[[gnu::always_inline]] inline bool row_indices(const D* __restrict row, std::int64_t w, const float* __restrict colx,
                                               float rowy, const FrameMap& map, std::int32_t* __restrict idx) {
  const FrameMap m = map;  // a local copy: the stores to idx provably leave the coefficients alone
  int bad = 0;
  for (std::int64_t c = 0; c < w; ++c) {
    const float d = static_cast<float>(row[c]);
    bad |= invalid_depth(row[c]);
    idx[c] = voxel_index<Planar>(colx[c] * d, rowy * d, d, d > 0.0f, m);
  }
  return bad != 0;
}

// `count` points (x, y, z interleaved) -> linear voxel index per point, `map.sentinel` outside
// the grid. Returns true when a coordinate is NaN or infinite (then the indices are not used).
template <bool Planar>
[[gnu::always_inline]] inline bool point_indices(const float* __restrict p, std::int64_t count, const FrameMap& map,
                                                 std::int32_t* __restrict idx) {
  const FrameMap m = map;
  int bad = 0;
  for (std::int64_t c = 0; c < count; ++c) {
    const float x = p[3 * c], y = p[3 * c + 1], z = p[3 * c + 2];
    bad |= nonfinite(x) | nonfinite(y) | nonfinite(z);
    idx[c] = voxel_index<Planar>(x, y, z, true, m);
  }
  return bad != 0;
}

using RowFn = bool (*)(const void*, std::int64_t, const float*, float, const FrameMap&, std::int32_t*);
using PointFn = bool (*)(const float*, std::int64_t, const FrameMap&, std::int32_t*);

// The same loops compiled for AVX2 (8 lanes, chosen at run time when the CPU has it) and for the
// baseline ISA. Both are plain IEEE float32 with no FMA, so they agree bit for bit.
template <bool Planar, class D>
__attribute__((target("avx2"))) bool row_indices_avx2(const void* row, std::int64_t w, const float* colx, float rowy,
                                                       const FrameMap& map, std::int32_t* idx) {
  return row_indices<Planar>(static_cast<const D*>(row), w, colx, rowy, map, idx);
}

template <bool Planar, class D>
bool row_indices_base(const void* row, std::int64_t w, const float* colx, float rowy, const FrameMap& map,
                      std::int32_t* idx) {
  return row_indices<Planar>(static_cast<const D*>(row), w, colx, rowy, map, idx);
}

template <bool Planar>
__attribute__((target("avx2"))) bool point_indices_avx2(const float* p, std::int64_t count, const FrameMap& map,
                                                         std::int32_t* idx) {
  return point_indices<Planar>(p, count, map, idx);
}

template <bool Planar>
bool point_indices_base(const float* p, std::int64_t count, const FrameMap& map, std::int32_t* idx) {
  return point_indices<Planar>(p, count, map, idx);
}

const bool kHasAvx2 = __builtin_cpu_supports("avx2");

template <class D>
RowFn pick_row_fn(bool planar) {
  if (kHasAvx2) return planar ? &row_indices_avx2<true, D> : &row_indices_avx2<false, D>;
  return planar ? &row_indices_base<true, D> : &row_indices_base<false, D>;
}

PointFn pick_point_fn(bool planar) {
  if (kHasAvx2) return planar ? &point_indices_avx2<true> : &point_indices_avx2<false>;
  return planar ? &point_indices_base<true> : &point_indices_base<false>;
}

bool rotates_about_z(const FrameMap& map) {
  return map.a[0][2] == 0.0f && map.a[1][2] == 0.0f && map.a[2][0] == 0.0f && map.a[2][1] == 0.0f;
}

template <class D>
std::int64_t first_invalid(const D* p, std::int64_t n) {
  for (std::int64_t i = 0; i < n; ++i)
    if (invalid_depth(p[i])) return i;
  return -1;
}

// Index of the first point with a NaN or infinite coordinate, or -1.
std::int64_t first_nonfinite(const float* p, std::int64_t count) {
  for (std::int64_t i = 0; i < count; ++i)
    if (nonfinite(p[3 * i]) || nonfinite(p[3 * i + 1]) || nonfinite(p[3 * i + 2])) return i;
  return -1;
}

// Per-worker scratch: per-column x constants and the frame's voxel index per input value.
struct Scratch {
  std::vector<float> colx;
  std::vector<std::int32_t> idx;
};

// A source of voxel indices for the scatter and compaction below, one per input kind (depth
// crops, point clouds). For frame i: pieces(i) >= 1 is the number of pieces its indices are
// computed in; indices(i, s, after_piece) fills s.idx with one linear voxel index per input
// value (sentinel G^3 where none), calls after_piece(k) after piece k (so a caller can interleave
// store-bound work, zeroing the grid, with this ALU-bound loop), and returns the first invalid
// input of the frame or -1; bad(i, p) reports that input.
template <class D>
struct DepthSource {
  const RaggedBatch<D>& batch;
  const float* affine;
  int grid;
  const Camera& cam;

  std::int64_t frames() const { return batch.n; }
  std::int64_t pieces(std::int64_t i) const { return batch.box(i).height(); }  // one per row

  template <class AfterPiece>
  std::int64_t indices(std::int64_t i, Scratch& s, AfterPiece&& after_piece) const {
    const Box box = batch.box(i);
    const std::int64_t w = box.width(), h = box.height();
    const D* crop = batch.depth + batch.offsets[i];
    const FrameMap map(affine + kAffineStride * i, grid);
    s.colx.resize(static_cast<std::size_t>(w));
    s.idx.resize(static_cast<std::size_t>(w * h));
    for (std::int64_t c = 0; c < w; ++c) s.colx[c] = (static_cast<float>(box.left + c) - cam.cx) * cam.ifx;
    // |colx|, |rowy| <= 1 keep x, y finite for every finite depth (a precondition of the planar form).
    float span = std::fabs((cam.cy - static_cast<float>(box.top)) * cam.ify);
    span = std::max(span, std::fabs((cam.cy - static_cast<float>(box.bottom - 1)) * cam.ify));
    span = std::max(span, std::max(std::fabs(s.colx.front()), std::fabs(s.colx.back())));
    const RowFn row_indices_fn = pick_row_fn<D>(rotates_about_z(map) && span <= 1.0f);
    for (std::int64_t r = 0; r < h; ++r) {
      const D* row = crop + r * w;
      const float rowy = (cam.cy - static_cast<float>(box.top + r)) * cam.ify;
      if (row_indices_fn(row, w, s.colx.data(), rowy, map, s.idx.data() + r * w))
        return r * w + first_invalid(row, w);
      after_piece(r);
    }
    return -1;
  }

  BadPixel bad(std::int64_t frame, std::int64_t pixel) const {
    BadPixel b;
    b.frame = frame;
    b.pixel = pixel;
    b.value = static_cast<double>(batch.depth[batch.offsets[frame] + pixel]);
    return b;
  }
};

struct PointSource {
  const PointBatch& batch;
  const float* affine;
  int grid;

  static constexpr std::int64_t kPiece = 4096;  // points per piece

  std::int64_t count(std::int64_t i) const { return batch.offsets[i + 1] - batch.offsets[i]; }
  std::int64_t frames() const { return batch.n; }
  std::int64_t pieces(std::int64_t i) const { return std::max<std::int64_t>(1, (count(i) + kPiece - 1) / kPiece); }

  template <class AfterPiece>
  std::int64_t indices(std::int64_t i, Scratch& s, AfterPiece&& after_piece) const {
    const std::int64_t m = count(i), parts = pieces(i);
    const float* p = batch.points + 3 * batch.offsets[i];
    const FrameMap map(affine + kAffineStride * i, grid);
    s.idx.resize(static_cast<std::size_t>(m));
    // Finite points are a precondition of the planar form; a frame with any other is reported, not used.
    const PointFn point_indices_fn = pick_point_fn(rotates_about_z(map));
    for (std::int64_t k = 0; k < parts; ++k) {  // an empty cloud is one empty piece
      const std::int64_t begin = k * kPiece, len = std::min(m, begin + kPiece) - begin;
      if (point_indices_fn(p + 3 * begin, len, map, s.idx.data() + begin))
        return begin + first_nonfinite(p + 3 * begin, len);
      after_piece(k);
    }
    return -1;
  }

  BadPixel bad(std::int64_t frame, std::int64_t point) const {
    const float* q = batch.points + 3 * (batch.offsets[frame] + point);
    BadPixel b;
    b.frame = frame;
    b.pixel = point;
    b.value = static_cast<double>(nonfinite(q[0]) ? q[0] : nonfinite(q[1]) ? q[1] : q[2]);
    return b;
  }
};

// Keeps the first bad pixel of the whole batch: slices are ordered, so the lowest worker wins.
BadPixel first_of(const std::vector<BadPixel>& per_worker) {
  for (const BadPixel& b : per_worker)
    if (b.found()) return b;
  return {};
}

// Copies n bytes with non-temporal stores where the CPU has them: a batch's grids much larger
// than the caches then go to memory without the read-for-ownership a normal store costs.
void stream_copy(void* dst, const void* src, std::size_t n) {
#if defined(__SSE2__)
  auto* d = static_cast<char*>(dst);
  const auto* s = static_cast<const char*>(src);
  const std::size_t head = std::min(n, (16 - reinterpret_cast<std::uintptr_t>(d) % 16) % 16);
  std::memcpy(d, s, head);
  std::size_t i = head;
  for (; i + 64 <= n; i += 64) {
    const __m128i a = _mm_loadu_si128(reinterpret_cast<const __m128i*>(s + i));
    const __m128i b = _mm_loadu_si128(reinterpret_cast<const __m128i*>(s + i + 16));
    const __m128i c = _mm_loadu_si128(reinterpret_cast<const __m128i*>(s + i + 32));
    const __m128i e = _mm_loadu_si128(reinterpret_cast<const __m128i*>(s + i + 48));
    _mm_stream_si128(reinterpret_cast<__m128i*>(d + i), a);
    _mm_stream_si128(reinterpret_cast<__m128i*>(d + i + 16), b);
    _mm_stream_si128(reinterpret_cast<__m128i*>(d + i + 32), c);
    _mm_stream_si128(reinterpret_cast<__m128i*>(d + i + 48), e);
  }
  std::memcpy(d + i, s + i, n - i);
  _mm_sfence();
#else
  std::memcpy(dst, src, n);
#endif
}

// Batches whose grids exceed this many bytes are built in a cached scratch grid and streamed out.
constexpr std::size_t kStreamBytes = std::size_t(16) << 20;


// Zeroes and fills the grids of every frame of `src` (the scatter both input kinds share).
template <class Source, class O>
BadPixel scatter_batch(const Source& src, int grid, O* out, unsigned threads) {
  const std::size_t voxels = static_cast<std::size_t>(grid) * grid * grid;
  const std::size_t n = static_cast<std::size_t>(src.frames());
  const bool stream = n * voxels * sizeof(O) > kStreamBytes;
  std::vector<BadPixel> bad(std::max(1u, threads));
  parallel_slices(n, threads, [&](std::size_t begin, std::size_t end, unsigned t) {
    Scratch s;
    const auto sentinel = static_cast<std::int32_t>(voxels);
    if (stream) {
      // Large batch (memory bound): mark in a scratch grid that stays in cache, stream it to out,
      // then clear exactly the voxels just marked (the scratch holds nothing else).
      std::vector<O> grid_cache(voxels, O(0));
      for (std::size_t i = begin; i < end; ++i) {
        O* frame = out + i * voxels;
        const std::int64_t p = src.indices(static_cast<std::int64_t>(i), s, [](std::int64_t) {});
        if (p >= 0) {
          std::memset(frame, 0, voxels * sizeof(O));
          bad[t] = src.bad(static_cast<std::int64_t>(i), p);
          return;
        }
        for (const std::int32_t k : s.idx)
          if (k != sentinel) grid_cache[k] = O(1);
        stream_copy(frame, grid_cache.data(), voxels * sizeof(O));
        for (const std::int32_t k : s.idx)
          if (k != sentinel) grid_cache[k] = O(0);
      }
      return;
    }
    for (std::size_t i = begin; i < end; ++i) {
      O* frame = out + i * voxels;
      // Zero the grid a slice per piece while the indices are computed, so stores and arithmetic
      // overlap; then mark the voxels while the grid is still in cache.
      const std::size_t pieces = static_cast<std::size_t>(src.pieces(static_cast<std::int64_t>(i)));
      const std::size_t chunk = (voxels + pieces - 1) / pieces;
      const std::int64_t p = src.indices(static_cast<std::int64_t>(i), s, [frame, chunk, voxels](std::int64_t r) {
        const std::size_t start = std::min(voxels, chunk * r);
        std::memset(frame + start, 0, (std::min(voxels, start + chunk) - start) * sizeof(O));
      });
      if (p >= 0) {
        std::memset(frame, 0, voxels * sizeof(O));
        bad[t] = src.bad(static_cast<std::int64_t>(i), p);
        return;
      }
      for (const std::int32_t k : s.idx)
        if (k != sentinel) frame[k] = O(1);
    }
  });
  return first_of(bad);
}

// Per frame of `src` the sorted unique linear indices of its occupied voxels.
template <class Source>
BadPixel compact_batch(const Source& src, int grid, std::vector<std::vector<std::int32_t>>& indices,
                       unsigned threads) {
  const std::int64_t voxels = static_cast<std::int64_t>(grid) * grid * grid;
  const std::size_t words = static_cast<std::size_t>(voxels / 64 + 1);
  indices.assign(static_cast<std::size_t>(src.frames()), {});
  std::vector<BadPixel> bad(std::max(1u, threads));
  parallel_slices(static_cast<std::size_t>(src.frames()), threads, [&](std::size_t begin, std::size_t end, unsigned t) {
    Scratch s;
    // One bit per voxel: marking is a cheap OR, and scanning the words in order yields the
    // indices sorted and unique without a sort.
    std::vector<std::uint64_t> bits(words, 0);
    for (std::size_t i = begin; i < end; ++i) {
      const std::int64_t p = src.indices(static_cast<std::int64_t>(i), s, [](std::int64_t) {});
      if (p >= 0) {
        bad[t] = src.bad(static_cast<std::int64_t>(i), p);
        return;
      }
      std::size_t lo = words, hi = 0;
      std::uint64_t* b = bits.data();
      const auto sentinel = static_cast<std::int32_t>(voxels);
      for (const std::int32_t k : s.idx) {
        if (k == sentinel) continue;
        const std::size_t wd = static_cast<std::size_t>(k) >> 6;
        b[wd] |= std::uint64_t(1) << (k & 63);
        lo = std::min(lo, wd);
        hi = std::max(hi, wd);
      }
      std::vector<std::int32_t>& list = indices[i];
      for (std::size_t wd = lo; wd <= hi && lo < words; ++wd) {
        std::uint64_t word = b[wd];
        b[wd] = 0;
        while (word) {
          list.push_back(static_cast<std::int32_t>(wd * 64 + static_cast<std::size_t>(__builtin_ctzll(word))));
          word &= word - 1;
        }
      }
    }
  });
  return first_of(bad);
}

}  // namespace

template <class D, class O>
BadPixel voxelize_batch(const RaggedBatch<D>& batch, const float* affine, int grid, const Camera& cam, O* out,
                        unsigned threads) {
  check_grid(grid);
  check_ragged(batch.size, batch.boxes, batch.offsets, batch.n);
  return scatter_batch(DepthSource<D>{batch, affine, grid, cam}, grid, out, threads);
}

template <class O>
BadPixel voxelize_points_batch(const PointBatch& batch, const float* affine, int grid, O* out, unsigned threads) {
  check_grid(grid);
  check_point_offsets(batch.size, batch.offsets, batch.n);
  return scatter_batch(PointSource{batch, affine, grid}, grid, out, threads);
}

template <class D>
BadPixel occupied_indices_batch(const RaggedBatch<D>& batch, const float* affine, int grid, const Camera& cam,
                                std::vector<std::vector<std::int32_t>>& indices, unsigned threads) {
  check_grid(grid);
  check_ragged(batch.size, batch.boxes, batch.offsets, batch.n);
  return compact_batch(DepthSource<D>{batch, affine, grid, cam}, grid, indices, threads);
}

template BadPixel voxelize_batch<float, std::uint8_t>(const RaggedBatch<float>&, const float*, int, const Camera&,
                                                       std::uint8_t*, unsigned);
template BadPixel voxelize_batch<float, float>(const RaggedBatch<float>&, const float*, int, const Camera&, float*,
                                               unsigned);
template BadPixel voxelize_batch<std::uint16_t, std::uint8_t>(const RaggedBatch<std::uint16_t>&, const float*, int,
                                                               const Camera&, std::uint8_t*, unsigned);
template BadPixel voxelize_batch<std::uint16_t, float>(const RaggedBatch<std::uint16_t>&, const float*, int,
                                                       const Camera&, float*, unsigned);
template BadPixel voxelize_points_batch<std::uint8_t>(const PointBatch&, const float*, int, std::uint8_t*, unsigned);
template BadPixel voxelize_points_batch<float>(const PointBatch&, const float*, int, float*, unsigned);
template BadPixel occupied_indices_batch<float>(const RaggedBatch<float>&, const float*, int, const Camera&,
                                                std::vector<std::vector<std::int32_t>>&, unsigned);
template BadPixel occupied_indices_batch<std::uint16_t>(const RaggedBatch<std::uint16_t>&, const float*, int,
                                                        const Camera&, std::vector<std::vector<std::int32_t>>&,
                                                        unsigned);

}  // namespace fastv2c
