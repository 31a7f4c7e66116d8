// IkSolver resource limits and option validation not covered by test_kinematics_kdl.cpp.

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "kernels/kinematics.hpp"
#include "pilekit/pilekit.hpp"
#include "support/expect_error.hpp"

using namespace pilekit;

TEST(KinematicsLimits, OversizedIterationBudgetsAreRefused) {
  IkOptions o;
  o.max_iterations = 200000;
  try {
    IkSolver s(KinematicChain::panda(), o);
    FAIL() << "accepted max_iterations = 200000";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kResourceLimit);
    EXPECT_NE(std::string(e.what()).find("options.max_iterations"), std::string::npos);
  }
  o.max_iterations = 20000;
  o.max_seeds = 20000;  // each fine, the product is not
  EXPECT_THROW(IkSolver(KinematicChain::panda(), o), Error);
  o.max_seeds = 10;
  EXPECT_NO_THROW(IkSolver(KinematicChain::panda(), o));
}

TEST(KinematicsLimits, UnavailableDeviceIsRefused) {
  if (Device::cuda(0).is_available()) GTEST_SKIP() << "a CUDA device is present";
  try {
    IkSolver s(KinematicChain::panda(), IkOptions(), Device::cuda(0));
    FAIL() << "accepted an unavailable device";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kDeviceUnavailable);
  }
}

TEST(KinematicsLimits, SingleTargetAndOneIterationStillReturnAResult) {
  // With one iteration from the mid-limits seed a far target is not reached, but the result is
  // the (finite) best attempt, and its reported error is that of the returned q.
  const KinematicChain arm = KinematicChain::panda();
  IkOptions o;
  o.max_iterations = 1;
  o.max_seeds = 1;
  Eigen::VectorXd q = arm.mid_limits();
  q[0] += 1.0;
  q[3] += 0.5;
  const IkResult r = IkSolver(arm, o).solve({arm.fk(q)});
  ASSERT_EQ(r.success.size(), 1u);
  EXPECT_EQ(r.success[0], 0);
  EXPECT_TRUE(r.q.allFinite());
  const double pe = (arm.fk(r.q.col(0)).translation() - arm.fk(q).translation()).norm();
  EXPECT_NEAR(r.position_error[0], pe, 1e-9);
  EXPECT_EQ(r.seeds_tried[0], 1);
}

// Found by a review of the IK code.
TEST(KinematicsLimits, DegenerateSettingsAreRefused) {
  IkOptions o;
  o.limit_shrink = 1e-17;  // the shrunk range rounded to 0: a NaN limit gradient
  EXPECT_THROW(IkSolver(KinematicChain::panda(), o), Error);
  o.limit_shrink = 1e-6;
  EXPECT_NO_THROW(IkSolver(KinematicChain::panda(), o));
  const KinematicChain arm = KinematicChain::panda();
  Eigen::VectorXd lo = arm.lower(), hi = arm.upper();
  lo[0] = -1e200;  // the limit weights take powers of the range
  EXPECT_THROW(arm.with_limits(lo, hi), Error);
  lo[0] = 0.0, hi[0] = 1e-100;  // its 4th power underflows: NaN weights (a review finding)
  EXPECT_TRUE(testdata::ThrowsError([&] { arm.with_limits(lo, hi); }, ErrorCode::kInvalidArgument,
                                    "upper - lower >= 1e-9"));
  hi[0] = 1e-9;
  EXPECT_NO_THROW(arm.with_limits(lo, hi));
}

// A rank-deficient J J^T (a chain of fewer than 6 joints) has manipulability 0, so the damping
// is on: the Cholesky's determinant once came out huge (a clamped negative pivot times the next).
TEST(KinematicsLimits, RankDeficientManipulabilityIsZero) {
  using L = kernels::ScalarLanes;
  // J J^T of a 4-column Jacobian
  double J[6][4];
  for (int r = 0; r < 6; ++r)
    for (int c = 0; c < 4; ++c) J[r][c] = std::sin(1.0 + 3.0 * r + 7.0 * c);
  double A[6][6];
  for (int r = 0; r < 6; ++r)
    for (int k = 0; k < 6; ++k) {
      A[r][k] = 0;
      for (int c = 0; c < 4; ++c) A[r][k] += J[r][c] * J[k][c];
    }
  double det = -1, none[1][6];
  kernels::cholesky6_solve<L>(A, none, 0, &det);
  EXPECT_TRUE(det >= 0 && det < 1e-20) << det;
}

// A URDF axis is a direction: one whose norm overflows (1e200) is still that direction.
TEST(KinematicsLimits, HugeUrdfAxisIsNormalised) {
  const std::string urdf = R"(<robot name="r">
  <link name="a"/><link name="b"/>
  <joint name="j" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="1e200 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>)";
  const KinematicChain c = KinematicChain::from_urdf_string(urdf, "a", "b");
  ASSERT_EQ(c.dof(), 1);
  EXPECT_NEAR(c.joints()[0].axis.x(), 1.0, 1e-12);
  EXPECT_EQ(c.joints()[0].axis.y(), 0.0);
  // "no limit" written as +-1e10 still loads (the bound on limits is 1e30)
  std::string wide = urdf;
  wide.replace(wide.find("lower=\"-1\" upper=\"1\""), 20, "lower=\"-1e10\" upper=\"1e10\"");
  EXPECT_EQ(KinematicChain::from_urdf_string(wide, "a", "b").upper()[0], 1e10);
}

// Joint values far beyond one turn (a "no limit" revolute joint written as +-1e10 seeds there):
// the vector lanes reduce them by whole turns instead of returning NaN, so batched FK agrees
// with the scalar chain in every lane, and IK with random seeds in such limits still solves.
TEST(KinematicsLimits, HugeJointValuesReduceByWholeTurns) {
  // the Panda with the URDF habit of +-1e10 for "no limit" (HugeUrdfAxisIsNormalised loads such
  // limits from a URDF)
  const KinematicChain panda = KinematicChain::panda();
  const KinematicChain c =
      panda.with_limits(Eigen::VectorXd::Constant(7, -1e10), Eigen::VectorXd::Constant(7, 1e10));
  const int dof = c.dof();
  constexpr int B = 16;  // whole vectors on every target, and a scalar check of each lane
  std::vector<double> q(dof * B), pos(3 * B), rot(9 * B);
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> U(-1e10, 1e10);
  for (auto& v : q) v = U(rng);
  q[0] = 2e6;  // just past the old bound
  forward_kinematics(c, image_view<const double>(q.data(), dof, B), image_view(pos.data(), 3, B),
                     image_view(rot.data(), 9, B));
  for (int b = 0; b < B; ++b) {
    Eigen::VectorXd qb(dof);
    for (int j = 0; j < dof; ++j) qb[j] = q[j * B + b];
    const Eigen::Vector3d p = c.fk(qb).translation();
    for (int a = 0; a < 3; ++a) {
      ASSERT_TRUE(std::isfinite(pos[a * B + b])) << "lane " << b;
      // at |q| ~ 1e10 one ulp of q is ~2e-6 rad, and the reduction may differ by as much
      EXPECT_NEAR(pos[a * B + b], p[a], 1e-4) << "lane " << b << " axis " << a;
    }
  }
  IkOptions o;
  o.seeding = IkSeeding::kRandom;
  std::vector<Transform> targets;
  for (int t = 0; t < 8; ++t)
    targets.push_back(c.fk(panda.mid_limits() + Eigen::VectorXd::Constant(dof, 0.05 * (t + 1))));
  const IkResult r = IkSolver(c, o).solve(targets);
  int solved = 0;
  for (int t = 0; t < 8; ++t) solved += r.success[t] ? 1 : 0;
  EXPECT_GE(solved, 6) << "random seeds in +-1e10 limits";
}

// A configuration's pose and Jacobian do not depend on its place in the batch, bit for bit: the
// batch's tail (B % lanes) ran the scalar lanes (libm sin / cos) while whole vectors ran
// Highway's, which differ in the last bits (a review finding). Each of 37 random
// configurations alone (a batch of 1: all tail) against its column of the batch.
TEST(Kinematics, BatchedFkDoesNotDependOnTheBatchPosition) {
  const KinematicChain c = KinematicChain::panda();
  const int dof = c.dof();
  constexpr int B = 37;
  std::vector<double> q(dof * B), pos(3 * B), rot(9 * B), jac(6 * dof * B);
  std::mt19937 rng(11);
  for (int j = 0; j < dof; ++j) {
    std::uniform_real_distribution<double> U(c.lower()[j], c.upper()[j]);
    for (int b = 0; b < B; ++b) q[j * B + b] = U(rng);
  }
  forward_kinematics(c, image_view<const double>(q.data(), dof, B), image_view(pos.data(), 3, B),
                     image_view(rot.data(), 9, B), image_view(jac.data(), 6 * dof, B));
  int differ = 0;
  for (int b = 0; b < B; ++b) {
    std::vector<double> q1(dof), p1(3), r1(9), j1(6 * dof);
    for (int j = 0; j < dof; ++j) q1[j] = q[j * B + b];
    forward_kinematics(c, image_view<const double>(q1.data(), dof, 1), image_view(p1.data(), 3, 1),
                       image_view(r1.data(), 9, 1), image_view(j1.data(), 6 * dof, 1));
    for (int a = 0; a < 3; ++a) differ += std::memcmp(&p1[a], &pos[a * B + b], 8) != 0;
    for (int k = 0; k < 9; ++k) differ += std::memcmp(&r1[k], &rot[k * B + b], 8) != 0;
    for (int r = 0; r < 6 * dof; ++r) differ += std::memcmp(&j1[r], &jac[r * B + b], 8) != 0;
  }
  EXPECT_EQ(differ, 0);
}

// A mimic joint on the path would be a free joint the robot does not have: refused, naming it.
TEST(KinematicsLimits, MimicJointOnThePathIsRefused) {
  const std::string urdf = R"(<robot name="r">
  <link name="a"/><link name="b"/><link name="c"/>
  <joint name="j1" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="b"/><child link="c"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
    <mimic joint="j1" multiplier="2" offset="0"/></joint>
</robot>)";
  EXPECT_TRUE(testdata::ThrowsError([&] { KinematicChain::from_urdf_string(urdf, "a", "c"); },
                                    ErrorCode::kUnsupported,
                                    std::vector<std::string>{"j2", "mimics joint 'j1'"}));
  EXPECT_EQ(KinematicChain::from_urdf_string(urdf, "a", "b").dof(), 1);  // off the path: fine
}

namespace {

// A kernel chain of one revolute joint about axis 0/1/2 (x/y/z) with the tip 1 m along x; shrunk
// limits +-shrunk, real limits +-real.
kernels::ChainParams one_joint_chain(int axis, double shrunk, double real) {
  kernels::ChainParams c{};
  c.dof = 1;
  for (int k = 0; k < 9; ++k) c.origin_r[0][k] = c.tip_r[k] = k % 4 == 0 ? 1.0 : 0.0;
  c.axis[0][axis] = 1.0;
  c.axis_is_z[0] = axis == 2;
  c.tip_p[0] = 1.0;
  c.lower[0] = -shrunk, c.upper[0] = shrunk, c.q_min[0] = -real, c.q_max[0] = real;
  return c;
}

// The default options' step constants, with 1e-6 tolerances.
kernels::IkStepParams step_params(int free_z) {
  const IkOptions d;
  return {1e-6,
          1e-6,
          d.manipulability_limit,
          d.damping_gain,
          d.null_space_gain,
          d.max_rotation_step,
          d.max_position_step,
          free_z};
}

}  // namespace

// A joint between its shrunk and its real limit (a given seed there, or an iterate clamped to
// the real limit) that moves back towards the centre is not moving towards a limit, so it keeps
// its full weight in the task. It was frozen: |dH/dq| of the clamped distances grew on the way
// back, so only the null-space term (0.01 rad per iteration) moved it.
TEST(KinematicsLimits, JointBeyondTheShrunkLimitsIsFreeToComeBack) {
  using L = kernels::ScalarLanes;
  // One revolute joint about z with the tip 1 m along x; real limits [-1, 1], shrunk [-0.5, 0.5].
  const kernels::ChainParams c = one_joint_chain(2, 0.5, 1.0);
  const kernels::IkStepParams o = step_params(0);
  const double goal = 0.2;
  const double target[12] = {
      std::cos(goal), -std::sin(goal), 0, std::sin(goal), std::cos(goal), 0, 0, 0, 1,
      std::cos(goal), std::sin(goal),  0};
  for (const double seed : {0.95, -0.95, 0.3}) {
    double q = seed, prev = 0, err[2];
    const double may_update = 1.0;
    int it = 0;
    for (; it < 12; ++it) {
      kernels::ik_step_lanes<L>(c, o, target, &q, &prev, err, &may_update, 1);
      if (err[0] < 1e-6 && err[1] < 1e-6) break;
    }
    // Frozen, the seed 0.95 would still be near 0.95 - 0.01 * 12 after 12 iterations.
    EXPECT_LT(it, 12) << "seed " << seed << ": q " << q << " error " << err[0] << " m";
    EXPECT_NEAR(q, goal, 1e-5) << "seed " << seed;
  }
}

// A rotation error of exactly pi has no skew part (sin pi is rounding noise), so the rotation
// correction was zero and IK never turned; the axis now comes from the symmetric part. One joint,
// the tip 1 m along x. About z, with the target turned by pi about z: the position error is
// along the radius at the seed, so only the rotation can start the joint. About x, with the tool
// z axis free and the target's z flipped (turned about x): the position is already right, and
// z x z_t = 0 gave no axis. About y, tool z free: a turn about x alone (the first fix) is in the
// null space of this chain and left it stuck (found by a review).
TEST(KinematicsLimits, RotationErrorOfPiIsCorrected) {
  using L = kernels::ScalarLanes;
  // (free tool z, joint axis): about z; about x and about y with the tool z free (a chain that
  // turns the tool about y only: the turn taken must not be about x alone)
  const int cases[3][2] = {{0, 2}, {1, 0}, {1, 1}};
  for (const auto& cs : cases) {
    const int free_z = cs[0], axis = cs[1];
    const kernels::ChainParams c = one_joint_chain(axis, 3.9, 4.0);
    const kernels::IkStepParams o = step_params(free_z);
    // the tool turned by pi about the joint axis (row-major R, then the tip's position)
    double target[12] = {1, 0, 0, 0, 1, 0, 0, 0, 1, 1, 0, 0};
    for (int k = 0; k < 3; ++k)
      if (k != axis) target[4 * k] = -1.0;
    if (axis != 0) target[9] = -1.0;  // the tip turned with it
    double q = 0, prev = 0, err[2];
    const double may_update = 1.0;
    kernels::ik_step_lanes<L>(c, o, target, &q, &prev, err, &may_update, 1);
    const std::string what = "free z " + std::to_string(free_z) + ", axis " + std::to_string(axis);
    EXPECT_NEAR(err[1], M_PI, 1e-12) << what;
    EXPECT_GT(std::abs(q), 0.05) << what << ": the first step turns the joint";
    for (int it = 0; it < 40 && !(err[0] < 1e-6 && err[1] < 1e-6); ++it)
      kernels::ik_step_lanes<L>(c, o, target, &q, &prev, err, &may_update, 1);
    EXPECT_LT(err[0], 1e-6) << what;
    EXPECT_LT(err[1], 1e-6) << what;
    EXPECT_NEAR(std::abs(q), M_PI, 1e-5) << what;
  }
}

// A URDF continuous joint wraps: from 3.0 rad to a target at -3.0 rad the short way is forward
// through pi. Clamped at pi (as before) the joint stopped there, 0.14 rad short. Given a range
// below a whole turn it is clamped again.
TEST(KinematicsLimits, ContinuousJointWrapsThroughPi) {
  const std::string urdf = R"(<robot name="r">
  <link name="a"/><link name="b"/><link name="c"/>
  <joint name="j" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/></joint>
  <joint name="tip" type="fixed"><parent link="b"/><child link="c"/>
    <origin xyz="1 0 0" rpy="0 0 0"/></joint>
</robot>)";
  const KinematicChain chain = KinematicChain::from_urdf_string(urdf, "a", "c");
  ASSERT_EQ(chain.dof(), 1);
  EXPECT_TRUE(chain.joints()[0].continuous);
  EXPECT_DOUBLE_EQ(chain.upper()[0], M_PI);
  Eigen::VectorXd goal(1);
  goal << -3.0;
  const std::vector<Transform> target{chain.fk(goal)};
  IkOptions o = IkOptions::strict();
  o.seeding = IkSeeding::kGiven;
  o.given_seeds = Eigen::MatrixXd::Constant(1, 1, 3.0);
  o.max_seeds = 1;
  o.max_iterations = 20;
  const IkResult r = IkSolver(chain, o).solve(target);
  EXPECT_EQ(r.success[0], 1) << "q " << r.q(0, 0) << ", rotation error " << r.rotation_error[0];
  EXPECT_NEAR(r.q(0, 0), -3.0, 1e-4);
  EXPECT_LE(r.iterations[0], 10);  // the short way: 0.28 rad, not 6 rad back through 0

  // A range wider than a turn keeps the iterate where it is: from 0.4 to a target at 0.5 in
  // [-10, 10] the answer is 0.5 (a modulo into [lower, lower + 2 pi) gave 0.5 - 2 pi).
  {
    Eigen::VectorXd lo(1), hi(1), g(1);
    lo << -10.0;
    hi << 10.0;
    g << 0.5;
    IkOptions w = o;
    w.given_seeds = Eigen::MatrixXd::Constant(1, 1, 0.4);
    const KinematicChain wide = chain.with_limits(lo, hi);
    const IkResult rw = IkSolver(wide, w).solve({wide.fk(g)});
    EXPECT_EQ(rw.success[0], 1);
    EXPECT_NEAR(rw.q(0, 0), 0.5, 1e-4);
  }
  // kClosestToReference measures a wrapping joint the short way round: -3.08 is 0.10 from 3.1
  // (the plain difference, 6.18, made a branch across pi lose to any nearer-looking one).
  {
    kernels::ChainParams c{};
    c.dof = 2;
    c.wrap[0] = 1;
    const double q[2] = {-3.08, -3.08}, ref[2] = {3.1, 3.1};
    const double d0 = 2 * M_PI - 6.18;
    EXPECT_NEAR(kernels::ik_reference_distance2(c, q, 1, ref), d0 * d0 + 6.18 * 6.18, 1e-9);
  }

  // limited to [-pi, 3.1]: clamped, so the forward path stops at 3.1
  Eigen::VectorXd lo(1), hi(1);
  lo << -M_PI;
  hi << 3.1;
  const IkResult c = IkSolver(chain.with_limits(lo, hi), o).solve(target);
  EXPECT_LE(c.q(0, 0), 3.1);
  EXPECT_GE(c.q(0, 0), -M_PI);
  if (c.success[0]) EXPECT_GT(c.iterations[0], r.iterations[0]);
}
