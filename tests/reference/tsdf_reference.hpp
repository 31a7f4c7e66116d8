#pragma once
// Plain scalar reference of TSDF integration, written from the formulas in pilekit/tsdf.hpp in
// double precision over a dense std::vector grid. The set of updated blocks is the library's
// documented rule (kernels::tsdf_pixel_blocks), evaluated here pixel by pixel.
#include <cstdint>
#include <vector>

#include "pilekit/pilekit.hpp"

namespace pilekit {
namespace reference {

/// Dense reference grid of nx x ny x nz voxels at `origin` (z fastest).
struct TsdfRefGrid {
  int nx = 0, ny = 0, nz = 0;
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  double voxel = 0.01, trunc = 0.04, max_weight = 255;
  bool along_ray = true;
  std::vector<double> tsdf, weight;
  std::size_t index(int x, int y, int z) const {
    return (static_cast<std::size_t>(x) * ny + y) * nz + z;
  }
};

/// Integrates a uint16 depth frame (millimetres) into the reference grid: the voxels of the
/// blocks the band rule marks from the pixels whose u and v are multiples of block_stride.
/// Returns how many blocks it marked (inside the grid or not).
std::size_t tsdf_integrate_reference(TsdfRefGrid& g, const std::vector<std::uint16_t>& depth_mm,
                                     int rows, int cols, const CameraIntrinsics& K,
                                     const Transform& T_W_C, double depth_scale = 0.001,
                                     int block_stride = 1);

}  // namespace reference
}  // namespace pilekit
