#pragma once
// Fixed partition of frames over threads: results never depend on the thread count.
#include <cstddef>

namespace fastv2c {
unsigned hardware_threads();
}  // namespace fastv2c
