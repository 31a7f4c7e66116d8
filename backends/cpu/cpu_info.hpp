#pragma once
#include <cstdint>
#include <string>

namespace pilekit {
namespace cpu {
/// Name of the best Highway target compiled in and supported by this CPU (e.g. "AVX2").
std::string simd_target_name();
/// The Highway targets pilekit's kernels were compiled for (HWY_TARGETS bits; the build may
/// leave some out, see PILEKIT_SIMD_FEW_TARGETS). Forcing a target outside this set through
/// hwy::SetSupportedTargetsForTest would dispatch to a missing entry.
std::int64_t compiled_simd_targets();
}  // namespace cpu
}  // namespace pilekit
