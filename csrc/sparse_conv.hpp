#pragma once
// A convolution evaluated only at listed output positions of a channels-last volume (the CPU
// engines' first residual block: the hand changes a small part of the grid, the rest is the
// empty grid's response and is not recomputed).
#include <cstdint>
#include <vector>

namespace fastv2c {

struct SparseConv {
  const float* in = nullptr;        // (in_rows, cin) channels last: a padded volume, flattened
  std::int64_t in_rows = 0;
  int cin = 0;
  const std::int64_t* rows = nullptr;  // (m,) output positions: a row of `in` each
  std::int64_t m = 0;
  const std::int64_t* taps = nullptr;  // (k,) row offsets of the kernel's taps
  int k = 0;
  const float* weight = nullptr;    // (k, cin, cout)
  const float* bias = nullptr;      // (cout,) or nullptr
  int cout = 0;
  bool accumulate = false;          // add to `out` instead of overwriting it
  bool relu = false;                // max(0, .) after the sum
  float* out = nullptr;             // (m, cout), or (out_count, cout) rows picked by out_rows
  const std::int64_t* out_rows = nullptr;  // (m,) or nullptr: output i goes to row out_rows[i]
};

// out[o(i)] (+)= bias + sum_t in[rows[i] + taps[t]] . weight[t], then ReLU if asked; o(i) = out_rows[i]
// or i. The caller has checked that every rows[i] + taps[t] lies in [0, in_rows) and every o(i) in out. Each output row is summed in one
// fixed order by one thread: results do not depend on `threads`.
void sparse_conv(const SparseConv& c, unsigned threads);

// dst[dst_rows[i]] = elementwise max of src[rows[group * i + j]], j < group (a max-pool of listed rows).
void max_rows(const float* src, const std::int64_t* rows, std::int64_t n, int group, int channels, float* dst,
              const std::int64_t* dst_rows);

// dst[rows[i]] = src[rows[i]] for the n listed rows of `channels` floats.
void copy_rows(const float* src, float* dst, const std::int64_t* rows, std::int64_t n, int channels);

// Flat indices of the nonzero values of x (count values), in increasing order.
template <class T>
std::vector<std::int64_t> nonzero_indices(const T* x, std::int64_t count);

// Whether sparse_conv runs its AVX2+FMA kernels on this CPU (else portable loops).
bool sparse_conv_vectorized();

}  // namespace fastv2c
