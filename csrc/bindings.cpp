// The only file that includes pybind11: converts arrays, checks shapes, releases the GIL, calls the core.
// The Python wrapper (fastv2c/voxel/cpp.py) validates arguments first; these checks guard the native
// code on their own, so a direct caller gets ValueError/TypeError, never a crash.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#include "reference_point.hpp"
#include "segment.hpp"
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

}  // namespace

PYBIND11_MODULE(_core, m) {
  m.doc() = "fastv2c C++ core (call it through fastv2c._cpp, which validates the arguments)";
  m.attr("max_depth_mm") = static_cast<double>(fastv2c::kMaxDepthMm);  // = fastv2c.spec.MAX_DEPTH_MM
  m.def("hardware_threads", &fastv2c::hardware_threads, "Number of hardware threads");
  m.def("pool_workers", &fastv2c::detail::pool_workers,
        "Worker threads the persistent pool of this process holds (0 until a multi-threaded call)");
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
