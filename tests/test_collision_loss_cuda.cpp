// CUDA voxelization vs the CPU backend, bit for bit (same kernels/collision_loss.hpp math, arg-min
// by packed 64-bit atomicMin with the same tie-break). Skips cleanly without a GPU.

#include <gtest/gtest.h>

#include <cstring>
#include <random>

#include "pilekit/buffer.hpp"
#include "pilekit/pose_refinement.hpp"

using namespace pilekit;

TEST(CollisionVoxelizeCuda, MatchesCpuBitForBit) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device ("
                 << (built_with_cuda() ? "the CUDA runtime reports none or no driver"
                                       : "pilekit built without CUDA")
                 << "): CUDA voxelization tests skipped";
  const Device gpu = Device::cuda(0);
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> U(0, 1);
  const int n = 3000, G = 32;
  VoxelGridSpec g;
  g.origin = Eigen::Vector3d(-0.1, -0.1, 0.0);
  g.pitch = 0.0066;
  g.size = G;
  std::vector<float> p, sdf;
  for (int i = 0; i < n; ++i) {
    for (int a = 0; a < 3; ++a)
      p.push_back(float(g.origin[a] + g.pitch * G * (1.2 * U(rng) - 0.1)));
    sdf.push_back(0.02f * (U(rng) - 0.3f));
  }
  for (VoxelizeVariant v : {VoxelizeVariant::kWindowed, VoxelizeVariant::kDense}) {
    CollisionLossOptions o;
    o.variant = v;
    const std::size_t nv = std::size_t(G) * G * G;
    std::vector<float> cg(nv), cs(nv), ci(nv), cgrad(3 * n);
    voxelize_points(points_view(p.data(), n), array_view(sdf.data(), n), g, o,
                    {grid_view(cg.data(), G, G, G), grid_view(cs.data(), G, G, G),
                     grid_view(ci.data(), G, G, G)});
    auto dp = DeviceBuffer<float>::from_host(p, gpu);
    auto ds = DeviceBuffer<float>::from_host(sdf, gpu);
    DeviceBuffer<float> dg(nv, gpu), dsu(nv, gpu), din(nv, gpu), dgrad(3 * n, gpu);
    voxelize_points(points_view<const float>(dp.data(), n, 3, gpu),
                    array_view<const float>(ds.data(), n, gpu), g, o,
                    {grid_view(dg.data(), G, G, G, gpu), grid_view(dsu.data(), G, G, G, gpu),
                     grid_view(din.data(), G, G, G, gpu)},
                    gpu);
    EXPECT_EQ(dg.to_host(), cg);
    EXPECT_EQ(dsu.to_host(), cs);
    EXPECT_EQ(din.to_host(), ci);
    // backward with the outputs themselves as upstream gradients
    voxelize_points_backward(points_view(p.data(), n), array_view(sdf.data(), n), g, o,
                             grid_view<const float>(cg.data(), G, G, G),
                             grid_view<const float>(cs.data(), G, G, G), {},
                             points_view(cgrad.data(), n));
    voxelize_points_backward(points_view<const float>(dp.data(), n, 3, gpu),
                             array_view<const float>(ds.data(), n, gpu), g, o,
                             grid_view<const float>(dg.data(), G, G, G, gpu),
                             grid_view<const float>(dsu.data(), G, G, G, gpu), {},
                             points_view(dgrad.data(), n, 3, gpu), gpu);
    EXPECT_EQ(dgrad.to_host(), cgrad);
  }
}
