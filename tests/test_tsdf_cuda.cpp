// Dense TSDF volume on CUDA vs the same volume on the CPU: same kernels/ functions, no FMA on
// either side, so integration, clearing and ray casting agree bit for bit. Skips without a GPU.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <thread>
#include <vector>

#include "api/src/tsdf_cuda_emulated.hpp"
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

// Every voxel (tsdf, weight, colour, label) of two dense volumes of scene_box()'s dims, bit for
// bit; returns the number of observed voxels (weight > 0), or -1 at the first difference.
std::int64_t same_voxels(const TsdfVolume& a, const TsdfVolume& b) {
  const TsdfConfig& c = a.config();
  std::int64_t observed = 0;
  for (int x = 0; x < c.dims[0]; ++x)
    for (int y = 0; y < c.dims[1]; ++y)
      for (int z = 0; z < c.dims[2]; ++z) {
        TsdfVoxelValue va, vb;
        const Eigen::Vector3i k(x, y, z);
        if (a.voxel(k, &va) != b.voxel(k, &vb)) return -1;
        if (std::memcmp(&va.tsdf, &vb.tsdf, 4) != 0 || va.weight != vb.weight || va.r != vb.r ||
            va.g != vb.g || va.b != vb.b || va.label != vb.label || va.confidence != vb.confidence)
          return -1;
        observed += va.weight > 0;
      }
  return observed;
}

// The CUDA backend's phases (block marking, voxel update, clear_box, ray casting) run on the
// host: the same voxels, meshes and renderings as the CPU backend, bit for bit, in ascending and
// descending element order (u16 and float depth, colour, labels, de-integration). Before, the
// TSDF CUDA code was device lambdas that nothing on a machine without a GPU could run.
TEST(TsdfCuda, KernelsEmulatedOnTheHostMatchTheCpu) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  TsdfConfig c = scene_box();
  c.with_color = true;
  c.with_labels = true;
  c.num_labels = 2;
  const auto s1 = testdata::make_synthetic_scene(7, 240, 320);
  const auto s2 = testdata::make_synthetic_scene(9, 240, 320, Eigen::Vector3d(0.3, 0.1, 0.6));
  std::vector<std::uint8_t> rgb(static_cast<std::size_t>(s1.rows) * s1.cols * 3);
  for (std::size_t i = 0; i < rgb.size(); ++i) rgb[i] = static_cast<std::uint8_t>((i * 37) % 251);
  const std::vector<std::uint16_t> labels(s1.mask.begin(), s1.mask.end());
  TsdfFrame f1;
  f1.depth = DepthImage(s1.depth_u16(), 0.001);
  f1.color =
      TensorView<const std::uint8_t, 3>(rgb.data(), {s1.rows, s1.cols, 3}, {s1.cols * 3, 3, 1});
  f1.labels = image_view<const std::uint16_t>(labels.data(), s1.rows, s1.cols);
  f1.intrinsics = s1.K;
  f1.T_W_C = s1.T_W_C;
  TsdfFrame f2;
  f2.depth = DepthImage(s2.depth_f32());
  f2.intrinsics = s2.K;
  f2.T_W_C = s2.T_W_C;
  for (const bool reverse : {false, true}) {
    TsdfVolume cpu_vol(c);
    TsdfVolume emu = detail::tsdf_volume_cuda_emulated(c, reverse);
    const char* order = reverse ? "descending" : "ascending";
    for (TsdfVolume* v : {&cpu_vol, &emu}) {
      v->integrate(f1);
      v->integrate(f2);
    }
    const std::int64_t observed = same_voxels(cpu_vol, emu);
    EXPECT_GT(observed, 100000) << order;
    const TsdfRendering ra = cpu_vol.raycast(s1.K, s1.T_W_C, 240, 320, 0.1, 2.0),
                        rb = emu.raycast(s1.K, s1.T_W_C, 240, 320, 0.1, 2.0);
    EXPECT_GT(std::count_if(ra.depth.begin(), ra.depth.end(), [](float d) { return d > 0; }), 20000)
        << order;
    EXPECT_EQ(ra.depth, rb.depth) << order;
    EXPECT_EQ(ra.normals, rb.normals) << order;
    EXPECT_EQ(ra.colors, rb.colors) << order;
    EXPECT_EQ(ra.labels, rb.labels) << order;
    const TsdfMesh ma = cpu_vol.extract_mesh(), mb = emu.extract_mesh();
    EXPECT_GT(ma.triangle_count(), 1000u) << order;
    EXPECT_EQ(ma.vertices, mb.vertices) << order;
    EXPECT_EQ(ma.colors, mb.colors) << order;
    EXPECT_EQ(ma.labels, mb.labels) << order;
    for (TsdfVolume* v : {&cpu_vol, &emu}) {
      v->deintegrate(f1);
      v->clear_box(Eigen::Vector3d(-0.3, -0.3, -0.05), Eigen::Vector3d(-0.1, 0.3, 0.3));
    }
    const std::int64_t after = same_voxels(cpu_vol, emu);
    EXPECT_GT(after, 10000) << order;
    EXPECT_LT(after, observed) << order;
  }
}

// The label maximum that validates frame.labels runs the CUDA backend's phase when emulated: a
// label image read through a row stride wider than the image, its largest label in the last
// pixel, is refused the same way as on the CPU, and the volumes stay unchanged; the largest
// allowed label passes.
TEST(TsdfCuda, EmulatedLabelMaximumReadsThroughTheRowStride) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  TsdfConfig c = scene_box();
  c.with_labels = true;
  c.num_labels = 3;
  const auto s = testdata::make_synthetic_scene(7, 120, 160);
  const std::int64_t pitch = s.cols + 7;
  std::vector<std::uint16_t> labels(static_cast<std::size_t>(s.rows * pitch), 9);  // padding
  for (std::int64_t r = 0; r < s.rows; ++r)
    for (std::int64_t u = 0; u < s.cols; ++u)
      labels[static_cast<std::size_t>(r * pitch + u)] =
          s.mask[static_cast<std::size_t>(r * s.cols + u)];
  const std::size_t last = static_cast<std::size_t>((s.rows - 1) * pitch + s.cols - 1);
  TsdfFrame f;
  f.depth = DepthImage(s.depth_u16(), 0.001);
  f.labels = ImageView<const std::uint16_t>(labels.data(), {s.rows, s.cols}, {pitch, 1});
  f.intrinsics = s.K;
  f.T_W_C = s.T_W_C;
  TsdfVolume cpu_vol(c);
  TsdfVolume emu = detail::tsdf_volume_cuda_emulated(c);
  for (TsdfVolume* v : {&cpu_vol, &emu}) {
    labels[last] = 3;  // = num_labels: refused
    try {
      v->integrate(f);
      ADD_FAILURE() << "label 3 accepted";
    } catch (const Error& e) {
      EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
      EXPECT_NE(std::string(e.what()).find("frame.labels holds label 3"), std::string::npos)
          << e.what();
    }
    EXPECT_EQ(v->extract_mesh().triangle_count(), 0u);
    labels[last] = 2;  // the largest allowed (the padding's 9s are never read)
    EXPECT_NO_THROW(v->integrate(f));
  }
  EXPECT_GT(same_voxels(cpu_vol, emu), 10000);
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
