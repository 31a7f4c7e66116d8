// OccupancyMap vs the scalar references in tests/reference (bit-exact log-odds on every voxel),
// dense == block-sparse, thread-count independence, OctoMap's semantics on hand-made rays, and
// bad input (error code + map unchanged).

#include <gtest/gtest.h>
#include <hwy/targets.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <random>
#include <set>

#include "api/src/occupancy_impl.hpp"
#include "backends/cpu/cpu_info.hpp"
#include "kernels/occupancy.hpp"
#include "pilekit/instance_map.hpp"
#include "reference/occupancy_reference.hpp"
#include "support/data.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"
#include "support/simd_targets.hpp"

using namespace pilekit;
using testdata::ThrowsError;

namespace {

OccupancyMapConfig scene_config(OccupancyStorage storage, double voxel = 0.02) {
  OccupancyMapConfig c;
  c.voxel_size = voxel;
  c.origin = Eigen::Vector3d(-0.48, -0.48, -0.16);
  c.storage = storage;
  const int n = static_cast<int>(std::lround(0.96 / voxel));
  c.dense_dims = Eigen::Vector3i(n, n, static_cast<int>(std::lround(1.12 / voxel)));
  return c;
}

::testing::AssertionResult same_as_reference(const OccupancyMap& m,
                                             const reference::RefOccupancy& ref) {
  const std::vector<OccupancyVoxel> got = m.observed_voxels();
  if (got.size() != ref.L.size())
    return ::testing::AssertionFailure()
           << got.size() << " observed voxels, reference has " << ref.L.size();
  auto it = ref.L.begin();
  for (std::size_t i = 0; i < got.size(); ++i, ++it) {
    const reference::Key k{got[i].key[0], got[i].key[1], got[i].key[2]};
    if (k != it->first || std::memcmp(&got[i].log_odds, &it->second, sizeof(float)) != 0)
      return ::testing::AssertionFailure()
             << "voxel " << i << ": (" << k[0] << "," << k[1] << "," << k[2]
             << ") = " << got[i].log_odds << ", reference (" << it->first[0] << "," << it->first[1]
             << "," << it->first[2] << ") = " << it->second;
  }
  return ::testing::AssertionSuccess();
}

bool same_voxels(const std::vector<OccupancyVoxel>& a, const std::vector<OccupancyVoxel>& b) {
  if (a.size() != b.size()) return false;
  for (std::size_t i = 0; i < a.size(); ++i)
    if (a[i].key != b[i].key || std::memcmp(&a[i].log_odds, &b[i].log_odds, 4) != 0) return false;
  return true;
}

}  // namespace

TEST(Occupancy, LogOddsConstantsMatchSpec) {
  OccupancyMap m(OccupancyMapConfig{});
  EXPECT_NEAR(m.log_odds_hit(), 0.8473f, 1e-4);
  EXPECT_NEAR(m.log_odds_miss(), -0.4055f, 1e-4);
  EXPECT_NEAR(m.log_odds_min(), -1.9924f, 1e-4);
  EXPECT_NEAR(m.log_odds_max(), 3.4761f, 1e-4);
  EXPECT_EQ(m.log_odds_occupied(), 0.0f);
  // Five hits saturate at 3.4761 (p = 0.97).
  const float pt[3] = {0.51f, 0.01f, 0.01f};
  for (int i = 0; i < 5; ++i)
    m.insert_points(points_view(pt, 1), Eigen::Vector3d(0.01, 0.01, 0.01));
  const Eigen::Vector3i k = m.key_of(Eigen::Vector3d(0.51, 0.01, 0.01));
  EXPECT_FLOAT_EQ(m.log_odds_at(k), m.log_odds_max());
  EXPECT_NEAR(m.probability_at(k), 0.97f, 1e-5);
}

TEST(Occupancy, DdaMatchesReferenceAndIsFaceConnected) {
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> U(-20.f, 20.f);
  for (int t = 0; t < 5000; ++t) {
    float q0[3] = {U(rng), U(rng), U(rng)}, q1[3] = {U(rng), U(rng), U(rng)};
    if (t % 7 == 0) q1[1] = q0[1];               // axis-parallel components
    if (t % 11 == 0) q1[0] = std::floor(q1[0]);  // ends on a voxel boundary
    const std::vector<reference::Key> ref = reference::ray_voxels(q0, q1);
    kernels::OccDda dda;
    dda.init(q0, q1);
    int k[3];
    std::size_t i = 0;
    while (dda.next(k)) {
      ASSERT_LT(i, ref.size());
      ASSERT_EQ(k[0], ref[i][0]);
      ASSERT_EQ(k[1], ref[i][1]);
      ASSERT_EQ(k[2], ref[i][2]);
      if (i > 0) {
        const int d = std::abs(ref[i][0] - ref[i - 1][0]) + std::abs(ref[i][1] - ref[i - 1][1]) +
                      std::abs(ref[i][2] - ref[i - 1][2]);
        ASSERT_EQ(d, 1) << "not face-connected";
      }
      ++i;
    }
    ASSERT_EQ(i, ref.size());
    // The first voxel is the start voxel; the end voxel is never emitted.
    const int e[3] = {kernels::occ_floor(q1[0]), kernels::occ_floor(q1[1]),
                      kernels::occ_floor(q1[2])};
    for (const auto& r : ref) ASSERT_FALSE(r[0] == e[0] && r[1] == e[1] && r[2] == e[2]);
  }
}

TEST(Occupancy, SingleRaySemantics) {
  OccupancyMapConfig c;
  c.voxel_size = 0.1;
  OccupancyMap m(c);
  // Along +x from voxel 0 to voxel 5: voxels 0..4 free, 5 occupied, others unknown.
  const float pts[6] = {0.55f, 0.05f, 0.05f, 0.25f, 0.05f, 0.05f};
  const OccupancyUpdateStats st =
      m.insert_points(points_view(pts, 2), Eigen::Vector3d(0.05, 0.05, 0.05));
  EXPECT_EQ(st.rays, 2);
  // Voxel 2 is hit by the second point and passed by the first ray: hit only.
  EXPECT_FLOAT_EQ(m.log_odds_at({2, 0, 0}), m.log_odds_hit());
  EXPECT_FLOAT_EQ(m.log_odds_at({5, 0, 0}), m.log_odds_hit());
  for (int x : {0, 1, 3, 4}) EXPECT_FLOAT_EQ(m.log_odds_at({x, 0, 0}), m.log_odds_miss()) << x;
  EXPECT_EQ(m.state_at({6, 0, 0}), VoxelState::kUnknown);
  EXPECT_EQ(m.state_at({-1, 0, 0}), VoxelState::kUnknown);
  EXPECT_EQ(st.hit_voxels, 2);
  EXPECT_EQ(st.miss_voxels, 4);
  // Max range 0.3 m: the ray to x = 0.95 stops at 0.35 and carries no hit.
  OccupancyMap r(c);
  OccupancyUpdateOptions o;
  o.max_range = 0.3;
  const float far[3] = {0.95f, 0.05f, 0.05f};
  r.insert_points(points_view(far, 1), Eigen::Vector3d(0.05, 0.05, 0.05), o);
  EXPECT_EQ(r.count(VoxelState::kOccupied), 0);
  for (int x : {0, 1, 2}) EXPECT_EQ(r.state_at({x, 0, 0}), VoxelState::kFree) << x;
  EXPECT_EQ(r.state_at({3, 0, 0}), VoxelState::kUnknown);  // the shortened ray's end voxel
  EXPECT_EQ(r.state_at({9, 0, 0}), VoxelState::kUnknown);
}

TEST(Occupancy, RayCarvingMatchesReferenceBitExact) {
  for (bool discretize : {false, true})
    for (double max_range : {-1.0, 0.8}) {
      const auto s = testdata::make_synthetic_scene(4);
      const std::vector<float> pts = testdata::world_points(s, 3);
      const Eigen::Vector3d org = s.T_W_C.translation();
      const float orgf[3] = {float(org[0]), float(org[1]), float(org[2])};
      for (OccupancyStorage st : {OccupancyStorage::kBlockSparse, OccupancyStorage::kDense}) {
        const OccupancyMapConfig c = scene_config(st);
        OccupancyMap m(c);
        reference::RefOccupancy ref(c);
        OccupancyUpdateOptions o;
        o.discretize = discretize;
        o.max_range = max_range;
        // Two views so that updates accumulate.
        for (int view = 0; view < 2; ++view) {
          m.insert_points(points_view(pts.data(), pts.size() / 3), org, o);
          reference::insert_points(ref, pts, orgf, static_cast<float>(max_range), discretize);
        }
        EXPECT_TRUE(same_as_reference(m, ref))
            << "discretize " << discretize << " max_range " << max_range << " dense "
            << (st == OccupancyStorage::kDense);
        EXPECT_GT(m.count(VoxelState::kOccupied), max_range < 0 ? 500 : 20);
        EXPECT_GT(m.count(VoxelState::kFree), 5000);
      }
    }
}

TEST(Occupancy, InsertDepthEqualsInsertPointsOfTheSamePixels) {
  const auto s = testdata::make_synthetic_scene(5);
  const OccupancyMapConfig c = scene_config(OccupancyStorage::kBlockSparse);
  OccupancyMap a(c), b(c);
  OccupancyUpdateOptions o;
  o.pixel_stride = 2;
  a.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C, o);
  // The same back-projection formula as kernels::occ_backproject.
  std::vector<float> pts;
  float r[9], t[3];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) r[3 * i + j] = float(s.T_W_C.linear()(i, j));
    t[i] = float(s.T_W_C.translation()(i));
  }
  for (int v = 0; v < s.rows; v += 2)
    for (int u = 0; u < s.cols; u += 2) {
      const float z = s.depth_m[v * s.cols + u];
      if (!(z > 0)) continue;
      float p[3];
      kernels::occ_backproject(float(u), float(v), z, float(s.K.fx), float(s.K.fy), float(s.K.cx),
                               float(s.K.cy), r, t, p);
      pts.insert(pts.end(), p, p + 3);
    }
  b.insert_points(points_view(pts.data(), pts.size() / 3), s.T_W_C.translation(), o);
  EXPECT_TRUE(same_voxels(a.observed_voxels(), b.observed_voxels()));
}

TEST(Occupancy, DenseEqualsSparse) {
  const auto s = testdata::make_synthetic_scene(6);
  OccupancyMap d(scene_config(OccupancyStorage::kDense)),
      sp(scene_config(OccupancyStorage::kBlockSparse));
  for (int view = 0; view < 3; ++view) {
    testdata::SyntheticScene v = s;
    v.T_W_C =
        testdata::look_at(Eigen::Vector3d(0.1 * view - 0.1, -0.15, 0.7), Eigen::Vector3d(0, 0, 0));
    testdata::render_scene(v);
    for (auto mode : {OccupancyUpdateMode::kRayCarving, OccupancyUpdateMode::kProjective}) {
      OccupancyUpdateOptions o;
      o.mode = mode;
      o.pixel_stride = 2;
      d.insert_depth(DepthImage(v.depth_u16()), v.K, v.T_W_C, o);
      sp.insert_depth(DepthImage(v.depth_u16()), v.K, v.T_W_C, o);
    }
  }
  // Sparse projective also updates blocks outside the dense box; compare inside it.
  std::vector<OccupancyVoxel> in;
  const Eigen::Vector3i dims = scene_config(OccupancyStorage::kDense).dense_dims;
  for (const OccupancyVoxel& v : sp.observed_voxels())
    if ((v.key.array() >= 0).all() && (v.key.array() < ((dims.array() + 7) / 8 * 8)).all())
      in.push_back(v);
  EXPECT_TRUE(same_voxels(d.observed_voxels(), in));
  EXPECT_GT(in.size(), 10000u);
}

TEST(Occupancy, ProjectiveMatchesReferenceBitExact) {
  const auto s = testdata::make_synthetic_scene(7);
  const OccupancyMapConfig c = scene_config(OccupancyStorage::kDense);
  OccupancyMap m(c);
  reference::RefOccupancy ref(c);
  const float band = 0.8660254f * 0.02f;
  for (double max_range : {-1.0, 0.7}) {
    OccupancyUpdateOptions o;
    o.mode = OccupancyUpdateMode::kProjective;
    o.max_range = max_range;
    m.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C, o);
    reference::projective_update(ref, s.depth_m, s.rows, s.cols, s.K, s.T_W_C, band,
                                 static_cast<float>(max_range), {0, 0, 0},
                                 {c.dense_dims[0] - 1, c.dense_dims[1] - 1, c.dense_dims[2] - 1});
  }
  EXPECT_TRUE(same_as_reference(m, ref));
  EXPECT_GT(m.count(VoxelState::kOccupied), 500);
}

// The projective update skips blocks that lie behind the camera, project outside the image or
// lie beyond every depth; the voxels must be those of the per-voxel test everywhere. A box much
// larger than the view, the camera inside it, seen from three poses (one looking sideways
// across the box, one with the table beyond a near max_range).
TEST(Occupancy, ProjectiveBlockSkippingChangesNothing) {
  OccupancyMapConfig c;
  c.voxel_size = 0.02;
  c.origin = Eigen::Vector3d(-1.5, -1.5, -0.5);
  c.storage = OccupancyStorage::kDense;
  c.dense_dims = Eigen::Vector3i(150, 150, 100);
  OccupancyMap m(c);
  reference::RefOccupancy ref(c);
  const float band = 0.8660254f * 0.02f;
  const Eigen::Vector3d eyes[3] = {{0.05, -0.12, 0.75}, {1.2, 0.3, 0.2}, {-0.6, -0.9, 1.1}};
  for (int k = 0; k < 3; ++k) {
    testdata::SyntheticScene s = testdata::make_synthetic_scene(3 + k, 240, 320, eyes[k]);
    OccupancyUpdateOptions o;
    o.mode = OccupancyUpdateMode::kProjective;
    o.max_range = k == 2 ? 0.9 : -1.0;
    const OccupancyUpdateStats st = m.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C, o);
    if (k < 2) EXPECT_GT(st.hit_voxels, 100) << k;
    EXPECT_GT(st.miss_voxels, 1000) << k;  // (view 2: misses only, the table lies beyond)
    // the skip does its work: most of the box lies outside each view
    // (3574-4188 of the 4693 blocks skipped)
    EXPECT_GT(st.skipped_blocks, m.block_count() / 2) << k;
    EXPECT_LT(st.skipped_blocks, m.block_count()) << k;
    reference::projective_update(ref, s.depth_m, s.rows, s.cols, s.K, s.T_W_C, band,
                                 static_cast<float>(o.max_range), {0, 0, 0},
                                 {c.dense_dims[0] - 1, c.dense_dims[1] - 1, c.dense_dims[2] - 1});
    EXPECT_TRUE(same_as_reference(m, ref)) << "after view " << k;
  }
}

// max_range is a ray length in both modes (the projective mode once compared it with the depth
// along z): a plane at z = 0.95 m under max_range = 1 m is a hit on the axis and not touched
// where its points are more than 1 m away.
TEST(Occupancy, ProjectiveMaxRangeIsARayLength) {
  OccupancyMapConfig c;
  c.voxel_size = 0.02;
  c.origin = Eigen::Vector3d(-1.0, -1.0, 0.0);
  c.storage = OccupancyStorage::kDense;
  c.dense_dims = Eigen::Vector3i(100, 100, 60);
  OccupancyMap m(c);
  const int rows = 480, cols = 640;
  CameraIntrinsics K;
  K.fx = K.fy = 500;
  K.cx = 320;
  K.cy = 240;
  std::vector<float> depth(static_cast<std::size_t>(rows) * cols, 0.95f);
  OccupancyUpdateOptions o;
  o.mode = OccupancyUpdateMode::kProjective;
  o.max_range = 1.0;
  m.insert_depth(DepthImage(image_view<const float>(depth.data(), rows, cols)), K,
                 Transform::Identity(), o);
  EXPECT_EQ(m.state(Eigen::Vector3d(0.0, 0.0, 0.95)), VoxelState::kOccupied);
  // pixel (600, 440): the plane's point there is 0.95 * |(0.56, 0.4, 1)| = 1.15 m away
  const Eigen::Vector3d corner(0.56 * 0.95, 0.4 * 0.95, 0.95);
  EXPECT_EQ(m.state(corner), VoxelState::kUnknown);
  EXPECT_EQ(m.state(corner * 0.8), VoxelState::kFree);  // 0.92 m along the ray: a miss
}

TEST(Occupancy, ProjectiveAndRayCarvingAgreeOnMostVoxels) {
  // Not the same semantics (see occupancy.hpp); on a frontal scene they should mostly agree.
  const auto s = testdata::make_synthetic_scene(8);
  OccupancyMap ray(scene_config(OccupancyStorage::kDense)),
      proj(scene_config(OccupancyStorage::kDense));
  OccupancyUpdateOptions o;
  ray.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C, o);
  o.mode = OccupancyUpdateMode::kProjective;
  proj.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C, o);
  std::int64_t both = 0, agree = 0;
  for (const OccupancyVoxel& v : ray.observed_voxels()) {
    const VoxelState b = proj.state_at(v.key);
    if (b == VoxelState::kUnknown) continue;
    ++both;
    agree += b == ray.state_at(v.key);
  }
  ASSERT_GT(both, 10000);
  EXPECT_GT(double(agree) / both, 0.95);
}

TEST(Occupancy, ThreadCountDoesNotChangeBits) {
  const auto s = testdata::make_synthetic_scene(9);
  std::vector<std::vector<OccupancyVoxel>> results;
  for (int threads : {1, 2}) {
    tbb::task_arena arena(threads);
    arena.execute([&] {
      OccupancyMap m(scene_config(OccupancyStorage::kBlockSparse, 0.01));
      m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
      OccupancyUpdateOptions o;
      o.mode = OccupancyUpdateMode::kProjective;
      m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C, o);
      results.push_back(m.observed_voxels());
    });
  }
  EXPECT_TRUE(same_voxels(results[0], results[1]));
  EXPECT_GT(results[0].size(), 100000u);
}

TEST(Occupancy, ClearAndCopy) {
  const auto s = testdata::make_synthetic_scene(10);
  OccupancyMap m(scene_config(OccupancyStorage::kBlockSparse));
  m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
  OccupancyMap copy = m;
  EXPECT_TRUE(same_voxels(copy.observed_voxels(), m.observed_voxels()));
  m.clear();
  EXPECT_EQ(m.observed_voxels().size(), 0u);
  EXPECT_GT(copy.observed_voxels().size(), 1000u);
}

// ---- bad input: error code and the map unchanged ----------------------------------------------

TEST(OccupancyBadInput, Config) {
  OccupancyMapConfig c;
  c.voxel_size = 0;
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "voxel_size"));
  c.voxel_size = -0.01;
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "voxel_size"));
  c.voxel_size = NAN;
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "voxel_size"));
  c.voxel_size = 1e-40;  // positive, but its float inverse is infinite
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "[1e-5, 100]"));
  c.voxel_size = 1e3;
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "voxel_size"));
  c = OccupancyMapConfig{};
  c.model.prob_hit = 1.0;
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "prob_hit"));
  c = OccupancyMapConfig{};
  c.model.clamp_min = 0.99;
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "clamp_min"));
  c = OccupancyMapConfig{};
  c.storage = OccupancyStorage::kDense;
  c.dense_dims = Eigen::Vector3i(1024, 1024, 1024);  // 6 GiB
  c.memory_cap_bytes = std::uint64_t{1} << 30;
  EXPECT_TRUE(
      ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kResourceLimit, "memory_cap_bytes"));
  c.dense_dims = Eigen::Vector3i(0, 8, 8);
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "dense_dims"));
  // The default (block-sparse) map has no CUDA backend: refused whether or not a GPU is there.
  EXPECT_TRUE(ThrowsError(
      [&] { OccupancyMap m(OccupancyMapConfig{}, Device::cuda(0)); },
      built_with_cuda() ? ErrorCode::kUnsupported : ErrorCode::kDeviceUnavailable, "cuda"));
  c = OccupancyMapConfig{};
  c.storage = OccupancyStorage::kDense;
  c.dense_dims = Eigen::Vector3i(8, 8, 8);
  if (!Device::cuda(0).is_available())
    EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c, Device::cuda(0)); },
                            ErrorCode::kDeviceUnavailable, "cuda"));
}

TEST(OccupancyBadInput, UpdatesLeaveTheMapUnchanged) {
  const auto s = testdata::make_synthetic_scene(11);
  OccupancyMap m(scene_config(OccupancyStorage::kBlockSparse));
  m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
  const std::vector<OccupancyVoxel> before = m.observed_voxels();
  const std::int64_t blocks = m.block_count();

  Transform bad = s.T_W_C;
  bad(0, 3) = NAN;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, bad); },
                          ErrorCode::kInvalidArgument, "T_W_C"));
  bad = s.T_W_C;
  bad.linear() *= 2.0;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, bad); },
                          ErrorCode::kInvalidArgument, "T_W_C"));
  bad = s.T_W_C;  // finite as a double, inf as the float the kernels use
  bad(0, 3) = 1e39;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, bad); },
                          ErrorCode::kInvalidArgument, "1e9 m"));
  {
    const std::vector<float> p = {0.1f, 0.1f, 0.1f};
    EXPECT_TRUE(
        ThrowsError([&] { m.insert_points(points_view(p.data(), 1), Eigen::Vector3d(0, 1e39, 0)); },
                    ErrorCode::kInvalidArgument, "sensor_origin_W"));
  }
  CameraIntrinsics K = s.K;
  K.fx = 0;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), K, s.T_W_C); },
                          ErrorCode::kInvalidArgument, "intrinsics.fx"));
  OccupancyUpdateOptions o;
  o.pixel_stride = 0;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C, o); },
                          ErrorCode::kInvalidArgument, "pixel_stride"));
  o.pixel_stride = 65537;  // (added to pixel coordinates in int)
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C, o); },
                          ErrorCode::kInvalidArgument, "pixel_stride"));
  o = {};
  o.max_range = INFINITY;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C, o); },
                          ErrorCode::kInvalidArgument, "max_range"));
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(), s.K, s.T_W_C); },
                          ErrorCode::kInvalidArgument, "depth"));
  const float pts[4] = {0.1f, 0.1f, 0.1f, 0.1f};
  EXPECT_TRUE(ThrowsError(
      [&] {
        m.insert_points(PointsView<const float>(pts, {2, 2}, {2, 1}), Eigen::Vector3d::Zero());
      },
      ErrorCode::kShapeMismatch, "points_W"));
  EXPECT_TRUE(ThrowsError(
      [&] { m.insert_points(points_view<const float>(nullptr, 1), Eigen::Vector3d::Zero()); },
      ErrorCode::kNullPointer, "points_W"));
  EXPECT_TRUE(ThrowsError([&] { m.insert_points(points_view(pts, 1), Eigen::Vector3d(NAN, 0, 0)); },
                          ErrorCode::kInvalidArgument, "sensor_origin_W"));
  o = {};
  o.mode = OccupancyUpdateMode::kProjective;
  EXPECT_TRUE(ThrowsError([&] { m.insert_points(points_view(pts, 1), Eigen::Vector3d::Zero(), o); },
                          ErrorCode::kInvalidArgument, "kProjective"));
  // Values the kernels take in float, bounded so that the float is what was meant (a review
  // found each of these accepted: max_range 1e-46 became 0, "no limit"; 1e300 inf; a band or a
  // depth scale of 1e39 inf, every voxel in view a hit or a miss; fx 1e39 sent every ray along
  // the axis).
  for (const double r : {1e-46, 1e-7, 1e300}) {
    o = {};
    o.max_range = r;
    EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C, o); },
                            ErrorCode::kInvalidArgument, "max_range"))
        << r;
  }
  o = {};
  o.mode = OccupancyUpdateMode::kProjective;
  o.projective_band = 1e39;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C, o); },
                          ErrorCode::kInvalidArgument, "projective_band"));
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16(), 1e39), s.K, s.T_W_C); },
                          ErrorCode::kInvalidArgument, "depth_scale"));
  K = s.K;
  K.fx = 1e39;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), K, s.T_W_C); },
                          ErrorCode::kInvalidArgument, "intrinsics.fx"));
  K = s.K;
  K.cy = -1e20;
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), K, s.T_W_C); },
                          ErrorCode::kInvalidArgument, "intrinsics.cy"));
  // A sensor whose voxel lies beyond the key range (2^20 voxels: 21 km at 2 cm) has no rays to
  // trace; the update did nothing and reported success.
  {
    const std::vector<float> p = {0.1f, 0.1f, 0.1f};
    EXPECT_TRUE(ThrowsError(
        [&] { m.insert_points(points_view(p.data(), 1), Eigen::Vector3d(25000, 0, 0)); },
        ErrorCode::kInvalidArgument, "key range"));
    bad = s.T_W_C;
    bad(2, 3) = -25000;
    EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, bad); },
                            ErrorCode::kInvalidArgument, "key range"));
  }
  EXPECT_TRUE(same_voxels(before, m.observed_voxels()));
  EXPECT_EQ(blocks, m.block_count());
}

// The configuration's float values and sizes: an origin beyond 1e9 m (inf as the store's float)
// and a sparse cap that holds no block are refused.
TEST(OccupancyBadInput, ConfigBounds) {
  OccupancyMapConfig c;
  c.origin = Eigen::Vector3d(1e39, 0, 0);
  EXPECT_TRUE(
      ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "config.origin"));
  c = OccupancyMapConfig{};
  c.memory_cap_bytes = 14000;  // below 12 KiB + one block (2,244 B)
  EXPECT_TRUE(
      ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "memory_cap_bytes"));
  c.memory_cap_bytes = 14532;
  EXPECT_NO_THROW(OccupancyMap m(c));
  // A block-sparse origin 2^20 voxels or more from the world origin: its float world keys would
  // step by several voxels (1e6 m at 1 cm: 6; a review finding). Just inside is accepted.
  c = OccupancyMapConfig{};
  c.voxel_size = 0.01;
  c.origin = Eigen::Vector3d(0, 1e6, 0);
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument,
                          std::vector<std::string>{"config.origin[1]", "local frame"}));
  c.origin = Eigen::Vector3d(0, 0, -10485.76);  // exactly 2^20 voxels
  EXPECT_TRUE(
      ThrowsError([&] { OccupancyMap m(c); }, ErrorCode::kInvalidArgument, "config.origin[2]"));
  c.origin = Eigen::Vector3d(10485.0, 0, -10485.0);
  EXPECT_NO_THROW(OccupancyMap m(c));
  InstanceMapConfig ic;
  ic.background.origin = Eigen::Vector3d(2e6, 0, 0);
  EXPECT_TRUE(ThrowsError([&] { InstanceMap m(ic); }, ErrorCode::kInvalidArgument, "origin"));
  // The background passes at 1 cm, its instance grids at 1 mm do not: refused when the map is
  // made, not at the first instance.
  ic.background.voxel_size = 0.01;
  ic.background.origin = Eigen::Vector3d(2000, 0, 0);
  ic.instance_voxel_size = 0.001;
  EXPECT_TRUE(ThrowsError([&] { InstanceMap m(ic); }, ErrorCode::kInvalidArgument,
                          std::vector<std::string>{"instance grids", "config.origin[0]"}));
  ic.instance_voxel_size = 0.002;
  EXPECT_NO_THROW(InstanceMap m(ic));
}

// memory_bytes() reports the arrays' capacity, and that stays within the cap: growing a sparse
// map once held twice the first update's voxels (the vectors' doubling), past the cap.
TEST(Occupancy, SparseMemoryStaysWithinTheCap) {
  const auto s = testdata::make_synthetic_scene(12);
  OccupancyMapConfig c = scene_config(OccupancyStorage::kBlockSparse);
  Transform moved = s.T_W_C;
  moved.translation() += Eigen::Vector3d(0.05, 0.03, 0.0);
  OccupancyMap probe(c);
  probe.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
  const std::int64_t first = probe.block_count();
  probe.insert_depth(DepthImage(s.depth_u16()), s.K, moved);
  const std::int64_t both = probe.block_count();
  ASSERT_GT(both, first);
  ASSERT_LT(both, 2 * first) << "the second view must add fewer blocks than the first holds";
  c.memory_cap_bytes = static_cast<std::uint64_t>(both + 8) * (512 * 4 + 128 + 68) + 1024 * 12;
  OccupancyMap m(c);
  m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
  EXPECT_LE(m.memory_bytes(), c.memory_cap_bytes);
  m.insert_depth(DepthImage(s.depth_u16()), s.K, moved);
  EXPECT_EQ(m.block_count(), both);
  EXPECT_LE(m.memory_bytes(), c.memory_cap_bytes);
}

TEST(OccupancyBadInput, SparseGrowthPastTheCapIsRefusedUnchanged) {
  const auto s = testdata::make_synthetic_scene(12);
  OccupancyMapConfig c = scene_config(OccupancyStorage::kBlockSparse);
  OccupancyMap probe(c);
  probe.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
  // A cap that holds the first view's blocks but not a second, shifted view's.
  // bytes per block (voxels, table), and the block table's first 1024 slots
  c.memory_cap_bytes = probe.block_count() * (512 * 4 + 128 + 68) + 1024 * 12 + 10;
  OccupancyMap m(c);
  m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
  EXPECT_EQ(m.block_count(), probe.block_count());
  const std::vector<OccupancyVoxel> before = m.observed_voxels();
  Transform moved = s.T_W_C;
  moved.translation() += Eigen::Vector3d(0.5, 0.3, 0.2);
  EXPECT_TRUE(ThrowsError([&] { m.insert_depth(DepthImage(s.depth_u16()), s.K, moved); },
                          ErrorCode::kResourceLimit, "memory_cap_bytes"));
  EXPECT_EQ(m.block_count(), probe.block_count());
  EXPECT_TRUE(same_voxels(before, m.observed_voxels()));
  // The map still works after the refusal.
  m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
  EXPECT_EQ(m.block_count(), probe.block_count());
}

// The key range is |i| < 2^20 on every path: a point floored to -2^20 was inserted (and listed)
// but state() and key_of() did not know the voxel (found by a review).
TEST(Occupancy, KeyRangeEdgeIsTheSameForInsertAndLookup) {
  OccupancyMapConfig c;
  c.voxel_size = 1.0;
  c.origin = Eigen::Vector3d::Zero();
  OccupancyMap m(c);
  const std::vector<float> p = {-1048575.5f, 0.5f, 0.5f, -1048574.5f, 0.5f, 0.5f};
  m.insert_points(points_view(p.data(), 2), Eigen::Vector3d(-1048570.5, 0.5, 0.5));
  for (const OccupancyVoxel& v : m.observed_voxels()) {
    EXPECT_GT(v.key.x(), -1048576) << "a voxel outside the key range was written";
    EXPECT_NE(m.state_at(v.key), VoxelState::kUnknown) << v.key.transpose();
  }
  EXPECT_EQ(m.state_at(Eigen::Vector3i(-1048575, 0, 0)), VoxelState::kOccupied);
  EXPECT_TRUE(ThrowsError([&] { m.key_of(Eigen::Vector3d(-1048575.5, 0.5, 0.5)); },
                          ErrorCode::kInvalidArgument, "key range"));
}

TEST(OccupancyBadInput, OctomapExport) {
  OccupancyMapConfig c;
  c.origin = Eigen::Vector3d(0.005, 0, 0);  // not a multiple of 2 cm
  OccupancyMap m(c);
  if (!OccupancyMap::octomap_export_available()) {
    EXPECT_TRUE(ThrowsError(
        [&] { m.save_octomap_bt(testdata::unique_temp_path(::testing::TempDir(), "x.bt")); },
        ErrorCode::kUnsupported, "liboctomap"));
    return;
  }
  EXPECT_TRUE(ThrowsError(
      [&] { m.save_octomap_bt(testdata::unique_temp_path(::testing::TempDir(), "x.bt")); },
      ErrorCode::kInvalidArgument, "origin"));
  OccupancyMap ok{OccupancyMapConfig{}};
  EXPECT_TRUE(ThrowsError([&] { ok.save_octomap_bt("/nonexistent-dir/x.bt"); }, ErrorCode::kIoError,
                          "/nonexistent-dir/x.bt"));
}

TEST(Occupancy, EarlyExitIsThreadIndependentAndCloseToExact) {
  const auto s = testdata::make_synthetic_scene(13);
  std::vector<std::vector<OccupancyVoxel>> results;
  OccupancyUpdateOptions o;
  o.early_exit = true;
  for (int threads : {1, 2}) {
    tbb::task_arena arena(threads);
    arena.execute([&] {
      OccupancyMap m(scene_config(OccupancyStorage::kBlockSparse, 0.01));
      m.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C, o);
      results.push_back(m.observed_voxels());
    });
  }
  EXPECT_TRUE(same_voxels(results[0], results[1]));
  OccupancyMap exact(scene_config(OccupancyStorage::kBlockSparse, 0.01));
  exact.insert_depth(DepthImage(s.depth_u16()), s.K, s.T_W_C);
  std::int64_t both = 0, agree = 0;
  for (const OccupancyVoxel& v : results[0]) {
    const float l = exact.log_odds_at(v.key);
    if (std::isnan(l)) continue;
    ++both;
    agree += (l > 0) == (v.log_odds > 0);
  }
  const std::int64_t n_exact = static_cast<std::int64_t>(exact.observed_voxels().size());
  EXPECT_EQ(agree, both);  // one update: the same hits, misses only where observed
  EXPECT_GT(double(both) / double(n_exact), 0.97) << both << " of " << n_exact;
}

// Rays that stress the block-by-block traversal of the carving pass: sensors and end points exactly
// on block faces, edges and corners (voxel 1/8 m, so every coordinate below is exact), rays along
// one axis or a block diagonal, negative keys, and rays crossing tens of 8^3 blocks; dense boxes
// that the rays leave and re-enter; against the scalar reference, with 1 and 2 threads.
TEST(Occupancy, BlockBoundaryRaysMatchReferenceBitExact) {
  std::mt19937 rng(17);
  std::uniform_int_distribution<int> face(-20, 20);  // block faces, x8 voxels
  std::uniform_real_distribution<float> U(-300.f, 300.f);
  // Sensor origins in voxel units: a block corner, a negative corner, a face, a block centre, a
  // voxel centre next to a face.
  const float origins[][3] = {
      {0, 0, 0}, {-8, -16, 8}, {16, 3.5f, -0.25f}, {4, 4, 4}, {7.5f, -8.5f, 0.5f}};
  std::vector<std::vector<float>> clouds;  // per origin, voxel units
  for (const auto& o : origins) {
    std::vector<float> c;
    auto add = [&](float x, float y, float z) { c.insert(c.end(), {x, y, z}); };
    for (float L : {1.f, 7.f, 8.f, 8.5f, 16.f, 64.f, 200.f, 255.5f})  // along each axis, both ways
      for (int a = 0; a < 3; ++a)
        for (float sgn : {1.f, -1.f}) {
          float p[3] = {o[0], o[1], o[2]};
          p[a] += sgn * L;
          add(p[0], p[1], p[2]);
        }
    for (float t : {8.f, 24.f, 64.f, 120.f}) {  // diagonals through block corners and edges
      add(o[0] + t, o[1] + t, o[2] + t);
      add(o[0] - t, o[1] + t, o[2] - t);
      add(o[0] + t, o[1] - t, o[2]);
      add(o[0], o[1] - t, o[2] - t);
    }
    for (int i = 0; i < 300; ++i) {  // ends on block faces, edges and corners
      float p[3] = {U(rng), U(rng), U(rng)};
      for (int a = 0; a < 3; ++a)
        if ((i >> a) & 1) p[a] = 8.0f * face(rng);
      add(p[0], p[1], p[2]);
    }
    for (int i = 0; i < 300; ++i) add(U(rng), U(rng), U(rng));  // long rays, many blocks
    clouds.push_back(c);
  }
  const float voxel = 0.125f;
  for (OccupancyStorage st : {OccupancyStorage::kBlockSparse, OccupancyStorage::kDense})
    for (bool discretize : {false, true})
      for (double max_range : {-1.0, 12.0}) {
        OccupancyMapConfig c;
        c.voxel_size = voxel;
        c.storage = st;
        if (st == OccupancyStorage::kDense) {
          // Keys shifted by 4 blocks; the rays leave the 12-block box and come back in.
          c.origin = Eigen::Vector3d(-4, -4, -4);
          c.dense_dims = Eigen::Vector3i(96, 96, 96);
        }
        std::vector<std::vector<OccupancyVoxel>> got;
        reference::RefOccupancy ref(c);
        for (int threads : {1, 2}) {
          tbb::task_arena arena(threads);
          arena.execute([&] {
            OccupancyMap m(c);
            OccupancyUpdateOptions o;
            o.discretize = discretize;
            o.max_range = max_range;
            for (std::size_t k = 0; k < clouds.size(); ++k) {
              std::vector<float> pts(clouds[k]);
              for (float& v : pts) v *= voxel;
              const float org[3] = {origins[k][0] * voxel, origins[k][1] * voxel,
                                    origins[k][2] * voxel};
              m.insert_points(points_view(pts.data(), pts.size() / 3),
                              Eigen::Vector3d(org[0], org[1], org[2]), o);
              if (threads == 1)
                reference::insert_points(ref, pts, org, static_cast<float>(max_range), discretize);
            }
            if (threads == 1)
              EXPECT_TRUE(same_as_reference(m, ref))
                  << "dense " << (st == OccupancyStorage::kDense) << " discretize " << discretize
                  << " max_range " << max_range;
            got.push_back(m.observed_voxels());
          });
        }
        EXPECT_TRUE(same_voxels(got[0], got[1]));
        EXPECT_GT(got[0].size(), 1000u);
        if (discretize || max_range > 0) continue;
        // The carving pass's SIMD width (16, 8, 4 lanes) does not change the result.
        for (std::int64_t t : testdata::usable_x86_vector_targets()) {
          const testdata::ForceSimdTarget force(t);
          OccupancyMap m(c);
          for (std::size_t k = 0; k < clouds.size(); ++k) {
            std::vector<float> pts(clouds[k]);
            for (float& v : pts) v *= voxel;
            m.insert_points(points_view(pts.data(), pts.size() / 3),
                            Eigen::Vector3d(origins[k][0], origins[k][1], origins[k][2]) * voxel);
          }
          EXPECT_TRUE(same_voxels(got[0], m.observed_voxels())) << hwy::TargetName(t);
        }
      }
  // A few long rays in a sparse map: their bounding box is too large for the carving pass's block
  // table, so every block is looked up one by one.
  OccupancyMapConfig c;
  c.voxel_size = voxel;
  OccupancyMap m(c);
  reference::RefOccupancy ref(c);
  const float org[3] = {0.5f * voxel, -8 * voxel, 16 * voxel};
  std::vector<float> pts;
  for (const float* p : {origins[0], origins[1]})
    for (float sgn : {1.f, -1.f})
      for (float L : {400.f, 520.f})
        for (float v : {p[0] + sgn * L, p[1] + L, p[2] - sgn * 0.75f * L}) pts.push_back(v * voxel);
  m.insert_points(points_view(pts.data(), pts.size() / 3), Eigen::Vector3d(org[0], org[1], org[2]));
  reference::insert_points(ref, pts, org, -1.0f, false);
  EXPECT_TRUE(same_as_reference(m, ref)) << "sparse, no block table";
  EXPECT_GT(ref.L.size(), 2000u);
}

// The sparse allocation pass's block walks (SIMD lanes = rays, skipping blocks the store has)
// give the block collector each new block first where the scalar loop does, so the merged new
// blocks are the same, in the same order, on every target: against an empty store and one that
// holds some of the blocks, on rays through block faces, edges and corners, along axes and
// diagonals, long ones (up to ~100 blocks), short ones inside the start block, from a first ray
// off the batch grid; and a sparse map's block order after an update of such rays is the same.
TEST(Occupancy, AllocationBlockWalksSameOnEveryTarget) {
  if (!testdata::scalar_target_usable()) GTEST_SKIP() << "no HWY_SCALAR target compiled";
  const std::vector<std::int64_t> targets = testdata::usable_x86_vector_targets();
  if (targets.empty()) GTEST_SKIP() << "no x86 SIMD target compiled and supported";
  std::mt19937 rng(5);
  std::uniform_int_distribution<int> face(-40, 40);
  std::uniform_real_distribution<float> U(-400.f, 400.f), u(-3.f, 3.f);
  const float origins[][3] = {
      {0, 0, 0}, {-8, -16, 8}, {16, 3.5f, -0.25f}, {4, 4, 4}, {7.5f, -8.5f, 0.5f}};
  const float inv_edge = 1.0f / 8.0f;
  std::int64_t total = 0;
  for (const auto& o : origins) {
    std::vector<float> q;  // end points, voxel units
    auto add = [&](float x, float y, float z) { q.insert(q.end(), {x, y, z}); };
    for (float L : {1.f, 7.f, 8.f, 8.5f, 16.f, 64.f, 200.f, 255.5f, 800.f})
      for (int a = 0; a < 3; ++a)
        for (float sgn : {1.f, -1.f}) {
          float p[3] = {o[0], o[1], o[2]};
          p[a] += sgn * L;
          add(p[0], p[1], p[2]);
        }
    for (float t : {8.f, 24.f, 64.f, 120.f, 400.f}) {
      add(o[0] + t, o[1] + t, o[2] + t);
      add(o[0] - t, o[1] + t, o[2] - t);
      add(o[0] + t, o[1] - t, o[2]);
      add(o[0], o[1] - t, o[2] - t);
    }
    for (int i = 0; i < 1500; ++i) {
      float p[3] = {U(rng), U(rng), U(rng)};
      for (int a = 0; a < 3; ++a)
        if ((i >> a) & 1) p[a] = 8.0f * face(rng);
      if (i % 7 == 0)
        for (int a = 0; a < 3; ++a) p[a] = o[a] + u(rng);  // short, often in the start block
      add(p[0], p[1], p[2]);
    }
    const std::int64_t n = static_cast<std::int64_t>(q.size() / 3);
    const float c0[3] = {o[0] * inv_edge, o[1] * inv_edge, o[2] * inv_edge};
    // Rays up to 260 voxels long, for the maps (to keep them small).
    std::vector<float> near;
    for (std::size_t j = 0; j < q.size(); j += 3)
      if (std::abs(q[j] - o[0]) < 260 && std::abs(q[j + 1] - o[1]) < 260 &&
          std::abs(q[j + 2] - o[2]) < 260)
        near.insert(near.end(), q.begin() + j, q.begin() + j + 3);
    const double voxel = 0.125;
    OccupancyMapConfig c;
    c.voxel_size = voxel;
    const Eigen::Vector3d org(o[0] * voxel, o[1] * voxel, o[2] * voxel);
    auto world = [&](const std::vector<float>& v, std::size_t count) {
      std::vector<float> w(v.begin(), v.begin() + 3 * count);
      for (float& x : w) x *= static_cast<float>(voxel);
      return w;
    };
    // The new blocks of the walks of rays [begin, end) after merge_new_blocks (first-added
    // order, duplicates dropped), against a store, on target t. With `listed`, the walks share a
    // first-listed table (as allocate_for_rays builds it; an empty store gets the rays' box) in
    // two chunks, the later chunk walked first, merged in chunk order.
    auto new_blocks = [&](const cpu::OccupancyStore& st, const std::vector<float>& rays,
                          std::int64_t begin, std::int64_t t, bool listed = false) {
      static const std::int32_t kNoBlock = -1;
      const testdata::ForceSimdTarget force(t);
      cpu::BlockWindow win;
      std::vector<std::int32_t> table;
      if (!cpu::block_window(st, o, rays, win, table)) {
        win = cpu::BlockWindow{};
        win.table = &kNoBlock;
        if (listed) {
          table.assign(static_cast<std::size_t>(cpu::ray_block_box(o, rays, win)), -1);
          win.table = table.data();
        }
      }
      const std::int64_t end = static_cast<std::int64_t>(rays.size() / 3);
      const std::int64_t mid = begin + (end - begin) / 3;
      cpu::BlockCollector col[2];
      if (listed) {
        std::vector<std::int32_t> first(table.size() + 1, std::numeric_limits<std::int32_t>::max());
        for (std::size_t i = 0; i < table.size(); ++i)
          if (table[i] >= 0) first[i] = -1;
        for (int k : {listed == 1 ? 1 : 0, listed == 1 ? 0 : 1})
          cpu::collect_ray_blocks(st, win, c0, rays.data(), inv_edge, k ? mid : begin,
                                  k ? end : mid, col[k], first.data());
      } else {
        cpu::collect_ray_blocks(st, win, c0, rays.data(), inv_edge, begin, end, col[0], nullptr);
      }
      std::vector<std::uint64_t> out;
      std::set<std::uint64_t> seen;
      for (const cpu::BlockCollector& cc : col)
        for (std::uint64_t k : cc.keys)
          if (seen.insert(k).second) out.push_back(k);
      return out;
    };
    // Stores: empty, and one holding the blocks of a third of the short rays (which the walks
    // skip).
    const std::vector<float> third = world(near, near.size() / 9);
    OccupancyMap part(c);
    part.insert_points(points_view(third.data(), third.size() / 3), org);
    const cpu::OccupancyStore empty;
    std::size_t fresh = 0, rest = 0;
    const cpu::OccupancyStore* part_store = &part.impl().store;
    for (const cpu::OccupancyStore* st : {&empty, part_store})
      for (std::int64_t begin : {std::int64_t{0}, std::int64_t{37}}) {
        const std::vector<std::uint64_t> want = new_blocks(*st, q, begin, HWY_SCALAR);
        for (std::int64_t t : targets)
          for (int listed : {0, 1, 2})
            EXPECT_TRUE(new_blocks(*st, q, begin, t, listed) == want)
                << hwy::TargetName(t) << " origin " << o[0] << " " << o[1] << " " << o[2]
                << " store of " << st->block_count() << " blocks, first ray " << begin
                << (listed ? ", first-listed table" : "") << (listed == 1 ? ", reversed" : "");
        (st == &empty ? fresh : rest) += want.size();
        total += static_cast<std::int64_t>(want.size());
      }
    EXPECT_LT(rest, fresh);  // the walks skipped blocks of the store
    EXPECT_GT(rest, 0u);
    // The map: the same blocks in the same order, the same voxels.
    std::set<std::uint64_t> alloc = {kernels::occ_pack_block(
        kernels::occ_floor(c0[0]), kernels::occ_floor(c0[1]), kernels::occ_floor(c0[2]))};
    for (std::uint64_t k : new_blocks(empty, near, 0, HWY_SCALAR)) alloc.insert(k);
    const std::size_t n_alloc = alloc.size();
    const std::vector<float> pts = world(near, near.size() / 3);
    OccupancyMap ref(c);
    {
      const testdata::ForceSimdTarget force(HWY_SCALAR);
      ref.insert_points(points_view(pts.data(), pts.size() / 3), org);
    }
    for (std::int64_t t : targets) {
      OccupancyMap m(c);
      {
        const testdata::ForceSimdTarget force(t);
        m.insert_points(points_view(pts.data(), pts.size() / 3), org);
      }
      // The blocks of the allocation pass come first, in its order; after them those the carving
      // pass adds for voxels the coarse walks missed (its overflow list, whose order already
      // differs between targets: compared as a set).
      const auto& A = m.impl().store.block_keys;
      const auto& B = ref.impl().store.block_keys;
      ASSERT_EQ(A.size(), B.size()) << hwy::TargetName(t);
      ASSERT_LE(n_alloc, A.size());
      EXPECT_TRUE(std::equal(A.begin(), A.begin() + n_alloc, B.begin())) << hwy::TargetName(t);
      std::vector<std::uint64_t> ta(A.begin() + n_alloc, A.end()), tb(B.begin() + n_alloc, B.end());
      std::sort(ta.begin(), ta.end());
      std::sort(tb.begin(), tb.end());
      EXPECT_TRUE(ta == tb) << hwy::TargetName(t);
      EXPECT_TRUE(same_voxels(m.observed_voxels(), ref.observed_voxels())) << hwy::TargetName(t);
    }
  }
  EXPECT_GT(total, 100000);
}

// allocate_for_rays's first-listed tables in a whole update: rays short enough for the tables
// (the rays' block box under 2^18 cells) and enough of them for several chunks, into a fresh map
// and then, from another origin, into the same map (the tables start from its block table). The
// allocation pass's new blocks must come in the scalar loop's order on every target, the
// carving's overflow blocks after them as the same set, and the voxels must be the same. (This
// guards the tables' set-up in allocate_for_rays: marking every other cell as held fails it. The
// drop rule itself is AllocationBlockWalksSameOnEveryTarget's: a coherent fan's rays reach their
// shared blocks in ray order, so a rule that also drops blocks of later rays passes here.)
TEST(Occupancy, AllocationFirstListedTablesKeepTheBlockOrder) {
  if (!testdata::scalar_target_usable()) GTEST_SKIP() << "no HWY_SCALAR target compiled";
  const std::vector<std::int64_t> targets = testdata::usable_x86_vector_targets();
  if (targets.empty()) GTEST_SKIP() << "no x86 SIMD target compiled and supported";
  const float voxel = 0.125f;
  const float inv_edge = 1.0f / static_cast<float>(kernels::kOccBlockEdge);
  std::mt19937 rng(17);
  std::uniform_real_distribution<float> jitter(-0.5f, 0.5f);
  const float origins[2][3] = {{3.3f, -2.7f, 1.1f}, {-20.f, 16.f, 8.f}};
  // rays (voxel units) of update k: a sensor's fan in row order (neighbouring rays share most of
  // their blocks, as a depth image's do) onto a wavy surface 60-110 voxels away, every 7th end
  // point moved onto a block face
  std::vector<float> rays[2];
  for (int k = 0; k < 2; ++k)
    for (int v = 0; v < 50; ++v)
      for (int u = 0; u < 60; ++u) {
        const float dx = (u - 30) / 40.0f, dy = (v - 25) / 40.0f;
        const float r = 85.0f + 25.0f * std::sin(0.2f * u + k) * std::cos(0.15f * v) + jitter(rng);
        float p[3] = {origins[k][0] + r * dx, origins[k][1] + r * dy, origins[k][2] + r};
        if ((u + v) % 7 == 0) p[(u + v) % 3] = 8.0f * std::round(p[(u + v) % 3] / 8.0f);
        rays[k].insert(rays[k].end(), p, p + 3);
      }
  // The allocation pass's new blocks by the scalar loop against store st (the sensor's block
  // first, then the rays' walks, duplicates and the store's blocks dropped).
  auto scalar_alloc = [&](const cpu::OccupancyStore& st, int k) {
    const testdata::ForceSimdTarget force(HWY_SCALAR);
    const float* o = origins[k];
    const float c0[3] = {o[0] * inv_edge, o[1] * inv_edge, o[2] * inv_edge};
    cpu::BlockCollector col;
    col.add(st, kernels::occ_floor(c0[0]), kernels::occ_floor(c0[1]), kernels::occ_floor(c0[2]));
    static const std::int32_t kNoBlock = -1;
    cpu::BlockWindow win;
    win.table = &kNoBlock;
    cpu::collect_ray_blocks(st, win, c0, rays[k].data(), inv_edge, 0,
                            static_cast<std::int64_t>(rays[k].size() / 3), col, nullptr);
    std::vector<std::uint64_t> out;
    std::set<std::uint64_t> seen;
    for (std::uint64_t key : col.keys)
      if (seen.insert(key).second) out.push_back(key);
    return out;
  };
  {  // the premise: tables in use (box under 2^18 cells), several chunks
    cpu::BlockWindow win;
    EXPECT_LE(cpu::ray_block_box(origins[0], rays[0], win), std::int64_t{1} << 18);
    EXPECT_GE(rays[0].size() / 3, 2048u);
  }
  OccupancyMapConfig c;
  c.voxel_size = voxel;
  auto insert = [&](OccupancyMap& m, int k, std::int64_t t) {
    std::vector<float> w(rays[k]);
    for (float& x : w) x *= voxel;
    const testdata::ForceSimdTarget force(t);
    m.insert_points(
        points_view(w.data(), w.size() / 3),
        Eigen::Vector3d(origins[k][0] * voxel, origins[k][1] * voxel, origins[k][2] * voxel));
  };
  OccupancyMap ref(c);
  std::vector<std::uint64_t> want[2];
  std::size_t before[3] = {0, 0, 0};  // blocks before update k (and after the last)
  for (int k = 0; k < 2; ++k) {
    want[k] = scalar_alloc(ref.impl().store, k);
    insert(ref, k, HWY_SCALAR);
    before[k + 1] = ref.impl().store.block_keys.size();
    ASSERT_LE(before[k] + want[k].size(), before[k + 1]);
  }
  EXPECT_GT(want[0].size(), 300u);
  EXPECT_GT(want[1].size(), 50u);  // the second update adds blocks to a map that has some
  for (std::int64_t t : targets) {
    OccupancyMap m(c);
    for (int k = 0; k < 2; ++k) {
      insert(m, k, t);
      const auto& A = m.impl().store.block_keys;
      ASSERT_EQ(A.size(), before[k + 1]) << hwy::TargetName(t) << " update " << k;
      EXPECT_TRUE(std::equal(want[k].begin(), want[k].end(), A.begin() + before[k]))
          << hwy::TargetName(t) << " update " << k;
      std::vector<std::uint64_t> ta(A.begin() + before[k] + want[k].size(), A.end()),
          tb(ref.impl().store.block_keys.begin() + before[k] + want[k].size(),
             ref.impl().store.block_keys.begin() + before[k + 1]);
      std::sort(ta.begin(), ta.end());
      std::sort(tb.begin(), tb.end());
      EXPECT_TRUE(ta == tb) << hwy::TargetName(t) << " update " << k;
    }
    EXPECT_TRUE(same_voxels(m.observed_voxels(), ref.observed_voxels())) << hwy::TargetName(t);
  }
}

TEST(Occupancy, SupportsCpuAndDenseCuda) {
  for (Op op : {Op::kOccupancyUpdate, Op::kInstanceFusion, Op::kSurroundingGrids})
    EXPECT_TRUE(supports(op, Device::cpu())) << to_string(op);
  // Dense maps have a CUDA backend (tests/test_occupancy_cuda.cpp); instance maps do not.
  EXPECT_EQ(supports(Op::kOccupancyUpdate, Device::cuda(0)), built_with_cuda());
  EXPECT_FALSE(supports(Op::kInstanceFusion, Device::cuda(0)));
  EXPECT_FALSE(supports(Op::kSurroundingGrids, Device::cuda(0)));
  EXPECT_STREQ(to_string(Op::kOccupancyUpdate), "occupancy_update");
  EXPECT_STREQ(to_string(Op::kInstanceFusion), "instance_fusion");
  EXPECT_STREQ(to_string(Op::kSurroundingGrids), "surrounding_grids");
}

// Unknown enum values are refused: an update mode (insert_points carved rays with it, insert_depth
// ran projective) and a storage (it became block-sparse); found by the session's diff review.
TEST(Occupancy, UnknownModeAndStorageAreRefused) {
  OccupancyMapConfig bad;
  bad.storage = static_cast<OccupancyStorage>(5);
  EXPECT_TRUE(
      ThrowsError([&] { OccupancyMap m(bad); }, ErrorCode::kInvalidArgument, "config.storage"));
  OccupancyMap m{OccupancyMapConfig{}};
  const std::vector<float> pts = {0.5f, 0.0f, 0.0f};
  OccupancyUpdateOptions o;
  o.mode = static_cast<OccupancyUpdateMode>(3);
  EXPECT_TRUE(ThrowsError(
      [&] { m.insert_points(points_view<const float>(pts.data(), 1), Eigen::Vector3d::Zero(), o); },
      ErrorCode::kInvalidArgument, "options.mode"));
  EXPECT_EQ(m.observed_voxels().size(), 0u);
}
