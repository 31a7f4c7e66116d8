#pragma once
#include <string>

namespace pilekit {
namespace cpu {
/// Name of the best Highway target compiled in and supported by this CPU (e.g. "AVX2").
std::string simd_target_name();
}  // namespace cpu
}  // namespace pilekit
