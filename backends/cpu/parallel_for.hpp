#pragma once
// The CPU backend's loops: oneTBB over blocked ranges. One definition, used by every CPU kernel.

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <cstdint>

namespace pilekit {
namespace cpu {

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

}  // namespace cpu
}  // namespace pilekit
