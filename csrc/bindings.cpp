// The only file that includes pybind11: converts arrays, checks shapes, releases the GIL, calls the core.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include "threads.hpp"

namespace py = pybind11;

PYBIND11_MODULE(_core, m) {
  m.doc() = "fastv2c C++ core";
  m.def("hardware_threads", &fastv2c::hardware_threads, "Number of hardware threads");
}
