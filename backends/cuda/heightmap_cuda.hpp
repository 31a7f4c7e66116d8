#pragma once
// CUDA backend of the heightmap operations (plain C++ interface; views hold device pointers).

#include <vector>

#include "backends/cuda/cuda_run.hpp"
#include "kernels/heightmap.hpp"
#include "pilekit/heightmap.hpp"

namespace pilekit {
namespace cuda {

void heightmap_from_depth(const std::vector<DepthFrame>& frames,
                          const std::vector<kernels::HeightmapParams>& params,
                          const HeightmapOutput& out, const CudaRun& run = {});
void heightmap_from_points(PointsView<const float> points, ArrayView<const std::uint8_t> mask,
                           const kernels::HeightmapParams& params, const HeightmapOutput& out,
                           const CudaRun& run = {});
kernels::DifferenceSums heightmap_difference(ImageView<const float> before,
                                             ImageView<const float> after,
                                             ImageView<const std::uint8_t> ex_before,
                                             ImageView<const std::uint8_t> ex_after,
                                             float threshold, ImageView<std::uint8_t> changed_mask,
                                             const CudaRun& run = {});

}  // namespace cuda
}  // namespace pilekit
