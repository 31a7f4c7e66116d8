#pragma once
// The bad-input matrix of issue 8 as a table: each row is one refused call, the ErrorCode it must
// raise and a word its message must contain. After every row the digest of every object involved
// (inputs, outputs, volumes, models) must equal the digest taken before the first row.

#include <gtest/gtest.h>
#include <sys/resource.h>
#include <unistd.h>

#include <cstdint>
#include <cstdio>
#include <functional>
#include <string>
#include <vector>

#include "support/expect_error.hpp"

namespace pilekit {
namespace testdata {

struct BadInputRow {
  std::string what;            ///< the bad input, for the failure message
  ErrorCode code;              ///< the code it must raise
  std::string needle;          ///< a word the message must contain (the argument's name)
  std::function<void()> call;  ///< the refused call
};

/// Runs every row; `state` digests everything the calls could touch. Returns the number of rows
/// run, so callers can check the table is not empty.
inline int expect_bad_input_matrix(const std::vector<BadInputRow>& rows,
                                   const std::function<std::uint64_t()>& state) {
  const std::uint64_t before = state();
  for (const BadInputRow& r : rows) {
    EXPECT_TRUE(ThrowsError(r.call, r.code, r.needle)) << r.what;
    EXPECT_EQ(state(), before) << r.what << ": state changed by a refused call";
  }
  return static_cast<int>(rows.size());
}

#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define PILEKIT_TEST_SANITIZED 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer) || \
    __has_feature(memory_sanitizer)
#define PILEKIT_TEST_SANITIZED 1
#endif
#endif
#ifndef PILEKIT_TEST_SANITIZED
#define PILEKIT_TEST_SANITIZED 0
#endif

/// While alive, caps the process's address space (RLIMIT_AS) at its current size plus
/// `headroom_bytes`, so that a call which tried to allocate an oversized request would get
/// std::bad_alloc (a test failure: not a pilekit::Error) instead of the memory. Death-free: the
/// soft limit is restored on destruction. Inactive under ASan/TSan, whose shadow memory needs
/// the address space; active() says whether the cap is in force.
class AddressSpaceCap {
 public:
  explicit AddressSpaceCap(std::uint64_t headroom_bytes) {
    if (PILEKIT_TEST_SANITIZED || getrlimit(RLIMIT_AS, &old_) != 0) return;
    unsigned long long pages = 0;
    if (std::FILE* f = std::fopen("/proc/self/statm", "r")) {
      if (std::fscanf(f, "%llu", &pages) != 1) pages = 0;
      std::fclose(f);
    }
    if (pages == 0) return;
    const std::uint64_t want =
        pages * static_cast<std::uint64_t>(sysconf(_SC_PAGESIZE)) + headroom_bytes;
    if (old_.rlim_cur != RLIM_INFINITY && old_.rlim_cur <= want) return;
    rlimit capped = old_;
    capped.rlim_cur = want;
    active_ = setrlimit(RLIMIT_AS, &capped) == 0;
  }
  ~AddressSpaceCap() {
    if (active_) setrlimit(RLIMIT_AS, &old_);
  }
  AddressSpaceCap(const AddressSpaceCap&) = delete;
  AddressSpaceCap& operator=(const AddressSpaceCap&) = delete;
  bool active() const { return active_; }

 private:
  rlimit old_{};
  bool active_ = false;
};

/// Runs `scenario` (it returns the checks that failed, "" when all hold) in a fresh process: the
/// "threadsafe" death-test style starts the test binary afresh for the calling test, so
/// address-space caps meet an allocator that earlier tests in this process did not leave holding
/// freed memory. Skips where the cap is unavailable (sanitizer builds).
inline void expect_scenario_in_fresh_process(const std::function<std::string()>& scenario) {
  if (!AddressSpaceCap(std::uint64_t{1} << 30).active())
    GTEST_SKIP() << "address-space cap unavailable (sanitizer build)";
  GTEST_FLAG_SET(death_test_style, "threadsafe");
  EXPECT_EXIT(
      {
        const std::string failed = scenario();
        std::fprintf(stderr, "scenario: %s\n", failed.empty() ? "ok" : failed.c_str());
        std::fflush(stderr);
        std::_Exit(failed.empty() ? 0 : 1);
      },
      ::testing::ExitedWithCode(0), "scenario: ok");
}

}  // namespace testdata
}  // namespace pilekit
