// Occupancy benchmarks on the first 7-Scenes redkitchen frame. Names <Kernel>/<case>/<impl>,
// impl = pilekit_cpu | octomap, so bench/ratio_table.py prints the ratios. Both run in this
// process on the same float points (every 2nd row and column of the frame: about 67k points) at
// the same resolution; OctoMap is the Debian liboctomap (insertPointCloud). Its update is a header
// template instantiated in this binary, parallel only when compiled with OpenMP (-fopenmp, which
// this binary is not; the Debian library has none either): its counter threads says which, and
// pilekit uses every core (counter threads). The .../pilekit_cpu_1thread cases run pilekit in a
// oneTBB arena of one thread: the like-for-like ratio against a one-thread OctoMap.
//
//   Occupancy/insert_67k_2cm/*            fresh map per iteration (sparse blocks allocated inside)
//   Occupancy/insert_67k_2cm_steady/*     into a map that already holds the frame (dense box for
//                                         pilekit), the per-frame cost of a running map
//   Occupancy/insert_67k_2cm_discretize/* one ray per distinct end voxel (OctoMap's discretize)
//   .../pilekit_cpu_early_exit            the approximate early-exit carving (see occupancy.hpp)
//   .../pilekit_cpu_1thread               exact carving on one thread (fresh and steady)
//   Occupancy/projective_2cm/pilekit_cpu  the projective mode on the same frame (dense box)
//   .../pilekit_cuda                      dense box on Device::cuda(0) (steady and projective;
//                                         registered only with a CUDA device): inputs uploaded
//                                         once outside the timed loop; each insert ends with a
//                                         device sync and transfers only counters (the host
//                                         mirror that queries read is not refreshed here)
//   InstanceFusion/10_instances_1cm/*     InstanceMap::integrate of a frame with 10 masks (tracking
//                                         + fusion) vs a single background occupancy update of
//                                         the same pixels (impl single_occupancy_update; the
//                                         masks' uncertain borders, which instance fusion skips,
//                                         are invalid depth there too)
// Counters: rays, voxels updated, peak_rss_mb (the process's high-water mark after the run).

#include <benchmark/benchmark.h>
#include <sys/resource.h>
#include <tbb/task_arena.h>

#include <cstdio>
#include <set>
#include <tuple>

#include "support/data.hpp"

#ifdef PILEKIT_HAVE_OCTOMAP
#include <octomap/OcTree.h>
#endif
#ifdef _OPENMP
#include <omp.h>
#endif

using namespace pilekit;

namespace {

// Scenario constants: do not change, or results stop being comparable with bench/RESULTS.md.
constexpr double kVoxel = 0.02;  // 2 cm, the OctoMap comparison
constexpr int kStride = 2;       // every 2nd row/column: ~67k points of the 640 x 480 frame
constexpr int kInstances = 10;
constexpr double kInstanceVoxel = 0.01;  // MoreFusion's 1 cm

struct Kitchen {
  bool ok = false;
  std::vector<testdata::RgbdFrame> frames;
  CameraIntrinsics K;
  std::vector<float> points;  // world xyz of the strided valid pixels of frame 0
  Eigen::Vector3d origin;
};

const Kitchen& kitchen() {
  static const Kitchen k = [] {
    Kitchen k;
    const std::string dir = testdata::sevenscenes_dir();
    if (dir.empty()) return k;
    k.frames = testdata::load_rgbd_folder(dir, 1);
    k.K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
    const auto& f = k.frames[0];
    k.points = testdata::world_points(f, k.K, kStride);
    k.origin = f.T_W_C.translation();
    k.ok = true;
    return k;
  }();
  return k;
}

double peak_rss_mb() {
  rusage r{};
  getrusage(RUSAGE_SELF, &r);
  return r.ru_maxrss / 1024.0;
}

OccupancyMapConfig sparse_config() {
  OccupancyMapConfig c;
  c.voxel_size = kVoxel;
  return c;
}

OccupancyMapConfig dense_config() {
  // A 6.4 x 6.4 x 6.4 m box around the kitchen frames (320^3 voxels of 2 cm, 196 MB).
  OccupancyMapConfig c;
  c.voxel_size = kVoxel;
  c.storage = OccupancyStorage::kDense;
  c.origin = Eigen::Vector3d(-3.2, -3.2, -2.0);
  c.dense_dims = Eigen::Vector3i(320, 320, 320);
  return c;
}

void counters(benchmark::State& st, const OccupancyUpdateStats& s) {
  st.counters["rays"] = static_cast<double>(s.rays);
  st.counters["voxels"] = static_cast<double>(s.hit_voxels + s.miss_voxels);
  st.counters["threads"] = cpu_thread_count();
  st.counters["peak_rss_mb"] = peak_rss_mb();
}

void insert_pilekit(benchmark::State& st, bool steady, bool discretize, bool early_exit) {
  const Kitchen& k = kitchen();
  const PointsView<const float> pts = points_view(k.points.data(), k.points.size() / 3);
  OccupancyUpdateOptions o;
  o.discretize = discretize;
  o.early_exit = early_exit;
  OccupancyUpdateStats s;
  if (steady) {
    OccupancyMap m(dense_config());
    m.insert_points(pts, k.origin, o);
    for (auto _ : st) s = m.insert_points(pts, k.origin, o);
    st.counters["map_mb"] = m.memory_bytes() / 1048576.0;
  } else {
    for (auto _ : st) {
      OccupancyMap m(sparse_config());
      s = m.insert_points(pts, k.origin, o);
      benchmark::DoNotOptimize(m.block_count());
      st.counters["map_mb"] = m.memory_bytes() / 1048576.0;
    }
  }
  counters(st, s);
}

void BM_insert_pilekit(benchmark::State& st, bool steady, bool discretize, bool early_exit) {
  if (!kitchen().ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  insert_pilekit(st, steady, discretize, early_exit);
}

// The same on one thread: a oneTBB arena of one (the library's thread_count() reports 1 inside).
void BM_insert_pilekit_1thread(benchmark::State& st, bool steady) {
  if (!kitchen().ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  tbb::task_arena one(1);
  one.execute([&] { insert_pilekit(st, steady, false, false); });
}

// Listing every observed voxel in key order (export, comparison with a peer) after one frame:
// the block-sparse 2 cm map of the kitchen frame.
void BM_observed_voxels(benchmark::State& st) {
  const Kitchen& k = kitchen();
  if (!k.ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  OccupancyMap m(sparse_config());
  m.insert_points(points_view(k.points.data(), k.points.size() / 3), k.origin);
  std::size_t n = 0;
  for (auto _ : st) {
    const std::vector<OccupancyVoxel> v = m.observed_voxels();
    n = v.size();
    benchmark::DoNotOptimize(v.data());
  }
  st.counters["voxels"] = static_cast<double>(n);
}

#ifdef PILEKIT_HAVE_OCTOMAP
void BM_insert_octomap(benchmark::State& st, bool steady, bool discretize) {
  const Kitchen& k = kitchen();
  if (!k.ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  octomap::Pointcloud cloud;
  for (std::size_t i = 0; i + 2 < k.points.size(); i += 3)
    cloud.push_back(k.points[i], k.points[i + 1], k.points[i + 2]);
  const octomap::point3d org(float(k.origin[0]), float(k.origin[1]), float(k.origin[2]));
  if (steady) {
    octomap::OcTree tree(kVoxel);
    tree.insertPointCloud(cloud, org, -1, false, discretize);
    for (auto _ : st) tree.insertPointCloud(cloud, org, -1, false, discretize);
    st.counters["map_mb"] = tree.memoryUsage() / 1048576.0;
  } else {
    for (auto _ : st) {
      octomap::OcTree tree(kVoxel);
      tree.insertPointCloud(cloud, org, -1, false, discretize);
      benchmark::DoNotOptimize(tree.size());
    }
    // (outside the timed loop: memoryUsage() walks the whole tree)
    octomap::OcTree tree(kVoxel);
    tree.insertPointCloud(cloud, org, -1, false, discretize);
    st.counters["map_mb"] = tree.memoryUsage() / 1048576.0;
  }
  // rays cast: one per point, or with discretize one per distinct end voxel (as pilekit counts)
  std::size_t rays = cloud.size();
  if (discretize) {
    octomap::OcTree keys(kVoxel);
    std::set<std::tuple<int, int, int>> ends;
    for (std::size_t i = 0; i < cloud.size(); ++i) {
      octomap::OcTreeKey key;
      if (keys.coordToKeyChecked(cloud[i], key)) ends.insert({key[0], key[1], key[2]});
    }
    rays = ends.size();
  }
  st.counters["rays"] = static_cast<double>(rays);
#ifdef _OPENMP
  st.counters["threads"] = omp_get_max_threads();
#else
  st.counters["threads"] = 1;  // (OctoMap's update compiled without OpenMP: serial)
#endif
  st.counters["peak_rss_mb"] = peak_rss_mb();
}
#endif

void BM_insert_cuda(benchmark::State& st) {
  const Kitchen& k = kitchen();
  if (!k.ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  const Device gpu = Device::cuda(0);
  const auto buf = DeviceBuffer<float>::from_host(k.points, gpu);
  const PointsView<const float> pts(buf.data(), {static_cast<std::int64_t>(k.points.size() / 3), 3},
                                    {3, 1}, gpu);
  OccupancyMap m(dense_config(), gpu);
  OccupancyUpdateStats s = m.insert_points(pts, k.origin, {});  // warm-up: context, workspace
  for (auto _ : st) s = m.insert_points(pts, k.origin, {});
  st.counters["map_mb"] = m.memory_bytes() / 1048576.0;
  counters(st, s);
}

void BM_projective_cuda(benchmark::State& st) {
  const Kitchen& k = kitchen();
  if (!k.ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  const Device gpu = Device::cuda(0);
  const auto& f = k.frames[0];
  const auto buf = DeviceBuffer<std::uint16_t>::from_host(f.depth, gpu);
  const DepthImage depth(
      ImageView<const std::uint16_t>(buf.data(), {f.rows, f.cols}, {f.cols, 1}, gpu));
  OccupancyMap m(dense_config(), gpu);
  OccupancyUpdateOptions o;
  o.mode = OccupancyUpdateMode::kProjective;
  OccupancyUpdateStats s = m.insert_depth(depth, k.K, f.T_W_C, o);  // warm-up
  for (auto _ : st) s = m.insert_depth(depth, k.K, f.T_W_C, o);
  counters(st, s);
}

const int kCudaRegistered = [] {
  if (!Device::cuda(0).is_available()) {
    std::fprintf(stderr,
                 "pilekit_bench: no CUDA device, Occupancy pilekit_cuda benchmarks skipped\n");
    return 0;
  }
  benchmark::RegisterBenchmark("Occupancy/insert_67k_2cm_steady/pilekit_cuda", BM_insert_cuda)
      ->Unit(benchmark::kMillisecond)
      ->UseRealTime();
  benchmark::RegisterBenchmark("Occupancy/projective_2cm/pilekit_cuda", BM_projective_cuda)
      ->Unit(benchmark::kMillisecond)
      ->UseRealTime();
  return 1;
}();

void BM_projective(benchmark::State& st) {
  const Kitchen& k = kitchen();
  if (!k.ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  OccupancyMap m(dense_config());
  OccupancyUpdateOptions o;
  o.mode = OccupancyUpdateMode::kProjective;
  const auto& f = k.frames[0];
  OccupancyUpdateStats s;
  for (auto _ : st) s = m.insert_depth(DepthImage(f.view()), k.K, f.T_W_C, o);
  counters(st, s);
}

// A synthetic labelled frame for instance fusion: the 7-Scenes frame's depth, with 10 masks cut
// as a 5 x 2 grid of rectangles in the image (labels 1..10, 3 px uncertain borders).
struct LabelledFrame {
  std::vector<std::int32_t> labels;
  std::vector<int> classes;
};

const LabelledFrame& labelled() {
  static const LabelledFrame lf = [] {
    LabelledFrame lf;
    const auto& f = kitchen().frames[0];
    lf.labels.assign(f.rows * f.cols, 0);
    for (int l = 0; l < kInstances; ++l) {
      const int c0 = 40 + (l % 5) * 115, r0 = 60 + (l / 5) * 200;
      for (int r = r0; r < r0 + 150; ++r)
        for (int c = c0; c < c0 + 90; ++c) {
          const bool border = r < r0 + 3 || r >= r0 + 147 || c < c0 + 3 || c >= c0 + 87;
          lf.labels[r * f.cols + c] = border ? -1 : l + 1;
        }
      lf.classes.push_back(l);
    }
    return lf;
  }();
  return lf;
}

InstanceMapConfig instance_config() {
  InstanceMapConfig c;
  c.background.voxel_size = kInstanceVoxel;
  c.pixel_stride = kStride;
  return c;
}

void BM_instance_fusion(benchmark::State& st) {
  const Kitchen& k = kitchen();
  if (!k.ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  const auto& f = k.frames[0];
  const LabelledFrame& lf = labelled();
  InstanceFrame fr;
  fr.depth = DepthImage(f.view());
  fr.labels = image_view(lf.labels.data(), f.rows, f.cols);
  fr.class_ids = lf.classes;
  fr.intrinsics = k.K;
  fr.T_W_C = f.T_W_C;
  // Steady state: the map already holds the frame's 10 instances, so tracking renders them all.
  InstanceMap map(instance_config());
  map.integrate(fr);
  InstanceFusionResult r;
  for (auto _ : st) r = map.integrate(fr);
  counters(st, r.background);
  st.counters["instances"] = map.instance_count();
}

void BM_instance_single_update(benchmark::State& st) {
  const Kitchen& k = kitchen();
  if (!k.ok) return st.SkipWithError("7-Scenes data not found (PILEKIT_DATA)");
  const auto& f = k.frames[0];
  // the pixels instance fusion uses: its uncertain mask borders (label -1) are skipped there
  const LabelledFrame& lf = labelled();
  std::vector<std::uint16_t> depth = f.depth;
  for (std::size_t i = 0; i < depth.size(); ++i)
    if (lf.labels[i] == -1) depth[i] = 0;
  const DepthImage d(image_view<const std::uint16_t>(depth.data(), f.rows, f.cols));
  OccupancyMap m(instance_config().background);
  OccupancyUpdateOptions o;
  o.pixel_stride = kStride;
  m.insert_depth(d, k.K, f.T_W_C, o);
  OccupancyUpdateStats s;
  for (auto _ : st) s = m.insert_depth(d, k.K, f.T_W_C, o);
  counters(st, s);
}

}  // namespace

BENCHMARK_CAPTURE(BM_insert_pilekit, fresh, false, false, false)
    ->Name("Occupancy/insert_67k_2cm/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_pilekit, fresh_ee, false, false, true)
    ->Name("Occupancy/insert_67k_2cm/pilekit_cpu_early_exit")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_pilekit, steady, true, false, false)
    ->Name("Occupancy/insert_67k_2cm_steady/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_pilekit, steady_ee, true, false, true)
    ->Name("Occupancy/insert_67k_2cm_steady/pilekit_cpu_early_exit")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_pilekit_1thread, fresh, false)
    ->Name("Occupancy/insert_67k_2cm/pilekit_cpu_1thread")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_pilekit_1thread, steady, true)
    ->Name("Occupancy/insert_67k_2cm_steady/pilekit_cpu_1thread")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_pilekit, discretize, false, true, false)
    ->Name("Occupancy/insert_67k_2cm_discretize/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_pilekit, discretize_ee, false, true, true)
    ->Name("Occupancy/insert_67k_2cm_discretize/pilekit_cpu_early_exit")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
#ifdef PILEKIT_HAVE_OCTOMAP
BENCHMARK_CAPTURE(BM_insert_octomap, fresh, false, false)
    ->Name("Occupancy/insert_67k_2cm/octomap")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_octomap, steady, true, false)
    ->Name("Occupancy/insert_67k_2cm_steady/octomap")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_insert_octomap, discretize, false, true)
    ->Name("Occupancy/insert_67k_2cm_discretize/octomap")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
#endif
BENCHMARK(BM_observed_voxels)
    ->Name("Occupancy/observed_voxels_2cm/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK(BM_projective)
    ->Name("Occupancy/projective_2cm/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK(BM_instance_fusion)
    ->Name("InstanceFusion/10_instances_1cm/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK(BM_instance_single_update)
    ->Name("InstanceFusion/10_instances_1cm/single_occupancy_update")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
