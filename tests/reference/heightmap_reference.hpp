#pragma once
// Plain scalar references for the heightmap operations, written from the documented formulas
// (pilekit/heightmap.hpp) without using kernels/: the way the original Python built heightmaps
// (back-project every pixel, sort by height, scatter so the highest point wins).

#include <vector>

#include "pilekit/pilekit.hpp"

namespace pilekit {
namespace reference {

/// Heightmap of host depth frames by sort-and-scatter. Bit-exact with the library by contract.
Heightmap heightmap_sort_scatter(const std::vector<DepthFrame>& frames, const HeightmapSpec& spec);
/// Same for world-frame points (n x 3) with an optional per-point mask.
Heightmap heightmap_points_sort_scatter(const std::vector<float>& xyz,
                                        const std::vector<std::uint8_t>& mask,
                                        const HeightmapSpec& spec);
/// Back-projected world points (x, y, z per valid pixel) of one frame, in float as documented.
std::vector<float> backproject(const DepthFrame& frame);
/// Hole filling by Gauss-Seidel iteration of the 5-point Laplace equation until the update is
/// below `tol` (an independent check of the sparse direct solve).
void fill_holes_gauss_seidel(std::vector<float>& height, const std::vector<std::uint8_t>& observed,
                             int rows, int cols, double tol = 1e-9);
/// The safety metric by a direct loop.
HeightmapDifference difference(const std::vector<float>& before, const std::vector<float>& after,
                               const std::vector<std::uint8_t>& exclude, double cell,
                               double threshold);

}  // namespace reference
}  // namespace pilekit
