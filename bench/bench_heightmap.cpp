// Heightmap benchmarks. Names follow <Kernel>/<case>/<impl>, impl = pilekit_cpu | pilekit_cuda |
// scalar_sort_scatter (the original Python's algorithm: back-project every pixel, sort by height,
// scatter), so bench/ratio_table.py can compute any ratio from --benchmark_format=json.

#include <benchmark/benchmark.h>

#include <cstdio>

#include "reference/heightmap_reference.hpp"
#include "support/data.hpp"

using namespace pilekit;

namespace {

// Scenario constants: do not change, or results stop being comparable with bench/RESULTS.md.
constexpr unsigned kSceneSeed = 42;  // synthetic tabletop pile, 6 boxes
constexpr int kDepthRows = 480, kDepthCols = 640;
const Eigen::Vector3d kEye(0.05, -0.12, 0.75);  // camera 0.75 m above the table, slightly off-axis

const testdata::SyntheticScene& scene() {
  static const testdata::SyntheticScene s =
      testdata::make_synthetic_scene(kSceneSeed, kDepthRows, kDepthCols, kEye);
  return s;
}
DepthFrame scene_frame() {
  const auto& s = scene();
  return DepthFrame{DepthImage(s.depth_u16()), s.mask_view(), s.K, s.T_W_C};
}
const HeightmapSpec kSpec = HeightmapSpec::safepicking(0.0, 0.0);  // 128 x 128 x 4 mm

void set_counters(benchmark::State& st, std::int64_t pixels) {
  st.SetItemsProcessed(st.iterations() * pixels);
  st.counters["threads"] = cpu_thread_count();
}

void BM_depth_cpu(benchmark::State& st) {
  const std::vector<DepthFrame> frames{scene_frame()};
  Heightmap h = make_heightmap(frames, kSpec);
  for (auto _ : st) {
    heightmap_from_depth(frames, kSpec, h.view());
    benchmark::DoNotOptimize(h.height.data());
  }
  set_counters(st, kDepthRows * kDepthCols);
  st.SetLabel(cpu_simd_target());
}

void BM_depth_scalar(benchmark::State& st) {
  const std::vector<DepthFrame> frames{scene_frame()};
  for (auto _ : st) {
    Heightmap h = reference::heightmap_sort_scatter(frames, kSpec);
    benchmark::DoNotOptimize(h.height.data());
  }
  set_counters(st, kDepthRows * kDepthCols);
}

void BM_depth_cuda(benchmark::State& st) {
  const Device gpu = Device::cuda(0);
  const auto& s = scene();
  auto depth = DeviceBuffer<std::uint16_t>::from_host(s.depth_mm, gpu);
  auto mask = DeviceBuffer<std::uint8_t>::from_host(s.mask, gpu);
  DeviceBuffer<float> height(128 * 128, gpu);
  DeviceBuffer<std::uint8_t> hmask(128 * 128, gpu);
  ImageView<const std::uint16_t> dv = depth.image(kDepthRows, kDepthCols);
  ImageView<const std::uint8_t> mv = mask.image(kDepthRows, kDepthCols);
  const std::vector<DepthFrame> frames{DepthFrame{DepthImage(dv), mv, s.K, s.T_W_C}};
  const HeightmapOutput out{height.image(128, 128), hmask.image(128, 128), {}};
  for (auto _ : st) {
    heightmap_from_depth(frames, kSpec, out);
    synchronize(gpu);
  }
  set_counters(st, kDepthRows * kDepthCols);
}

// Real data: the first 7-Scenes frame into a 2.56 m x 2.56 m map at 1 cm (256 x 256).
struct Kitchen {
  std::vector<testdata::RgbdFrame> frames;
  CameraIntrinsics K;
  HeightmapSpec spec;
};
const Kitchen* kitchen() {
  static const Kitchen* k = []() -> const Kitchen* {
    const std::string dir = testdata::sevenscenes_dir();
    if (dir.empty()) return nullptr;
    auto* kk = new Kitchen;
    kk->frames = testdata::load_rgbd_folder(dir, 8);
    kk->K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
    kk->spec = testdata::kitchen_spec(kk->frames);
    return kk;
  }();
  return k;
}
std::vector<DepthFrame> kitchen_frames(int n) {
  std::vector<DepthFrame> v;
  for (int i = 0; i < n; ++i)
    v.push_back(DepthFrame{
        DepthImage(kitchen()->frames[i].view()), {}, kitchen()->K, kitchen()->frames[i].T_W_C});
  return v;
}

void BM_kitchen(benchmark::State& st, int n_frames, bool scalar) {
  const auto frames = kitchen_frames(n_frames);
  Heightmap h = make_heightmap(frames, kitchen()->spec);
  for (auto _ : st) {
    if (scalar) {
      Heightmap r = reference::heightmap_sort_scatter(frames, kitchen()->spec);
      benchmark::DoNotOptimize(r.height.data());
    } else {
      heightmap_from_depth(frames, kitchen()->spec, h.view());
      benchmark::DoNotOptimize(h.height.data());
    }
  }
  set_counters(st, static_cast<std::int64_t>(n_frames) * 640 * 480);
}

// World points: the scene's back-projected pixels (about 300k points).
void BM_points(benchmark::State& st, bool scalar) {
  static const std::vector<float> xyz = reference::backproject(scene_frame());
  const std::int64_t n = static_cast<std::int64_t>(xyz.size() / 3);
  Heightmap h = make_heightmap(points_view<const float>(xyz.data(), n), {}, kSpec);
  for (auto _ : st) {
    if (scalar) {
      Heightmap r = reference::heightmap_points_sort_scatter(xyz, {}, kSpec);
      benchmark::DoNotOptimize(r.height.data());
    } else {
      heightmap_from_points(points_view<const float>(xyz.data(), n), {}, kSpec, h.view());
      benchmark::DoNotOptimize(h.height.data());
    }
  }
  set_counters(st, n);
}

void BM_difference(benchmark::State& st) {
  const Heightmap a = make_heightmap({scene_frame()}, kSpec);
  std::vector<float> b = a.height;
  for (std::size_t i = 0; i < b.size(); i += 3) b[i] += 0.02f;
  for (auto _ : st) {
    auto d =
        heightmap_difference(image_view<const float>(a.height.data(), 128, 128),
                             image_view<const float>(b.data(), 128, 128),
                             image_view<const std::uint8_t>(a.mask.data(), 128, 128), {}, 0.004);
    benchmark::DoNotOptimize(d);
  }
}

void BM_fill_holes(benchmark::State& st) {
  // Holes from the off-axis view's occlusion shadows behind the boxes (as seen in the scene).
  const Heightmap a = make_heightmap({scene_frame()}, kSpec);
  std::vector<float> h;
  std::int64_t filled = 0;
  for (auto _ : st) {
    h = a.height;
    filled = fill_heightmap_holes(image_view(h.data(), 128, 128),
                                  image_view<const std::uint8_t>(a.observed.data(), 128, 128));
  }
  st.counters["filled_cells"] = static_cast<double>(filled);
}

const int kRegistered = [] {
  benchmark::AddCustomContext("pilekit_version", PILEKIT_VERSION_STRING);
  benchmark::AddCustomContext("pilekit_build_type", PILEKIT_BUILD_TYPE);
  benchmark::AddCustomContext("pilekit_cpu_simd", cpu_simd_target());
  benchmark::AddCustomContext("pilekit_cpu_threads", std::to_string(cpu_thread_count()));
  benchmark::AddCustomContext("pilekit_cuda_devices", std::to_string(cuda_device_count()));
  benchmark::RegisterBenchmark("Heightmap/depth_640x480_to_128x128/pilekit_cpu", BM_depth_cpu)
      ->Unit(benchmark::kMicrosecond);
  benchmark::RegisterBenchmark("Heightmap/depth_640x480_to_128x128/scalar_sort_scatter",
                               BM_depth_scalar)
      ->Unit(benchmark::kMicrosecond);
  if (Device::cuda(0).is_available())
    benchmark::RegisterBenchmark("Heightmap/depth_640x480_to_128x128/pilekit_cuda", BM_depth_cuda)
        ->Unit(benchmark::kMicrosecond)
        ->UseRealTime();
  else
    std::fprintf(stderr, "pilekit_bench: no CUDA device, pilekit_cuda benchmarks skipped\n");
  benchmark::RegisterBenchmark("Heightmap/points_300k_to_128x128/pilekit_cpu", BM_points, false)
      ->Unit(benchmark::kMicrosecond);
  benchmark::RegisterBenchmark("Heightmap/points_300k_to_128x128/scalar_sort_scatter", BM_points,
                               true)
      ->Unit(benchmark::kMicrosecond);
  if (kitchen()) {
    benchmark::RegisterBenchmark("Heightmap/7scenes_1frame_to_256x256/pilekit_cpu", BM_kitchen, 1,
                                 false)
        ->Unit(benchmark::kMicrosecond);
    benchmark::RegisterBenchmark("Heightmap/7scenes_1frame_to_256x256/scalar_sort_scatter",
                                 BM_kitchen, 1, true)
        ->Unit(benchmark::kMicrosecond);
    benchmark::RegisterBenchmark("Heightmap/7scenes_8frames_to_256x256/pilekit_cpu", BM_kitchen, 8,
                                 false)
        ->Unit(benchmark::kMicrosecond);
    benchmark::RegisterBenchmark("Heightmap/7scenes_8frames_to_256x256/scalar_sort_scatter",
                                 BM_kitchen, 8, true)
        ->Unit(benchmark::kMicrosecond);
  } else {
    std::fprintf(
        stderr,
        "pilekit_bench: 7-Scenes frames not found under PILEKIT_DATA=%s, real-data cases skipped\n",
        testdata::data_dir().c_str());
  }
  benchmark::RegisterBenchmark("HeightmapDifference/128x128/pilekit_cpu", BM_difference)
      ->Unit(benchmark::kMicrosecond);
  benchmark::RegisterBenchmark("HeightmapFillHoles/128x128_scene_shadows/pilekit_cpu",
                               BM_fill_holes)
      ->Unit(benchmark::kMicrosecond);
  return 0;
}();

}  // namespace
