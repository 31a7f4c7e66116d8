// Dense TSDF volume on CUDA vs the same volume on the CPU: same kernels/ functions, no FMA on
// either side, so integration, clearing and ray casting agree bit for bit. Skips without a GPU.
#include <gtest/gtest.h>

#include <cmath>
#include <thread>
#include <vector>

#include "pilekit/pilekit.hpp"
#include "support/data.hpp"

namespace pilekit {
namespace {

// A dense 0.61 x 0.61 x 0.32 m box at 4 mm around the synthetic scenes' objects (on the CPU).
TsdfConfig scene_box() {
  TsdfConfig c;
  c.storage = TsdfStorage::kDense;
  c.voxel_size = 0.004;
  c.truncation = 0.02;
  c.origin = Eigen::Vector3d(-0.3, -0.3, -0.05);
  c.dims = {152, 152, 80};
  return c;
}

TEST(TsdfCuda, DenseMatchesCpuBitForBit) {
  if (cuda_device_count() == 0) GTEST_SKIP() << "no CUDA device";
  const auto scene = testdata::make_synthetic_scene(7, 240, 320);
  TsdfConfig c = scene_box();
  c.with_labels = true;
  c.num_labels = 2;
  TsdfVolume cpu_vol(c);
  c.device = Device::cuda(0);
  TsdfVolume gpu_vol(c);
  std::vector<std::uint16_t> labels(scene.mask.begin(), scene.mask.end());
  auto depth_d = DeviceBuffer<std::uint16_t>::from_host(scene.depth_mm, c.device);
  auto labels_d = DeviceBuffer<std::uint16_t>::from_host(labels, c.device);
  TsdfFrame fc;
  fc.depth = DepthImage(scene.depth_u16(), 0.001);
  fc.labels = image_view<const std::uint16_t>(labels.data(), scene.rows, scene.cols);
  fc.intrinsics = scene.K;
  fc.T_W_C = scene.T_W_C;
  TsdfFrame fg = fc;
  fg.depth =
      DepthImage(ImageView<const std::uint16_t>(depth_d.image(scene.rows, scene.cols)), 0.001);
  fg.labels = ImageView<const std::uint16_t>(labels_d.image(scene.rows, scene.cols));
  cpu_vol.integrate(fc);
  gpu_vol.integrate(fg);
  cpu_vol.clear_box(Eigen::Vector3d(-0.3, -0.3, -0.05), Eigen::Vector3d(-0.1, 0.3, 0.3));
  gpu_vol.clear_box(Eigen::Vector3d(-0.3, -0.3, -0.05), Eigen::Vector3d(-0.1, 0.3, 0.3));
  const TsdfMesh a = cpu_vol.extract_mesh(), b = gpu_vol.extract_mesh();
  ASSERT_GT(a.triangle_count(), 1000u);
  EXPECT_EQ(a.vertices, b.vertices);
  EXPECT_EQ(a.triangles, b.triangles);
  EXPECT_EQ(a.labels, b.labels);
  const TsdfRendering ra = cpu_vol.raycast(scene.K, scene.T_W_C, 240, 320, 0.1, 2.0);
  const TsdfRendering rb = gpu_vol.raycast(scene.K, scene.T_W_C, 240, 320, 0.1, 2.0);
  EXPECT_EQ(ra.depth, rb.depth);
  EXPECT_EQ(ra.normals, rb.normals);
  EXPECT_EQ(ra.labels, rb.labels);
  gpu_vol.deintegrate(fg);
  cpu_vol.deintegrate(fc);
  EXPECT_EQ(cpu_vol.extract_mesh().vertices, gpu_vol.extract_mesh().vertices);
}

// The const reads of a CUDA volume go through one host copy, downloaded once per change under a
// lock: concurrent reads agree with a sequential one (each read rebuilt the copy unlocked before,
// freeing the memory another read was using), and a read after an update sees the update.
TEST(TsdfCuda, ConcurrentReadsShareOneHostCopy) {
  if (cuda_device_count() == 0) GTEST_SKIP() << "no CUDA device";
  const auto scene = testdata::make_synthetic_scene(8, 240, 320);
  TsdfConfig c = scene_box();
  c.device = Device::cuda(0);
  TsdfVolume vol(c);
  auto depth_d = DeviceBuffer<std::uint16_t>::from_host(scene.depth_mm, c.device);
  TsdfFrame f;
  f.depth =
      DepthImage(ImageView<const std::uint16_t>(depth_d.image(scene.rows, scene.cols)), 0.001);
  f.intrinsics = scene.K;
  f.T_W_C = scene.T_W_C;
  vol.integrate(f);
  const TsdfMesh want = vol.extract_mesh();
  ASSERT_GT(want.triangle_count(), 1000u);
  vol.deintegrate(f);  // the copy is stale again: the threads race to download it
  vol.integrate(f);
  std::vector<std::thread> threads;
  std::vector<int> same(4, 0);
  for (int t = 0; t < 4; ++t)
    threads.emplace_back([&, t] {
      int ok = 1;
      for (int k = 0; k < 3; ++k) ok &= vol.extract_mesh().vertices == want.vertices ? 1 : 0;
      TsdfVoxelValue v;
      ok &= vol.voxel(Eigen::Vector3i(76, 76, 20), &v) ? 1 : 0;
      same[t] = ok;
    });
  for (auto& th : threads) th.join();
  EXPECT_EQ(same, std::vector<int>(4, 1));
  vol.clear_box(Eigen::Vector3d(-1, -1, -1), Eigen::Vector3d(1, 1, 1));
  EXPECT_EQ(vol.extract_mesh().triangle_count(), 0u);  // the copy followed the device
}

TEST(TsdfCuda, SparseIsRefused) {
  if (cuda_device_count() == 0) GTEST_SKIP() << "no CUDA device";
  TsdfConfig c;
  c.device = Device::cuda(0);
  try {
    TsdfVolume v(c);
    FAIL() << "a block-sparse CUDA volume was accepted";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kUnsupported);
  }
}

}  // namespace
}  // namespace pilekit
