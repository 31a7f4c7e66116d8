#pragma once
// CPU backend of the heightmap operations. Arguments are validated by api/src before these run.

#include <vector>

#include "kernels/heightmap.hpp"
#include "pilekit/heightmap.hpp"

namespace pilekit {
namespace cpu {

/// Accumulates every frame (frames[i] with params[i]) and writes the outputs.
void heightmap_from_depth(const std::vector<DepthFrame>& frames,
                          const std::vector<kernels::HeightmapParams>& params,
                          const HeightmapOutput& out);
void heightmap_from_points(PointsView<const float> points, ArrayView<const std::uint8_t> mask,
                           const kernels::HeightmapParams& params, const HeightmapOutput& out);
kernels::DifferenceSums heightmap_difference(ImageView<const float> before,
                                             ImageView<const float> after,
                                             ImageView<const std::uint8_t> ex_before,
                                             ImageView<const std::uint8_t> ex_after,
                                             float threshold, ImageView<std::uint8_t> changed_mask);

}  // namespace cpu
}  // namespace pilekit
