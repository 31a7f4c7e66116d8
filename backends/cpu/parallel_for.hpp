#pragma once
// The CPU backend's loops: oneTBB over blocked ranges. One definition, used by every CPU kernel.

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <cstdint>
#include <exception>
#include <thread>
#include <vector>

namespace pilekit {
namespace cpu {

#ifdef PILEKIT_STD_THREADS
// ThreadSanitizer builds: oneTBB from Debian is not instrumented, so TSan cannot see its hand-offs
// and reports every value passed to a task as a race. These builds run the same chunks on
// std::threads, whose creation and join TSan understands, so races in pilekit's own code show.
inline int thread_count() {
  return static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
}

// A chunk's exception is caught on its thread and rethrown here after every thread has joined
// (the lowest chunk's first), as oneTBB rethrows a task's exception in the caller: an exception
// leaving a std::thread's function would call std::terminate.
template <typename F>
void parallel_chunks(std::int64_t n, int chunks, F&& f) {
  if (n <= 0 || chunks <= 0) return;
  std::vector<std::exception_ptr> errors(static_cast<std::size_t>(chunks));
  auto run = [&](int c) {
    try {
      f(c, n * c / chunks, n * (c + 1) / chunks);
    } catch (...) {
      errors[static_cast<std::size_t>(c)] = std::current_exception();
    }
  };
  std::vector<std::thread> workers;
  for (int c = 1; c < chunks; ++c) workers.emplace_back(run, c);
  run(0);
  for (auto& w : workers) w.join();
  for (const std::exception_ptr& e : errors)
    if (e) std::rethrow_exception(e);
}

/// Most calls of one parallel_chunks(n, chunks, f) that can run at the same time.
inline int max_concurrent_tasks(int chunks) { return std::max(1, chunks); }

template <typename F>
void parallel_for(std::int64_t n, F&& f, std::int64_t grain = 1024) {
  const int chunks = static_cast<int>(std::max<std::int64_t>(
      1, std::min<std::int64_t>(thread_count(), n / std::max<std::int64_t>(grain, 1))));
  parallel_chunks(n, chunks, [&](int, std::int64_t b, std::int64_t e) {
    for (std::int64_t i = b; i < e; ++i) f(i);
  });
}
#else
/// Calls f(i) for i in [0, n), spread over the worker threads.
template <typename F>
void parallel_for(std::int64_t n, F&& f, std::int64_t grain = 1024) {
  if (n <= 0) return;
  tbb::parallel_for(tbb::blocked_range<std::int64_t>(0, n, std::max<std::int64_t>(grain, 1)),
                    [&](const tbb::blocked_range<std::int64_t>& r) {
                      for (std::int64_t i = r.begin(); i != r.end(); ++i) f(i);
                    });
}

/// Splits [0, n) into `chunks` contiguous, fixed parts and calls f(chunk, begin, end) for each in
/// parallel. The split depends only on n and chunks, never on scheduling, so per-chunk results
/// (e.g. private accumulators) are reproducible.
template <typename F>
void parallel_chunks(std::int64_t n, int chunks, F&& f) {
  if (n <= 0 || chunks <= 0) return;
  tbb::parallel_for(0, chunks, [&](int c) {
    const std::int64_t b = n * c / chunks, e = n * (c + 1) / chunks;
    f(c, b, e);
  });
}

/// Worker threads available to this call (oneTBB's arena concurrency).
inline int thread_count() { return tbb::this_task_arena::max_concurrency(); }

/// Most calls of one parallel_chunks(n, chunks, f) that can run at the same time.
inline int max_concurrent_tasks(int chunks) {
  return std::max(1, std::min(chunks, thread_count()));
}
#endif

}  // namespace cpu
}  // namespace pilekit
