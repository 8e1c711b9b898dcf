#include "voxelize.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <type_traits>

#include "threads.hpp"

#if defined(__SSE2__)
#include <immintrin.h>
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

const bool kHasAvx2 = cpu_has_avx2();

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

// ---- the depth path: marks in per-thread bitmaps, expanded straight into out -------------------
//
// Per row, the span of non-zero depths is found first (outside it every pixel is +-0, no data, and
// the arithmetic is skipped: a hand fills about half its box); the span's voxel indices mark bits of
// G^3-bit map (85 KB at G = 88: it stays in L2), and the map is then expanded into the frame, one
// store of every output byte: the zeroing and the scatter are one pass. Neighbouring pixels mostly
// land in one 64-bit word, and marking them in order would chain every pixel's read-modify-write on
// the one before through memory: a row's span is marked in kLanes interleaved quarters instead.
// Spare words past the last take the marks of empty and out-of-grid pixels (one per quarter, so
// they do not chain either), and the marking has no branch.

constexpr int kLanes = 4;

// The map of one worker: nwords words, then kLanes spare ones. The expansion leaves it clear.
struct Marks {
  std::vector<std::uint64_t> words;
  std::size_t nwords = 0;

  explicit Marks(std::size_t n) : words(n + kLanes, 0), nwords(n) {}
  std::uint64_t* map() { return words.data(); }
  const unsigned char* bytes() const { return reinterpret_cast<const unsigned char*>(words.data()); }
  // The 64 marks of voxels [v, v + 64) (v a multiple of 8, v + 64 <= voxels): one unaligned 8-byte
  // load (little-endian: voxel v is bit v % 8 of byte v / 8); zero(v) clears them.
  std::uint64_t at(std::size_t v) const {
    std::uint64_t x;
    std::memcpy(&x, bytes() + v / 8, sizeof x);
    return x;
  }
  void zero(std::size_t v) const {
    const std::uint64_t x = 0;
    std::memcpy(const_cast<unsigned char*>(bytes()) + v / 8, &x, sizeof x);
  }
  std::uint8_t bit(std::size_t v) const { return static_cast<std::uint8_t>((bytes()[v >> 3] >> (v & 7)) & 1u); }
  void clear() { std::memset(words.data(), 0, nwords * sizeof(std::uint64_t)); }  // the spare words need not be
};

inline bool empty_depth(float d) {
  std::uint32_t bits;
  std::memcpy(&bits, &d, sizeof bits);
  return (bits & 0x7fffffffu) == 0u;
}
inline bool empty_depth(std::uint16_t d) { return d == 0; }

struct RowMarks {
  std::uint64_t* map;
};

// One row: true when it holds an invalid depth (then nothing is marked); else marks the voxel of
// every valid pixel (map.sentinel + 64 q, a spare word, where none).
template <bool Planar, class D>
[[gnu::always_inline]] inline bool row_bits(const D* __restrict row, std::int64_t w, const float* __restrict colx,
                                            float rowy, const FrameMap& map, std::int32_t* __restrict idx,
                                            RowMarks& marks) {
  // The span's ends, 16 pixels at a time first (a branch per block, not per pixel). Outside the span
  // every value is +-0 (valid: no data), so only the span is checked for invalid depths.
  std::int64_t c0 = 0, c1 = w;
  for (; c0 + 16 <= c1; c0 += 16) {
    int any = 0;
    for (int j = 0; j < 16; ++j) any |= !empty_depth(row[c0 + j]);
    if (any) break;
  }
  while (c0 < c1 && empty_depth(row[c0])) ++c0;
  for (; c1 - 16 >= c0; c1 -= 16) {
    int any = 0;
    for (int j = 1; j <= 16; ++j) any |= !empty_depth(row[c1 - j]);
    if (any) break;
  }
  while (c1 > c0 && empty_depth(row[c1 - 1])) --c1;
  const FrameMap m = map;
  const std::int64_t len = c1 - c0;
  const D* __restrict r = row + c0;
  const float* __restrict cx = colx + c0;
  const std::int32_t sentinel = m.sentinel;
  int bad = 0;
  for (std::int64_t c = 0; c < len; ++c) {
    const float d = static_cast<float>(r[c]);
    bad |= invalid_depth(r[c]);
    idx[c] = voxel_index<Planar>(cx[c] * d, rowy * d, d, d > 0.0f, m);
  }
  if (bad) return true;
  std::uint64_t* __restrict bits = marks.map;
  // Quarter q's non-voxels go to spare word nwords + q (sentinel = 64 * nwords).
  const auto mark = [bits, sentinel](std::int32_t k, std::uint32_t q) {
    const auto u = static_cast<std::uint32_t>(k == sentinel ? k + 64 * q : k);
    bits[u >> 6] |= std::uint64_t(1) << (u & 63u);
  };
  const std::int64_t q = len / 4;
  const std::int32_t* __restrict i1 = idx + q;
  const std::int32_t* __restrict i2 = idx + 2 * q;
  const std::int32_t* __restrict i3 = idx + 3 * q;
  for (std::int64_t c = 0; c < q; ++c) {
    mark(idx[c], 0);
    mark(i1[c], 1);
    mark(i2[c], 2);
    mark(i3[c], 3);
  }
  for (std::int64_t c = 4 * q; c < len; ++c) mark(idx[c], 0);
  return false;
}
static_assert(kLanes == 4, "row_bits marks in four quarters");

using RowBitsFn = bool (*)(const void*, std::int64_t, const float*, float, const FrameMap&, std::int32_t*, RowMarks&);

template <bool Planar, class D>
__attribute__((target("avx2"))) bool row_bits_avx2(const void* row, std::int64_t w, const float* colx, float rowy,
                                                    const FrameMap& map, std::int32_t* idx, RowMarks& marks) {
  return row_bits<Planar>(static_cast<const D*>(row), w, colx, rowy, map, idx, marks);
}

template <bool Planar, class D>
bool row_bits_base(const void* row, std::int64_t w, const float* colx, float rowy, const FrameMap& map,
                   std::int32_t* idx, RowMarks& marks) {
  return row_bits<Planar>(static_cast<const D*>(row), w, colx, rowy, map, idx, marks);
}

template <class D>
RowBitsFn pick_row_bits_fn(bool planar) {
  if (kHasAvx2) return planar ? &row_bits_avx2<true, D> : &row_bits_avx2<false, D>;
  return planar ? &row_bits_base<true, D> : &row_bits_base<false, D>;
}

// Marks frame i's voxels in `marks` (clear on entry). Returns the first invalid pixel of the
// frame, or -1.
template <class D>
std::int64_t depth_bits(const RaggedBatch<D>& batch, std::int64_t i, const float* affine, int grid, const Camera& cam,
                        Scratch& s, Marks& marks) {
  const Box box = batch.box(i);
  const std::int64_t w = box.width(), h = box.height();
  const D* crop = batch.depth + batch.offsets[i];
  FrameMap map(affine + kAffineStride * i, grid);
  map.sentinel = static_cast<std::int32_t>(marks.nwords * 64);  // bit 0 of the first spare word
  s.colx.resize(static_cast<std::size_t>(w));
  s.idx.resize(static_cast<std::size_t>(w));
  for (std::int64_t c = 0; c < w; ++c) s.colx[c] = (static_cast<float>(box.left + c) - cam.cx) * cam.ifx;
  // |colx|, |rowy| <= 1 keep x, y finite for every finite depth (a precondition of the planar form).
  float span = std::fabs((cam.cy - static_cast<float>(box.top)) * cam.ify);
  span = std::max(span, std::fabs((cam.cy - static_cast<float>(box.bottom - 1)) * cam.ify));
  span = std::max(span, std::max(std::fabs(s.colx.front()), std::fabs(s.colx.back())));
  const RowBitsFn fn = pick_row_bits_fn<D>(rotates_about_z(map) && span <= 1.0f);
  RowMarks rm{marks.map()};
  std::int64_t bad = -1;
  for (std::int64_t r = 0; r < h; ++r) {
    const D* row = crop + r * w;
    const float rowy = (cam.cy - static_cast<float>(box.top + r)) * cam.ify;
    if (fn(row, w, s.colx.data(), rowy, map, s.idx.data(), rm)) {
      bad = r * w + first_invalid(row, w);
      break;
    }
  }
  return bad;
}

// marks (one per voxel, `voxels` of them) -> out[0 .. voxels) as 0/1 values.
// `stream`: non-temporal stores (a batch far larger than the caches goes to memory without the
// read-for-ownership a normal store costs).
template <class O>
void expand_bits_base(Marks& marks, std::size_t voxels, O* out, bool stream) {
  constexpr std::size_t kChunk = 4096;  // values staged at a time for the streaming copy
  O stage[kChunk];
  for (std::size_t v0 = 0; v0 < voxels; v0 += kChunk) {
    const std::size_t count = std::min(kChunk, voxels - v0);
    O* dst = stream ? stage : out + v0;
    std::size_t j = 0;
    for (; j + 64 <= count; j += 64) {  // zeros (a vector fill), then the few ones bit by bit
      std::uint64_t m = marks.at(v0 + j);
      std::fill(dst + j, dst + j + 64, O(0));
      for (; m != 0; m &= m - 1) dst[j + static_cast<std::size_t>(__builtin_ctzll(m))] = O(1);
    }
    for (; j < count; ++j) dst[j] = static_cast<O>(marks.bit(v0 + j));
    if (stream) stream_copy(out + v0, stage, count * sizeof(O));
  }
  marks.clear();
}

#if defined(__SSE2__)
// 32 bits -> 32 bytes of 0/1 (bit j -> byte j).
__attribute__((target("avx2"), always_inline)) inline __m256i half(std::uint32_t m) {
  const __m256i shuf = _mm256_setr_epi8(0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2, 3, 3, 3,
                                        3, 3, 3, 3, 3);
  const __m256i sel = _mm256_set1_epi64x(static_cast<long long>(0x8040201008040201ull));
  const __m256i v = _mm256_shuffle_epi8(_mm256_set1_epi32(static_cast<int>(m)), shuf);
  return _mm256_and_si256(_mm256_cmpeq_epi8(_mm256_and_si256(v, sel), sel), _mm256_set1_epi8(1));
}

// The 64 values of voxels [v, v + 64) at out + v: two 32-byte stores (Store says how). Most of a
// hand's grid is empty: outside the marked range, and for a zero word, the stores are of zeros.
template <class Store>
__attribute__((target("avx2"), always_inline)) inline void expand_at(const Marks& marks, std::size_t v, std::uint8_t* out,
                                                                     Store&& store) {
  const std::uint64_t m = marks.at(v);
  if (m == 0) {
    store(out + v, _mm256_setzero_si256());
    store(out + v + 32, _mm256_setzero_si256());
  } else {
    store(out + v, half(static_cast<std::uint32_t>(m)));
    store(out + v + 32, half(static_cast<std::uint32_t>(m >> 32)));
    marks.zero(v);
  }
}

__attribute__((target("avx2"))) void expand_bits_u8_avx2(Marks& marks, std::size_t voxels, std::uint8_t* out,
                                                          bool stream) {
  // Stores aligned to 32 bytes (an unaligned 32-byte store that splits a cache line costs about
  // twice): the 64 values at any voxel that is a multiple of 8 come from one load of the map.
  const std::size_t head = std::min(voxels, (32 - reinterpret_cast<std::uintptr_t>(out) % 32) % 32);
  if (head % 8 != 0) {  // an out not even 8-byte aligned (a view): the portable loop
    expand_bits_base(marks, voxels, out, stream);
    return;
  }
  for (std::size_t v = 0; v < head; ++v) out[v] = marks.bit(v);
  std::memset(marks.map(), 0, head / 8);
  std::size_t v = head;
  if (stream) {
    const auto store = [](std::uint8_t* o, __m256i x) __attribute__((target("avx2"))) {
      _mm256_stream_si256(reinterpret_cast<__m256i*>(o), x);
    };
    for (; v + 64 <= voxels; v += 64) expand_at(marks, v, out, store);
  } else {
    const auto store = [](std::uint8_t* o, __m256i x) __attribute__((target("avx2"))) {
      _mm256_store_si256(reinterpret_cast<__m256i*>(o), x);
    };
    for (; v + 64 <= voxels; v += 64) expand_at(marks, v, out, store);
  }
  const std::size_t tail = v;
  for (; v < voxels; ++v) out[v] = marks.bit(v);
  std::memset(reinterpret_cast<unsigned char*>(marks.map()) + tail / 8, 0, (voxels + 7) / 8 - tail / 8);
  if (stream) _mm_sfence();
}


// float32 grids: the same bits -> 0.0f/1.0f, 64 values (256 bytes) a word; zero words are plain
// zero stores. Needs out 16-byte aligned (non-temporal 16-byte stores when streaming).
__attribute__((target("avx2"))) void expand_bits_f32_avx2(Marks& marks, std::size_t voxels, float* out, bool stream) {
  if (reinterpret_cast<std::uintptr_t>(out) % 16 != 0) {
    expand_bits_base(marks, voxels, out, stream);
    return;
  }
  const std::size_t nfull = voxels / 64;
  alignas(32) std::uint8_t bytes[64];
  for (std::size_t wd = 0; wd < nfull; ++wd) {
    const std::size_t v = 64 * wd;
    const std::uint64_t m = marks.at(v);
    float* o = out + v;
    if (m == 0) {
      const __m128 z = _mm_setzero_ps();
      if (stream)
        for (int k = 0; k < 16; ++k) _mm_stream_ps(o + 4 * k, z);
      else
        for (int k = 0; k < 16; ++k) _mm_store_ps(o + 4 * k, z);
      continue;
    }
    marks.zero(v);
    _mm256_store_si256(reinterpret_cast<__m256i*>(bytes), half(static_cast<std::uint32_t>(m)));
    _mm256_store_si256(reinterpret_cast<__m256i*>(bytes + 32), half(static_cast<std::uint32_t>(m >> 32)));
    for (int q = 0; q < 8; ++q) {
      const __m256 f = _mm256_cvtepi32_ps(
          _mm256_cvtepu8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(bytes + 8 * q))));
      if (stream) {
        _mm_stream_ps(o + 8 * q, _mm256_castps256_ps128(f));
        _mm_stream_ps(o + 8 * q + 4, _mm256_extractf128_ps(f, 1));
      } else {
        _mm256_storeu_ps(o + 8 * q, f);
      }
    }
  }
  const std::size_t tail = 64 * nfull;
  for (std::size_t v = tail; v < voxels; ++v) out[v] = static_cast<float>(marks.bit(v));
  std::memset(reinterpret_cast<unsigned char*>(marks.map()) + tail / 8, 0, (voxels + 7) / 8 - tail / 8);
  if (stream) _mm_sfence();
}
#endif

template <class O>
void expand_bits(Marks& marks, std::size_t voxels, O* out, bool stream) {
#if defined(__SSE2__)
  if constexpr (std::is_same_v<O, std::uint8_t>) {
    if (kHasAvx2) return expand_bits_u8_avx2(marks, voxels, out, stream);
  } else if constexpr (std::is_same_v<O, float>) {
    if (kHasAvx2) return expand_bits_f32_avx2(marks, voxels, out, stream);
  }
#endif
  expand_bits_base(marks, voxels, out, stream);
}

template <class D, class O>
BadPixel scatter_depth(const RaggedBatch<D>& batch, const float* affine, int grid, const Camera& cam, O* out,
                       unsigned threads) {
  const std::size_t voxels = static_cast<std::size_t>(grid) * grid * grid;
  const std::size_t n = static_cast<std::size_t>(batch.n);
  const std::size_t nwords = (voxels + 63) / 64;
  const bool stream = n * voxels * sizeof(O) > kStreamBytes;
  threads = static_cast<unsigned>(std::max<std::size_t>(1, std::min<std::size_t>({threads, kMaxThreads, n})));
  std::vector<BadPixel> bad(threads);
  // Frames are claimed one at a time, in order, by whichever worker is free: the work balances by
  // what each frame costs (its pixels), not by frame count, and a worker the OS holds back (another
  // process on the core) does not hold the batch up. Each frame's grid depends on that frame
  // alone, so the results never depend on who took which.
  std::atomic<std::size_t> next{0};
  std::atomic<bool> stop{false};
  parallel_slices(threads, threads, [&](std::size_t, std::size_t, unsigned t) {
    Scratch s;
    Marks marks(nwords);
    for (;;) {
      if (stop.load(std::memory_order_relaxed)) return;
      const std::size_t i = next.fetch_add(1, std::memory_order_relaxed);
      if (i >= n) return;
      O* frame = out + i * voxels;
      const std::int64_t p = depth_bits(batch, static_cast<std::int64_t>(i), affine, grid, cam, s, marks);
      if (p >= 0) {
        std::memset(frame, 0, voxels * sizeof(O));
        bad[t] = DepthSource<D>{batch, affine, grid, cam}.bad(static_cast<std::int64_t>(i), p);
        stop.store(true, std::memory_order_relaxed);
        return;
      }
      expand_bits(marks, voxels, frame, stream);  // leaves marks clear
    }
  });
  BadPixel first;  // the lowest frame's: frames are claimed in order, so every earlier one was voxelized
  for (const BadPixel& b : bad)
    if (b.found() && (!first.found() || b.frame < first.frame)) first = b;
  return first;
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

void affine_maps(const double* refs, const double* aug, const double* cos_theta, const double* sin_theta,
                 std::int64_t n, int grid, double cube_mm, float* packed) {
  const double g_over_c = static_cast<double>(grid) / cube_mm;
  const double half = static_cast<double>(grid) / 2.0;
  for (std::int64_t i = 0; i < n; ++i) {
    const double* r = refs + 3 * i;
    const double scale = aug ? aug[5 * i] : 1.0;
    const double c = aug ? cos_theta[i] : 1.0, s = aug ? sin_theta[i] : 0.0;
    const double k = scale * g_over_c;
    const double a[3][3] = {{k * c, -(k * s), 0.0}, {k * s, k * c, 0.0}, {0.0, 0.0, k}};
    float* o = packed + kAffineStride * i;
    for (int row = 0; row < 3; ++row) {
      // NumPy's einsum order for "nij,nj->ni": ((0 + a0 r0) + a1 r1) + a2 r2, then (G/2 + t) - that.
      double dot = 0.0;
      dot += a[row][0] * r[0];
      dot += a[row][1] * r[1];
      dot += a[row][2] * r[2];
      const double t = aug ? aug[5 * i + 2 + row] : 0.0;
      for (int j = 0; j < 3; ++j) o[4 * row + j] = static_cast<float>(a[row][j]);
      o[4 * row + 3] = static_cast<float>((half + t) - dot);
    }
  }
}

template <class D, class O>
BadPixel voxelize_batch(const RaggedBatch<D>& batch, const float* affine, int grid, const Camera& cam, O* out,
                        unsigned threads) {
  check_grid(grid);
  check_ragged(batch.size, batch.boxes, batch.offsets, batch.n);
  return scatter_depth(batch, affine, grid, cam, out, threads);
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
