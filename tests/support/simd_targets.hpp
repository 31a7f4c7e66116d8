#pragma once
// The Highway targets a test can force: those this build compiled and this CPU runs. Tests that
// compare SIMD code with Highway's scalar target force each in turn through ForceSimdTarget,
// which puts dispatch back when the scope ends, also when an assertion throws.

#include <hwy/targets.h>

#include <cstdint>
#include <vector>

#include "backends/cpu/cpu_info.hpp"

namespace pilekit {
namespace testdata {

/// Every usable target as a one-bit mask, in bit order (best targets have the lowest bits).
inline std::vector<std::int64_t> usable_simd_targets() {
  const std::int64_t usable = hwy::SupportedTargets() & cpu::compiled_simd_targets();
  std::vector<std::int64_t> out;
  for (int b = 0; b < 63; ++b)
    if (usable & (std::int64_t{1} << b)) out.push_back(std::int64_t{1} << b);
  return out;
}
/// The usable x86 vector targets (AVX-512, AVX2, SSE4), without the scalar one.
inline std::vector<std::int64_t> usable_x86_vector_targets() {
  std::vector<std::int64_t> out;
  for (std::int64_t t : usable_simd_targets())
    if (t == HWY_AVX3 || t == HWY_AVX2 || t == HWY_SSE4) out.push_back(t);
  return out;
}
/// True when Highway's scalar target was compiled (the sanitizer builds compile fewer targets).
inline bool scalar_target_usable() {
  return (hwy::SupportedTargets() & cpu::compiled_simd_targets() & HWY_SCALAR) != 0;
}

/// Forces dynamic dispatch to one target for the scope.
class ForceSimdTarget {
 public:
  explicit ForceSimdTarget(std::int64_t target) { hwy::SetSupportedTargetsForTest(target); }
  ~ForceSimdTarget() { hwy::SetSupportedTargetsForTest(0); }
  ForceSimdTarget(const ForceSimdTarget&) = delete;
  ForceSimdTarget& operator=(const ForceSimdTarget&) = delete;
};

}  // namespace testdata
}  // namespace pilekit
