// Dense OccupancyMap on CUDA vs the same map on the CPU: the same kernels/occupancy.hpp stepping
// and update, the same claim rule (hits before misses, one update per voxel per scan), no FMA on
// either side, so every voxel's log-odds agree bit for bit. Two ways:
//  - on a GPU (skipped cleanly without one): Device::cuda(0) maps fed device views;
//  - on every build with CUDA: the CUDA backend's phase functions run on the host, one element
//    after the other in ascending and in descending order (detail::occupancy_map_cuda_emulated),
//    through the same API path (validation, host mirror, queries, copies).

#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include "api/src/occupancy_cuda_emulated.hpp"
#include "api/src/occupancy_impl.hpp"
#include "pilekit/buffer.hpp"
#include "pilekit/occupancy.hpp"
#include "support/data.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;
using testdata::ThrowsError;

namespace {

std::string no_gpu_message() {
  return std::string("no CUDA device (") +
         (built_with_cuda() ? "the CUDA runtime reports none or no driver"
                            : "pilekit built without CUDA") +
         "): CUDA occupancy tests skipped";
}

// A box smaller than the scenes' reach, so that many rays leave it (and some start outside it).
OccupancyMapConfig box_config() {
  OccupancyMapConfig c;
  c.voxel_size = 0.01;
  c.origin = Eigen::Vector3d(-0.3, -0.25, -0.06);
  c.storage = OccupancyStorage::kDense;
  c.dense_dims = Eigen::Vector3i(60, 52, 45);  // rounded up to 64 x 56 x 48
  return c;
}

enum class Input { kPoints, kPointsStrided, kDepthU16, kDepthF32 };

struct Scan {
  std::string name;
  Input input = Input::kPoints;
  std::vector<float> pts;  // xyz per point (kPoints, kPointsStrided)
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  testdata::SyntheticScene scene;  // depth inputs
  OccupancyUpdateOptions o;
};

testdata::SyntheticScene view(unsigned seed, const Eigen::Vector3d& eye) {
  testdata::SyntheticScene s = testdata::make_synthetic_scene(seed, 120, 160);
  s.T_W_C = testdata::look_at(eye, Eigen::Vector3d(0, 0, 0));
  testdata::render_scene(s);
  return s;
}

// Several scans: points (default, max range, discretize, column-strided, sensor outside the box,
// some non-finite and far-away points), depth (uint16 / float, stride, max range) and projective.
std::vector<Scan> scans() {
  std::vector<Scan> out;
  // The box spans z in [-0.06, 0.42): a's sensor is inside it, b's and far's above it; the table
  // extends past the box's sides, so many rays leave (or enter) it.
  const testdata::SyntheticScene a = view(3, Eigen::Vector3d(0.05, -0.12, 0.38));
  const testdata::SyntheticScene b = view(4, Eigen::Vector3d(-0.2, 0.1, 0.45));
  const testdata::SyntheticScene far = view(5, Eigen::Vector3d(0.4, 0.35, 0.6));  // outside
  Scan s;
  s.name = "points";
  s.pts = testdata::world_points(a, 1);
  for (float bad : {NAN, INFINITY, 1e30f}) s.pts.insert(s.pts.end(), {bad, 0.1f, 0.1f});
  s.origin = a.T_W_C.translation();
  out.push_back(s);
  s.name = "points max_range";
  s.o.max_range = 0.5;
  out.push_back(s);
  s.name = "points discretize";
  s.o = {};
  s.o.discretize = true;
  s.pts = testdata::world_points(b, 1);
  s.origin = b.T_W_C.translation();
  out.push_back(s);
  s.name = "points discretize max_range";
  s.o.max_range = 0.4;
  out.push_back(s);
  s.name = "points column-strided, sensor outside the box";
  s.o = {};
  s.input = Input::kPointsStrided;
  s.pts = testdata::world_points(far, 1);
  s.origin = far.T_W_C.translation();
  out.push_back(s);
  s = Scan{};
  s.name = "depth u16 stride 2";
  s.input = Input::kDepthU16;
  s.scene = b;
  s.o.pixel_stride = 2;
  out.push_back(s);
  s.name = "depth f32 max_range";
  s.input = Input::kDepthF32;
  s.scene = a;
  s.scene.depth_m[5] = NAN;
  s.scene.depth_m[6] = INFINITY;
  s.scene.depth_m[7] = -1.0f;
  s.o = {};
  s.o.max_range = 0.45;
  out.push_back(s);
  s.name = "depth u16 discretize, sensor outside the box";
  s.input = Input::kDepthU16;
  s.scene = far;
  s.o = {};
  s.o.discretize = true;
  out.push_back(s);
  s.name = "projective u16";
  s.scene = a;
  s.o = {};
  s.o.mode = OccupancyUpdateMode::kProjective;
  out.push_back(s);
  s.name = "projective f32 band max_range";
  s.input = Input::kDepthF32;
  s.scene = b;
  s.o.projective_band = 0.015;
  s.o.max_range = 0.5;
  out.push_back(s);
  s.name = "points again after projective";
  s.input = Input::kPoints;
  s.o = {};
  s.pts = testdata::world_points(a, 2);
  s.origin = a.T_W_C.translation();
  out.push_back(s);
  return out;
}

// Applies a scan to a map, with the inputs copied to the map's device.
OccupancyUpdateStats apply(OccupancyMap& m, const Scan& s) {
  const Device d = m.device();
  if (s.input == Input::kPoints || s.input == Input::kPointsStrided) {
    const std::int64_t n = static_cast<std::int64_t>(s.pts.size() / 3);
    std::vector<float> host = s.pts;
    std::array<std::int64_t, 2> strides = {3, 1};
    if (s.input == Input::kPointsStrided) {  // x, y, z every 2nd float, 8 floats per point
      host.assign(8 * n, NAN);
      for (std::int64_t i = 0; i < n; ++i)
        for (int a = 0; a < 3; ++a) host[8 * i + 2 * a] = s.pts[3 * i + a];
      strides = {8, 2};
    }
    DeviceBuffer<float> buf = DeviceBuffer<float>::from_host(host, d);
    return m.insert_points(PointsView<const float>(buf.data(), {n, 3}, strides, d), s.origin, s.o);
  }
  const testdata::SyntheticScene& sc = s.scene;
  if (s.input == Input::kDepthU16) {
    DeviceBuffer<std::uint16_t> buf = DeviceBuffer<std::uint16_t>::from_host(sc.depth_mm, d);
    return m.insert_depth(DepthImage(ImageView<const std::uint16_t>(buf.image(sc.rows, sc.cols))),
                          sc.K, sc.T_W_C, s.o);
  }
  DeviceBuffer<float> buf = DeviceBuffer<float>::from_host(sc.depth_m, d);
  return m.insert_depth(DepthImage(ImageView<const float>(buf.image(sc.rows, sc.cols))), sc.K,
                        sc.T_W_C, s.o);
}

::testing::AssertionResult SameVoxels(const OccupancyMap& got, const OccupancyMap& cpu) {
  const std::vector<OccupancyVoxel> a = got.observed_voxels(), b = cpu.observed_voxels();
  if (a.size() != b.size())
    return ::testing::AssertionFailure() << a.size() << " observed voxels vs " << b.size();
  for (std::size_t i = 0; i < a.size(); ++i)
    if (a[i].key != b[i].key || std::memcmp(&a[i].log_odds, &b[i].log_odds, 4) != 0)
      return ::testing::AssertionFailure()
             << "voxel " << i << " (" << a[i].key.transpose() << ") = " << a[i].log_odds
             << ", CPU (" << b[i].key.transpose() << ") = " << b[i].log_odds;
  return ::testing::AssertionSuccess();
}

::testing::AssertionResult SameStats(const OccupancyUpdateStats& a, const OccupancyUpdateStats& b) {
  if (a.rays == b.rays && a.hit_voxels == b.hit_voxels && a.miss_voxels == b.miss_voxels &&
      a.new_blocks == b.new_blocks)
    return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure()
         << "rays " << a.rays << " / " << b.rays << ", hits " << a.hit_voxels << " / "
         << b.hit_voxels << ", misses " << a.miss_voxels << " / " << b.miss_voxels
         << ", new blocks " << a.new_blocks << " / " << b.new_blocks;
}

// Every scan into `m` and into a CPU map; both compared after each scan (each comparison also
// refreshes m's host mirror, so later scans run on a map whose mirror is stale, then fresh).
void expect_matches_cpu(OccupancyMap& m, const std::string& what) {
  OccupancyMap cpu(box_config());
  std::int64_t hits = 0, misses = 0;
  for (const Scan& s : scans()) {
    const OccupancyUpdateStats sg = apply(m, s), sc = apply(cpu, s);
    EXPECT_TRUE(SameStats(sg, sc)) << what << ": " << s.name;
    EXPECT_TRUE(SameVoxels(m, cpu)) << what << ": " << s.name;
    hits += sc.hit_voxels;
    misses += sc.miss_voxels;
  }
  EXPECT_GT(hits, 5000) << what;
  EXPECT_GT(misses, 50000) << what;
  EXPECT_GT(cpu.count(VoxelState::kOccupied), 1000) << what;
  EXPECT_EQ(m.count(VoxelState::kOccupied), cpu.count(VoxelState::kOccupied)) << what;
  EXPECT_EQ(m.count(VoxelState::kFree), cpu.count(VoxelState::kFree)) << what;
  EXPECT_EQ(m.count(VoxelState::kUnknown), cpu.count(VoxelState::kUnknown)) << what;
  // Point queries, including keys outside the box.
  for (const Eigen::Vector3i& k :
       {Eigen::Vector3i(30, 25, 6), Eigen::Vector3i(-1, 3, 3), Eigen::Vector3i(64, 0, 0),
        Eigen::Vector3i(12, 40, 20), Eigen::Vector3i(1 << 21, 0, 0)}) {
    const float a = m.log_odds_at(k), b = cpu.log_odds_at(k);
    EXPECT_TRUE(std::memcmp(&a, &b, 4) == 0 || (std::isnan(a) && std::isnan(b))) << what;
    EXPECT_EQ(m.state_at(k), cpu.state_at(k)) << what;
  }
}

}  // namespace

TEST(OccupancyCuda, DenseMatchesCpuBitForBit) {
  if (!Device::cuda(0).is_available()) GTEST_SKIP() << no_gpu_message();
  OccupancyMap gpu(box_config(), Device::cuda(0));
  EXPECT_EQ(gpu.device(), Device::cuda(0));
  expect_matches_cpu(gpu, "cuda:0");
  // Copies are deep, moves keep the voxels, clear forgets them on the device too.
  OccupancyMap copy = gpu;
  EXPECT_TRUE(SameVoxels(copy, gpu));
  gpu.clear();
  EXPECT_EQ(gpu.observed_voxels().size(), 0u);
  EXPECT_GT(copy.observed_voxels().size(), 10000u);
  OccupancyMap moved = std::move(copy);
  OccupancyMap cpu(box_config());
  for (const Scan& s : scans()) {
    apply(gpu, s);
    apply(cpu, s);
  }
  EXPECT_TRUE(SameVoxels(gpu, cpu)) << "after clear";
}

TEST(OccupancyCuda, BadInputOnTheGpuLeavesTheMapUnchanged) {
  if (!Device::cuda(0).is_available()) GTEST_SKIP() << no_gpu_message();
  OccupancyMap gpu(box_config(), Device::cuda(0));
  apply(gpu, scans()[0]);
  const std::vector<OccupancyVoxel> before = gpu.observed_voxels();
  const std::vector<float> pts = {0.1f, 0.1f, 0.1f};
  OccupancyUpdateOptions o;
  EXPECT_TRUE(ThrowsError(
      [&] { gpu.insert_points(points_view(pts.data(), 1), Eigen::Vector3d::Zero(), o); },
      ErrorCode::kDeviceMismatch, "points_W"));
  auto dev = DeviceBuffer<float>::from_host(pts, Device::cuda(0));
  o.early_exit = true;
  EXPECT_TRUE(ThrowsError(
      [&] {
        gpu.insert_points(PointsView<const float>(dev.data(), {1, 3}, {3, 1}, Device::cuda(0)),
                          Eigen::Vector3d::Zero(), o);
      },
      ErrorCode::kUnsupported, "early_exit"));
  // a view labelled cuda:0 over host memory is refused before a kernel reads it (the fault lost
  // the CUDA context for the whole process)
  o.early_exit = false;
  EXPECT_TRUE(ThrowsError(
      [&] {
        gpu.insert_points(PointsView<const float>(pts.data(), {1, 3}, {3, 1}, Device::cuda(0)),
                          Eigen::Vector3d::Zero(), o);
      },
      ErrorCode::kDeviceMismatch, std::vector<std::string>{"points_W", "host memory"}));
  EXPECT_EQ(before.size(), gpu.observed_voxels().size());
  // and the map still updates
  gpu.insert_points(PointsView<const float>(dev.data(), {1, 3}, {3, 1}, Device::cuda(0)),
                    Eigen::Vector3d::Zero(), o);
}

// The CUDA kernels' phase functions run on the host: the whole pipeline (points -> rays, hash set,
// bounds, hit and miss claims, the lists, the update, depth back-projection, the projective pass)
// against the CPU backend, in ascending and descending element order.
TEST(OccupancyCuda, KernelsEmulatedOnTheHostMatchTheCpu) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  for (bool reverse : {false, true}) {
    OccupancyMap m = detail::occupancy_map_cuda_emulated(box_config(), reverse);
    expect_matches_cpu(m, reverse ? "emulated, descending" : "emulated, ascending");
  }
}

// The projective pass skips the blocks none of whose voxels can change, on both backends
// (kernels::occ_projective_skip_block, with the largest depth reduced on the device): a box of
// 3 x 3 x 2 m around the cameras, most of it out of view, behind a camera or beyond the depths;
// three views, one with max_range. The CPU map is checked against the scalar reference in
// test_occupancy.cpp (Occupancy.ProjectiveBlockSkippingChangesNothing).
TEST(OccupancyCuda, ProjectiveBlockSkippingMatchesTheCpu) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  OccupancyMapConfig c;
  c.voxel_size = 0.02;
  c.origin = Eigen::Vector3d(-1.5, -1.5, -0.5);
  c.storage = OccupancyStorage::kDense;
  c.dense_dims = Eigen::Vector3i(150, 150, 100);
  std::vector<std::pair<std::string, OccupancyMap>> maps;
  maps.emplace_back("emulated", detail::occupancy_map_cuda_emulated(c));
  maps.emplace_back("emulated, descending", detail::occupancy_map_cuda_emulated(c, true));
  if (Device::cuda(0).is_available()) maps.emplace_back("cuda:0", OccupancyMap(c, Device::cuda(0)));
  OccupancyMap cpu(c);
  const Eigen::Vector3d eyes[3] = {{0.05, -0.12, 0.75}, {1.2, 0.3, 0.2}, {-0.6, -0.9, 1.1}};
  for (int k = 0; k < 3; ++k) {
    Scan s;
    s.input = Input::kDepthF32;
    s.scene = testdata::make_synthetic_scene(3 + k, 240, 320, eyes[k]);
    s.o.mode = OccupancyUpdateMode::kProjective;
    s.o.max_range = k == 2 ? 0.9 : -1.0;
    const OccupancyUpdateStats want = apply(cpu, s);
    EXPECT_GT(want.miss_voxels, 1000) << k;
    EXPECT_GT(want.skipped_blocks, cpu.block_count() / 2) << k;
    for (auto& [name, m] : maps) {
      const OccupancyUpdateStats got = apply(m, s);
      EXPECT_EQ(got.hit_voxels, want.hit_voxels) << name << ", view " << k;
      EXPECT_EQ(got.miss_voxels, want.miss_voxels) << name << ", view " << k;
      // the same blocks skipped (not only the same voxels: a device that skipped none would
      // give those too)
      EXPECT_EQ(got.skipped_blocks, want.skipped_blocks) << name << ", view " << k;
      EXPECT_TRUE(SameVoxels(m, cpu)) << name << ", after view " << k;
    }
  }
}

TEST(OccupancyCuda, EmulatedMapCopiesMovesAndClears) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  const std::vector<Scan> all = scans();
  OccupancyMap m = detail::occupancy_map_cuda_emulated(box_config());
  OccupancyMap cpu(box_config());
  apply(m, all[0]);
  apply(cpu, all[0]);
  OccupancyMap copy = m;  // copied while m's mirror is stale
  EXPECT_TRUE(SameVoxels(copy, cpu));
  apply(m, all[5]);
  apply(cpu, all[5]);
  EXPECT_TRUE(SameVoxels(m, cpu));
  EXPECT_FALSE(SameVoxels(copy, cpu));  // the copy did not follow
  apply(copy, all[5]);
  EXPECT_TRUE(SameVoxels(copy, cpu));  // the copy has its own device store
  OccupancyMap moved = std::move(copy);
  EXPECT_TRUE(SameVoxels(moved, cpu));
  copy = moved;  // copy-assignment
  EXPECT_TRUE(SameVoxels(copy, cpu));
  m.clear();
  EXPECT_EQ(m.observed_voxels().size(), 0u);
  EXPECT_EQ(m.count(VoxelState::kOccupied), 0);
  cpu.clear();
  for (int i : {1, 8}) {
    apply(m, all[i]);
    apply(cpu, all[i]);
  }
  EXPECT_TRUE(SameVoxels(m, cpu)) << "after clear";
  EXPECT_EQ(m.memory_bytes(), cpu.memory_bytes());
  EXPECT_EQ(m.block_count(), cpu.block_count());
}

TEST(OccupancyCuda, RefusalsLeaveTheMapUnchanged) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  OccupancyMapConfig sparse = box_config();
  sparse.storage = OccupancyStorage::kBlockSparse;
  // Refused before the device is looked at, so also on machines without a GPU.
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(sparse, Device::cuda(0)); }, ErrorCode::kUnsupported,
                          std::vector<std::string>{"config.storage", "cuda:0"}));
  EXPECT_TRUE(ThrowsError([&] { detail::occupancy_map_cuda_emulated(sparse); },
                          ErrorCode::kUnsupported, "config.storage"));
  if (!Device::cuda(0).is_available())
    EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(box_config(), Device::cuda(0)); },
                            ErrorCode::kDeviceUnavailable, "cuda:0"));

  const std::vector<Scan> all = scans();
  OccupancyMap m = detail::occupancy_map_cuda_emulated(box_config());
  apply(m, all[0]);
  const std::vector<OccupancyVoxel> before = m.observed_voxels();
  Scan s = all[0];
  s.o.early_exit = true;
  EXPECT_TRUE(ThrowsError([&] { apply(m, s); }, ErrorCode::kUnsupported, "options.early_exit"));
  s = all[5];
  s.o.early_exit = true;
  EXPECT_TRUE(ThrowsError([&] { apply(m, s); }, ErrorCode::kUnsupported, "options.early_exit"));
  s.o.pixel_stride = 0;
  EXPECT_TRUE(ThrowsError([&] { apply(m, s); }, ErrorCode::kInvalidArgument, "pixel_stride"));
  s = all[0];
  s.origin[1] = NAN;
  EXPECT_TRUE(ThrowsError([&] { apply(m, s); }, ErrorCode::kInvalidArgument, "sensor_origin_W"));
  s = all[0];
  s.o.mode = OccupancyUpdateMode::kProjective;
  EXPECT_TRUE(ThrowsError([&] { apply(m, s); }, ErrorCode::kInvalidArgument, "kProjective"));
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(), all[5].scene.K, all[5].scene.T_W_C); },
                          ErrorCode::kInvalidArgument, "depth"));
  const std::vector<OccupancyVoxel> after = m.observed_voxels();
  ASSERT_EQ(before.size(), after.size());
  for (std::size_t i = 0; i < before.size(); ++i)
    ASSERT_TRUE(before[i].key == after[i].key &&
                std::memcmp(&before[i].log_odds, &after[i].log_odds, 4) == 0);
  // The projective mode ignores early_exit, as on the CPU.
  s = all[8];
  s.o.early_exit = true;
  EXPECT_GT(apply(m, s).hit_voxels, 0);
}

TEST(OccupancyCuda, SupportsFollowsTheBuild) {
  EXPECT_TRUE(supports(Op::kOccupancyUpdate, Device::cpu()));
  EXPECT_EQ(supports(Op::kOccupancyUpdate, Device::cuda(0)), built_with_cuda());
  EXPECT_FALSE(supports(Op::kInstanceFusion, Device::cuda(0)));
  EXPECT_FALSE(supports(Op::kSurroundingGrids, Device::cuda(0)));
}

// OccupancyMap::load onto CUDA: the file's voxels are uploaded into the device store (emulated on
// every build with CUDA, and on a GPU when there is one), then the map updates as the CPU map it
// was saved from.
TEST(OccupancyCuda, LoadedMapsHoldTheFilesVoxelsAndUpdateAsTheCpu) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  const std::vector<Scan> all = scans();
  ASSERT_GE(all.size(), 3u);
  OccupancyMap cpu(box_config());
  apply(cpu, all[0]);
  apply(cpu, all[1]);
  const std::string path =
      testdata::unique_temp_path(::testing::TempDir(), "pk_occ_cuda_load.pkocc");
  cpu.save(path);
  const std::vector<unsigned char> bytes = testdata::read_file_bytes(path);
  std::vector<std::pair<std::string, OccupancyMap>> maps;
  maps.emplace_back("emulated", detail::occupancy_load_cuda_emulated(bytes.data(), bytes.size()));
  if (Device::cuda(0).is_available())
    maps.emplace_back("cuda:0", OccupancyMap::load(path, Device::cuda(0)));
  std::remove(path.c_str());
  for (auto& [what, m] : maps) {
    // the host mirror is what the load filled: mark it stale, so that the comparison reads the
    // device store (what the upload wrote) back
    m.impl().mirror_stale.store(true);
    EXPECT_TRUE(SameVoxels(m, cpu)) << what << ": as loaded";
  }
  for (std::size_t k = 2; k < all.size(); ++k) {
    apply(cpu, all[k]);
    for (auto& [what, m] : maps) {
      apply(m, all[k]);
      EXPECT_TRUE(SameVoxels(m, cpu)) << what << ": " << all[k].name;
    }
  }
  // a block-sparse file cannot go onto CUDA
  OccupancyMapConfig sparse = box_config();
  sparse.storage = OccupancyStorage::kBlockSparse;
  OccupancyMap s(sparse);
  apply(s, all[0]);
  s.save(path);
  const std::vector<unsigned char> sb = testdata::read_file_bytes(path);
  std::remove(path.c_str());
  EXPECT_TRUE(ThrowsError([&] { detail::occupancy_load_cuda_emulated(sb.data(), sb.size()); },
                          ErrorCode::kUnsupported, "storage"));
}
