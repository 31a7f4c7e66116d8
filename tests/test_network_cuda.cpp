// The scorer row MLP on CUDA against the CPU backend (skipped without a GPU), and the device
// checks that run everywhere.

#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "pilekit/pilekit.hpp"
#include "reference/network_reference.hpp"
#include "support/expect_error.hpp"

namespace pilekit {
namespace {

using testdata::ThrowsError;

struct ScorerCase {
  std::vector<float> hm = std::vector<float>(128 * 128), grasps = std::vector<float>(32 * 6),
                     poses = std::vector<float>(300 * 7);
  ScorerObject obj{std::vector<float>(14, 0.1f)};
  ScorerCase() {
    std::mt19937 rng(5);
    std::uniform_real_distribution<float> u(-0.5f, 0.5f);
    for (auto* v : {&hm, &grasps, &poses})
      for (float& x : *v) x = u(rng);
  }
};

TEST(NetworkCuda, ScorerRowsMatchTheCpu) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device (built with CUDA: " << built_with_cuda() << ")";
  const ScorerCase c;
  for (bool pickable : {true, false}) {
    const ReorientScorer s(
        reference::random_scorer(pickable, 7),
        pickable ? ReorientScorer::Kind::kPickable : ReorientScorer::Kind::kReorientable);
    const Tensor cpu = s.score(c.hm, c.obj, c.grasps, c.poses);
    const Tensor gpu = s.score(c.hm, c.obj, c.grasps, c.poses, Device::cuda(0));
    ASSERT_EQ(gpu.shape, cpu.shape);
    for (std::size_t i = 0; i < cpu.data.size(); ++i)
      EXPECT_LE(std::fabs(gpu.data[i] - cpu.data[i]), 1e-4 * std::max(1.0f, std::fabs(cpu.data[i])))
          << i;
  }
}

TEST(NetworkCuda, UnavailableOrUnsupportedDevicesAreRejected) {
  const ScorerCase c;
  const ReorientScorer s(reference::random_scorer(true, 8), ReorientScorer::Kind::kPickable);
  EXPECT_TRUE(ThrowsError([&] { s.score(c.hm, c.obj, c.grasps, c.poses, Device::cuda(99)); },
                          ErrorCode::kDeviceUnavailable, "device"));
  EXPECT_EQ(supports(Op::kReorientScorerRows, Device::cuda(0)), built_with_cuda());
  EXPECT_FALSE(supports(Op::kNetworkInference, Device::cuda(0)));
  EXPECT_TRUE(supports(Op::kNetworkInference, Device::cpu()));
}

}  // namespace
}  // namespace pilekit
