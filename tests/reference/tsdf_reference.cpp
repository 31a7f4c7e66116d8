#include "reference/tsdf_reference.hpp"

#include <cmath>
#include <set>
#include <tuple>

#include "kernels/tsdf.hpp"

namespace pilekit {
namespace reference {

std::size_t tsdf_integrate_reference(TsdfRefGrid& g, const std::vector<std::uint16_t>& depth_mm,
                                     int rows, int cols, const CameraIntrinsics& K,
                                     const Transform& T_W_C, double depth_scale, int block_stride) {
  // the blocks to update: the library's documented band rule
  kernels::TsdfFrameParams p{};
  p.fx = static_cast<float>(K.fx);
  p.fy = static_cast<float>(K.fy);
  p.cx = static_cast<float>(K.cx);
  p.cy = static_cast<float>(K.cy);
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) p.r_wc[3 * i + j] = static_cast<float>(T_W_C.linear()(i, j));
    // the band rule works in the volume's own frame (camera minus origin, in double)
    p.t_wc[i] = static_cast<float>(T_W_C.translation()[i] - g.origin[i]);
    p.origin[i] = 0.0f;
  }
  p.voxel_size = static_cast<float>(g.voxel);
  p.inv_block = static_cast<float>(1.0 / (8.0 * g.voxel));
  p.truncation = static_cast<float>(g.trunc);
  std::set<std::tuple<int, int, int>> blocks;
  for (int v = 0; v < rows; v += block_stride)
    for (int u = 0; u < cols; u += block_stride) {
      const std::uint16_t raw = depth_mm[static_cast<std::size_t>(v) * cols + u];
      if (raw == 0 || raw == 65535) continue;
      const float d = static_cast<float>(raw) * static_cast<float>(depth_scale);
      kernels::tsdf_pixel_blocks(p, u, v, d, [&](int bx, int by, int bz) {
        blocks.insert({bx, by, bz});
      });
    }
  const Transform T_C_W = T_W_C.inverse();
  for (const auto& b : blocks) {
    for (int l = 0; l < 512; ++l) {
      const int x = std::get<0>(b) * 8 + (l >> 6), y = std::get<1>(b) * 8 + ((l >> 3) & 7),
                z = std::get<2>(b) * 8 + (l & 7);
      if (x < 0 || y < 0 || z < 0 || x >= g.nx || y >= g.ny || z >= g.nz) continue;
      const Eigen::Vector3d pw =
          g.origin + (Eigen::Vector3d(x, y, z).array() + 0.5).matrix() * g.voxel;
      const Eigen::Vector3d pc = T_C_W * pw;
      if (!(pc.z() > 1e-4)) continue;
      const double uu = std::floor(K.fx * pc.x() / pc.z() + K.cx + 0.5);
      const double vv = std::floor(K.fy * pc.y() / pc.z() + K.cy + 0.5);
      if (uu < 0 || vv < 0 || uu >= cols || vv >= rows) continue;
      const std::uint16_t raw =
          depth_mm[static_cast<std::size_t>(vv) * cols + static_cast<std::size_t>(uu)];
      if (raw == 0 || raw == 65535) continue;
      const double d = raw * depth_scale;
      double sdf = d - pc.z();
      if (g.along_ray) sdf *= pc.norm() / pc.z();
      if (sdf < -g.trunc) continue;
      const double t = std::min(1.0, sdf / g.trunc);
      const std::size_t i = g.index(x, y, z);
      const double w = g.weight[i];
      g.tsdf[i] = (g.tsdf[i] * w + t) / (w + 1);
      g.weight[i] = std::min(w + 1, g.max_weight);
    }
  }
  return blocks.size();
}

}  // namespace reference
}  // namespace pilekit
