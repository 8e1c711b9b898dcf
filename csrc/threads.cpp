#include "threads.hpp"

#include <thread>

namespace fastv2c {
unsigned hardware_threads() {
  unsigned n = std::thread::hardware_concurrency();
  return n == 0 ? 1u : n;
}
}  // namespace fastv2c
