// The only file that includes pybind11: converts arrays, checks shapes, releases the GIL, calls the core.
// The Python wrapper (fastv2c/voxel/cpp.py) validates arguments first; these checks guard the native
// code on their own, so a direct caller gets ValueError/TypeError, never a crash.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#include "near_tiles.hpp"
#include "reference_point.hpp"
#include "segment.hpp"
#include "sparse_conv.hpp"
#include "threads.hpp"
#include "voxelize.hpp"

namespace py = pybind11;
using fastv2c::BadPixel;
using fastv2c::Camera;
using fastv2c::RaggedBatch;

namespace {

std::string shape_str(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t k = 0; k < a.ndim(); ++k) s += (k ? ", " : "") + std::to_string(a.shape(k));
  return s + (a.ndim() == 1 ? ",)" : ")");
}

// Checks dtype, C-contiguity and shape (-1 = any extent), returns the data pointer.
template <class T>
const T* input(const py::array& a, const char* name, std::initializer_list<py::ssize_t> shape) {
  if (!py::isinstance<py::array_t<T>>(a))
    throw py::type_error(std::string(name) + " must have dtype " + std::string(py::str(py::dtype::of<T>())) +
                         ", got " + std::string(py::str(a.dtype())));
  if (!(a.flags() & py::array::c_style)) throw std::invalid_argument(std::string(name) + " must be C-contiguous");
  bool ok = a.ndim() == static_cast<py::ssize_t>(shape.size());
  py::ssize_t k = 0;
  for (py::ssize_t want : shape) {
    if (ok && want >= 0 && a.shape(k) != want) ok = false;
    ++k;
  }
  if (!ok) throw std::invalid_argument(std::string(name) + " has the wrong shape " + shape_str(a));
  return static_cast<const T*>(a.data());
}

Camera camera(py::tuple cam) {
  if (cam.size() != 4) throw std::invalid_argument("camera must be (cx, cy, ifx, ify)");
  return {cam[0].cast<float>(), cam[1].cast<float>(), cam[2].cast<float>(), cam[3].cast<float>()};
}

unsigned thread_count(int threads) {
  if (threads < 1) throw std::invalid_argument("threads must be a positive integer");
  return static_cast<unsigned>(threads);
}

py::object bad_tuple(const BadPixel& b) {
  if (!b.found()) return py::none();
  return py::make_tuple(b.frame, b.pixel, b.value);
}

template <class D>
RaggedBatch<D> ragged(const py::array& depth, const py::array& boxes, const py::array& offsets) {
  const D* d = input<D>(depth, "depth", {-1});
  const auto* bx = input<std::int64_t>(boxes, "boxes", {-1, 4});
  const std::int64_t n = boxes.shape(0);
  const auto* off = input<std::int64_t>(offsets, "offsets", {n + 1});
  fastv2c::check_ragged(depth.shape(0), bx, off, n);
  return {d, depth.shape(0), bx, off, n};
}

const float* affine_input(const py::array& affine, std::int64_t n) {
  return input<float>(affine, "affine", {n, fastv2c::kAffineStride});
}

bool is_u16(const py::array& depth) {
  if (py::isinstance<py::array_t<std::uint16_t>>(depth)) return true;
  if (py::isinstance<py::array_t<float>>(depth)) return false;
  throw py::type_error("depth must be float32 or uint16, got " + std::string(py::str(depth.dtype())));
}

void check_out_flags(const py::array& out) {
  if (!(out.flags() & py::array::c_style)) throw std::invalid_argument("out must be C-contiguous");
  if (!out.writeable()) throw std::invalid_argument("out must be writeable");
}

// Checks that out holds n grids of grid^3 values and calls fill(O* data) for its dtype O (uint8
// or float32) with the GIL released: the one output path of voxelize and voxelize_points.
template <class Fill>
BadPixel fill_out(py::array& out, std::int64_t n, int grid, Fill&& fill) {
  if (grid < 1 || grid > 1024) throw std::invalid_argument("grid must be in [1, 1024]");
  const auto voxels = static_cast<py::ssize_t>(grid) * grid * grid;
  if (out.size() != n * voxels || out.ndim() < 1 || out.shape(0) != n)
    throw std::invalid_argument("out has " + std::to_string(out.size()) + " values for " + std::to_string(n) +
                                " frames of " + std::to_string(grid) + "^3");
  if (py::isinstance<py::array_t<std::uint8_t>>(out)) {
    auto* o = static_cast<std::uint8_t*>(out.mutable_data());
    py::gil_scoped_release release;
    return fill(o);
  }
  if (py::isinstance<py::array_t<float>>(out)) {
    auto* o = static_cast<float*>(out.mutable_data());
    py::gil_scoped_release release;
    return fill(o);
  }
  throw py::type_error("out must be uint8 or float32, got " + std::string(py::str(out.dtype())));
}

template <class D>
BadPixel voxelize_typed(const py::array& depth, const py::array& boxes, const py::array& offsets,
                        const py::array& affine, py::array& out, int grid, const Camera& cam, unsigned threads) {
  const RaggedBatch<D> batch = ragged<D>(depth, boxes, offsets);
  const float* A = affine_input(affine, batch.n);
  return fill_out(out, batch.n, grid,
                  [&](auto* o) { return fastv2c::voxelize_batch(batch, A, grid, cam, o, threads); });
}

py::object voxelize(const py::array& depth, const py::array& boxes, const py::array& offsets,
                    const py::array& affine, py::array out, int grid, py::tuple cam, int threads) {
  const Camera c = camera(cam);
  const unsigned t = thread_count(threads);
  check_out_flags(out);
  return bad_tuple(is_u16(depth) ? voxelize_typed<std::uint16_t>(depth, boxes, offsets, affine, out, grid, c, t)
                                 : voxelize_typed<float>(depth, boxes, offsets, affine, out, grid, c, t));
}

py::object voxelize_points(const py::array& points, const py::array& offsets, const py::array& affine,
                           py::array out, int grid, int threads) {
  const unsigned t = thread_count(threads);
  check_out_flags(out);
  const float* p = input<float>(points, "points", {-1, 3});
  const auto* off = input<std::int64_t>(offsets, "offsets", {-1});
  if (offsets.shape(0) < 1) throw std::invalid_argument("offsets must have shape (N + 1,), got (0,)");
  const std::int64_t n = offsets.shape(0) - 1;
  fastv2c::check_point_offsets(points.shape(0), off, n);
  const fastv2c::PointBatch batch{p, points.shape(0), off, n};
  const float* A = affine_input(affine, n);
  return bad_tuple(fill_out(out, n, grid, [&](auto* o) { return fastv2c::voxelize_points_batch(batch, A, grid, o, t); }));
}

template <class D>
py::tuple occupied_typed(const py::array& depth, const py::array& boxes, const py::array& offsets,
                         const py::array& affine, int grid, const Camera& cam, unsigned threads) {
  const RaggedBatch<D> batch = ragged<D>(depth, boxes, offsets);
  const float* A = affine_input(affine, batch.n);
  std::vector<std::vector<std::int32_t>> lists;
  BadPixel bad;
  {
    py::gil_scoped_release release;
    bad = fastv2c::occupied_indices_batch<D>(batch, A, grid, cam, lists, threads);
  }
  py::array_t<std::int64_t> index_offsets(static_cast<py::ssize_t>(lists.size() + 1));
  auto* io = index_offsets.mutable_data();
  io[0] = 0;
  for (std::size_t i = 0; i < lists.size(); ++i) io[i + 1] = io[i] + static_cast<std::int64_t>(lists[i].size());
  py::array_t<std::int32_t> indices(static_cast<py::ssize_t>(io[lists.size()]));
  auto* ix = indices.mutable_data();
  for (std::size_t i = 0; i < lists.size(); ++i)
    if (!lists[i].empty()) std::memcpy(ix + io[i], lists[i].data(), lists[i].size() * sizeof(std::int32_t));
  return py::make_tuple(indices, index_offsets, bad_tuple(bad));
}

py::tuple occupied_indices(const py::array& depth, const py::array& boxes, const py::array& offsets,
                           const py::array& affine, int grid, py::tuple cam, int threads) {
  const Camera c = camera(cam);
  const unsigned t = thread_count(threads);
  return is_u16(depth) ? occupied_typed<std::uint16_t>(depth, boxes, offsets, affine, grid, c, t)
                       : occupied_typed<float>(depth, boxes, offsets, affine, grid, c, t);
}

template <class D>
py::tuple reference_typed(const py::array& depth, const py::array& boxes, const py::array& offsets,
                          const Camera& cam, double cube_mm, unsigned threads) {
  const RaggedBatch<D> batch = ragged<D>(depth, boxes, offsets);
  py::array_t<double> out({static_cast<py::ssize_t>(batch.n), py::ssize_t(3)});
  double* o = out.mutable_data();
  fastv2c::ReferenceStatus status;
  {
    py::gil_scoped_release release;
    status = fastv2c::reference_points_batch<D>(batch, cam, cube_mm, o, threads);
  }
  return py::make_tuple(out, bad_tuple(status.bad), status.empty_frame);
}

py::tuple reference_points(const py::array& depth, const py::array& boxes, const py::array& offsets, py::tuple cam,
                           double cube_mm, int threads) {
  const Camera c = camera(cam);
  const unsigned t = thread_count(threads);
  if (!(cube_mm > 0.0)) throw std::invalid_argument("cube_mm must be positive");
  return is_u16(depth) ? reference_typed<std::uint16_t>(depth, boxes, offsets, c, cube_mm, t)
                       : reference_typed<float>(depth, boxes, offsets, c, cube_mm, t);
}

template <class D>
py::tuple segment_typed(const py::array& images, double cube_mm, unsigned threads) {
  const D* img = input<D>(images, "images", {-1, -1, -1});
  const std::int64_t n = images.shape(0), h = images.shape(1), w = images.shape(2);
  if (h <= 0 || w <= 0) throw std::invalid_argument("images must have a positive height and width");
  std::vector<fastv2c::Segment<D>> segs;
  {
    py::gil_scoped_release release;
    segs = fastv2c::segment_hands<D>(img, n, h, w, cube_mm, threads);
  }
  BadPixel bad;
  std::int64_t empty = -1;
  py::array_t<std::int64_t> boxes({static_cast<py::ssize_t>(n), py::ssize_t(4)});
  py::array_t<std::int64_t> offsets(static_cast<py::ssize_t>(n + 1));
  auto* bx = boxes.mutable_data();
  auto* off = offsets.mutable_data();
  off[0] = 0;
  for (std::int64_t i = 0; i < n; ++i) {
    const auto& s = segs[i];
    if (!bad.found() && s.bad_pixel >= 0) bad = {i, s.bad_pixel, s.bad_value};
    if (empty < 0 && s.empty) empty = i;
    bx[4 * i] = s.box.left, bx[4 * i + 1] = s.box.top, bx[4 * i + 2] = s.box.right, bx[4 * i + 3] = s.box.bottom;
    off[i + 1] = off[i] + static_cast<std::int64_t>(s.crop.size());
  }
  py::array_t<D> flat(static_cast<py::ssize_t>(off[n]));
  D* f = flat.mutable_data();
  for (std::int64_t i = 0; i < n; ++i)
    if (!segs[i].crop.empty()) std::memcpy(f + off[i], segs[i].crop.data(), segs[i].crop.size() * sizeof(D));
  return py::make_tuple(flat, boxes, offsets, bad_tuple(bad), empty);
}

py::tuple segment_hands(const py::array& images, double cube_mm, int threads) {
  const unsigned t = thread_count(threads);
  if (!(cube_mm > 0.0)) throw std::invalid_argument("cube_mm must be positive");
  if (py::isinstance<py::array_t<std::uint16_t>>(images)) return segment_typed<std::uint16_t>(images, cube_mm, t);
  if (py::isinstance<py::array_t<float>>(images)) return segment_typed<float>(images, cube_mm, t);
  throw py::type_error("images must be float32 or uint16, got " + std::string(py::str(images.dtype())));
}

// ---- the public call's fast path: every structural check of fastv2c.checks, natively --------------

// a is an ndarray of dtype T, C-contiguous, of exactly this shape.
template <class T>
bool is_exact(const py::handle& h, std::initializer_list<py::ssize_t> shape) {
  if (!py::isinstance<py::array_t<T>>(h)) return false;
  const auto a = py::reinterpret_borrow<py::array>(h);
  if (!(a.flags() & py::array::c_style) || a.ndim() != static_cast<py::ssize_t>(shape.size())) return false;
  py::ssize_t k = 0;
  for (py::ssize_t want : shape)
    if (a.shape(k++) != want) return false;
  return true;
}

bool all_finite(const double* p, std::int64_t count) {
  for (std::int64_t i = 0; i < count; ++i)
    if (!std::isfinite(p[i])) return false;
  return true;
}

py::array_t<float> affine_maps(py::array_t<double, py::array::c_style | py::array::forcecast> refs, py::object aug,
                               py::object cos_theta, py::object sin_theta, int grid, double cube_mm) {
  const std::int64_t n = refs.ndim() == 2 && refs.shape(1) == 3 ? refs.shape(0) : -1;
  if (n < 0) throw std::invalid_argument("refs must have shape (N, 3)");
  const double *a = nullptr, *c = nullptr, *s = nullptr;
  if (!aug.is_none()) {
    if (!is_exact<double>(aug, {n, 5}) || !is_exact<double>(cos_theta, {n}) || !is_exact<double>(sin_theta, {n}))
      throw std::invalid_argument("aug must be float64 (N, 5), cos_theta and sin_theta float64 (N,), C-contiguous");
    a = static_cast<const double*>(py::reinterpret_borrow<py::array>(aug).data());
    c = static_cast<const double*>(py::reinterpret_borrow<py::array>(cos_theta).data());
    s = static_cast<const double*>(py::reinterpret_borrow<py::array>(sin_theta).data());
  }
  py::array_t<float> packed({static_cast<py::ssize_t>(n), static_cast<py::ssize_t>(fastv2c::kAffineStride)});
  fastv2c::affine_maps(refs.data(), a, c, s, n, grid, cube_mm, packed.mutable_data());
  return packed;
}

// fastv2c.voxel.cpp.voxelize_depth's fast path: when every argument is already what the Python
// checks would return unchanged (exact dtypes, C-contiguous, shapes, boxes inside the image,
// offsets matching them, finite refs and aug, positive scales, a writeable out of the grid's shape),
// the maps are built here and the batch voxelized; returns None or the first invalid depth as
// (frame, pixel, value). Returns False, having touched nothing, when any check fails: the caller
// then runs the Python checks, which raise the one wording of each error (or convert the input).
py::object voxelize_checked(const py::object& depth, const py::object& boxes, const py::object& offsets,
                            const py::object& refs, const py::object& aug, const py::object& cos_theta,
                            const py::object& sin_theta, py::object out, int grid, double cube_mm, py::tuple cam,
                            std::int64_t width, std::int64_t height, int threads) {
  const py::object slow = py::bool_(false);
  if (threads < 1 || grid < 1 || grid > 1024 || !(cube_mm > 0.0)) return slow;
  const bool u16 = py::isinstance<py::array_t<std::uint16_t>>(depth);
  if (!u16 && !py::isinstance<py::array_t<float>>(depth)) return slow;
  const auto d = py::reinterpret_borrow<py::array>(depth);
  if (d.ndim() != 1 || !(d.flags() & py::array::c_style)) return slow;
  if (!py::isinstance<py::array_t<std::int64_t>>(boxes)) return slow;
  const auto bx = py::reinterpret_borrow<py::array>(boxes);
  if (bx.ndim() != 2 || bx.shape(1) != 4) return slow;
  const std::int64_t n = bx.shape(0);
  if (!is_exact<std::int64_t>(boxes, {n, 4}) || !is_exact<std::int64_t>(offsets, {n + 1}) ||
      !is_exact<double>(refs, {n, 3}))
    return slow;
  if (!aug.is_none() &&
      (!is_exact<double>(aug, {n, 5}) || !is_exact<double>(cos_theta, {n}) || !is_exact<double>(sin_theta, {n})))
    return slow;
  const bool out_u8 = py::isinstance<py::array_t<std::uint8_t>>(out);
  if (!out_u8 && !py::isinstance<py::array_t<float>>(out)) return slow;
  auto o = py::reinterpret_borrow<py::array>(out);
  if (!(o.flags() & py::array::c_style) || !o.writeable()) return slow;
  const py::ssize_t g = grid;
  const bool shape5 = o.ndim() == 5 && o.shape(0) == n && o.shape(1) == 1 && o.shape(2) == g && o.shape(3) == g &&
                      o.shape(4) == g;
  const bool shape4 = o.ndim() == 4 && o.shape(0) == n && o.shape(1) == g && o.shape(2) == g && o.shape(3) == g;
  if (!shape5 && !shape4) return slow;
  const auto* b = static_cast<const std::int64_t*>(bx.data());
  const auto* off = static_cast<const std::int64_t*>(py::reinterpret_borrow<py::array>(offsets).data());
  const std::int64_t w = std::min<std::int64_t>(width, std::int64_t(1) << 24);
  const std::int64_t h = std::min<std::int64_t>(height, std::int64_t(1) << 24);
  if (off[0] != 0) return slow;
  for (std::int64_t i = 0; i < n; ++i) {
    const std::int64_t l = b[4 * i], t = b[4 * i + 1], r = b[4 * i + 2], bt = b[4 * i + 3];
    if (l < 0 || t < 0 || r > w || bt > h || r <= l || bt <= t) return slow;
    if (off[i + 1] != off[i] + (r - l) * (bt - t)) return slow;  // off[i] <= i * 2^48 here: no overflow
  }
  if (off[n] != d.shape(0)) return slow;
  const auto* rf = static_cast<const double*>(py::reinterpret_borrow<py::array>(refs).data());
  if (!all_finite(rf, 3 * n)) return slow;
  const double *a = nullptr, *c = nullptr, *s = nullptr;
  if (!aug.is_none()) {
    a = static_cast<const double*>(py::reinterpret_borrow<py::array>(aug).data());
    if (!all_finite(a, 5 * n)) return slow;
    for (std::int64_t i = 0; i < n; ++i)
      if (!(a[5 * i] > 0.0)) return slow;
    c = static_cast<const double*>(py::reinterpret_borrow<py::array>(cos_theta).data());
    s = static_cast<const double*>(py::reinterpret_borrow<py::array>(sin_theta).data());
  }
  const Camera cm = camera(cam);
  std::vector<float> packed(static_cast<std::size_t>(n * fastv2c::kAffineStride));
  fastv2c::affine_maps(rf, a, c, s, n, grid, cube_mm, packed.data());
  const auto t = static_cast<unsigned>(threads);
  BadPixel bad;
  void* data = o.mutable_data();
  {
    py::gil_scoped_release release;
    if (u16) {
      const RaggedBatch<std::uint16_t> batch{static_cast<const std::uint16_t*>(d.data()), d.shape(0), b, off, n};
      bad = out_u8 ? fastv2c::voxelize_batch(batch, packed.data(), grid, cm, static_cast<std::uint8_t*>(data), t)
                   : fastv2c::voxelize_batch(batch, packed.data(), grid, cm, static_cast<float*>(data), t);
    } else {
      const RaggedBatch<float> batch{static_cast<const float*>(d.data()), d.shape(0), b, off, n};
      bad = out_u8 ? fastv2c::voxelize_batch(batch, packed.data(), grid, cm, static_cast<std::uint8_t*>(data), t)
                   : fastv2c::voxelize_batch(batch, packed.data(), grid, cm, static_cast<float*>(data), t);
    }
  }
  return bad_tuple(bad);
}

// out.fill(0) on `threads` threads of the pool, each zeroing an equal slice (memset): the
// multi-threaded floor the benchmarks set the voxelizer against.
void zero_fill(py::array out, int threads) {
  const unsigned t = thread_count(threads);
  check_out_flags(out);
  auto* o = static_cast<unsigned char*>(out.mutable_data());
  const std::size_t bytes = static_cast<std::size_t>(out.nbytes());
  py::gil_scoped_release release;
  fastv2c::parallel_slices(t, t, [&](std::size_t begin, std::size_t end, unsigned) {
    for (std::size_t k = begin; k < end; ++k) {
      const std::size_t lo = bytes * k / t, hi = bytes * (k + 1) / t;
      std::memset(o + lo, 0, hi - lo);
    }
  });
}

}  // namespace


// Every listed row (`what`) of a (R, c) float32 array `name` lies in [0, R): checked before native
// code reads or writes it.
void checked_rows(const py::array& a, const char* name, const char* what, const std::int64_t* rows, std::int64_t n,
                  py::ssize_t c) {
  const std::int64_t count = a.size() / c;
  if (n > 0) {
    const auto [lo, hi] = std::minmax_element(rows, rows + n);
    if (*lo < 0 || *hi >= count)
      throw std::invalid_argument(std::string(what) + " reach row " + std::to_string(*lo < 0 ? *lo : *hi) +
                                  ", outside " + name + "'s " + std::to_string(count) + " rows");
  }
}

py::ssize_t channels_of(const py::array& a, const char* name, bool writeable) {
  if (!py::isinstance<py::array_t<float>>(a))
    throw py::type_error(std::string(name) + " must have dtype float32, got " + std::string(py::str(a.dtype())));
  if (!(a.flags() & py::array::c_style)) throw std::invalid_argument(std::string(name) + " must be C-contiguous");
  if (writeable && !a.writeable()) throw std::invalid_argument(std::string(name) + " must be writeable");
  if (a.ndim() < 1 || a.shape(a.ndim() - 1) < 1) throw std::invalid_argument(std::string(name) + " must have a channel axis");
  return a.shape(a.ndim() - 1);
}

// fastv2c.voxel.sparse_conv.sparse_conv: every index is checked here, so no call reads out of bounds.
void sparse_conv(const py::array& in, const py::array& rows, const py::array& taps, const py::array& weight,
                 const py::object& bias, py::array out, const py::object& out_rows, bool accumulate, bool relu,
                 int threads) {
  const unsigned t = thread_count(threads);
  const py::ssize_t cin = channels_of(in, "in", false);
  const auto* r = input<std::int64_t>(rows, "rows", {-1});
  const auto* tp = input<std::int64_t>(taps, "taps", {-1});
  const py::ssize_t m = rows.shape(0), k = taps.shape(0);
  const auto* w = input<float>(weight, "weight", {k, cin, -1});
  const py::ssize_t cout = weight.shape(2);
  const float* b = nullptr;
  if (!bias.is_none()) b = input<float>(py::reinterpret_borrow<py::array>(bias), "bias", {cout});
  check_out_flags(out);
  if (!py::isinstance<py::array_t<float>>(out)) throw py::type_error("out must be float32");
  const std::int64_t* orows = nullptr;
  if (!out_rows.is_none()) orows = input<std::int64_t>(py::reinterpret_borrow<py::array>(out_rows), "out_rows", {m});
  if (out.ndim() < 1 || out.shape(out.ndim() - 1) != cout || (!orows && (out.ndim() != 2 || out.shape(0) != m)))
    throw std::invalid_argument("out has the wrong shape " + shape_str(out) + " for " + std::to_string(m) + " rows of " +
                                std::to_string(cout) + " channels");
  if (cout < 1 || k < 1) throw std::invalid_argument("in, taps and weight must not be empty");
  if (orows) checked_rows(out, "out", "out_rows", orows, m, cout);
  const std::int64_t in_rows = in.size() / cin;
  if (m > 0) {
    const auto [rlo, rhi] = std::minmax_element(r, r + m);
    const auto [tlo, thi] = std::minmax_element(tp, tp + k);
    if (*rlo + *tlo < 0 || *rhi + *thi >= in_rows)
      throw std::invalid_argument("rows + taps reach row " + std::to_string(*rlo + *tlo < 0 ? *rlo + *tlo : *rhi + *thi) +
                                  ", outside in's " + std::to_string(in_rows) + " rows");
  }
  fastv2c::SparseConv c;
  c.in = static_cast<const float*>(in.data());
  c.in_rows = in_rows;
  c.cin = static_cast<int>(cin);
  c.rows = r;
  c.m = m;
  c.taps = tp;
  c.k = static_cast<int>(k);
  c.weight = w;
  c.bias = b;
  c.cout = static_cast<int>(cout);
  c.accumulate = accumulate;
  c.relu = relu;
  c.out = static_cast<float*>(out.mutable_data());
  c.out_rows = orows;
  py::gil_scoped_release release;
  fastv2c::sparse_conv(c, t);
}


void max_rows(const py::array& src, const py::array& rows, int group, py::array dst, const py::array& dst_rows) {
  const py::ssize_t c = channels_of(src, "src", false);
  if (channels_of(dst, "dst", true) != c) throw std::invalid_argument("src and dst must have the same channels");
  if (group < 1) throw std::invalid_argument("group must be a positive integer");
  const auto* r = input<std::int64_t>(rows, "rows", {-1});
  const auto* d = input<std::int64_t>(dst_rows, "dst_rows", {-1});
  const std::int64_t n = dst_rows.shape(0);
  if (rows.shape(0) != n * group)
    throw std::invalid_argument("rows must hold group * len(dst_rows) = " + std::to_string(n * group) + " rows");
  checked_rows(src, "src", "rows", r, n * group, c);
  checked_rows(dst, "dst", "dst_rows", d, n, c);
  if (src.data() == dst.data()) throw std::invalid_argument("src and dst must be different arrays");
  const float* s = static_cast<const float*>(src.data());
  float* o = static_cast<float*>(dst.mutable_data());
  py::gil_scoped_release release;
  fastv2c::max_rows(s, r, n, group, static_cast<int>(c), o, d);
}

void copy_rows(const py::array& src, py::array dst, const py::array& rows) {
  const py::ssize_t c = channels_of(src, "src", false);
  if (channels_of(dst, "dst", true) != c || src.size() != dst.size())
    throw std::invalid_argument("src and dst must have the same shape");
  const auto* r = input<std::int64_t>(rows, "rows", {-1});
  checked_rows(src, "src", "rows", r, rows.shape(0), c);
  const float* s = static_cast<const float*>(src.data());
  float* o = static_cast<float*>(dst.mutable_data());
  py::gil_scoped_release release;
  fastv2c::copy_rows(s, o, r, rows.shape(0), static_cast<int>(c));
}

template <class T>
py::array_t<std::int64_t> nonzero_typed(const py::array& x) {
  std::vector<std::int64_t> idx;
  {
    py::gil_scoped_release release;
    idx = fastv2c::nonzero_indices(static_cast<const T*>(x.data()), x.size());
  }
  py::array_t<std::int64_t> out(static_cast<py::ssize_t>(idx.size()));
  std::copy(idx.begin(), idx.end(), out.mutable_data());
  return out;
}

py::array_t<std::int64_t> flat_nonzero(const py::array& x) {
  if (!(x.flags() & py::array::c_style)) throw std::invalid_argument("x must be C-contiguous");
  if (py::isinstance<py::array_t<float>>(x)) return nonzero_typed<float>(x);
  if (py::isinstance<py::array_t<std::uint8_t>>(x)) return nonzero_typed<std::uint8_t>(x);
  throw py::type_error("x must be float32 or uint8, got " + std::string(py::str(x.dtype())));
}

template <class T>
py::array_t<std::int64_t> near_tiles_typed(const py::array& grids, std::int64_t n, int grid, int tile, int reach,
                                           unsigned t) {
  py::array_t<std::int64_t> counts(static_cast<py::ssize_t>(n));
  auto* c = counts.mutable_data();
  const T* g = static_cast<const T*>(grids.data());
  {
    py::gil_scoped_release release;
    fastv2c::near_tile_counts<T>(g, n, grid, tile, reach, c, t);
  }
  return counts;
}

// The gather block's tiles of a grid of side `grid`: grid even, tile a positive divisor of grid / 2.
void check_tile(std::int64_t grid, int tile, int reach) {
  if (grid < 2 || grid % 2) throw std::invalid_argument("grids must be cubes of an even side, got " + std::to_string(grid));
  if (reach < 0) throw std::invalid_argument("reach must be >= 0, got " + std::to_string(reach));
  if (tile < 1 || (grid / 2) % tile)
    throw std::invalid_argument("tile must be a positive divisor of G / 2 = " + std::to_string(grid / 2) + ", got " +
                                std::to_string(tile));
}

// grids (N, 1, G, G, G) or (N, G, G, G), uint8 or float32, C-contiguous; G even, tile dividing G / 2.
py::array_t<std::int64_t> near_tile_counts(const py::array& grids, int tile, int reach, int threads) {
  const unsigned t = thread_count(threads);
  if (!(grids.flags() & py::array::c_style)) throw std::invalid_argument("grids must be C-contiguous");
  const py::ssize_t d = grids.ndim();
  if ((d != 4 && d != 5) || (d == 5 && grids.shape(1) != 1))
    throw std::invalid_argument("grids must have shape (N, 1, G, G, G) or (N, G, G, G), got " + shape_str(grids));
  const py::ssize_t g = grids.shape(d - 1);
  if (grids.shape(d - 2) != g || grids.shape(d - 3) != g)
    throw std::invalid_argument("grids must be cubes of an even side, got " + shape_str(grids));
  check_tile(g, tile, reach);
  const std::int64_t n = grids.shape(0);
  if (py::isinstance<py::array_t<float>>(grids)) return near_tiles_typed<float>(grids, n, int(g), tile, reach, t);
  if (py::isinstance<py::array_t<std::uint8_t>>(grids))
    return near_tiles_typed<std::uint8_t>(grids, n, int(g), tile, reach, t);
  throw py::type_error("grids must be float32 or uint8, got " + std::string(py::str(grids.dtype())));
}

// indices (K,) int32 and offsets (N + 1,) int64 (0 = offsets[0] <= ... <= offsets[N] = K) of compact grids of side
// `grid` (even; tile dividing grid / 2).
py::array_t<std::int64_t> near_tile_counts_compact(const py::array& indices, const py::array& offsets, int grid,
                                                   int tile, int reach, int threads) {
  const unsigned t = thread_count(threads);
  const auto* idx = input<std::int32_t>(indices, "indices", {-1});
  const auto* off = input<std::int64_t>(offsets, "index_offsets", {-1});
  if (offsets.shape(0) < 1) throw std::invalid_argument("index_offsets must have shape (N + 1,), got (0,)");
  const std::int64_t n = offsets.shape(0) - 1;
  fastv2c::check_point_offsets(indices.shape(0), off, n);
  check_tile(grid, tile, reach);
  py::array_t<std::int64_t> counts(static_cast<py::ssize_t>(n));
  std::int64_t bad;
  {
    py::gil_scoped_release release;
    bad = fastv2c::near_tile_counts_compact(idx, off, n, grid, tile, reach, counts.mutable_data(), t);
  }
  if (bad >= 0)
    throw std::invalid_argument("indices[" + std::to_string(bad) + "] = " + std::to_string(idx[bad]) +
                                " lies outside the grid [0, " + std::to_string(std::int64_t(grid) * grid * grid) + ")");
  return counts;
}

PYBIND11_MODULE(_core, m) {
  m.doc() = "fastv2c C++ core (call it through fastv2c._cpp, which validates the arguments)";
  m.attr("max_depth_mm") = static_cast<double>(fastv2c::kMaxDepthMm);  // = fastv2c.spec.MAX_DEPTH_MM
  m.def("sparse_conv", &sparse_conv, py::arg("in"), py::arg("rows"), py::arg("taps"), py::arg("weight"),
        py::arg("bias"), py::arg("out"), py::arg("out_rows"), py::arg("accumulate"), py::arg("relu"), py::arg("threads"),
        "A convolution at listed output rows of a channels-last volume (fastv2c.voxel.sparse_conv)");
  m.def("max_rows", &max_rows, py::arg("src"), py::arg("rows"), py::arg("group"), py::arg("dst"), py::arg("dst_rows"),
        "dst[dst_rows[i]] = max of src[rows[group i + j]] (fastv2c.voxel.sparse_conv)");
  m.def("copy_rows", &copy_rows, py::arg("src"), py::arg("dst"), py::arg("rows"), "dst[rows] = src[rows]");
  m.def("near_tile_counts", &near_tile_counts, py::arg("grids"), py::arg("tile"), py::arg("reach"), py::arg("threads"),
        "Per grid, the first block's tiles near occupied voxels (fastv2c.nn.gather.tiles_needed of each frame)");
  m.def("near_tile_counts_compact", &near_tile_counts_compact, py::arg("indices"), py::arg("index_offsets"),
        py::arg("grid"), py::arg("tile"), py::arg("reach"), py::arg("threads"), "near_tile_counts of compact grids");
  m.def("flat_nonzero", &flat_nonzero, py::arg("x"), "Flat indices of x's nonzero values (float32 or uint8)");
  m.def("sparse_conv_vectorized", &fastv2c::sparse_conv_vectorized, "Whether sparse_conv uses AVX2+FMA here");
  m.def("hardware_threads", &fastv2c::hardware_threads, "Number of hardware threads");
  m.def("pool_workers", &fastv2c::detail::pool_workers,
        "Worker threads the persistent pool of this process holds (0 until a multi-threaded call)");
  m.def("affine_maps", &affine_maps, py::arg("refs"), py::arg("aug"), py::arg("cos_theta"), py::arg("sin_theta"),
        py::arg("grid"), py::arg("cube_mm"),
        "pack_affine(*spec.affine_maps(refs, aug)) natively, bit for bit, with NumPy's cos/sin of aug[:, 1] given "
        "(aug None: the identity).");
  m.def("voxelize_checked", &voxelize_checked, py::arg("depth"), py::arg("boxes"), py::arg("offsets"), py::arg("refs"),
        py::arg("aug"), py::arg("cos_theta"), py::arg("sin_theta"), py::arg("out"), py::arg("grid"), py::arg("cube_mm"),
        py::arg("camera"), py::arg("width"), py::arg("height"), py::arg("threads"),
        "voxelize_depth's fast path: False (nothing done) unless every structural check passes; else None or "
        "the first invalid depth (frame, pixel, value).");
  m.def("zero_fill", &zero_fill, py::arg("out"), py::arg("threads"),
        "Zeroes out (C-contiguous) on `threads` threads, an equal slice each: a benchmark floor.");
  m.def("voxelize", &voxelize, py::arg("depth"), py::arg("boxes"), py::arg("offsets"), py::arg("affine"),
        py::arg("out"), py::arg("grid"), py::arg("camera"), py::arg("threads"),
        "Fused depth -> grid into out (N*G^3 uint8/float32, C-contiguous). Returns None or the first "
        "invalid depth as (frame, pixel, value).");
  m.def("voxelize_points", &voxelize_points, py::arg("points"), py::arg("offsets"), py::arg("affine"), py::arg("out"),
        py::arg("grid"), py::arg("threads"),
        "Point clouds (P,3) float32 mm, ragged by offsets (N+1,) -> grids into out (N*G^3 uint8/float32, "
        "C-contiguous). Returns None or the first non-finite point as (cloud, point, value).");
  m.def("occupied_indices", &occupied_indices, py::arg("depth"), py::arg("boxes"), py::arg("offsets"),
        py::arg("affine"), py::arg("grid"), py::arg("camera"), py::arg("threads"),
        "Compact grids: (int32 indices, int64 offsets (N+1,), bad pixel or None).");
  m.def("reference_points", &reference_points, py::arg("depth"), py::arg("boxes"), py::arg("offsets"),
        py::arg("camera"), py::arg("cube_mm"), py::arg("threads"),
        "(refs (N,3) float64, bad pixel or None, first empty frame or -1).");
  m.def("segment_hands", &segment_hands, py::arg("images"), py::arg("cube_mm"), py::arg("threads"),
        "(N,H,W) images -> (flat crops, boxes (N,4), offsets (N+1,), bad pixel or None, first empty image or -1).");
}
