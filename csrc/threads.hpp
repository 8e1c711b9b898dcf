#pragma once
// Fixed partition of frames over threads: results never depend on the thread count.
#include <cstddef>
#include <exception>
#include <thread>
#include <vector>

namespace fastv2c {

unsigned hardware_threads();

// Runs body(begin, end, worker) on `threads` contiguous, equal slices of [0, n): worker 0
// gets the first slice and runs on the calling thread. The first exception (by worker) is rethrown.
template <class Body>
void parallel_slices(std::size_t n, unsigned threads, Body&& body) {
  if (threads < 1) threads = 1;
  if (threads > n) threads = n == 0 ? 1u : static_cast<unsigned>(n);
  std::vector<std::exception_ptr> errors(threads);
  auto run = [&](unsigned t) {
    const std::size_t begin = n * t / threads, end = n * (t + 1) / threads;
    try {
      body(begin, end, t);
    } catch (...) {
      errors[t] = std::current_exception();
    }
  };
  std::vector<std::thread> pool;
  pool.reserve(threads - 1);
  for (unsigned t = 1; t < threads; ++t) pool.emplace_back(run, t);
  run(0);
  for (auto& th : pool) th.join();
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
}

}  // namespace fastv2c
