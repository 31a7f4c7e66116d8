// CUDA backend vs CPU backend, bit for bit (both run the same kernels/ math). Skips cleanly
// without a GPU (any cudaGetDeviceCount error counts as none).

#include <gtest/gtest.h>

#include <algorithm>
#include <cstring>

#include "api/src/heightmap_cuda_emulated.hpp"
#include "reference/heightmap_reference.hpp"
#include "support/data.hpp"
#include "support/expect_error.hpp"

using namespace pilekit;

namespace {

#define SKIP_WITHOUT_GPU()                                                          \
  if (!Device::cuda(0).is_available())                                              \
  GTEST_SKIP() << "no CUDA device ("                                                \
               << (built_with_cuda() ? "the CUDA runtime reports none or no driver" \
                                     : "pilekit built without CUDA")                \
               << "): CUDA heightmap tests skipped"

struct GpuOut {
  DeviceBuffer<float> height;
  DeviceBuffer<std::uint8_t> mask, observed;
  GpuOut(int rows, int cols)
      : height(rows * cols, Device::cuda(0)),
        mask(rows * cols, Device::cuda(0)),
        observed(rows * cols, Device::cuda(0)) {}
  HeightmapOutput view(int rows, int cols) {
    return {height.image(rows, cols), mask.image(rows, cols), observed.image(rows, cols)};
  }
  void expect_equal(const Heightmap& cpu, const char* what) const {
    const auto h = height.to_host();
    const auto m = mask.to_host();
    const auto o = observed.to_host();
    ASSERT_EQ(h.size(), cpu.height.size());
    EXPECT_EQ(std::memcmp(h.data(), cpu.height.data(), h.size() * sizeof(float)), 0)
        << what << ": height differs";
    EXPECT_EQ(m, cpu.mask) << what << ": mask differs";
    EXPECT_EQ(o, cpu.observed) << what << ": observed differs";
  }
};

}  // namespace

TEST(HeightmapCuda, SupportsReportsTheCudaBackend) {
  EXPECT_EQ(supports(Op::kHeightmapFromDepth, Device::cuda(0)), built_with_cuda());
  EXPECT_EQ(supports(Op::kHeightmapFromPoints, Device::cuda(0)), built_with_cuda());
  EXPECT_EQ(supports(Op::kHeightmapDifference, Device::cuda(0)), built_with_cuda());
  EXPECT_FALSE(supports(Op::kHeightmapFillHoles, Device::cuda(0)));
}

TEST(HeightmapCuda, DepthU16WithMaskMatchesCpuBitExact) {
  SKIP_WITHOUT_GPU();
  const auto s = testdata::make_synthetic_scene(21);
  const Device gpu = Device::cuda(0);
  auto depth = DeviceBuffer<std::uint16_t>::from_host(s.depth_mm, gpu);
  auto mask = DeviceBuffer<std::uint8_t>::from_host(s.mask, gpu);
  for (auto spec : {HeightmapSpec::safepicking(0, 0), HeightmapSpec::reorientbot(0.03, 0.01)}) {
    GpuOut out(spec.rows, spec.cols);
    heightmap_from_depth({DepthFrame{DepthImage(depth.image(s.rows, s.cols)),
                                     mask.image(s.rows, s.cols), s.K, s.T_W_C}},
                         spec, out.view(spec.rows, spec.cols));
    out.expect_equal(
        make_heightmap({DepthFrame{DepthImage(s.depth_u16()), s.mask_view(), s.K, s.T_W_C}}, spec),
        "u16");
  }
}

TEST(HeightmapCuda, F32MultiViewAndPointsMatchCpuBitExact) {
  SKIP_WITHOUT_GPU();
  const Device gpu = Device::cuda(0);
  const auto a = testdata::make_synthetic_scene(22, 331, 637);
  const auto b = testdata::make_synthetic_scene(22, 331, 637, Eigen::Vector3d(-0.2, 0.1, 0.6));
  auto da = DeviceBuffer<float>::from_host(a.depth_m, gpu);
  auto db = DeviceBuffer<float>::from_host(b.depth_m, gpu);
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  GpuOut out(spec.rows, spec.cols);
  heightmap_from_depth({DepthFrame{DepthImage(da.image(a.rows, a.cols)), {}, a.K, a.T_W_C},
                        DepthFrame{DepthImage(db.image(b.rows, b.cols)), {}, b.K, b.T_W_C}},
                       spec, out.view(spec.rows, spec.cols));
  out.expect_equal(make_heightmap({DepthFrame{DepthImage(a.depth_f32()), {}, a.K, a.T_W_C},
                                   DepthFrame{DepthImage(b.depth_f32()), {}, b.K, b.T_W_C}},
                                  spec),
                   "f32 two views");
  const std::vector<float> xyz =
      reference::backproject(DepthFrame{DepthImage(a.depth_f32()), {}, a.K, a.T_W_C});
  const std::int64_t n = static_cast<std::int64_t>(xyz.size() / 3);
  auto dxyz = DeviceBuffer<float>::from_host(xyz, gpu);
  GpuOut pout(spec.rows, spec.cols);
  heightmap_from_points(dxyz.points(n), {}, spec, pout.view(spec.rows, spec.cols));
  pout.expect_equal(make_heightmap(points_view<const float>(xyz.data(), n), {}, spec), "points");
}

TEST(HeightmapCuda, SevenScenesFrameMatchesCpuBitExact) {
  SKIP_WITHOUT_GPU();
  const std::string dir = testdata::sevenscenes_dir();
  if (dir.empty())
    GTEST_SKIP() << "7-Scenes frames not found under PILEKIT_DATA=" << testdata::data_dir();
  const auto frames = testdata::load_rgbd_folder(dir, 4);
  const CameraIntrinsics K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
  const HeightmapSpec spec = testdata::kitchen_spec(frames);
  std::vector<DeviceBuffer<std::uint16_t>> bufs;
  std::vector<DepthFrame> gpu_frames, cpu_frames;
  for (const auto& f : frames)
    bufs.push_back(DeviceBuffer<std::uint16_t>::from_host(f.depth, Device::cuda(0)));
  for (std::size_t i = 0; i < frames.size(); ++i) {
    gpu_frames.push_back(DepthFrame{
        DepthImage(bufs[i].image(frames[i].rows, frames[i].cols)), {}, K, frames[i].T_W_C});
    cpu_frames.push_back(DepthFrame{DepthImage(frames[i].view()), {}, K, frames[i].T_W_C});
  }
  GpuOut out(spec.rows, spec.cols);
  heightmap_from_depth(gpu_frames, spec, out.view(spec.rows, spec.cols));
  out.expect_equal(make_heightmap(cpu_frames, spec), "7-Scenes 4 frames");
}

TEST(HeightmapCuda, HoleFillingAndDifferenceMatchCpu) {
  SKIP_WITHOUT_GPU();
  const Device gpu = Device::cuda(0);
  const auto s = testdata::make_synthetic_scene(23);
  auto depth = DeviceBuffer<std::uint16_t>::from_host(s.depth_mm, gpu);
  HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  spec.fill_holes = true;
  GpuOut out(spec.rows, spec.cols);
  heightmap_from_depth({DepthFrame{DepthImage(depth.image(s.rows, s.cols)), {}, s.K, s.T_W_C}},
                       spec, {out.height.image(128, 128), {}, {}});
  const Heightmap cpu =
      make_heightmap({DepthFrame{DepthImage(s.depth_u16()), {}, s.K, s.T_W_C}}, spec);
  EXPECT_EQ(out.height.to_host(), cpu.height);
  std::vector<float> after = cpu.height;
  for (std::size_t i = 0; i < after.size(); i += 11) after[i] += 0.03f;
  auto b = DeviceBuffer<float>::from_host(cpu.height, gpu);
  auto a = DeviceBuffer<float>::from_host(after, gpu);
  DeviceBuffer<std::uint8_t> changed(128 * 128, gpu);
  const auto dg = heightmap_difference(b.image(128, 128), a.image(128, 128), {}, {}, 0.004, 0.01,
                                       changed.image(128, 128));
  std::vector<std::uint8_t> changed_cpu(128 * 128);
  const auto dc = heightmap_difference(image_view<const float>(cpu.height.data(), 128, 128),
                                       image_view<const float>(after.data(), 128, 128), {}, {},
                                       0.004, 0.01, image_view(changed_cpu.data(), 128, 128));
  EXPECT_EQ(dg.changed_cells, dc.changed_cells);
  EXPECT_EQ(dg.volume_litres, dc.volume_litres);
  EXPECT_EQ(changed.to_host(), changed_cpu);
}

// The CUDA backend's phases run on the host (detail::HeightmapCudaEmulation, ascending and
// descending element order): the same heightmaps and differences as the CPU backend, bit for
// bit, for u16 depth with a mask, two float views, points, hole filling and a difference.
// Before, this code was device lambdas that nothing on a machine without a GPU could run.
TEST(HeightmapCuda, KernelsEmulatedOnTheHostMatchTheCpu) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  const auto s = testdata::make_synthetic_scene(21);
  const auto a = testdata::make_synthetic_scene(22, 331, 637);
  const auto b = testdata::make_synthetic_scene(22, 331, 637, Eigen::Vector3d(-0.2, 0.1, 0.6));
  const std::vector<float> xyz =
      reference::backproject(DepthFrame{DepthImage(a.depth_f32()), {}, a.K, a.T_W_C});
  const std::int64_t n = static_cast<std::int64_t>(xyz.size() / 3);
  std::vector<std::uint8_t> point_mask(static_cast<std::size_t>(n));
  for (std::int64_t i = 0; i < n; ++i) point_mask[i] = i % 3 == 0;
  HeightmapSpec holes = HeightmapSpec::safepicking(0, 0);
  holes.fill_holes = true;
  const auto all = [&] {
    std::vector<Heightmap> out;
    for (auto spec : {HeightmapSpec::safepicking(0, 0), HeightmapSpec::reorientbot(0.03, 0.01)})
      out.push_back(make_heightmap(
          {DepthFrame{DepthImage(s.depth_u16()), s.mask_view(), s.K, s.T_W_C}}, spec));
    out.push_back(make_heightmap({DepthFrame{DepthImage(a.depth_f32()), {}, a.K, a.T_W_C},
                                  DepthFrame{DepthImage(b.depth_f32()), {}, b.K, b.T_W_C}},
                                 HeightmapSpec::safepicking(0, 0)));
    out.push_back(make_heightmap(points_view<const float>(xyz.data(), n),
                                 array_view<const std::uint8_t>(point_mask.data(), n),
                                 HeightmapSpec::safepicking(0, 0)));
    out.push_back(make_heightmap({DepthFrame{DepthImage(s.depth_u16()), {}, s.K, s.T_W_C}}, holes));
    return out;
  };
  const std::vector<Heightmap> want = all();
  std::vector<float> after = want[0].height;
  for (std::size_t i = 0; i < after.size(); i += 11) after[i] += 0.03f;
  const auto diff = [&](std::vector<std::uint8_t>& changed) {
    return heightmap_difference(image_view<const float>(want[0].height.data(), 128, 128),
                                image_view<const float>(after.data(), 128, 128),
                                image_view<const std::uint8_t>(want[1].mask.data(), 128, 128), {},
                                0.004, 0.01, image_view(changed.data(), 128, 128));
  };
  std::vector<std::uint8_t> changed_cpu(128 * 128);
  const HeightmapDifference dc = diff(changed_cpu);
  ASSERT_GT(dc.changed_cells, 100);
  for (const bool reverse : {false, true}) {
    const detail::HeightmapCudaEmulation emulate(reverse);
    const std::vector<Heightmap> got = all();
    ASSERT_EQ(got.size(), want.size());
    for (std::size_t k = 0; k < got.size(); ++k) {
      ASSERT_EQ(got[k].height.size(), want[k].height.size());
      EXPECT_EQ(std::memcmp(got[k].height.data(), want[k].height.data(),
                            got[k].height.size() * sizeof(float)),
                0)
          << "case " << k << (reverse ? ", descending" : "");
      EXPECT_EQ(got[k].mask, want[k].mask) << "case " << k;
      EXPECT_EQ(got[k].observed, want[k].observed) << "case " << k;
    }
    std::vector<std::uint8_t> changed(128 * 128);
    const HeightmapDifference dg = diff(changed);
    EXPECT_EQ(dg.changed_cells, dc.changed_cells);
    EXPECT_EQ(dg.compared_cells, dc.compared_cells);
    EXPECT_EQ(dg.volume_litres, dc.volume_litres);
    EXPECT_EQ(changed, changed_cpu);
  }
  // (the masked cells of case 0 and the observed cells of every case are what the test sees)
  EXPECT_GT(std::count(want[0].mask.begin(), want[0].mask.end(), 1), 50);
}

// Views labelled cuda:0 over host memory are refused before a kernel touches them, for the view
// the device is read from too (out.height, and heightmap_difference's before: only the other
// views were checked, and the kernel's fault lost the CUDA context; found by a review). Needs a
// GPU: not run on the machines without one.
TEST(HeightmapCuda, HostMemoryLabelledCudaIsRefused) {
  SKIP_WITHOUT_GPU();
  const Device gpu = Device::cuda(0);
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  std::vector<float> host(128 * 128, 0.0f), pts = {0, 0, 0.1f};
  auto dpts = DeviceBuffer<float>::from_host(pts, gpu);
  const ImageView<float> fake(host.data(), {128, 128}, {128, 1}, gpu);
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        heightmap_from_points(PointsView<const float>(dpts.data(), {1, 3}, {3, 1}, gpu), {}, spec,
                              {fake, {}, {}});
      },
      ErrorCode::kDeviceMismatch, "out.height"));
  auto a = DeviceBuffer<float>::from_host(host, gpu);
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        heightmap_difference(ImageView<const float>(host.data(), {128, 128}, {128, 1}, gpu),
                             a.image(128, 128), {}, {}, 0.004, 0.01);
      },
      ErrorCode::kDeviceMismatch, "before"));
}
