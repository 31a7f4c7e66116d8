// OccupancyMap vs OctoMap (Debian liboctomap) on the real 7-Scenes frames: same float points,
// same sensor origins, same 2 cm resolution, insertPointCloud semantics on both sides.
// Agreement of occupied/free on the voxels both observed must be >= 99 %. The remaining
// differences come from voxel keys: OctoMap computes floor(x / res) in double from the float
// point, pilekit floor((x - o) * (1/res)) in float, so a point within ~1e-7 m of a voxel face can
// land in the neighbouring voxel, and its ray then passes slightly different voxels; the DDA's
// tMax is double in OctoMap, float here, which moves ties along the ray the same way.

#include <gtest/gtest.h>

#include <cstdio>

#include "support/data.hpp"
#include "support/file_bytes.hpp"

#ifdef PILEKIT_HAVE_OCTOMAP
#include <octomap/OcTree.h>
#endif

using namespace pilekit;

#ifdef PILEKIT_HAVE_OCTOMAP
namespace {

struct Cloud {
  std::vector<float> xyz;
  Eigen::Vector3d origin;
};

std::vector<Cloud> kitchen_clouds(int every, int stride) {
  std::vector<Cloud> out;
  const std::string dir = testdata::sevenscenes_dir();
  const auto frames = testdata::load_rgbd_folder(dir);
  const CameraIntrinsics K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
  for (std::size_t i = 0; i < frames.size(); i += every) {
    const auto& f = frames[i];
    Cloud c;
    c.origin = f.T_W_C.translation();
    c.xyz = testdata::world_points(f, K, stride);
    out.push_back(std::move(c));
  }
  return out;
}

struct Agreement {
  std::int64_t both = 0, agree = 0, identical = 0, only_pilekit = 0, occ_mismatch = 0,
               free_mismatch = 0;
  double max_abs_logodds_diff_agreeing = 0;
};

Agreement compare(const OccupancyMap& m, const octomap::OcTree& tree) {
  Agreement a;
  for (const OccupancyVoxel& v : m.observed_voxels()) {
    const Eigen::Vector3d c = m.center_of(v.key);
    const octomap::OcTreeNode* n = tree.search(c.x(), c.y(), c.z());
    if (!n) {
      ++a.only_pilekit;
      continue;
    }
    ++a.both;
    const bool occ_p = m.state_at(v.key) == VoxelState::kOccupied;
    const bool occ_o = tree.isNodeOccupied(n);
    a.identical += n->getLogOdds() == v.log_odds;
    if (occ_p == occ_o) {
      ++a.agree;
      a.max_abs_logodds_diff_agreeing =
          std::max(a.max_abs_logodds_diff_agreeing, double(std::abs(n->getLogOdds() - v.log_odds)));
    } else if (occ_p) {
      ++a.occ_mismatch;
    } else {
      ++a.free_mismatch;
    }
  }
  return a;
}

}  // namespace
#endif

TEST(OccupancyOctoMap, SevenScenesAgreementAtLeast99Percent) {
#ifndef PILEKIT_HAVE_OCTOMAP
  GTEST_SKIP() << "OctoMap not found at configure time";
#else
  if (testdata::sevenscenes_dir().empty()) GTEST_SKIP() << "7-Scenes data not found (PILEKIT_DATA)";
  const std::vector<Cloud> clouds = kitchen_clouds(4, 2);  // 9 frames, ~67k points each
  ASSERT_GE(clouds.size(), 5u);
  for (int variant = 0; variant < 3; ++variant) {
    const bool discretize = variant == 1, early_exit = variant == 2;
    OccupancyMapConfig c;
    c.voxel_size = 0.02;  // origin 0: voxels coincide with OctoMap's cells
    OccupancyMap m(c);
    octomap::OcTree tree(0.02);
    if (variant == 0)
      std::printf(
          "[ OctoMap ] liboctomap's built-in model (log-odds): hit %.4f miss %.4f clamp "
          "[%.4f, %.4f]; set to the probabilities 0.7 / 0.4 / 0.12 / 0.97 for this test\n",
          tree.getProbHitLog(), tree.getProbMissLog(), tree.getClampingThresMinLog(),
          tree.getClampingThresMaxLog());
    tree.setProbHit(c.model.prob_hit);
    tree.setProbMiss(c.model.prob_miss);
    tree.setClampingThresMin(c.model.clamp_min);
    tree.setClampingThresMax(c.model.clamp_max);
    OccupancyUpdateOptions o;
    o.discretize = discretize;
    o.early_exit = early_exit;
    std::int64_t total_points = 0;
    for (const Cloud& cl : clouds) {
      m.insert_points(points_view(cl.xyz.data(), cl.xyz.size() / 3), cl.origin, o);
      octomap::Pointcloud pc;
      for (std::size_t i = 0; i + 2 < cl.xyz.size(); i += 3)
        pc.push_back(cl.xyz[i], cl.xyz[i + 1], cl.xyz[i + 2]);
      tree.insertPointCloud(
          pc, octomap::point3d(float(cl.origin[0]), float(cl.origin[1]), float(cl.origin[2])), -1,
          false, discretize);
      total_points += static_cast<std::int64_t>(pc.size());
    }
    const Agreement a = compare(m, tree);
    const double frac = double(a.agree) / double(a.both);
    std::printf(
        "[ OctoMap ] discretize %d early_exit %d: %lld points, %lld voxels both observed, "
        "agreement %.5f "
        "(pilekit occupied/OctoMap free %lld, pilekit free/OctoMap occupied %lld), observed "
        "only by pilekit %lld, OctoMap leaves %zu, identical log-odds %lld, max |dL| where states "
        "agree %.4f\n",
        int(discretize), int(early_exit), (long long)total_points, (long long)a.both, frac,
        (long long)a.occ_mismatch, (long long)a.free_mismatch, (long long)a.only_pilekit,
        tree.getNumLeafNodes(), (long long)a.identical, a.max_abs_logodds_diff_agreeing);
    EXPECT_GT(a.both, 100000);
    EXPECT_GE(frac, 0.99) << "variant " << variant;
  }
#endif
}

TEST(OccupancyOctoMap, BtExportReadsBackWithTheSameStates) {
#ifndef PILEKIT_HAVE_OCTOMAP
  GTEST_SKIP() << "OctoMap not found at configure time";
#else
  if (testdata::sevenscenes_dir().empty()) GTEST_SKIP() << "7-Scenes data not found (PILEKIT_DATA)";
  ASSERT_TRUE(OccupancyMap::octomap_export_available());
  const std::vector<Cloud> clouds = kitchen_clouds(16, 4);
  OccupancyMapConfig c;
  c.voxel_size = 0.02;
  c.origin = Eigen::Vector3d(-0.1, 0.04, 0.0);  // multiples of the voxel size
  OccupancyMap m(c);
  for (const Cloud& cl : clouds)
    m.insert_points(points_view(cl.xyz.data(), cl.xyz.size() / 3), cl.origin);
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_occupancy_export.bt";
  m.save_octomap_bt(path);
  octomap::OcTree tree(0.1);
  ASSERT_TRUE(tree.readBinary(path));
  EXPECT_DOUBLE_EQ(tree.getResolution(), 0.02);
  std::int64_t checked = 0, wrong = 0, missing = 0;
  for (const OccupancyVoxel& v : m.observed_voxels()) {
    const Eigen::Vector3d p = m.center_of(v.key);
    const octomap::OcTreeNode* n = tree.search(p.x(), p.y(), p.z());
    if (!n) {
      ++missing;
      continue;
    }
    ++checked;
    wrong += tree.isNodeOccupied(n) != (m.state_at(v.key) == VoxelState::kOccupied);
  }
  EXPECT_EQ(missing, 0);
  EXPECT_EQ(wrong, 0);
  EXPECT_GT(checked, 10000);
  std::remove(path.c_str());
#endif
}
