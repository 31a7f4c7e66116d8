// CUDA kinematics vs the CPU backend (same kernels/kinematics_lanes.inc math). Skips cleanly
// without a GPU.

#include <gtest/gtest.h>

#include <random>

#include "pilekit/pilekit.hpp"
#include "support/expect_error.hpp"
#include "support/odd_chain.hpp"

using namespace pilekit;

namespace {
Eigen::MatrixXd random_configs(const KinematicChain& c, int n, unsigned seed) {
  std::mt19937 rng(seed);
  Eigen::MatrixXd q(c.dof(), n);
  for (int b = 0; b < n; ++b)
    for (int j = 0; j < c.dof(); ++j)
      q(j, b) = std::uniform_real_distribution<double>(c.lower()[j], c.upper()[j])(rng);
  return q;
}
}  // namespace

TEST(KinematicsCuda, BatchedFkMatchesCpu) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device: CUDA kinematics tests skipped";
  // the Panda (z-axis joints) and a chain with general axes and prismatic joints
  for (const KinematicChain& chain :
       {KinematicChain::panda(KinematicChain::panda_suction_tool()), testdata::odd_chain()}) {
    const int B = 1000, dof = chain.dof();
    const Eigen::MatrixXd q = random_configs(chain, B, 3);
    // Row-major SoA host copy (row j = joint j of every configuration).
    std::vector<double> qh(static_cast<std::size_t>(dof) * B);
    for (int j = 0; j < dof; ++j)
      for (int b = 0; b < B; ++b) qh[j * B + b] = q(j, b);
    std::vector<double> pos(3 * B), rot(9 * B), jac(6 * dof * B);
    forward_kinematics(chain, image_view<const double>(qh.data(), dof, B),
                       image_view(pos.data(), 3, B), image_view(rot.data(), 9, B),
                       image_view(jac.data(), 6 * dof, B));
    const Device gpu = Device::cuda(0);
    auto qd = DeviceBuffer<double>::from_host(qh, gpu);
    DeviceBuffer<double> pd(3 * B, gpu), rd(9 * B, gpu), jd(6 * dof * B, gpu);
    forward_kinematics(chain, qd.image(dof, B), pd.image(3, B), rd.image(9, B),
                       jd.image(6 * dof, B));
    const auto pg = pd.to_host(), rg = rd.to_host(), jg = jd.to_host();
    for (int i = 0; i < 3 * B; ++i) ASSERT_NEAR(pg[i], pos[i], 1e-12);
    for (int i = 0; i < 9 * B; ++i) ASSERT_NEAR(rg[i], rot[i], 1e-12);
    for (int i = 0; i < 6 * dof * B; ++i) ASSERT_NEAR(jg[i], jac[i], 1e-12);
  }
}

TEST(KinematicsCuda, IkSolvesTheSameTargetsAsCpu) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device: CUDA kinematics tests skipped";
  KinematicChain chain = KinematicChain::panda();
  const Eigen::MatrixXd q = random_configs(chain, 2000, 4);
  std::vector<Transform> targets;
  for (int b = 0; b < q.cols(); ++b) targets.push_back(chain.fk(q.col(b)));
  IkOptions o;
  o.limit_shrink = 1.0;
  const IkResult cpu = IkSolver(chain, o, Device::cpu()).solve(targets);
  const IkResult gpu = IkSolver(chain, o, Device::cuda(0)).solve(targets);
  EXPECT_GE(gpu.solved(), cpu.solved() - 5);
  for (std::size_t t = 0; t < targets.size(); ++t) {
    if (!gpu.success[t]) continue;
    const Transform T = chain.fk(gpu.q.col(t));
    ASSERT_LT((T.translation() - targets[t].translation()).norm(), 1e-3);
    ASSERT_LT(Eigen::AngleAxisd(T.linear().transpose() * targets[t].linear()).angle(), 0.01745329);
  }
}

// q labelled cuda:0 over host memory is refused before the kernel reads it (only the outputs'
// memory was checked; found by a review). Needs a GPU: not run on the machines without one.
TEST(KinematicsCuda, HostMemoryLabelledCudaIsRefused) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device: CUDA kinematics tests skipped";
  const KinematicChain chain = KinematicChain::panda();
  const int B = 4;
  std::vector<double> qh(7 * B, 0.0);
  const Device gpu = Device::cuda(0);
  DeviceBuffer<double> pd(3 * B, gpu), rd(9 * B, gpu);
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        forward_kinematics(chain, ImageView<const double>(qh.data(), {7, B}, {B, 1}, gpu),
                           pd.image(3, B), rd.image(9, B));
      },
      ErrorCode::kDeviceMismatch, "q"));
}
