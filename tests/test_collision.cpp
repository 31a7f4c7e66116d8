// RobotCollisionModel: the Panda's collision meshes (self-collision at home and when folded,
// box and mesh obstacles, batched check() against the per-configuration calls), a toy URDF with
// box / cylinder / sphere primitives and a scaled mesh (poses of fixed and held joints), the bad
// input matrix, and a cross-check of the KinematicChain::panda() preset against the URDF chain.

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <fstream>
#include <limits>
#include <map>
#include <random>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include "support/data.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;

namespace {

const double kNaN = std::numeric_limits<double>::quiet_NaN();

using pilekit::testdata::ThrowsError;

std::string panda_urdf() { return testdata::data_dir() + "/panda/panda.urdf"; }

bool file_exists(const std::string& path) { return static_cast<bool>(std::ifstream(path)); }

#define SKIP_WITHOUT_PANDA()                                                                \
  do {                                                                                      \
    if (!file_exists(panda_urdf()))                                                         \
      GTEST_SKIP() << "Panda URDF not found at " << panda_urdf()                            \
                   << " (set PILEKIT_DATA to the data folder that holds panda/panda.urdf)"; \
  } while (0)

/// Writes `text` to a file in the test temp folder and returns its path.
std::string write_temp(const std::string& name, const std::string& text) {
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_collision_" + name;
  std::ofstream(path) << text;
  return path;
}

std::string pairs_str(const std::vector<std::pair<std::string, std::string>>& pairs) {
  std::string s;
  for (const auto& p : pairs) s += "(" + p.first + ", " + p.second + ") ";
  return s.empty() ? "none" : s;
}

bool has_pair(const std::vector<std::pair<std::string, std::string>>& pairs, const std::string& a,
              const std::string& b) {
  for (const auto& p : pairs)
    if ((p.first == a && p.second == b) || (p.first == b && p.second == a)) return true;
  return false;
}

Eigen::MatrixXd random_configs(const KinematicChain& chain, int n, unsigned seed) {
  std::mt19937 rng(seed);
  Eigen::MatrixXd qs(chain.dof(), n);
  for (int b = 0; b < n; ++b)
    for (int j = 0; j < chain.dof(); ++j)
      qs(j, b) = std::uniform_real_distribution<double>(chain.lower()[j], chain.upper()[j])(rng);
  return qs;
}

Transform translation(double x, double y, double z) {
  Transform T = Transform::Identity();
  T.translation() = Eigen::Vector3d(x, y, z);
  return T;
}

/// The arm folded onto itself: joint 4 at its lower limit, joint 6 at 0.9 rad, so link7 and the
/// hand come down onto link1/link2. Every pair listed below still collides under +-0.05 rad
/// perturbations of all joints (checked while choosing it).
Eigen::VectorXd folded(const KinematicChain& chain) {
  Eigen::VectorXd q(7);
  q << 0, 0, 0, chain.lower()[3], 0, 0.9, M_PI / 4;
  return q;
}

class CollisionPanda : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!file_exists(panda_urdf()))
      GTEST_SKIP() << "Panda URDF not found at " << panda_urdf()
                   << " (set PILEKIT_DATA to the data folder that holds panda/panda.urdf)";
  }
  KinematicChain chain_ = KinematicChain::panda();
};

}  // namespace

// ---- the Panda --------------------------------------------------------------------------------

TEST_F(CollisionPanda, LinksWithGeometry) {
  const RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const std::vector<std::string> expect = {"panda_link0",      "panda_link1",      "panda_link2",
                                           "panda_link3",      "panda_link4",      "panda_link5",
                                           "panda_link6",      "panda_link7",      "panda_hand",
                                           "panda_leftfinger", "panda_rightfinger"};
  EXPECT_EQ(m.links(), expect);
  EXPECT_EQ(m.scene_size(), 0);
}

// link_meshes: every link's mesh, posed by the chain. Turning joint 1 (axis z through the base
// origin) by theta must rotate every vertex beyond link 0 by Rz(theta) and leave link 0 alone.
TEST_F(CollisionPanda, LinkMeshesFollowTheChain) {
  const RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const Eigen::VectorXd q = KinematicChain::panda_home();
  const auto a = m.link_meshes(q);
  std::vector<std::string> names;
  for (const auto& lm : a) {
    if (names.empty() || names.back() != lm.link) names.push_back(lm.link);
    EXPECT_GT(lm.triangles.cols(), 10) << lm.link;
    EXPECT_TRUE(lm.vertices.allFinite()) << lm.link;
    EXPECT_GE(lm.triangles.minCoeff(), 0);
    EXPECT_LT(lm.triangles.maxCoeff(), lm.vertices.cols()) << lm.link;
  }
  EXPECT_EQ(names, m.links());
  Eigen::VectorXd q2 = q;
  const double theta = 0.7;
  q2[0] += theta;
  const auto b = m.link_meshes(q2);
  ASSERT_EQ(a.size(), b.size());
  const Eigen::Matrix3d Rz = Eigen::AngleAxisd(theta, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  for (std::size_t i = 0; i < a.size(); ++i) {
    ASSERT_EQ(a[i].vertices.cols(), b[i].vertices.cols());
    const Eigen::Matrix3Xd expect = a[i].link == "panda_link0" ? a[i].vertices : Rz * a[i].vertices;
    EXPECT_LT((expect - b[i].vertices).cwiseAbs().maxCoeff(), 1e-9) << a[i].link;
    // pose: the mesh in its own frame (pose^-1 * vertices) is the same at both configurations,
    // and the pose turns with the chain like the vertices
    const Eigen::Matrix3Xd la = a[i].pose.inverse() * a[i].vertices;
    const Eigen::Matrix3Xd lb = b[i].pose.inverse() * b[i].vertices;
    EXPECT_LT((la - lb).cwiseAbs().maxCoeff(), 1e-9) << a[i].link;
    const Eigen::Matrix3d expect_R = a[i].link == "panda_link0"
                                         ? Eigen::Matrix3d(a[i].pose.linear())
                                         : Eigen::Matrix3d(Rz * a[i].pose.linear());
    EXPECT_LT((expect_R - b[i].pose.linear()).cwiseAbs().maxCoeff(), 1e-9) << a[i].link;
  }
  // link_mesh_poses: the same poses, in the same order, without the vertices
  {
    const std::vector<Transform> pa = m.link_mesh_poses(q), pb = m.link_mesh_poses(q2);
    ASSERT_EQ(pa.size(), a.size());
    ASSERT_EQ(pb.size(), b.size());
    for (std::size_t i = 0; i < a.size(); ++i) {
      EXPECT_EQ(pa[i].matrix(), a[i].pose.matrix()) << a[i].link;
      EXPECT_EQ(pb[i].matrix(), b[i].pose.matrix()) << b[i].link;
    }
    EXPECT_TRUE(ThrowsError([&] { m.link_mesh_poses(Eigen::VectorXd(3)); },
                            ErrorCode::kShapeMismatch, "q"));
  }
  // the link frames are the chain's: panda_link7's geometry pose is link_poses' joint-7 frame
  // (the Panda URDF's collision origins are identity)
  {
    const std::vector<Transform> frames = chain_.link_poses(q);
    for (const auto& lm : a)
      if (lm.link == "panda_link7")
        EXPECT_LT((lm.pose.matrix() - frames[6].matrix()).cwiseAbs().maxCoeff(), 1e-9);
  }
  // the hand sits at the flange: its vertices lie within 15 cm of the tip
  const Eigen::Vector3d flange = chain_.fk(q).translation();
  for (const auto& lm : a)
    if (lm.link == "panda_hand")
      for (Eigen::Index c = 0; c < lm.vertices.cols(); ++c)
        EXPECT_LT((lm.vertices.col(c) - flange).norm(), 0.15);
  Eigen::VectorXd bad = q;
  bad[2] = NAN;
  EXPECT_TRUE(ThrowsError([&] { m.link_meshes(bad); }, ErrorCode::kInvalidArgument, "q"));
  EXPECT_TRUE(
      ThrowsError([&] { m.link_meshes(Eigen::VectorXd(3)); }, ErrorCode::kShapeMismatch, "q"));
}

TEST_F(CollisionPanda, CheckedPairsSkipAdjacentAndDefaultDisabled) {
  const RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const auto pairs = m.checked_pairs();
  // Adjacent links (panda_link8 has no geometry, so link7 and the hand are adjacent through it).
  for (int i = 0; i < 7; ++i)
    EXPECT_FALSE(
        has_pair(pairs, "panda_link" + std::to_string(i), "panda_link" + std::to_string(i + 1)));
  EXPECT_FALSE(has_pair(pairs, "panda_link7", "panda_hand"));
  EXPECT_FALSE(has_pair(pairs, "panda_hand", "panda_leftfinger"));
  EXPECT_FALSE(has_pair(pairs, "panda_hand", "panda_rightfinger"));
  // The closed fingers overlap at every configuration: disabled by the default rule.
  EXPECT_FALSE(has_pair(pairs, "panda_leftfinger", "panda_rightfinger"));
  // Pairs that can really collide stay checked.
  EXPECT_TRUE(has_pair(pairs, "panda_link1", "panda_hand"));
  EXPECT_TRUE(has_pair(pairs, "panda_link5", "panda_link7"));
  EXPECT_TRUE(has_pair(pairs, "panda_link0", "panda_link6"));
  // 11 links: 55 pairs - 10 adjacent - 1 default-disabled.
  EXPECT_EQ(pairs.size(), 44u) << pairs_str(pairs);
  for (const auto& p : pairs) {
    const auto links = m.links();
    EXPECT_LT(std::find(links.begin(), links.end(), p.first),
              std::find(links.begin(), links.end(), p.second));
  }
}

TEST_F(CollisionPanda, HomeIsFree) {
  const RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const Eigen::VectorXd home = KinematicChain::panda_home();
  EXPECT_FALSE(m.self_collision(home)) << pairs_str(m.colliding_pairs(home));
  EXPECT_FALSE(m.scene_collision(home));
  EXPECT_TRUE(m.colliding_pairs(home).empty()) << pairs_str(m.colliding_pairs(home));
  // The same model built on the URDF's own chain agrees.
  const KinematicChain urdf_chain =
      KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_link8");
  const RobotCollisionModel m2 = RobotCollisionModel::from_urdf_file(panda_urdf(), urdf_chain);
  EXPECT_FALSE(m2.self_collision(home));
}

TEST_F(CollisionPanda, FoldedArmCollidesWithItself) {
  const RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const Eigen::VectorXd q = folded(chain_);
  const auto pairs = m.colliding_pairs(q);
  EXPECT_TRUE(m.self_collision(q)) << pairs_str(pairs);
  EXPECT_TRUE(has_pair(pairs, "panda_link1", "panda_hand")) << pairs_str(pairs);
  EXPECT_TRUE(has_pair(pairs, "panda_link1", "panda_link7")) << pairs_str(pairs);
  EXPECT_TRUE(has_pair(pairs, "panda_link2", "panda_hand")) << pairs_str(pairs);
  for (const auto& p : pairs) {  // nothing from the near-base links' own neighbours
    EXPECT_NE(p.first, p.second);
    EXPECT_TRUE(p.second.rfind("scene:", 0) != 0) << "no obstacles were added";
  }
  EXPECT_FALSE(m.scene_collision(q));
  // Robust: small perturbations of every joint stay in self collision.
  std::mt19937 rng(7);
  for (int t = 0; t < 20; ++t) {
    Eigen::VectorXd p = q;
    for (int j = 0; j < 7; ++j) p[j] += std::uniform_real_distribution<double>(-0.05, 0.05)(rng);
    p = p.cwiseMax(chain_.lower()).cwiseMin(chain_.upper());
    EXPECT_TRUE(m.self_collision(p));
  }
}

TEST_F(CollisionPanda, DisablePairRemovesItFromTheChecks) {
  RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const Eigen::VectorXd q = folded(chain_);
  const auto pairs = m.colliding_pairs(q);
  ASSERT_FALSE(pairs.empty());
  const std::size_t before = m.checked_pairs().size();
  m.disable_pair(pairs[0].second, pairs[0].first);  // either order
  EXPECT_EQ(m.checked_pairs().size(), before - 1);
  EXPECT_FALSE(has_pair(m.checked_pairs(), pairs[0].first, pairs[0].second));
  m.disable_pair(pairs[0].first, pairs[0].second);  // again: no change
  EXPECT_EQ(m.checked_pairs().size(), before - 1);
  for (const auto& p : pairs) m.disable_pair(p.first, p.second);
  EXPECT_FALSE(m.self_collision(q)) << pairs_str(m.colliding_pairs(q));
  EXPECT_TRUE(ThrowsError([&] { m.disable_pair("panda_link8", "panda_link1"); },
                          ErrorCode::kInvalidArgument, "panda_link8"));
  EXPECT_TRUE(ThrowsError([&] { m.disable_pair("panda_link1", "nope"); },
                          ErrorCode::kInvalidArgument, "nope"));
  EXPECT_TRUE(ThrowsError([&] { m.disable_pair("panda_link1", "panda_link1"); },
                          ErrorCode::kInvalidArgument, "panda_link1"));
}

TEST_F(CollisionPanda, BoxObstacleAtTheHand) {
  RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const Eigen::VectorXd home = KinematicChain::panda_home();
  const Eigen::Vector3d hand = chain_.fk(home).translation();
  m.add_box(translation(hand.x(), hand.y(), hand.z()), Eigen::Vector3d(0.08, 0.08, 0.08));
  EXPECT_EQ(m.scene_size(), 1);
  EXPECT_TRUE(m.scene_collision(home));
  EXPECT_FALSE(m.self_collision(home));  // obstacles do not count as self collision
  const auto pairs = m.colliding_pairs(home);
  EXPECT_TRUE(has_pair(pairs, "panda_hand", "scene:0")) << pairs_str(pairs);
  for (const auto& p : pairs) EXPECT_EQ(p.second, "scene:0") << pairs_str(pairs);
  m.clear_scene();
  EXPECT_EQ(m.scene_size(), 0);
  EXPECT_FALSE(m.scene_collision(home));
  m.add_box(translation(2.0, 2.0, 2.0), Eigen::Vector3d(0.5, 0.5, 0.5));  // far away
  EXPECT_FALSE(m.scene_collision(home));
  // A rotated box whose centre is 0.3 m from the hand but that reaches it along its long axis.
  Transform T = translation(hand.x(), hand.y() + 0.3, hand.z());
  T.linear() = Eigen::AngleAxisd(M_PI / 2, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  m.add_box(T, Eigen::Vector3d(0.7, 0.02, 0.02));  // long along the rotated x = base y
  EXPECT_TRUE(m.scene_collision(home));
  EXPECT_TRUE(has_pair(m.colliding_pairs(home), "panda_hand", "scene:1"))
      << pairs_str(m.colliding_pairs(home));
  m.clear_scene();
  T.linear().setIdentity();  // the same box along base x: misses the hand
  m.add_box(T, Eigen::Vector3d(0.7, 0.02, 0.02));
  EXPECT_FALSE(m.scene_collision(home)) << pairs_str(m.colliding_pairs(home));
}

TEST_F(CollisionPanda, MeshObstacle) {
  RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const Eigen::VectorXd home = KinematicChain::panda_home();
  const Eigen::Vector3d hand = chain_.fk(home).translation();
  // A square plate (two triangles), 0.4 m wide, through the hand, normal along base x.
  Eigen::Matrix3Xd v(3, 4);
  v << 0, 0, 0, 0,           //
      -0.2, 0.2, 0.2, -0.2,  //
      -0.2, -0.2, 0.2, 0.2;
  Eigen::Matrix3Xi f(3, 2);
  f << 0, 0,  //
      1, 2,   //
      2, 3;
  m.add_mesh(v, f, translation(hand.x(), hand.y(), hand.z()));
  EXPECT_TRUE(m.scene_collision(home));
  EXPECT_TRUE(has_pair(m.colliding_pairs(home), "panda_hand", "scene:0"));
  m.clear_scene();
  m.add_mesh(v, f, translation(hand.x() + 1.0, hand.y(), hand.z()));  // a metre in front
  EXPECT_FALSE(m.scene_collision(home));
}

TEST_F(CollisionPanda, BatchedCheckMatchesPerConfiguration) {
  RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  // A table 3 cm below the base (link0 starts at z = 0) and two obstacles in the workspace.
  m.add_box(translation(0.5, 0.0, -0.05), Eigen::Vector3d(0.6, 1.2, 0.04));
  m.add_box(translation(0.45, 0.3, 0.3), Eigen::Vector3d(0.1, 0.1, 0.6));
  m.add_box(translation(0.3, -0.4, 0.5), Eigen::Vector3d(0.15, 0.15, 0.15));
  const int n = 200;
  Eigen::MatrixXd qs = random_configs(chain_, n, 42);
  qs.col(0) = KinematicChain::panda_home();
  qs.col(1) = folded(chain_);
  const std::vector<std::uint8_t> both = m.check(qs);
  const std::vector<std::uint8_t> self_only = m.check(qs, true, false);
  const std::vector<std::uint8_t> scene_only = m.check(qs, false, true);
  const std::vector<std::uint8_t> none = m.check(qs, false, false);
  ASSERT_EQ(both.size(), static_cast<std::size_t>(n));
  int n_self = 0, n_scene = 0, n_free = 0;
  for (int b = 0; b < n; ++b) {
    const bool s = m.self_collision(qs.col(b));
    const bool o = m.scene_collision(qs.col(b));
    EXPECT_EQ(both[b], (s || o) ? 1 : 0) << "configuration " << b;
    EXPECT_EQ(self_only[b], s ? 1 : 0) << "configuration " << b;
    EXPECT_EQ(scene_only[b], o ? 1 : 0) << "configuration " << b;
    EXPECT_EQ(none[b], 0);
    EXPECT_EQ(!m.colliding_pairs(qs.col(b)).empty(), s || o) << "configuration " << b;
    n_self += s;
    n_scene += o;
    n_free += !(s || o);
  }
  // The sample must exercise every outcome for the comparison to mean something.
  EXPECT_GT(n_self, 5);
  EXPECT_GT(n_scene, 5);
  EXPECT_GT(n_free, 5);
  EXPECT_EQ(both[0], 0);
  EXPECT_EQ(both[1], 1);
  EXPECT_TRUE(m.check(Eigen::MatrixXd(7, 0)).empty());
}

TEST_F(CollisionPanda, MovedModelKeepsWorking) {
  RobotCollisionModel a = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  a.add_box(translation(2, 0, 0), Eigen::Vector3d(0.1, 0.1, 0.1));
  RobotCollisionModel b = std::move(a);
  EXPECT_EQ(b.scene_size(), 1);
  EXPECT_TRUE(b.self_collision(folded(chain_)));
  RobotCollisionModel c = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  c = std::move(b);
  EXPECT_EQ(c.scene_size(), 1);
  EXPECT_FALSE(c.self_collision(KinematicChain::panda_home()));
}

// ---- bad input ----------------------------------------------------------------------------------

TEST_F(CollisionPanda, BadConfigurationsThrow) {
  const RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  const Eigen::VectorXd short_q = Eigen::VectorXd::Zero(6);
  Eigen::VectorXd nan_q = KinematicChain::panda_home();
  nan_q[2] = kNaN;
  EXPECT_TRUE(ThrowsError([&] { m.self_collision(short_q); }, ErrorCode::kShapeMismatch, "6"));
  EXPECT_TRUE(ThrowsError([&] { m.scene_collision(short_q); }, ErrorCode::kShapeMismatch));
  EXPECT_TRUE(ThrowsError([&] { m.colliding_pairs(short_q); }, ErrorCode::kShapeMismatch));
  EXPECT_TRUE(ThrowsError([&] { m.self_collision(nan_q); }, ErrorCode::kInvalidArgument, "q"));
  EXPECT_TRUE(ThrowsError([&] { m.scene_collision(nan_q); }, ErrorCode::kInvalidArgument));
  EXPECT_TRUE(ThrowsError([&] { m.colliding_pairs(nan_q); }, ErrorCode::kInvalidArgument));
  EXPECT_TRUE(
      ThrowsError([&] { m.check(Eigen::MatrixXd::Zero(6, 3)); }, ErrorCode::kShapeMismatch, "qs"));
  Eigen::MatrixXd qs = Eigen::MatrixXd::Zero(7, 3);
  qs(4, 2) = std::numeric_limits<double>::infinity();
  EXPECT_TRUE(ThrowsError([&] { m.check(qs); }, ErrorCode::kInvalidArgument, "qs"));
}

TEST_F(CollisionPanda, BadObstaclesThrowAndLeaveTheSceneUnchanged) {
  RobotCollisionModel m = RobotCollisionModel::from_urdf_file(panda_urdf(), chain_);
  m.add_box(translation(2, 0, 0), Eigen::Vector3d(0.1, 0.1, 0.1));
  ASSERT_EQ(m.scene_size(), 1);
  const Transform I = Transform::Identity();
  Transform scaled = I;
  scaled.linear() *= 2.0;
  Transform nan_T = I;
  nan_T.translation().x() = kNaN;
  auto expect_bad = [&](auto&& f, ErrorCode code, const std::string& needle) {
    EXPECT_TRUE(ThrowsError(f, code, needle));
    EXPECT_EQ(m.scene_size(), 1);
  };
  expect_bad([&] { m.add_box(I, Eigen::Vector3d(0.1, 0.0, 0.1)); }, ErrorCode::kInvalidArgument,
             "size[1]");
  expect_bad([&] { m.add_box(I, Eigen::Vector3d(-0.1, 0.1, 0.1)); }, ErrorCode::kInvalidArgument,
             "size[0]");
  expect_bad([&] { m.add_box(I, Eigen::Vector3d(0.1, 0.1, kNaN)); }, ErrorCode::kInvalidArgument,
             "size[2]");
  expect_bad([&] { m.add_box(scaled, Eigen::Vector3d(0.1, 0.1, 0.1)); },
             ErrorCode::kInvalidArgument, "T_base_box");
  expect_bad([&] { m.add_box(nan_T, Eigen::Vector3d(0.1, 0.1, 0.1)); }, ErrorCode::kInvalidArgument,
             "T_base_box");

  Eigen::Matrix3Xd v(3, 3);
  v << 0, 1, 0,  //
      0, 0, 1,   //
      0, 0, 0;
  Eigen::Matrix3Xi f(3, 1);
  f << 0, 1, 2;
  Eigen::Matrix3Xi f_out = f, f_neg = f;
  f_out(2, 0) = 3;
  f_neg(0, 0) = -1;
  Eigen::Matrix3Xd v_nan = v;
  v_nan(1, 1) = kNaN;
  expect_bad([&] { m.add_mesh(v, f_out, I); }, ErrorCode::kInvalidArgument, "triangles");
  expect_bad([&] { m.add_mesh(v, f_neg, I); }, ErrorCode::kInvalidArgument, "triangles");
  expect_bad([&] { m.add_mesh(v_nan, f, I); }, ErrorCode::kInvalidArgument, "vertices");
  expect_bad([&] { m.add_mesh(Eigen::Matrix3Xd(3, 0), Eigen::Matrix3Xi(3, 0), I); },
             ErrorCode::kInvalidArgument, "vertices");
  expect_bad([&] { m.add_mesh(v, Eigen::Matrix3Xi(3, 0), I); }, ErrorCode::kInvalidArgument,
             "triangles");
  expect_bad([&] { m.add_mesh(v, f, scaled); }, ErrorCode::kInvalidArgument, "T_base_mesh");
  m.add_mesh(v, f, translation(3, 0, 0));  // the control: the same arguments, valid
  EXPECT_EQ(m.scene_size(), 2);
}

TEST(CollisionModel, BadFilesAndChainsThrow) {
  EXPECT_TRUE(ThrowsError(
      [] {
        RobotCollisionModel::from_urdf_file("/nonexistent/robot.urdf", KinematicChain::panda());
      },
      ErrorCode::kIoError, "/nonexistent/robot.urdf"));
  EXPECT_TRUE(ThrowsError(
      [] { RobotCollisionModel::from_urdf_file(::testing::TempDir(), KinematicChain::panda()); },
      ErrorCode::kIoError));
  const std::string garbage = write_temp("garbage.urdf", "<robot name=\"x\"><link></robot");
  EXPECT_TRUE(
      ThrowsError([&] { RobotCollisionModel::from_urdf_file(garbage, KinematicChain::panda()); },
                  ErrorCode::kParseError));
  const std::string toy_xml = R"(<robot name="toy">
  <link name="a"><collision>
    <geometry><mesh filename="no_such_mesh.stl"/></geometry></collision></link>
  <link name="b"/>
  <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>)";
  const std::string toy = write_temp("missing_mesh.urdf", toy_xml);
  const KinematicChain toy_chain = KinematicChain::from_urdf_file(toy, "a", "b");
  EXPECT_TRUE(ThrowsError([&] { RobotCollisionModel::from_urdf_file(toy, toy_chain); },
                          ErrorCode::kIoError, "no_such_mesh.stl"));
  if (!file_exists(panda_urdf())) GTEST_SKIP() << "Panda URDF not found at " << panda_urdf();
  // A chain whose links the Panda URDF does not have.
  EXPECT_TRUE(ThrowsError([&] { RobotCollisionModel::from_urdf_file(panda_urdf(), toy_chain); },
                          ErrorCode::kInvalidArgument, "'a'"));
  const std::string toy_b_xml = R"(<robot name="toy">
  <link name="panda_link0"/><link name="zzz"/>
  <joint name="j" type="revolute"><parent link="panda_link0"/><child link="zzz"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>)";
  const KinematicChain tip_chain =
      KinematicChain::from_urdf_string(toy_b_xml, "panda_link0", "zzz");
  EXPECT_TRUE(ThrowsError([&] { RobotCollisionModel::from_urdf_file(panda_urdf(), tip_chain); },
                          ErrorCode::kInvalidArgument, "'zzz'"));
}

// ---- primitives and fixed / held joints on a toy robot -----------------------------------------

// base: box 0.2 x 0.2 x 0.1 (top at z = 0.1). arm (chain joint j1 about z at height 0.1):
// cylinder r 0.02, 0.4 long along x (collision origin rotated). tool: sphere r 0.03 on a fixed
// joint 0.4 along the arm. slider: a 5 cm cube on a prismatic joint (not in the chain) along x,
// origin (0, 0.3, 0.1), limits [0.1, 0.6]: held at 0.1, i.e. at (0.1, 0.3, 0.1).
const char* kToyUrdf = R"(<robot name="toy">
  <link name="base"><collision><origin xyz="0 0 0.05"/>
    <geometry><box size="0.2 0.2 0.1"/></geometry></collision></link>
  <link name="arm"><collision><origin xyz="0.2 0 0" rpy="0 1.5707963267948966 0"/>
    <geometry><cylinder radius="0.02" length="0.4"/></geometry></collision></link>
  <link name="tool"><collision><geometry><sphere radius="0.03"/></geometry></collision></link>
  <link name="slider"><collision>
    <geometry><box size="0.05 0.05 0.05"/></geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="arm"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="fix" type="fixed"><parent link="arm"/><child link="tool"/>
    <origin xyz="0.4 0 0"/></joint>
  <joint name="slide" type="prismatic"><parent link="base"/><child link="slider"/>
    <origin xyz="0 0.3 0.1"/><axis xyz="1 0 0"/>
    <limit lower="0.1" upper="0.6" effort="1" velocity="1"/></joint>
</robot>)";

TEST(CollisionToy, PrimitivesFixedAndHeldJoints) {
  const std::string urdf = write_temp("toy.urdf", kToyUrdf);
  const KinematicChain chain = KinematicChain::from_urdf_file(urdf, "base", "arm");
  RobotCollisionModel m = RobotCollisionModel::from_urdf_file(urdf, chain);
  const auto links = m.links();
  EXPECT_EQ(std::set<std::string>(links.begin(), links.end()),
            (std::set<std::string>{"base", "arm", "tool", "slider"}));
  // Adjacent: base-arm, arm-tool, base-slider; nothing collides at q = 0, so nothing is disabled.
  const auto pairs = m.checked_pairs();
  EXPECT_EQ(pairs.size(), 3u) << pairs_str(pairs);
  EXPECT_TRUE(has_pair(pairs, "base", "tool"));
  EXPECT_TRUE(has_pair(pairs, "arm", "slider"));
  EXPECT_TRUE(has_pair(pairs, "tool", "slider"));

  const Eigen::VectorXd q0 = Eigen::VectorXd::Zero(1);
  EXPECT_FALSE(m.self_collision(q0));
  // The arm swung towards the slider at its lower limit (atan2(0.3, 0.1) = 1.249 rad) hits it;
  // the slider at its upper limit (0.6, 0.3) would be out of the arm's reach (0.67 m > 0.43 m).
  Eigen::VectorXd q_hit(1);
  q_hit << std::atan2(0.3, 0.1);
  EXPECT_TRUE(m.self_collision(q_hit)) << pairs_str(m.colliding_pairs(q_hit));
  EXPECT_TRUE(has_pair(m.colliding_pairs(q_hit), "arm", "slider"));

  const Eigen::Vector3d e(0.004, 0.004, 0.004);  // a 4 mm probe cube
  auto probe = [&](double x, double y, double z, const Eigen::VectorXd& q) {
    m.clear_scene();
    m.add_box(translation(x, y, z), e);
    return m.colliding_pairs(q);
  };
  // Sphere (tool) on the fixed joint: inside its radius beyond the cylinder's end, not outside.
  EXPECT_TRUE(has_pair(probe(0.425, 0, 0.1, q0), "tool", "scene:0"));
  EXPECT_TRUE(probe(0.44, 0, 0.1, q0).empty());
  // The tool follows the chain joint.
  Eigen::VectorXd q1(1);
  q1 << 0.5;
  EXPECT_TRUE(
      has_pair(probe(0.4 * std::cos(0.5), 0.4 * std::sin(0.5), 0.1, q1), "tool", "scene:0"));
  EXPECT_TRUE(probe(0.4 * std::cos(0.5), -0.4 * std::sin(0.5), 0.1, q1).empty());
  // Cylinder along the arm's x (collision origin rotation), radius 0.02.
  EXPECT_TRUE(has_pair(probe(0.2, 0, 0.115, q0), "arm", "scene:0"));
  EXPECT_TRUE(probe(0.2, 0, 0.125, q0).empty());
  EXPECT_TRUE(probe(0.2, 0.025, 0.1, q0).empty());
  // Box base with its collision origin: top face at z = 0.1, side at x = 0.1.
  EXPECT_TRUE(has_pair(probe(0.05, -0.05, 0.099, q0), "base", "scene:0"));
  EXPECT_TRUE(probe(0.05, -0.05, -0.005, q0).empty());
  // Slider held at its lower limit: at (0.1, 0.3, 0.1), not at the joint origin (0, 0.3, 0.1).
  EXPECT_TRUE(has_pair(probe(0.12, 0.3, 0.1, q0), "slider", "scene:0"));
  EXPECT_TRUE(probe(0.0, 0.3, 0.1, q0).empty());
}

TEST(CollisionToy, DefaultDisabledPairsCollideAtBothMidAndZero) {
  // The arm points at the held slider at q = atan2(0.3, 0.1) = 1.249 rad.
  const std::string urdf = write_temp("toy_default.urdf", kToyUrdf);
  const KinematicChain chain = KinematicChain::from_urdf_file(urdf, "base", "arm");
  auto limits = [](double lo, double hi) {
    return std::make_pair(Eigen::VectorXd::Constant(1, lo), Eigen::VectorXd::Constant(1, hi));
  };
  // Mid 1.25 hits the slider, zero clamped to 1.0 does not: the pair stays checked.
  const auto a = limits(1.0, 1.5);
  const RobotCollisionModel keep =
      RobotCollisionModel::from_urdf_file(urdf, chain.with_limits(a.first, a.second));
  EXPECT_TRUE(has_pair(keep.checked_pairs(), "arm", "slider")) << pairs_str(keep.checked_pairs());
  EXPECT_TRUE(keep.self_collision(Eigen::VectorXd::Constant(1, 1.25)));
  // Mid 1.25 and zero clamped to 1.2 both hit it: disabled, so never reported.
  const auto b = limits(1.2, 1.3);
  const RobotCollisionModel drop =
      RobotCollisionModel::from_urdf_file(urdf, chain.with_limits(b.first, b.second));
  EXPECT_FALSE(has_pair(drop.checked_pairs(), "arm", "slider")) << pairs_str(drop.checked_pairs());
  EXPECT_EQ(drop.checked_pairs().size(), 2u);
  EXPECT_FALSE(drop.self_collision(Eigen::VectorXd::Constant(1, 1.25)));
}

TEST(CollisionToy, MeshScaleIsApplied) {
  const std::string finger = testdata::data_dir() + "/panda/meshes/collision/finger.stl";
  if (!file_exists(finger)) GTEST_SKIP() << "finger.stl not found at " << finger;
  // finger.stl spans z in [0, 0.054]; scaled by 4 along z it reaches 0.215.
  auto make = [&](const std::string& scale) {
    const std::string xml =
        "<robot name=\"m\"><link name=\"a\"><collision><geometry><mesh "
        "filename=\"" +
        finger + "\" scale=\"" + scale +
        "\"/></geometry></collision></link><link name=\"b\"/><joint "
        "name=\"j\" type=\"revolute\"><parent link=\"a\"/><child link=\"b\"/>"
        "<axis xyz=\"0 0 1\"/><limit lower=\"-1\" upper=\"1\" effort=\"1\" "
        "velocity=\"1\"/></joint></robot>";
    const std::string path = write_temp("scaled_" + scale.substr(4) + ".urdf", xml);
    return RobotCollisionModel::from_urdf_file(path,
                                               KinematicChain::from_urdf_string(xml, "a", "b"));
  };
  RobotCollisionModel plain = make("1 1 1");
  RobotCollisionModel tall = make("1 1 4");
  // A rod through the finger's width at z = 0.1 crosses the scaled mesh's side walls only.
  for (RobotCollisionModel* m : {&plain, &tall})
    m->add_box(translation(0, 0.013, 0.1), Eigen::Vector3d(0.1, 0.004, 0.004));
  const Eigen::VectorXd q = Eigen::VectorXd::Zero(1);
  EXPECT_FALSE(plain.scene_collision(q));
  EXPECT_TRUE(tall.scene_collision(q));
}

// ---- the Panda preset against the URDF chain
// -----------------------------------------------------

TEST(CollisionPandaPreset, MatchesTheUrdfChain) {
  SKIP_WITHOUT_PANDA();
  const KinematicChain urdf =
      KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_link8");
  const KinematicChain preset = KinematicChain::panda();
  ASSERT_EQ(urdf.dof(), preset.dof());
  EXPECT_EQ(urdf.base_link(), preset.base_link());
  EXPECT_EQ(urdf.tip_link(), preset.tip_link());
  for (int i = 0; i < urdf.dof(); ++i) {
    EXPECT_EQ(urdf.joints()[i].name, preset.joints()[i].name);
    EXPECT_EQ(urdf.joints()[i].child_link, preset.joints()[i].child_link);
    // The preset's (datasheet) limits lie within the URDF's hard limits.
    EXPECT_GE(preset.lower()[i], urdf.lower()[i]);
    EXPECT_LE(preset.upper()[i], urdf.upper()[i]);
  }
  Eigen::MatrixXd qs = random_configs(urdf, 100, 5);
  qs.col(0).setZero();
  qs.col(1) = KinematicChain::panda_home();
  for (int b = 0; b < qs.cols(); ++b) {
    const auto a = urdf.link_poses(qs.col(b));
    const auto p = preset.link_poses(qs.col(b));
    ASSERT_EQ(a.size(), p.size());
    for (std::size_t k = 0; k < a.size(); ++k)
      EXPECT_LT((a[k].matrix() - p[k].matrix()).cwiseAbs().maxCoeff(), 1e-9)
          << "configuration " << b << ", link " << k;
  }
  // The README's reference: panda_link8 at (0.088, 0, 0.926) with R = diag(1, -1, -1) at q = 0.
  const Transform T0 = preset.fk(Eigen::VectorXd::Zero(7));
  EXPECT_LT((T0.translation() - Eigen::Vector3d(0.088, 0, 0.926)).norm(), 1e-9);
  EXPECT_LT((T0.linear() - Eigen::Vector3d(1, -1, -1).asDiagonal().toDenseMatrix()).norm(), 1e-9);
}

// URDF boxes come back wound outwards: every box mesh of link_meshes encloses a positive signed
// volume equal to its size (they were wound inwards, -volume, before; found by a review).
TEST(CollisionToy, BoxMeshesAreWoundOutwards) {
  const std::string urdf = write_temp("toy_winding.urdf", kToyUrdf);
  const KinematicChain chain = KinematicChain::from_urdf_file(urdf, "base", "arm");
  const RobotCollisionModel m = RobotCollisionModel::from_urdf_file(urdf, chain);
  std::map<std::string, double> volume;
  for (const auto& lm : m.link_meshes(Eigen::VectorXd::Constant(1, 0.3))) {
    double v = 0;
    for (int f = 0; f < lm.triangles.cols(); ++f) {
      const Eigen::Vector3d a = lm.vertices.col(lm.triangles(0, f)),
                            b = lm.vertices.col(lm.triangles(1, f)),
                            c = lm.vertices.col(lm.triangles(2, f));
      v += a.dot(b.cross(c)) / 6.0;
    }
    volume[lm.link] = v;
  }
  ASSERT_EQ(volume.count("base"), 1u);
  ASSERT_EQ(volume.count("slider"), 1u);
  EXPECT_NEAR(volume["base"], 0.2 * 0.2 * 0.1, 1e-12);
  EXPECT_NEAR(volume["slider"], 0.05 * 0.05 * 0.05, 1e-12);
}

// A held joint's origin is bounded like every other URDF position (1e9 m): at 1e17 m rounding
// erased the links' offsets and the pair filter dropped real pairs (found by a review).
TEST(CollisionToy, HeldJointOriginBeyondTheBoundIsAParseError) {
  std::string xml = kToyUrdf;
  const std::string from = "<origin xyz=\"0 0.3 0.1\"/>";
  ASSERT_NE(xml.find(from), std::string::npos);
  xml.replace(xml.find(from), from.size(), "<origin xyz=\"0 1e17 0.1\"/>");
  const std::string urdf = write_temp("toy_far_held.urdf", xml);
  const KinematicChain chain = KinematicChain::from_urdf_file(urdf, "base", "arm");
  EXPECT_TRUE(ThrowsError([&] { RobotCollisionModel::from_urdf_file(urdf, chain); },
                          ErrorCode::kParseError, "held joint 'slide'"));
}
