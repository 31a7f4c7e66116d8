// IkSolver resource limits and option validation not covered by test_kinematics_kdl.cpp.

#include <gtest/gtest.h>

#include "pilekit/pilekit.hpp"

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
