#pragma once
// The CPU backend's loops: oneTBB over blocked ranges. One definition, used by every CPU kernel.

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>
#include <tbb/task_group.h>

#include <algorithm>
#include <atomic>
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

// At most thread_count() threads (this one included) take the chunks in turn from a shared
// counter. A chunk's exception is caught on its thread and rethrown here after every thread has
// joined (the lowest chunk's first), as oneTBB rethrows a task's exception in the caller: an
// exception leaving a std::thread's function would call std::terminate. A thread that cannot be
// started (std::system_error, or no memory for the vector) leaves its share to the others: each
// chunk still runs once. (Before, one thread per chunk; a failed start left the started threads
// joinable: std::terminate.)
template <typename F>
void parallel_chunks(std::int64_t n, int chunks, F&& f) {
  if (n <= 0 || chunks <= 0) return;
  std::vector<std::exception_ptr> errors(static_cast<std::size_t>(chunks));
  std::atomic<int> next{0};
  auto work = [&]() {
    for (int c = next.fetch_add(1); c < chunks; c = next.fetch_add(1)) {
      try {
        f(c, n * c / chunks, n * (c + 1) / chunks);
      } catch (...) {
        errors[static_cast<std::size_t>(c)] = std::current_exception();
      }
    }
  };
  std::vector<std::thread> workers;
  try {
    const int extra = std::min(chunks, thread_count()) - 1;
    workers.reserve(static_cast<std::size_t>(std::max(extra, 0)));
    for (int t = 0; t < extra; ++t) workers.emplace_back(work);
  } catch (...) {
  }
  work();
  for (auto& w : workers) w.join();
  for (const std::exception_ptr& e : errors)
    if (e) std::rethrow_exception(e);
}

/// Most calls of one parallel_chunks(n, chunks, f) that can run at the same time.
inline int max_concurrent_tasks(int chunks) {
  return std::max(1, std::min(chunks, thread_count()));
}

template <typename F>
void parallel_for(std::int64_t n, F&& f, std::int64_t grain = 1024) {
  const int chunks = static_cast<int>(std::max<std::int64_t>(
      1, std::min<std::int64_t>(thread_count(), n / std::max<std::int64_t>(grain, 1))));
  parallel_chunks(n, chunks, [&](int, std::int64_t b, std::int64_t e) {
    for (std::int64_t i = b; i < e; ++i) f(i);
  });
}
#else
// Every loop runs in its own isolated task_group_context. Bound to the caller's context (oneTBB's
// default), a loop started inside a task group that is being cancelled (a caller's
// tbb::parallel_for over several volumes, one of whose iterations threw) returns at once with
// some or all of its tasks never run, and the library's steps that read a loop's results (block
// lists, depth conversions, lookups) went on with half of them (found by a review). Isolated, a
// loop runs to its end or throws; the caller's cancellation reaches it only through the
// caller's own tasks. (Isolation from cancellation only: the tasks still run in the caller's
// arena, and a body's exception still cancels the loop's own tasks and reaches the caller.)

/// Calls f(i) for i in [0, n), spread over the worker threads.
template <typename F>
void parallel_for(std::int64_t n, F&& f, std::int64_t grain = 1024) {
  if (n <= 0) return;
  tbb::task_group_context ctx(tbb::task_group_context::isolated);
  tbb::parallel_for(
      tbb::blocked_range<std::int64_t>(0, n, std::max<std::int64_t>(grain, 1)),
      [&](const tbb::blocked_range<std::int64_t>& r) {
        for (std::int64_t i = r.begin(); i != r.end(); ++i) f(i);
      },
      ctx);
}

/// Splits [0, n) into `chunks` contiguous, fixed parts and calls f(chunk, begin, end) for each in
/// parallel. The split depends only on n and chunks, never on scheduling, so per-chunk results
/// (e.g. private accumulators) are reproducible.
template <typename F>
void parallel_chunks(std::int64_t n, int chunks, F&& f) {
  if (n <= 0 || chunks <= 0) return;
  tbb::task_group_context ctx(tbb::task_group_context::isolated);
  tbb::parallel_for(
      0, chunks,
      [&](int c) {
        const std::int64_t b = n * c / chunks, e = n * (c + 1) / chunks;
        f(c, b, e);
      },
      ctx);
}

/// Worker threads available to this call (oneTBB's arena concurrency).
inline int thread_count() { return tbb::this_task_arena::max_concurrency(); }

/// Most calls of one parallel_chunks(n, chunks, f) that can run at the same time.
inline int max_concurrent_tasks(int chunks) {
  return std::max(1, std::min(chunks, thread_count()));
}
#endif

namespace detail {

/// Calls each(k) once for every k in [0, count): first through run_loop(g), a parallel loop
/// calling g(k) for all k, or, when it stops early, for some; then here, on this thread, for
/// those it did not reach. A loop stops early where oneTBB cannot allocate a task (it cancels the
/// tasks not started, waits for the running ones and rethrows std::bad_alloc), or where a
/// run_loop not isolated from the caller's task group (parallel_for and parallel_chunks are)
/// sees it cancelled (then it returns normally): the flags are read either way.
/// An exception of each(k) itself reaches the caller after the loop and the rest; that k is not
/// run again.
/// One byte per k records which ran (without memory for them, every k runs here).
template <typename Each, typename RunLoop>
void each_once(std::int64_t count, const Each& each, const RunLoop& run_loop) {
  if (count <= 0) return;
  std::vector<unsigned char> done;
  std::exception_ptr body_error;
  std::atomic<bool> body_failed{false};
  try {
    done.assign(static_cast<std::size_t>(count), 0);
    run_loop([&](std::int64_t k) {
      try {
        each(k);
      } catch (...) {
        if (!body_failed.exchange(true)) body_error = std::current_exception();
      }
      done[static_cast<std::size_t>(k)] = 1;  // (one writer per element; read after the join)
    });
  } catch (...) {  // the loop's own failure, or no memory for the flags (done is empty)
  }
  // (the rest first, then a body's exception: every element still runs once; an exception here
  // is kept like one in the loop, so the remaining elements still run and the first error is the
  // one reported: it escaped at once before, leaving the rest unrun; found by a review)
  for (std::int64_t k = 0; k < count; ++k) {
    if (!done.empty() && done[static_cast<std::size_t>(k)]) continue;
    try {
      each(k);
    } catch (...) {
      if (!body_error) body_error = std::current_exception();
    }
  }
  if (body_error) std::rethrow_exception(body_error);
}

}  // namespace detail

/// Runs f(chunk, begin, end) for every chunk of `run_chunks(n, chunks, g)`'s split exactly once,
/// also when that loop stops before it ran them all (detail::each_once). The run_chunks
/// argument is for tests.
template <typename F, typename RunChunks>
void run_every_chunk(std::int64_t n, int chunks, F&& f, RunChunks&& run_chunks) {
  if (n <= 0 || chunks <= 0) return;
  detail::each_once(
      chunks,
      [&](std::int64_t k) {
        const int c = static_cast<int>(k);
        f(c, n * c / chunks, n * (c + 1) / chunks);
      },
      [&](const auto& g) {
        run_chunks(n, chunks, [&](int c, std::int64_t, std::int64_t) { g(c); });
      });
}

/// parallel_chunks for the steps that change a map in place and must not stop half done: every
/// chunk runs, on this thread where the parallel loop could not start it (run_every_chunk).
template <typename F>
void parallel_chunks_all(std::int64_t n, int chunks, F&& f) {
  run_every_chunk(n, chunks, f,
                  [](std::int64_t n2, int c2, const auto& g) { parallel_chunks(n2, c2, g); });
}

/// Runs f(i) for every i in [0, n) exactly once, also when `run_loop(n, g)` (a loop calling
/// g(i)) stops before it called g for all (detail::each_once). The run_loop argument is for
/// tests.
template <typename F, typename RunLoop>
void run_every_element(std::int64_t n, F&& f, RunLoop&& run_loop) {
  detail::each_once(n, f, [&](const auto& g) { run_loop(n, g); });
}

/// parallel_for for the loops that change a volume in place and must not stop half done: every
/// f(i) runs once, on this thread where the parallel loop could not start its task
/// (run_every_element). The same scheduling as parallel_for.
template <typename F>
void parallel_for_all(std::int64_t n, F&& f, std::int64_t grain = 1024) {
  run_every_element(n, f, [grain](std::int64_t n2, const auto& g) { parallel_for(n2, g, grain); });
}

}  // namespace cpu
}  // namespace pilekit
