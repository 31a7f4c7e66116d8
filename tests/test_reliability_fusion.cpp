// Reliability of the fusion and network families (issue 8): bit-identical results for 1 and 2
// threads, concurrent const queries of one object from several threads (and independent objects
// used from different threads), and refused calls leaving the object's contents unchanged
// (digest of every voxel before and after).
#include <gtest/gtest.h>
#include <tbb/task_arena.h>

#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>
#include <string>
#include <thread>
#include <vector>

#include "api/src/occupancy_impl.hpp"
#include "pilekit/instance_map.hpp"
#include "pilekit/network.hpp"
#include "pilekit/occupancy.hpp"
#include "pilekit/pose_refinement.hpp"
#include "pilekit/tsdf.hpp"
#include "reference/network_reference.hpp"
#include "support/bad_input_matrix.hpp"
#include "support/data.hpp"
#include "support/digest.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;
using testdata::Digest;

namespace {

// The synthetic tabletop (six boxes) from two viewpoints, depth in metres.
const std::vector<testdata::SyntheticScene>& scenes() {
  static const std::vector<testdata::SyntheticScene> s = {
      testdata::make_synthetic_scene(3, 240, 320, Eigen::Vector3d(0.05, -0.12, 0.75)),
      testdata::make_synthetic_scene(3, 240, 320, Eigen::Vector3d(-0.3, 0.1, 0.6))};
  return s;
}

TsdfConfig tsdf_config(TsdfStorage storage) {
  TsdfConfig c;
  c.storage = storage;
  c.voxel_size = 0.01;
  c.truncation = 0.04;
  c.origin = Eigen::Vector3d(-0.64, -0.64, -0.16);
  c.dims = {128, 128, 64};
  return c;
}

void integrate_all(TsdfVolume& v) {
  for (const auto& s : scenes()) {
    TsdfFrame f;
    f.depth = DepthImage(s.depth_f32());
    f.intrinsics = s.K;
    f.T_W_C = s.T_W_C;
    v.integrate(f);
  }
}

// Digest of every voxel of the volume's bounding box (through the public voxel() query).
std::uint64_t tsdf_digest(const TsdfVolume& v) {
  Digest d;
  const auto& c = tsdf_config(TsdfStorage::kDense);
  for (int x = 0; x < c.dims[0]; ++x)
    for (int y = 0; y < c.dims[1]; ++y)
      for (int z = 0; z < c.dims[2]; ++z) {
        TsdfVoxelValue val;
        const bool has = v.voxel(Eigen::Vector3i(x, y, z), &val);
        d.pod(has);
        if (has) d.pod(val.tsdf).pod(val.weight);
      }
  return d.value();
}

std::uint64_t occupancy_digest(const OccupancyMap& m) {
  Digest d;
  for (const OccupancyVoxel& v : m.observed_voxels()) d.pod(v);
  return d.value();
}

// Every grid of an instance map: voxels and block counts of the background and each instance.
std::uint64_t instance_digest(const InstanceMap& m) {
  Digest d;
  d.pod(occupancy_digest(m.background())).pod(m.background().block_count());
  d.pod(m.instance_count());
  for (int i = 0; i < m.instance_count(); ++i)
    d.pod(m.class_of(i)).pod(occupancy_digest(m.instance(i))).pod(m.instance(i).block_count());
  return d.value();
}

using testdata::instance_frame;

std::vector<std::int32_t> mask_labels(const testdata::SyntheticScene& s) {
  return std::vector<std::int32_t>(s.mask.begin(), s.mask.end());
}

}  // namespace

TEST(ReliabilityFusion, TsdfIsBitIdenticalForOneAndTwoThreads) {
  for (TsdfStorage storage : {TsdfStorage::kDense, TsdfStorage::kBlockSparse}) {
    TsdfVolume one(tsdf_config(storage)), two(tsdf_config(storage));
    TsdfMesh m1, m2;
    TsdfRendering r1, r2;
    const auto& s = scenes()[0];
    tbb::task_arena(1).execute([&] {
      integrate_all(one);
      m1 = one.extract_mesh();
      r1 = one.raycast(s.K, s.T_W_C, s.rows, s.cols);
    });
    tbb::task_arena(2).execute([&] {
      integrate_all(two);
      m2 = two.extract_mesh();
      r2 = two.raycast(s.K, s.T_W_C, s.rows, s.cols);
    });
    EXPECT_EQ(tsdf_digest(one), tsdf_digest(two));
    EXPECT_GT(m1.triangle_count(), 1000u);  // a real surface, not an empty comparison
    EXPECT_EQ(m1.vertices, m2.vertices);
    EXPECT_EQ(m1.triangles, m2.triangles);
    EXPECT_EQ(r1.depth, r2.depth);
  }
}

TEST(ReliabilityFusion, ConcurrentTsdfQueriesAndIndependentVolumes) {
  TsdfVolume shared(tsdf_config(TsdfStorage::kBlockSparse));
  integrate_all(shared);
  const auto& s = scenes()[1];
  const TsdfRendering ref = shared.raycast(s.K, s.T_W_C, s.rows, s.cols);
  const TsdfMesh ref_mesh = shared.extract_mesh();
  std::vector<TsdfRendering> renders(2);
  std::vector<TsdfMesh> meshes(2);
  std::vector<std::uint64_t> own(2);
  std::vector<std::thread> threads;
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {  // const queries on one volume
      renders[t] = shared.raycast(s.K, s.T_W_C, s.rows, s.cols);
      meshes[t] = shared.extract_mesh();
    });
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {  // independent volumes, one per thread
      TsdfVolume v(tsdf_config(TsdfStorage::kBlockSparse));
      integrate_all(v);
      own[t] = tsdf_digest(v);
    });
  for (auto& th : threads) th.join();
  const std::uint64_t expected = tsdf_digest(shared);
  for (int t = 0; t < 2; ++t) {
    EXPECT_EQ(renders[t].depth, ref.depth);
    EXPECT_EQ(meshes[t].vertices, ref_mesh.vertices);
    EXPECT_EQ(own[t], expected);
  }
}

using testdata::read_file_bytes;

// save is a const call: threads saving one occupancy map and one instance map (to one path and
// to their own), with others querying them and others loading what was saved, all get the
// single-threaded bytes and voxels.
TEST(ReliabilityFusion, ConcurrentSavesAndLoadsOfOccupancyAndInstanceMaps) {
  OccupancyMapConfig oc;
  oc.voxel_size = 0.01;
  OccupancyMap occ(oc);
  for (const auto& s : scenes()) occ.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C);
  InstanceMapConfig ic;
  ic.background.voxel_size = 0.02;
  InstanceMap inst(ic);
  const std::vector<std::int32_t> labels = mask_labels(scenes()[0]);
  inst.integrate(instance_frame(scenes()[0], labels));
  ASSERT_EQ(inst.instance_count(), 1);
  const std::string dir = testdata::unique_temp_path(::testing::TempDir(), "");  // (a prefix)
  occ.save(dir + "pk_rel_occ_ref.pkocc");
  inst.save(dir + "pk_rel_inst_ref.pkins");
  const std::vector<unsigned char> occ_ref = read_file_bytes(dir + "pk_rel_occ_ref.pkocc"),
                                   inst_ref = read_file_bytes(dir + "pk_rel_inst_ref.pkins");
  const std::uint64_t occ_digest = occupancy_digest(occ), inst_digest = instance_digest(inst);
  std::vector<std::vector<unsigned char>> own_occ(2), own_inst(2);
  std::vector<std::uint64_t> queried(2), loaded_occ(2), loaded_inst(2);
  std::vector<std::thread> threads;
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {  // saves of the shared maps: to one path, then to its own
      for (int i = 0; i < 3; ++i) {
        occ.save(dir + "pk_rel_occ_shared.pkocc");
        inst.save(dir + "pk_rel_inst_shared.pkins");
      }
      const std::string mine = dir + "pk_rel_own_" + std::to_string(t);
      occ.save(mine + ".pkocc");
      inst.save(mine + ".pkins");
      own_occ[t] = read_file_bytes(mine + ".pkocc");
      own_inst[t] = read_file_bytes(mine + ".pkins");
      std::remove((mine + ".pkocc").c_str());
      std::remove((mine + ".pkins").c_str());
    });
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {  // const queries of the shared maps meanwhile
      queried[t] = occupancy_digest(occ) ^ instance_digest(inst);
    });
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {  // loads from the reference bytes
      loaded_occ[t] =
          occupancy_digest(OccupancyMap::load_from_memory(occ_ref.data(), occ_ref.size()));
      loaded_inst[t] =
          instance_digest(InstanceMap::load_from_memory(inst_ref.data(), inst_ref.size()));
    });
  for (auto& th : threads) th.join();
  for (int t = 0; t < 2; ++t) {
    EXPECT_EQ(own_occ[t], occ_ref);
    EXPECT_EQ(own_inst[t], inst_ref);
    EXPECT_EQ(queried[t], occ_digest ^ inst_digest);
    EXPECT_EQ(loaded_occ[t], occ_digest);
    EXPECT_EQ(loaded_inst[t], inst_digest);
  }
  // the file in place after the racing saves is one whole save
  EXPECT_EQ(read_file_bytes(dir + "pk_rel_occ_shared.pkocc"), occ_ref);
  EXPECT_EQ(read_file_bytes(dir + "pk_rel_inst_shared.pkins"), inst_ref);
  EXPECT_EQ(occupancy_digest(OccupancyMap::load(dir + "pk_rel_occ_shared.pkocc")), occ_digest);
  EXPECT_EQ(instance_digest(InstanceMap::load(dir + "pk_rel_inst_shared.pkins")), inst_digest);
  for (const char* f : {"pk_rel_occ_ref.pkocc", "pk_rel_inst_ref.pkins", "pk_rel_occ_shared.pkocc",
                        "pk_rel_inst_shared.pkins"})
    std::remove((dir + f).c_str());
}

// Loads of a path that another thread keeps replacing with maps of two sizes read one whole file
// each time (the size comes from the opened file, not from a stat of the path before opening).
TEST(ReliabilityFusion, LoadsBesideSavesOfAnotherSizeReadOneWholeFile) {
  OccupancyMapConfig oc;
  oc.voxel_size = 0.01;
  OccupancyMap small(oc), big(oc);
  small.insert_depth(DepthImage(scenes()[0].depth_f32()), scenes()[0].K, scenes()[0].T_W_C);
  for (const auto& s : scenes()) big.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C);
  InstanceMapConfig ic;
  ic.background.voxel_size = 0.02;
  InstanceMap one(ic), two(ic);
  const std::vector<std::int32_t> la = mask_labels(scenes()[0]), lb = mask_labels(scenes()[1]);
  one.integrate(instance_frame(scenes()[0], la));
  two.integrate(instance_frame(scenes()[0], la));
  two.integrate(instance_frame(scenes()[1], lb));
  const std::string prefix = testdata::unique_temp_path(::testing::TempDir(), "pk_rel_swap");
  const std::string occ_path = prefix + ".pkocc", inst_path = prefix + ".pkins";
  small.save(occ_path);
  big.save(prefix + ".big.pkocc");
  ASSERT_NE(read_file_bytes(occ_path).size(), read_file_bytes(prefix + ".big.pkocc").size());
  std::remove((prefix + ".big.pkocc").c_str());
  one.save(inst_path);
  const std::uint64_t occ_digests[2] = {occupancy_digest(small), occupancy_digest(big)};
  const std::uint64_t inst_digests[2] = {instance_digest(one), instance_digest(two)};
  std::atomic<bool> done{false};
  std::atomic<int> loads{0}, failures{0};
  std::vector<std::string> errors(2);
  std::vector<std::thread> threads;
  threads.emplace_back([&] {
    // (each pair of saves waits for a load after the previous pair: loads and saves interleave
    // however the threads are scheduled)
    for (int i = 0; i < 40; ++i) {
      while (loads.load() < i / 2 + 1) std::this_thread::yield();
      (i % 2 ? big : small).save(occ_path);
      (i % 2 ? two : one).save(inst_path);
    }
    done = true;
  });
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {
      while (!done) {
        try {
          const std::uint64_t a = occupancy_digest(OccupancyMap::load(occ_path));
          const std::uint64_t b = instance_digest(InstanceMap::load(inst_path));
          if ((a != occ_digests[0] && a != occ_digests[1]) ||
              (b != inst_digests[0] && b != inst_digests[1]))
            ++failures;
        } catch (const Error& e) {
          ++failures;
          errors[t] = e.what();
        }
        ++loads;
      }
    });
  for (auto& th : threads) th.join();
  EXPECT_EQ(failures.load(), 0) << errors[0] << " / " << errors[1] << " (" << loads.load()
                                << " loads)";
  std::remove(occ_path.c_str());
  std::remove(inst_path.c_str());
}

TEST(ReliabilityFusion, RefusedTsdfAndOccupancyUpdatesLeaveEveryVoxelUnchanged) {
  TsdfVolume v(tsdf_config(TsdfStorage::kBlockSparse));
  integrate_all(v);
  OccupancyMapConfig oc;
  oc.voxel_size = 0.02;
  OccupancyMap map(oc);
  const auto& s = scenes()[0];
  map.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C);
  const std::uint64_t tsdf_before = tsdf_digest(v), occ_before = occupancy_digest(map);
  ASSERT_GT(map.observed_voxels().size(), 1000u);
  Transform bad = s.T_W_C;
  bad.translation().x() = NAN;
  Transform scaled = s.T_W_C;
  scaled.linear() *= 2.0;
  std::vector<std::uint16_t> small(10 * 10, 1000);
  TsdfFrame f_nan{DepthImage(s.depth_f32()), {}, {}, s.K, bad};
  TsdfFrame f_scaled{DepthImage(s.depth_f32()), {}, {}, s.K, scaled};
  TsdfFrame f_labels{DepthImage(s.depth_f32()),
                     {},
                     image_view<const std::uint16_t>(small.data(), 10, 10),
                     s.K,
                     s.T_W_C};
  EXPECT_TRUE(testdata::ThrowsError([&] { v.integrate(f_nan); }, ErrorCode::kInvalidArgument));
  EXPECT_TRUE(testdata::ThrowsError([&] { v.integrate(f_scaled); }, ErrorCode::kInvalidArgument));
  EXPECT_ANY_THROW(v.integrate(f_labels));  // labels given to a volume without labels
  EXPECT_TRUE(testdata::ThrowsError([&] { v.deintegrate(f_nan); }, ErrorCode::kInvalidArgument));
  EXPECT_ANY_THROW(v.clear_box(Eigen::Vector3d(0, 0, NAN), Eigen::Vector3d(1, 1, 1)));
  EXPECT_EQ(tsdf_digest(v), tsdf_before);
  EXPECT_TRUE(testdata::ThrowsError([&] { map.insert_depth(DepthImage(s.depth_f32()), s.K, bad); },
                                    ErrorCode::kInvalidArgument));
  const std::vector<float> pts = {0.1f, 0.1f, 0.1f};
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        map.insert_points(points_view<const float>(pts.data(), 1), Eigen::Vector3d(0, 0, NAN));
      },
      ErrorCode::kInvalidArgument));
  EXPECT_EQ(occupancy_digest(map), occ_before);
}

// An instance map's frame is all or nothing: its instance grids are updated before its
// background, and when the background then refuses the frame (its memory cap), the instance grids
// updated before go back to what they were. The cap here is exactly the first view's background
// blocks; the second view needs more.
TEST(ReliabilityFusion, InstanceMapRefusedBackgroundLeavesTheInstanceGridsUnchanged) {
  const auto& a = scenes()[0];
  const auto& b = scenes()[1];
  const std::vector<std::int32_t> la = mask_labels(a), lb = mask_labels(b);
  InstanceMapConfig c;
  c.background.voxel_size = 0.02;
  c.instance_voxel_size = 0.002;  // (fine enough that the second view adds instance blocks)
  InstanceMap twin(c);  // no cap: what the second view does
  twin.integrate(instance_frame(a, la));
  const std::int64_t first = twin.background().block_count();
  ASSERT_EQ(twin.instance_count(), 1);
  const std::uint64_t twin_instance = occupancy_digest(twin.instance(0));
  const std::uint64_t twin_bytes = twin.instance(0).memory_bytes();
  const InstanceFusionResult rb = twin.integrate(instance_frame(b, lb));
  ASSERT_EQ(rb.instance_of_label, std::vector<int>{0});  // the second view's mask is instance 0
  ASSERT_NE(occupancy_digest(twin.instance(0)), twin_instance);
  ASSERT_GT(twin.instance(0).memory_bytes(), twin_bytes);  // its grid grows
  ASSERT_GT(twin.background().block_count(), first);

  c.background.memory_cap_bytes =
      static_cast<std::uint64_t>(first) * (kOccBytesPerBlock + kOccTableBytesPerBlock) +
      kOccTableFixedBytes;
  InstanceMap map(c);
  map.integrate(instance_frame(a, la));
  ASSERT_EQ(map.background().block_count(), first);
  const std::uint64_t before = instance_digest(map);
  const std::uint64_t bytes[2] = {map.background().memory_bytes(), map.instance(0).memory_bytes()};
  // (the background's refusal: "this update needs"; the instance cap's says "instance 0")
  EXPECT_TRUE(testdata::ThrowsError([&] { map.integrate(instance_frame(b, lb)); },
                                    ErrorCode::kResourceLimit, "this update needs"));
  EXPECT_EQ(instance_digest(map), before);
  // "map unchanged" includes the memory it holds: the instance grid's grown arrays are given back
  EXPECT_EQ(map.background().memory_bytes(), bytes[0]);
  EXPECT_EQ(map.instance(0).memory_bytes(), bytes[1]);
  // and the map goes on: the first view again gives what a map that never failed makes of it
  InstanceMap again(c);
  again.integrate(instance_frame(a, la));
  again.integrate(instance_frame(a, la));
  map.integrate(instance_frame(a, la));
  EXPECT_EQ(instance_digest(map), instance_digest(again));
}

namespace {

// A dense 256^3 box at 2 cm about the world origin, and 200,000 points on a sphere of radius
// 2.4 m in it (rays from the centre carve millions of distinct voxels).
OccupancyMapConfig dense_box_config() {
  OccupancyMapConfig dc;
  dc.storage = OccupancyStorage::kDense;
  dc.voxel_size = 0.02;
  dc.origin = Eigen::Vector3d(-2.56, -2.56, -2.56);
  dc.dense_dims = Eigen::Vector3i(256, 256, 256);
  return dc;
}
std::vector<float> sphere_points() {
  std::vector<float> ball;
  for (int i = 0; i < 200000; ++i) {
    const double z = 1.0 - 2.0 * (i + 0.5) / 200000, r = std::sqrt(1 - z * z), b = 2.39996 * i;
    ball.push_back(static_cast<float>(2.4 * r * std::cos(b)));
    ball.push_back(static_cast<float>(2.4 * r * std::sin(b)));
    ball.push_back(static_cast<float>(2.4 * z));
  }
  return ball;
}

// The scenario of OutOfMemoryUpdatesLeaveBlocksAndVoxelsUnchanged; returns what failed ("" if
// nothing). Runs in a freshly started copy of the test binary (see the test), where no earlier
// test has left freed heap behind that would let the updates below fit under the cap.
std::string out_of_memory_scenario() {
  std::string failed;
  const auto check = [&](bool ok, const char* what) {
    if (!ok) failed += std::string(what) + "; ";
  };
  const auto& s = scenes()[0];
  OccupancyMapConfig oc;
  oc.voxel_size = 0.02;
  oc.memory_cap_bytes = std::uint64_t{64} << 30;
  OccupancyMap map(oc), twin(oc);
  map.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C);
  twin.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C);
  // 4,000 rays fanned over a hemisphere out to 60 m: ~1e6 new blocks (~2 GiB of voxels)
  std::vector<float> far;
  for (int i = 0; i < 4000; ++i) {
    const double a = 0.0031 * i, b = 0.37 * i;
    far.push_back(static_cast<float>(60 * std::cos(b) * std::sin(a)));
    far.push_back(static_cast<float>(60 * std::sin(b) * std::sin(a)));
    far.push_back(static_cast<float>(60 * std::cos(a)));
  }
  // A dense box allocates no block: what runs out there is the update's voxel lists (millions
  // of distinct voxels), after the carving has claimed scratch bits.
  const OccupancyMapConfig dc = dense_box_config();
  OccupancyMap dense(dc), dense_twin(dc);
  const std::vector<float> ball = sphere_points();
  const auto ball_view = points_view<const float>(ball.data(), 200000);
  TsdfConfig tc = tsdf_config(TsdfStorage::kBlockSparse);
  tc.voxel_size = 0.005;
  tc.truncation = 0.5;  // a 1 m band: ~1e5 blocks (~400 MiB) for the frame below
  tc.memory_cap_bytes = std::size_t{64} << 30;
  TsdfVolume vol(tc);
  std::vector<float> wall(240 * 320, 3.0f);
  TsdfFrame f;
  f.depth = DepthImage(image_view<const float>(wall.data(), 240, 320));
  f.intrinsics = s.K;
  f.T_W_C = s.T_W_C;
  // A TSDF volume that holds the scene, then a 4096 x 4096 16-bit frame with depth only in a
  // 16 x 16 patch 0.3 m away: its few new blocks fit (in the pools' last chunk, or a new chunk
  // of about 1 MiB), then the voxel pass's image in metres (64 MiB) does not. The new blocks
  // are given back: the volume is as before.
  TsdfVolume vol2(tsdf_config(TsdfStorage::kBlockSparse)),
      vol2_twin(tsdf_config(TsdfStorage::kBlockSparse));
  TsdfFrame scene_frame;
  scene_frame.depth = DepthImage(s.depth_f32());
  scene_frame.intrinsics = s.K;
  scene_frame.T_W_C = s.T_W_C;
  vol2.integrate(scene_frame);
  vol2_twin.integrate(scene_frame);
  std::vector<std::uint16_t> big(std::size_t{4096} * 4096, 0);
  for (int v = 0; v < 16; ++v)
    for (int u = 0; u < 16; ++u)
      big[std::size_t(static_cast<int>(s.K.cy) + v) * 4096 + static_cast<int>(s.K.cx) + u] = 300;
  TsdfFrame big_frame;
  big_frame.depth = DepthImage(image_view<const std::uint16_t>(big.data(), 4096, 4096));
  big_frame.intrinsics = s.K;
  big_frame.T_W_C = s.T_W_C;
  const std::int64_t vol2_blocks = vol2.block_count();
  const std::size_t vol2_bytes = vol2.memory_bytes();
  // An instance map whose background already holds the frame's blocks (a first frame without
  // instances) and whose instance grid would need ~3e4 blocks at 0.5 mm (~70 MiB): the instance
  // update runs out of memory, and the background, updated after it, is not touched either.
  InstanceMapConfig ic;
  ic.background.voxel_size = 0.02;
  ic.instance_voxel_size = 0.0005;
  InstanceMap imap(ic), imap_twin(ic);
  const std::vector<std::int32_t> none(s.depth_m.size(), 0);
  std::vector<std::int32_t> all(s.depth_m.size(), 1);
  imap.integrate(instance_frame(s, none));
  imap_twin.integrate(instance_frame(s, none));
  // Another with a small mapped instance (a strip of 400 pixels of the target box, class 3): the
  // next frame updates it (the same strip, label 1), then a new instance of class 4 (every other
  // pixel, label 2) runs out of memory; the mapped instance goes back from its snapshot.
  InstanceMap imap2(ic);
  std::vector<std::int32_t> strip(s.depth_m.size(), 0), strip_rest(s.depth_m.size(), 0);
  for (std::size_t k = 0, taken = 0; k < s.mask.size(); ++k) {
    if (s.depth_m[k] > 0) strip_rest[k] = 2;
    if (s.mask[k] && s.depth_m[k] > 0 && taken < 400) {
      strip[k] = strip_rest[k] = 1;
      ++taken;
    }
  }
  InstanceFrame strip_frame = instance_frame(s, strip), rest_frame = instance_frame(s, strip_rest);
  rest_frame.class_ids = {3, 4};
  imap2.integrate(strip_frame);
  imap2.integrate(rest_frame);  // (not yet under the cap: must fit, and must reuse instance 0)
  check(imap2.instance_count() == 2, "instance map 2: the frames do not make two instances");
  InstanceMap imap3(ic);
  imap3.integrate(strip_frame);
  const std::uint64_t inst3_before = instance_digest(imap3);
  // A projective update of a wall 60 m away: ~1e7 blocks in the frustum.
  OccupancyMap proj(oc);
  OccupancyUpdateOptions po;
  po.mode = OccupancyUpdateMode::kProjective;
  proj.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C, po);
  std::vector<float> far_wall(s.depth_m.size(), 60.0f);
  const DepthImage far_depth(image_view<const float>(far_wall.data(), s.rows, s.cols));
  const std::uint64_t proj_before = occupancy_digest(proj);
  const std::int64_t proj_blocks = proj.block_count();
  const std::uint64_t inst_before = instance_digest(imap);
  const std::uint64_t occ_before = occupancy_digest(map), dense_before = occupancy_digest(dense);
  const std::uint64_t bytes_before = map.memory_bytes();
  {
    testdata::AddressSpaceCap cap(std::uint64_t{16} << 20);
    if (!cap.active()) return "address-space cap unavailable";
    check(testdata::ThrowsError(
              [&] {
                map.insert_points(points_view<const float>(far.data(), 4000),
                                  Eigen::Vector3d::Zero());
              },
              ErrorCode::kOutOfMemory),
          "sparse occupancy update: not kOutOfMemory");
    check(testdata::ThrowsError([&] { dense.insert_points(ball_view, Eigen::Vector3d::Zero()); },
                                ErrorCode::kOutOfMemory),
          "dense occupancy update: not kOutOfMemory");
    check(testdata::ThrowsError([&] { vol.integrate(f); }, ErrorCode::kOutOfMemory),
          "TSDF integrate: not kOutOfMemory");
    check(testdata::ThrowsError([&] { vol2.integrate(big_frame); }, ErrorCode::kOutOfMemory),
          "TSDF integrate (voxel pass): not kOutOfMemory");
    check(testdata::ThrowsError([&] { proj.insert_depth(far_depth, s.K, s.T_W_C, po); },
                                ErrorCode::kOutOfMemory),
          "projective occupancy update: not kOutOfMemory");
    check(testdata::ThrowsError([&] { imap.integrate(instance_frame(s, all)); },
                                ErrorCode::kOutOfMemory),
          "instance map integrate: not kOutOfMemory");
    check(testdata::ThrowsError([&] { imap3.integrate(rest_frame); }, ErrorCode::kOutOfMemory),
          "instance map 3 integrate: not kOutOfMemory");
  }
  check(occupancy_digest(proj) == proj_before && proj.block_count() == proj_blocks,
        "projective map changed");
  check(instance_digest(imap) == inst_before, "instance map changed");
  check(instance_digest(imap3) == inst3_before, "instance map 3 changed (the mapped instance)");
  imap.integrate(instance_frame(s, all));
  imap_twin.integrate(instance_frame(s, all));
  check(imap.instance_count() == 1 && imap.instance(0).block_count() > 10000,
        "instance map: the frame makes no large instance grid without the cap");
  check(instance_digest(imap) == instance_digest(imap_twin), "instance map differs from its twin");
  check(occupancy_digest(map) == occ_before, "sparse map changed");
  check(map.memory_bytes() >= bytes_before, "sparse map memory shrank");
  check(occupancy_digest(dense) == dense_before, "dense map changed");
  check(vol.block_count() == 0, "TSDF volume kept blocks");
  check(vol2.block_count() == vol2_blocks && vol2.memory_bytes() == vol2_bytes,
        "TSDF volume 2 kept the frame's blocks");
  vol2.integrate(big_frame);  // without the cap: the frame adds blocks, as on the twin
  vol2_twin.integrate(big_frame);
  check(vol2.block_count() > vol2_blocks, "TSDF volume 2: the patch adds no block");
  check(tsdf_digest(vol2) == tsdf_digest(vol2_twin), "TSDF volume 2 differs from its twin");
  // no scratch bit left set: the next updates give what they give on twins that never failed
  const auto& s2 = scenes()[1];
  map.insert_depth(DepthImage(s2.depth_f32()), s2.K, s2.T_W_C);
  twin.insert_depth(DepthImage(s2.depth_f32()), s2.K, s2.T_W_C);
  check(occupancy_digest(map) == occupancy_digest(twin), "sparse map differs from its twin");
  dense.insert_points(ball_view, Eigen::Vector3d::Zero());
  dense_twin.insert_points(ball_view, Eigen::Vector3d::Zero());
  check(dense.observed_voxels().size() > 1000000u, "dense update observed too little");
  check(occupancy_digest(dense) == occupancy_digest(dense_twin), "dense map differs from its twin");
  TsdfFrame scene;  // the volume still integrates
  scene.depth = DepthImage(s.depth_f32());
  scene.intrinsics = s.K;
  scene.T_W_C = s.T_W_C;
  vol.integrate(scene);
  check(vol.block_count() > 100, "TSDF volume integrates nothing after the failure");
  return failed;
}

}  // namespace

namespace {

// The scenario of ReadsAndConstructionOutOfMemoryAreKOutOfMemory ("" when every check holds).
std::string read_out_of_memory_scenario() {
  std::string failed;
  const auto check = [&](bool ok, const char* what) {
    if (!ok) failed += std::string(what) + "; ";
  };
  const auto& s = scenes()[0];
  // Built before the cap: a dense map with >1e6 observed voxels, a dense TSDF volume of 2^15
  // blocks holding the scene, an instance map with one instance, a 4096 x 4096 depth image and
  // 4e6 pose errors.
  const OccupancyMapConfig dc = dense_box_config();
  OccupancyMap dense(dc);
  const std::vector<float> ball = sphere_points();
  dense.insert_points(points_view<const float>(ball.data(), 200000), Eigen::Vector3d::Zero());
  const std::uint64_t dense_before = occupancy_digest(dense);
  TsdfConfig tc = tsdf_config(TsdfStorage::kDense);
  tc.voxel_size = 0.005;
  tc.dims = {256, 256, 256};
  tc.origin = Eigen::Vector3d(-0.64, -0.64, -0.3);
  TsdfVolume vol(tc);
  TsdfFrame f;
  f.depth = DepthImage(s.depth_f32());
  f.intrinsics = s.K;
  f.T_W_C = s.T_W_C;
  vol.integrate(f);
  const std::uint64_t vol_before = tsdf_digest(vol);
  InstanceMapConfig ic;
  ic.background.voxel_size = 0.02;
  InstanceMap imap(ic);
  std::vector<std::int32_t> all(s.depth_m.size(), 1);
  imap.integrate(instance_frame(s, all));
  const std::uint64_t imap_before = instance_digest(imap);
  const std::vector<std::uint16_t> big(std::size_t{4096} * 4096, 1000);
  const DepthImage big_depth(image_view<const std::uint16_t>(big.data(), 4096, 4096), 0.001);
  const std::vector<double> errors(4000000, 0.01);
  OccupancyMapConfig huge = dc;
  huge.dense_dims = Eigen::Vector3i(512, 512, 512);  // ~570 MB
  huge.memory_cap_bytes = std::uint64_t{64} << 30;
  InstanceMapConfig huge_ic = ic;
  huge_ic.background = huge;
  const std::string bt = testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_oom_read.bt";
  std::remove(bt.c_str());
  {
    testdata::AddressSpaceCap cap(std::uint64_t{16} << 20);
    if (!cap.active()) return "address-space cap unavailable";
    check(testdata::ThrowsError([&] { OccupancyMap m(huge); }, ErrorCode::kOutOfMemory,
                                "OccupancyMap"),
          "dense OccupancyMap constructor: not kOutOfMemory");
    check(testdata::ThrowsError([&] { InstanceMap m(huge_ic); }, ErrorCode::kOutOfMemory,
                                "OccupancyMap"),
          "InstanceMap constructor (dense background): not kOutOfMemory");
    check(testdata::ThrowsError([&] { (void)dense.observed_voxels(); }, ErrorCode::kOutOfMemory,
                                "observed_voxels"),
          "observed_voxels: not kOutOfMemory");
    if (OccupancyMap::octomap_export_available())
      check(testdata::ThrowsError([&] { dense.save_octomap_bt(bt); }, ErrorCode::kOutOfMemory,
                                  "save_octomap_bt"),
            "save_octomap_bt: not kOutOfMemory");
    check(testdata::ThrowsError([&] { (void)vol.extract_mesh(); }, ErrorCode::kOutOfMemory,
                                "extract_mesh"),
          "extract_mesh: not kOutOfMemory");
    check(testdata::ThrowsError([&] { (void)vol.raycast(s.K, s.T_W_C, 8192, 8192); },
                                ErrorCode::kOutOfMemory, "raycast"),
          "raycast: not kOutOfMemory");
    check(testdata::ThrowsError(
              [&] {
                SurroundingGridOptions o;
                o.grid_size = 256;
                (void)surrounding_grids(imap, 0, Eigen::Vector3d(0, 0, 0.05), 0.2, o);
              },
              ErrorCode::kOutOfMemory, "surrounding_grids"),
          "surrounding_grids: not kOutOfMemory");
    check(testdata::ThrowsError([&] { (void)imap.render_mask(0, big_depth, s.K, s.T_W_C); },
                                ErrorCode::kOutOfMemory, "render_mask"),
          "render_mask: not kOutOfMemory");
    check(
        testdata::ThrowsError([&] { (void)pose_auc(errors); }, ErrorCode::kOutOfMemory, "pose_auc"),
        "pose_auc: not kOutOfMemory");
  }
  check(occupancy_digest(dense) == dense_before, "dense map changed");
  check(tsdf_digest(vol) == vol_before, "TSDF volume changed");
  check(instance_digest(imap) == imap_before, "instance map changed");
  check(!std::ifstream(bt).good(), "save_octomap_bt left a file");
  check(vol.extract_mesh().triangle_count() > 1000, "no mesh without the cap");
  check(pose_auc(errors) > 0.8, "pose_auc without the cap");
  return failed;
}

}  // namespace

// Constructors and reads whose allocations grow with the map, the image or the input (an
// address-space cap 16 MiB above the process's size): kOutOfMemory naming the call, not
// std::bad_alloc (found by two reviews), and every object as before. A fresh process, as above.
TEST(ReliabilityFusion, ReadsAndConstructionOutOfMemoryAreKOutOfMemory) {
  testdata::expect_scenario_in_fresh_process(read_out_of_memory_scenario);
}

// Updates that need far more memory than the process may take (an address-space cap 16 MiB
// above its current size; memory caps high enough that kResourceLimit does not refuse them
// first): kOutOfMemory, not std::bad_alloc, with every block and voxel as before; and the next
// update gives what it gives on a twin that never failed (no scratch bit left set). A death
// test in the "threadsafe" style, which starts the test binary afresh for the scenario.
TEST(ReliabilityFusion, OutOfMemoryUpdatesLeaveBlocksAndVoxelsUnchanged) {
  testdata::expect_scenario_in_fresh_process(out_of_memory_scenario);
}

namespace {

// Scores whose outputs alone need more memory than the process may take (an address-space cap
// 32 MiB above its current size): kOutOfMemory naming the call, not std::bad_alloc. Returns the
// failed checks ("" when all hold).
std::string network_out_of_memory_scenario() {
  std::string failed;
  const auto check = [&](const ::testing::AssertionResult& ok, const char* what) {
    if (!ok) failed += std::string(what) + ": " + ok.message() + "; ";
  };
  const QNetwork net(reference::random_qnetwork(QNetworkVariant::kFusion, 5));
  QObservation ob;
  ob.heightmap.assign(2 * 128 * 128, 0.05f);
  ob.objects.assign(2 * QNetwork::kObjectFeatures, 0.1f);
  const ActionSet many =
      ActionSet::from_values(std::vector<float>(std::size_t{6} << 23, 0.01f));  // 2^23 actions
  const ReorientScorer scorer(reference::random_scorer(false, 42),
                              ReorientScorer::Kind::kReorientable);
  const std::vector<float> hm(128 * 128, 0.02f), f = scorer.encode(hm);
  ScorerObject obj{std::vector<float>(14, 0.1f)};
  const std::vector<float> grasps(4096 * 6, 0.1f), poses(4096 * 7, 0.1f);  // 2^24 rows
  QNetworkOptions bf16;
  bf16.precision = Precision::kBF16;
  ScorerOptions sbf16;
  sbf16.precision = Precision::kBF16;
  // the worker threads exist before the cap (small calls on every path)
  const Tensor q_small = net.score(ob, ActionSet::code486());
  (void)net.score(ob, ActionSet::code486(), bf16);
  (void)scorer.score_encoded(f, obj, std::vector<float>(grasps.begin(), grasps.begin() + 6 * 64),
                             poses);
  {
    testdata::AddressSpaceCap cap(std::uint64_t{32} << 20);
    if (!cap.active()) return "address-space cap unavailable";
    check(testdata::ThrowsError([&] { net.score(ob, many); }, ErrorCode::kOutOfMemory,
                                "QNetwork::score"),
          "QNetwork::score (f32)");
    check(testdata::ThrowsError([&] { net.score(ob, many, bf16); }, ErrorCode::kOutOfMemory,
                                "QNetwork::score"),
          "QNetwork::score (bf16)");
    check(testdata::ThrowsError([&] { scorer.score_encoded(f, obj, grasps, poses); },
                                ErrorCode::kOutOfMemory, "ReorientScorer::score_encoded"),
          "ReorientScorer::score_encoded (f32)");
    check(testdata::ThrowsError([&] { scorer.score_encoded(f, obj, grasps, poses, sbf16); },
                                ErrorCode::kOutOfMemory, "ReorientScorer::score_encoded"),
          "ReorientScorer::score_encoded (bf16)");
    // score() names itself, not the score_encoded() it runs on
    check(testdata::ThrowsError([&] { scorer.score(hm, obj, grasps, poses); },
                                ErrorCode::kOutOfMemory, "ReorientScorer::score: out of memory"),
          "ReorientScorer::score");
  }
  // and the network still scores (the cap lifted)
  check(net.score(ob, ActionSet::code486()).data == q_small.data ? ::testing::AssertionSuccess()
                                                                 : ::testing::AssertionFailure(),
        "scores changed after the cap");
  return failed;
}

}  // namespace

// In a fresh process (the "threadsafe" death-test style starts the test binary afresh): run
// after other tests in one process, the allocator could hold freed memory that met the 32 MiB
// outputs under the cap, and the test failed about half the time after the Tsdf and Occupancy
// tests.
TEST(ReliabilityNetwork, OutOfMemoryScoresAreKOutOfMemory) {
  testdata::expect_scenario_in_fresh_process(network_out_of_memory_scenario);
}

TEST(ReliabilityNetwork, ConcurrentScoresOnOneNetworkMatchSequentialResults) {
  const QNetwork net(reference::random_qnetwork(QNetworkVariant::kFusion, 5));
  QObservation ob;
  ob.heightmap.assign(2 * 128 * 128, 0.05f);
  for (int i = 0; i < 3; ++i) {
    std::vector<float> o(QNetwork::kObjectFeatures, 0.1f * (i + 1));
    o[i] = 1.0f;
    ob.objects.insert(ob.objects.end(), o.begin(), o.end());
  }
  const Tensor ref = net.score(ob, ActionSet::code486());
  std::vector<Tensor> out(3);
  std::vector<std::thread> threads;
  for (int t = 0; t < 3; ++t)
    threads.emplace_back([&, t] { out[t] = net.score(ob, ActionSet::code486()); });
  for (auto& th : threads) th.join();
  for (const Tensor& q : out) EXPECT_EQ(q.data, ref.data);
}
