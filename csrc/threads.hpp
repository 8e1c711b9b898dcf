#pragma once
// Fixed partition of work over a persistent thread pool: results never depend on the thread count.
#include <cstddef>
#include <exception>
#include <vector>

namespace fastv2c {

unsigned hardware_threads();

// Most threads one call uses (more would only add wake-ups; results do not depend on it).
constexpr unsigned kMaxThreads = 256;

namespace detail {
// Runs task(ctx, t) once for every t in [0, threads): t = 0 on the calling thread, the others
// on the process-wide pool (created on first use, grown on demand, re-created in a forked child).
// While another call holds the pool, or when a worker cannot be started, the caller runs those
// tasks itself, in order: the same tasks, so the same results. task must not throw.
void run_tasks(unsigned threads, void (*task)(void*, unsigned), void* ctx);
// Number of workers the pool holds now (for tests of its reuse).
unsigned pool_workers();
}  // namespace detail

// Runs body(begin, end, worker) on `threads` contiguous, equal slices of [0, n): the slice
// boundaries depend only on n and threads, and worker t always gets slice t. The first exception
// (by slice) is rethrown after every slice has finished.
template <class Body>
void parallel_slices(std::size_t n, unsigned threads, Body&& body) {
  if (threads < 1) threads = 1;
  if (threads > kMaxThreads) threads = kMaxThreads;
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
  if (threads == 1) {
    run(0);  // no pool, no synchronisation: the common DataLoader-worker case
  } else {
    using Run = decltype(run);
    detail::run_tasks(threads, [](void* ctx, unsigned t) { (*static_cast<Run*>(ctx))(t); }, &run);
  }
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
}

}  // namespace fastv2c
