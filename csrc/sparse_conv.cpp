#include "sparse_conv.hpp"

#include <algorithm>
#include <vector>

#include "threads.hpp"

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define FASTV2C_X86 1
#endif

namespace fastv2c {
namespace {

// Output rows a task takes at a time: enough to amortise a wake-up, small enough to balance.
constexpr std::int64_t kRowsPerChunk = 48;

void rows_portable(const SparseConv& c, std::int64_t begin, std::int64_t end) {
  std::vector<float> acc(c.cout);
  for (std::int64_t i = begin; i < end; ++i) {
    float* o = c.out + (c.out_rows ? c.out_rows[i] : i) * c.cout;
    for (int j = 0; j < c.cout; ++j) acc[j] = (c.accumulate ? o[j] : 0.0f) + (c.bias ? c.bias[j] : 0.0f);
    for (int t = 0; t < c.k; ++t) {
      const float* src = c.in + (c.rows[i] + c.taps[t]) * c.cin;
      const float* w = c.weight + static_cast<std::int64_t>(t) * c.cin * c.cout;
      for (int ci = 0; ci < c.cin; ++ci) {
        const float s = src[ci];
        if (s == 0.0f) continue;  // post-ReLU inputs are mostly zero
        const float* wr = w + static_cast<std::int64_t>(ci) * c.cout;
        for (int j = 0; j < c.cout; ++j) acc[j] += s * wr[j];
      }
    }
    for (int j = 0; j < c.cout; ++j) o[j] = c.relu ? std::max(acc[j], 0.0f) : acc[j];
  }
}

#ifdef FASTV2C_X86
// Six output rows by a panel of 16 output channels from `col`: twelve accumulators in named
// registers (an array of them would be kept in memory by the compiler), each weight pair loaded
// once for the six rows. Rows past `n` (< 6) repeat row 0 and are not stored.
__attribute__((target("avx2,fma"))) void block_6x16(const SparseConv& c, std::int64_t i0, int n, int col) {
  const std::int64_t r0 = c.rows[i0], r1 = c.rows[i0 + (n > 1)], r2 = c.rows[i0 + 2 * (n > 2)],
                     r3 = c.rows[i0 + 3 * (n > 3)], r4 = c.rows[i0 + 4 * (n > 4)], r5 = c.rows[i0 + 5 * (n > 5)];
  __m256 a00, a01, a10, a11, a20, a21, a30, a31, a40, a41, a50, a51;
  a00 = a10 = a20 = a30 = a40 = a50 = c.bias ? _mm256_loadu_ps(c.bias + col) : _mm256_setzero_ps();
  a01 = a11 = a21 = a31 = a41 = a51 = c.bias ? _mm256_loadu_ps(c.bias + col + 8) : _mm256_setzero_ps();
  for (int t = 0; t < c.k; ++t) {
    const std::int64_t tap = c.taps[t];
    // One macro per row keeps the six rows' code identical and the accumulators named.
#define FASTV2C_SOURCE(p) const float* s##p = c.in + (r##p + tap) * c.cin;
    FASTV2C_SOURCE(0) FASTV2C_SOURCE(1) FASTV2C_SOURCE(2) FASTV2C_SOURCE(3) FASTV2C_SOURCE(4) FASTV2C_SOURCE(5)
#undef FASTV2C_SOURCE
    const float* w = c.weight + static_cast<std::int64_t>(t) * c.cin * c.cout + col;
    for (int ci = 0; ci < c.cin; ++ci, w += c.cout) {
      const __m256 w0 = _mm256_loadu_ps(w), w1 = _mm256_loadu_ps(w + 8);
#define FASTV2C_ROW(p)                              \
  {                                                 \
    const __m256 b = _mm256_broadcast_ss(s##p + ci); \
    a##p##0 = _mm256_fmadd_ps(b, w0, a##p##0);       \
    a##p##1 = _mm256_fmadd_ps(b, w1, a##p##1);       \
  }
      FASTV2C_ROW(0) FASTV2C_ROW(1) FASTV2C_ROW(2) FASTV2C_ROW(3) FASTV2C_ROW(4) FASTV2C_ROW(5)
#undef FASTV2C_ROW
    }
  }
  const __m256 acc[6][2] = {{a00, a01}, {a10, a11}, {a20, a21}, {a30, a31}, {a40, a41}, {a50, a51}};
  const __m256 zero = _mm256_setzero_ps();
  for (int p = 0; p < n; ++p)
    for (int v = 0; v < 2; ++v) {
      float* o = c.out + (c.out_rows ? c.out_rows[i0 + p] : i0 + p) * c.cout + col + 8 * v;
      __m256 x = acc[p][v];
      if (c.accumulate) x = _mm256_add_ps(_mm256_loadu_ps(o), x);
      _mm256_storeu_ps(o, c.relu ? _mm256_max_ps(x, zero) : x);
    }
}

void rows_avx2(const SparseConv& c, std::int64_t begin, std::int64_t end) {
  for (int col = 0; col < c.cout; col += 16)
    for (std::int64_t i = begin; i < end; i += 6) block_6x16(c, i, static_cast<int>(std::min<std::int64_t>(6, end - i)), col);
}

bool cpu_has_avx2_fma() {
  static const bool has = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return has;
}
#endif

using RowsFn = void (*)(const SparseConv&, std::int64_t, std::int64_t);

RowsFn pick(int cout) {
#ifdef FASTV2C_X86
  if (cpu_has_avx2_fma()) {
    if (cout % 16 == 0) return rows_avx2;
  }
#endif
  (void)cout;
  return rows_portable;
}

}  // namespace

bool sparse_conv_vectorized() {
#ifdef FASTV2C_X86
  return cpu_has_avx2_fma();
#else
  return false;
#endif
}

void max_rows(const float* src, const std::int64_t* rows, std::int64_t n, int group, int channels, float* dst,
              const std::int64_t* dst_rows) {
  for (std::int64_t i = 0; i < n; ++i) {
    float* o = dst + dst_rows[i] * channels;
    const std::int64_t* r = rows + i * group;
    std::copy(src + r[0] * channels, src + (r[0] + 1) * channels, o);
    for (int j = 1; j < group; ++j) {
      const float* s = src + r[j] * channels;
      for (int k = 0; k < channels; ++k) o[k] = std::max(o[k], s[k]);
    }
  }
}

void copy_rows(const float* src, float* dst, const std::int64_t* rows, std::int64_t n, int channels) {
  for (std::int64_t i = 0; i < n; ++i) std::copy(src + rows[i] * channels, src + (rows[i] + 1) * channels, dst + rows[i] * channels);
}

template <class T>
std::vector<std::int64_t> nonzero_indices(const T* x, std::int64_t count) {
  std::vector<std::int64_t> out;
  std::int64_t i = 0;
  // Occupancy grids are mostly zero: skip blocks of 16 zero values with one test.
  for (; i + 16 <= count; i += 16) {
    T any = 0;
    for (int j = 0; j < 16; ++j) any = any || x[i + j] != T(0);
    if (!any) continue;
    for (int j = 0; j < 16; ++j)
      if (x[i + j] != T(0)) out.push_back(i + j);
  }
  for (; i < count; ++i)
    if (x[i] != T(0)) out.push_back(i);
  return out;
}

template std::vector<std::int64_t> nonzero_indices<float>(const float*, std::int64_t);
template std::vector<std::int64_t> nonzero_indices<std::uint8_t>(const std::uint8_t*, std::int64_t);

void sparse_conv(const SparseConv& c, unsigned threads) {
  if (c.m <= 0) return;
  const RowsFn fn = pick(c.cout);
  const std::int64_t chunks = (c.m + kRowsPerChunk - 1) / kRowsPerChunk;
  parallel_slices(static_cast<std::size_t>(chunks), threads, [&](std::size_t b, std::size_t e, unsigned) {
    fn(c, static_cast<std::int64_t>(b) * kRowsPerChunk, std::min<std::int64_t>(c.m, static_cast<std::int64_t>(e) * kRowsPerChunk));
  });
}

}  // namespace fastv2c
