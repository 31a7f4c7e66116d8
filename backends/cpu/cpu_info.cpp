#include "backends/cpu/cpu_info.hpp"

#include <hwy/highway.h>
#include <hwy/targets.h>

namespace pilekit {
namespace cpu {

std::string simd_target_name() {
  // Highway numbers targets so that the lowest set bit is the best one.
  const std::int64_t usable = hwy::SupportedTargets() & HWY_TARGETS;
  const std::int64_t best = usable & -usable;
  return best ? hwy::TargetName(best) : "scalar";
}

std::int64_t compiled_simd_targets() { return HWY_TARGETS; }

}  // namespace cpu
}  // namespace pilekit
