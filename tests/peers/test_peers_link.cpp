// Checks that the heavy peers found at configure time link and run in one binary, so the
// comparison tests in this directory fail loudly (not skip) when a found peer is broken.
#include <gtest/gtest.h>

#ifdef PILEKIT_HAVE_TORCH
#include <torch/torch.h>
#endif
#ifdef PILEKIT_HAVE_OPEN3D
#include <open3d/Open3D.h>
#endif
#ifdef PILEKIT_HAVE_OCTOMAP
#include <octomap/octomap.h>
#endif

TEST(PeersLink, TorchComputes) {
#ifdef PILEKIT_HAVE_TORCH
  torch::Tensor a = torch::ones({2, 3});
  EXPECT_FLOAT_EQ(a.sum().item<float>(), 6.0f);
#else
  GTEST_SKIP() << "LibTorch not found at configure time";
#endif
}

TEST(PeersLink, Open3DComputes) {
#ifdef PILEKIT_HAVE_OPEN3D
  open3d::geometry::PointCloud pc;
  pc.points_.push_back({1.0, 2.0, 3.0});
  EXPECT_EQ(pc.points_.size(), 1u);
  EXPECT_DOUBLE_EQ(pc.GetCenter().z(), 3.0);
#else
  GTEST_SKIP() << "Open3D not found at configure time";
#endif
}

TEST(PeersLink, OctoMapComputes) {
#ifdef PILEKIT_HAVE_OCTOMAP
  octomap::OcTree tree(0.02);
  tree.updateNode(octomap::point3d(0.1f, 0.1f, 0.1f), true);
  octomap::OcTreeNode* n = tree.search(0.1, 0.1, 0.1);
  ASSERT_NE(n, nullptr);
  EXPECT_TRUE(tree.isNodeOccupied(n));
#else
  GTEST_SKIP() << "OctoMap not found at configure time";
#endif
}
