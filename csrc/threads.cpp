// The persistent pool behind parallel_slices: thread start-up (~10 us a call) is paid once.
#include "threads.hpp"

#include <unistd.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <system_error>
#include <thread>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace fastv2c {

unsigned hardware_threads() {
  unsigned n = std::thread::hardware_concurrency();
  return n == 0 ? 1u : n;
}

namespace {

inline void cpu_relax() {
#if defined(__SSE2__)
  _mm_pause();
#endif
}

// A worker spins this long for the next job before it sleeps: batched calls come back to back
// in a loader loop, and a condition-variable wake-up costs about as much as a small job.
constexpr auto kSpin = std::chrono::microseconds(300);

template <class Ready>
bool spin_until(Ready&& ready) {
  const auto stop = std::chrono::steady_clock::now() + kSpin;
  for (unsigned i = 1;; ++i) {
    if (ready()) return true;
    cpu_relax();
    if (i % 64 == 0 && std::chrono::steady_clock::now() > stop) return false;
  }
}

// One job at a time (`busy`); every worker acknowledges every job, so a job's fields are never
// rewritten while a worker may still read them. Never destroyed: its threads live as long as the
// process, and a forked child (which has none of them) leaves it behind and builds a new one.
struct Pool {
  const pid_t pid = getpid();
  std::atomic<bool> busy{false};
  std::mutex m;
  std::condition_variable wake, done;
  unsigned sleepers = 0;                 // workers waiting on `wake` (guarded by m)
  std::atomic<std::uint64_t> generation{0};
  std::atomic<unsigned> pending{0};      // workers yet to acknowledge the current job
  std::atomic<unsigned> size{0};         // started workers (written only by the job holder)
  // The current job, written by the holder before `generation` is bumped.
  void (*task)(void*, unsigned) = nullptr;
  void* ctx = nullptr;
  unsigned threads = 0;
  std::vector<std::thread> workers;

  void worker(unsigned id, std::uint64_t seen) {
    for (;;) {
      std::uint64_t g = 0;
      if (!spin_until([&] { return (g = generation.load(std::memory_order_acquire)) != seen; })) {
        std::unique_lock<std::mutex> lock(m);
        ++sleepers;
        wake.wait(lock, [&] { return (g = generation.load(std::memory_order_acquire)) != seen; });
        --sleepers;
      }
      seen = g;
      if (id < threads) task(ctx, id);
      if (pending.fetch_sub(1, std::memory_order_acq_rel) == 1) {
        std::lock_guard<std::mutex> lock(m);
        done.notify_all();
      }
    }
  }

  // Called by the job holder only: starts workers 1 .. want-1 that are missing; returns how many run.
  unsigned grow(unsigned want) {
    while (size.load(std::memory_order_relaxed) + 1 < want) {
      const unsigned id = size.load(std::memory_order_relaxed) + 1;
      try {
        workers.emplace_back([this, id, g = generation.load()] { worker(id, g); });
      } catch (const std::system_error&) {
        break;  // out of threads: the caller runs the rest itself
      }
      size.store(id, std::memory_order_relaxed);
    }
    return size.load(std::memory_order_relaxed);
  }

  void run(unsigned want, void (*fn)(void*, unsigned), void* arg) {
    const unsigned n = grow(want);
    task = fn, ctx = arg, threads = want;
    pending.store(n, std::memory_order_relaxed);
    {
      std::lock_guard<std::mutex> lock(m);
      generation.fetch_add(1, std::memory_order_release);
      if (sleepers) wake.notify_all();
    }
    fn(arg, 0);
    for (unsigned t = n + 1; t < want; ++t) fn(arg, t);  // workers that could not be started
    if (!spin_until([&] { return pending.load(std::memory_order_acquire) == 0; })) {
      std::unique_lock<std::mutex> lock(m);
      done.wait(lock, [&] { return pending.load(std::memory_order_acquire) == 0; });
    }
  }
};

std::atomic<Pool*> g_pool{nullptr};

// The pool of this process: a child of fork() inherits the parent's pointer but none of its
// threads (and perhaps a lock held mid-job), so it abandons that pool and makes its own.
Pool* current_pool() {
  Pool* p = g_pool.load(std::memory_order_acquire);
  const pid_t pid = getpid();
  while (p == nullptr || p->pid != pid) {
    auto fresh = std::make_unique<Pool>();
    if (g_pool.compare_exchange_strong(p, fresh.get(), std::memory_order_acq_rel)) return fresh.release();
    // Another thread installed one first: p now holds it; loop to check it belongs to us.
  }
  return p;
}

}  // namespace

namespace detail {

void run_tasks(unsigned threads, void (*task)(void*, unsigned), void* ctx) {
  Pool* pool = current_pool();
  bool expected = false;
  if (threads <= 1 || !pool->busy.compare_exchange_strong(expected, true, std::memory_order_acquire)) {
    // Pool in use by another caller (another Python thread): run every slice here, in order.
    for (unsigned t = 0; t < threads; ++t) task(ctx, t);
    return;
  }
  pool->run(threads, task, ctx);
  pool->busy.store(false, std::memory_order_release);
}

unsigned pool_workers() { return current_pool()->size.load(std::memory_order_relaxed); }

}  // namespace detail
}  // namespace fastv2c
