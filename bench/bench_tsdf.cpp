// TSDF benchmarks on the real 7-Scenes frames. Names <Kernel>/<case>/<impl>, impl = pilekit_cpu |
// open3d (t::geometry::VoxelBlockGrid on the CPU, same frames, same process).
//   TsdfIntegrate/kitchen_{5mm,1cm}: one 640 x 480 frame per iteration, cycling over the first
//     kFrames frames (block allocation included; after the first cycle few blocks are new);
//     pilekit_cpu measures the sdf along the pixel's ray (SdfMode::kAlongRay, the default),
//     pilekit_cpu_along_z along the camera z axis (SdfMode::kAlongZ: depth - z, as Open3D's
//     VoxelBlockGrid::Integrate computes it), and pilekit_cpu_open3d_settings also finds blocks
//     from every 4th pixel of every 4th row (block_stride 4, as Open3D's
//     GetUniqueBlockCoordinates does: its down_factor 4), the like-for-like case (it finds fewer
//     blocks than the default: compare volume_MB);
//   TsdfMesh/kitchen_{5mm,1cm}: marching cubes of the volume holding all kFrames frames;
//   TsdfIntegrate/kitchen_{5mm,1cm}_dense/{pilekit_cpu,pilekit_cuda}: the same frames into a dense
//     volume (the only storage CUDA has) over the box of the frames' points (depth <= 3 m) widened
//     by the truncation, along the ray; pilekit_cuda is registered only with a CUDA device, its
//     depth images uploaded once outside the timed loop (integrate returns after the GPU's work).
// Counters: volume_MB (voxel memory of the volume), peak_rss_MB (process peak resident set so
// far: the Open3D and pilekit cases share the process, so run one filter at a time for a clean
// figure).
#include <benchmark/benchmark.h>
#include <sys/resource.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "support/data.hpp"

#ifdef PILEKIT_HAVE_OPEN3D
#include <open3d/Open3D.h>
#endif

using namespace pilekit;

namespace {

// Scenario constants: do not change, or results stop being comparable with bench/RESULTS_tsdf.md.
constexpr int kFrames = 8;            // first 8 frames of 7-Scenes redkitchen (frame-000150...)
constexpr double kTruncation = 0.04;  // ReorientBot's obstacle TSDF (KERNEL_SPEC section 2)
constexpr double kDepthMax = 3.0;     // metres, both libraries

struct Kitchen {
  std::vector<testdata::RgbdFrame> frames;
  CameraIntrinsics K;
};
const Kitchen* kitchen() {
  static const Kitchen* k = []() -> Kitchen* {
    const std::string dir = testdata::sevenscenes_dir();
    if (dir.empty()) return nullptr;
    auto* kk = new Kitchen;
    kk->frames = testdata::load_rgbd_folder(dir, kFrames);
    kk->K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
    return kk;
  }();
  return k;
}

double peak_rss_mb() {
  struct rusage ru;
  getrusage(RUSAGE_SELF, &ru);
  return ru.ru_maxrss / 1024.0;
}

TsdfConfig config(double voxel, SdfMode mode = SdfMode::kAlongRay, int block_stride = 1) {
  TsdfConfig c;
  c.sdf_mode = mode;
  c.block_stride = block_stride;
  c.storage = TsdfStorage::kBlockSparse;
  c.voxel_size = voxel;
  c.truncation = kTruncation;
  c.max_depth = kDepthMax;
  return c;
}
TsdfFrame frame(const Kitchen& k, int i) {
  TsdfFrame f;
  f.depth = DepthImage(k.frames[i].view(), 0.001);
  f.intrinsics = k.K;
  f.T_W_C = k.frames[i].T_W_C;
  return f;
}

void BM_integrate_cpu(benchmark::State& st, double voxel, SdfMode mode, int block_stride) {
  const Kitchen* k = kitchen();
  if (!k) return st.SkipWithError("7-Scenes frames not found");
  TsdfVolume vol(config(voxel, mode, block_stride));
  for (int i = 0; i < kFrames; ++i) vol.integrate(frame(*k, i));  // warm-up
  int i = 0;
  for (auto _ : st) {
    vol.integrate(frame(*k, i));
    i = (i + 1) % kFrames;
  }
  st.SetItemsProcessed(st.iterations() * 640 * 480);
  st.counters["threads"] = cpu_thread_count();
  st.counters["volume_MB"] = vol.memory_bytes() / 1048576.0;
  st.counters["peak_rss_MB"] = peak_rss_mb();
}

void BM_mesh_cpu(benchmark::State& st, double voxel) {
  const Kitchen* k = kitchen();
  if (!k) return st.SkipWithError("7-Scenes frames not found");
  TsdfVolume vol(config(voxel));
  for (int i = 0; i < kFrames; ++i) vol.integrate(frame(*k, i));
  std::size_t tris = 0;
  for (auto _ : st) {
    TsdfMesh m = vol.extract_mesh();
    tris = m.triangle_count();
    benchmark::DoNotOptimize(m.vertices.data());
  }
  st.counters["triangles"] = static_cast<double>(tris);
  st.counters["volume_MB"] = vol.memory_bytes() / 1048576.0;
  st.counters["peak_rss_MB"] = peak_rss_mb();
}

// A dense volume over the box of the frames' points (depth <= kDepthMax), widened by the
// truncation and a voxel on every side.
TsdfConfig dense_config(const Kitchen& k, double voxel) {
  Eigen::Vector3d lo = Eigen::Vector3d::Constant(1e30), hi = -lo;
  for (const auto& f : k.frames) {
    const std::vector<float> pts = testdata::world_points(f, k.K, 1, kDepthMax);
    for (std::size_t i = 0; i < pts.size(); i += 3) {
      const Eigen::Vector3d p(pts[i], pts[i + 1], pts[i + 2]);
      lo = lo.cwiseMin(p);
      hi = hi.cwiseMax(p);
    }
  }
  TsdfConfig c = config(voxel);
  c.storage = TsdfStorage::kDense;
  if (!(lo.x() <= hi.x())) {  // no point: dims 0, which the caller reports
    c.dims = {0, 0, 0};
    return c;
  }
  const double margin = kTruncation + voxel;
  c.origin = lo - Eigen::Vector3d::Constant(margin);
  for (int a = 0; a < 3; ++a)
    c.dims[a] = (static_cast<int>(std::ceil((hi[a] - lo[a] + 2 * margin) / voxel)) + 7) / 8 * 8;
  return c;
}

void BM_integrate_dense(benchmark::State& st, double voxel, bool cuda) {
  const Kitchen* k = kitchen();
  if (!k) return st.SkipWithError("7-Scenes frames not found");
  TsdfConfig c = dense_config(*k, voxel);
  if (c.dims[0] == 0) return st.SkipWithError("no depth point within range in the frames");
  if (cuda) c.device = Device::cuda(0);
  TsdfVolume vol(c);
  std::vector<DeviceBuffer<std::uint16_t>> bufs;  // the frames on the volume's device
  std::vector<TsdfFrame> frames;
  for (int i = 0; i < kFrames; ++i) {
    TsdfFrame f = frame(*k, i);
    if (cuda) {
      const auto& fr = k->frames[i];
      bufs.push_back(DeviceBuffer<std::uint16_t>::from_host(fr.depth, c.device));
      f.depth =
          DepthImage(ImageView<const std::uint16_t>(bufs.back().image(fr.rows, fr.cols)), 0.001);
    }
    frames.push_back(f);
  }
  for (const TsdfFrame& f : frames) vol.integrate(f);  // warm-up (and the CUDA context)
  int i = 0;
  for (auto _ : st) {
    vol.integrate(frames[i]);
    i = (i + 1) % kFrames;
  }
  st.SetItemsProcessed(st.iterations() * 640 * 480);
  st.counters["volume_MB"] = vol.memory_bytes() / 1048576.0;
  st.counters["voxels_M"] = static_cast<double>(c.dims[0]) * c.dims[1] * c.dims[2] / 1e6;
}

const int kCudaRegistered = [] {
  if (!Device::cuda(0).is_available()) {
    std::fprintf(stderr,
                 "pilekit_bench: no CUDA device, TsdfIntegrate pilekit_cuda benchmarks "
                 "skipped\n");
    return 0;
  }
  for (const double voxel : {0.005, 0.01}) {
    const std::string name = std::string("TsdfIntegrate/kitchen_") +
                             (voxel < 0.0075 ? "5mm" : "1cm") + "_dense/pilekit_cuda";
    benchmark::RegisterBenchmark(name.c_str(), BM_integrate_dense, voxel, true)
        ->Unit(benchmark::kMillisecond)
        ->UseRealTime();
  }
  return 1;
}();

#ifdef PILEKIT_HAVE_OPEN3D
namespace o3c = open3d::core;
namespace o3t = open3d::t::geometry;

struct O3dFrames {
  std::vector<o3t::Image> depth;
  std::vector<o3c::Tensor> extrinsic;
  o3c::Tensor intrinsic;
};
O3dFrames o3d_frames(const Kitchen& k) {
  O3dFrames f;
  f.intrinsic = o3c::Tensor::Init<double>({{k.K.fx, 0, k.K.cx}, {0, k.K.fy, k.K.cy}, {0, 0, 1}});
  for (const auto& fr : k.frames) {
    o3c::Tensor d({fr.rows, fr.cols, 1}, o3c::UInt16);
    std::memcpy(d.GetDataPtr(), fr.depth.data(), fr.depth.size() * 2);
    f.depth.emplace_back(d);
    const Eigen::Matrix4d T_C_W = fr.T_W_C.inverse().matrix();
    o3c::Tensor e({4, 4}, o3c::Float64);
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) e[r][c] = T_C_W(r, c);
    f.extrinsic.push_back(e);
  }
  return f;
}
// Open3D's defaults: block resolution 16, float tsdf + float weight (as ours).
o3t::VoxelBlockGrid o3d_grid(double voxel) {
  return o3t::VoxelBlockGrid({"tsdf", "weight"}, {o3c::Float32, o3c::Float32}, {{1}, {1}},
                             static_cast<float>(voxel), 16, 40000, o3c::Device("CPU:0"));
}
void o3d_integrate(o3t::VoxelBlockGrid& g, const O3dFrames& f, int i, double voxel) {
  const float mult = static_cast<float>(kTruncation / voxel);
  o3c::Tensor coords = g.GetUniqueBlockCoordinates(f.depth[i], f.intrinsic, f.extrinsic[i], 1000.0f,
                                                   static_cast<float>(kDepthMax), mult);
  g.Integrate(coords, f.depth[i], f.intrinsic, f.extrinsic[i], 1000.0f,
              static_cast<float>(kDepthMax), mult);
}

void BM_integrate_open3d(benchmark::State& st, double voxel) {
  const Kitchen* k = kitchen();
  if (!k) return st.SkipWithError("7-Scenes frames not found");
  const O3dFrames f = o3d_frames(*k);
  o3t::VoxelBlockGrid g = o3d_grid(voxel);
  for (int i = 0; i < kFrames; ++i) o3d_integrate(g, f, i, voxel);
  int i = 0;
  for (auto _ : st) {
    o3d_integrate(g, f, i, voxel);
    i = (i + 1) % kFrames;
  }
  st.SetItemsProcessed(st.iterations() * 640 * 480);
  st.counters["peak_rss_MB"] = peak_rss_mb();
}

void BM_mesh_open3d(benchmark::State& st, double voxel) {
  const Kitchen* k = kitchen();
  if (!k) return st.SkipWithError("7-Scenes frames not found");
  const O3dFrames f = o3d_frames(*k);
  o3t::VoxelBlockGrid g = o3d_grid(voxel);
  for (int i = 0; i < kFrames; ++i) o3d_integrate(g, f, i, voxel);
  std::int64_t tris = 0;
  for (auto _ : st) {
    o3t::TriangleMesh m = g.ExtractTriangleMesh(1.0f);  // weight >= 1: every observed voxel
    tris = m.GetTriangleIndices().GetLength();
  }
  st.counters["triangles"] = static_cast<double>(tris);
  st.counters["peak_rss_MB"] = peak_rss_mb();
}
#endif

}  // namespace

BENCHMARK_CAPTURE(BM_integrate_cpu, kitchen_5mm, 0.005, SdfMode::kAlongRay, 1)
    ->Name("TsdfIntegrate/kitchen_5mm/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_integrate_cpu, kitchen_1cm, 0.01, SdfMode::kAlongRay, 1)
    ->Name("TsdfIntegrate/kitchen_1cm/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_integrate_cpu, kitchen_5mm_along_z, 0.005, SdfMode::kAlongZ, 1)
    ->Name("TsdfIntegrate/kitchen_5mm/pilekit_cpu_along_z")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_integrate_cpu, kitchen_1cm_along_z, 0.01, SdfMode::kAlongZ, 1)
    ->Name("TsdfIntegrate/kitchen_1cm/pilekit_cpu_along_z")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_integrate_cpu, kitchen_5mm_o3d, 0.005, SdfMode::kAlongZ, 4)
    ->Name("TsdfIntegrate/kitchen_5mm/pilekit_cpu_open3d_settings")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_integrate_cpu, kitchen_1cm_o3d, 0.01, SdfMode::kAlongZ, 4)
    ->Name("TsdfIntegrate/kitchen_1cm/pilekit_cpu_open3d_settings")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_integrate_dense, kitchen_5mm_dense, 0.005, false)
    ->Name("TsdfIntegrate/kitchen_5mm_dense/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_integrate_dense, kitchen_1cm_dense, 0.01, false)
    ->Name("TsdfIntegrate/kitchen_1cm_dense/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_mesh_cpu, kitchen_5mm, 0.005)
    ->Name("TsdfMesh/kitchen_5mm/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_mesh_cpu, kitchen_1cm, 0.01)
    ->Name("TsdfMesh/kitchen_1cm/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
#ifdef PILEKIT_HAVE_OPEN3D
BENCHMARK_CAPTURE(BM_integrate_open3d, kitchen_5mm, 0.005)
    ->Name("TsdfIntegrate/kitchen_5mm/open3d")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_integrate_open3d, kitchen_1cm, 0.01)
    ->Name("TsdfIntegrate/kitchen_1cm/open3d")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_mesh_open3d, kitchen_5mm, 0.005)
    ->Name("TsdfMesh/kitchen_5mm/open3d")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_mesh_open3d, kitchen_1cm, 0.01)
    ->Name("TsdfMesh/kitchen_1cm/open3d")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
#endif
