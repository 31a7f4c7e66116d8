// The scorer row MLP and QNetwork::score on CUDA against the CPU backend (skipped without a
// GPU), the CUDA Q-network kernel's code emulated on the host (every build with CUDA), and the
// device checks that run everywhere.

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>
#include <string>
#include <vector>

#include "api/src/network_qnet_cuda.hpp"
#include "kernels/network.hpp"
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

// ---- QNetwork::score on CUDA ------------------------------------------------------------------

constexpr QNetworkVariant kVariants[] = {QNetworkVariant::kFusion, QNetworkVariant::kHeightmapOnly,
                                         QNetworkVariant::kPoseOnly};

// A arbitrary actions: translations within +-0.08 m, rotations within +-0.6 rad.
ActionSet random_actions(std::int64_t A, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> t(-0.08f, 0.08f), r(-0.6f, 0.6f);
  std::vector<float> v(static_cast<std::size_t>(A) * 6);
  for (std::int64_t a = 0; a < A; ++a)
    for (int k = 0; k < 6; ++k) v[a * 6 + k] = k < 3 ? t(rng) : r(rng);
  return ActionSet::from_values(std::move(v));
}

std::string variant_name(QNetworkVariant v) {
  return v == QNetworkVariant::kFusion     ? "fusion"
         : v == QNetworkVariant::kPoseOnly ? "pose-only"
                                           : "heightmap-only";
}

// Every Q within a relative 1e-4 (of max(1, |cpu|): Q values are O(1) and may cross zero).
::testing::AssertionResult QClose(const Tensor& got, const Tensor& cpu) {
  if (got.shape != cpu.shape)
    return ::testing::AssertionFailure()
           << "shape " << got.shape_str() << " vs " << cpu.shape_str();
  double worst = 0.0;
  std::size_t at = 0;
  for (std::size_t i = 0; i < cpu.data.size(); ++i) {
    const double d = std::fabs(static_cast<double>(got.data[i]) - cpu.data[i]) /
                     std::max(1.0, std::fabs(static_cast<double>(cpu.data[i])));
    if (!(d <= worst)) {  // NaN counts as the worst
      worst = d;
      at = i;
    }
  }
  if (worst <= 1e-4) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure() << "relative difference " << worst << " at " << at << " ("
                                       << got.data[at] << " vs " << cpu.data[at] << ")";
}

TEST(NetworkCuda, DotColumnIsTheColumnOfAProduct) {
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  std::vector<float> x(40), wt(40 * 7);
  for (float& v : x) v = u(rng);
  for (float& v : wt) v = u(rng);
  for (int col = 0; col < 7; ++col) {
    float want = 0.0f;
    for (int k = 0; k < 40; ++k) want += x[k] * wt[k * 7 + col];
    EXPECT_EQ(kernels::dot_column(x.data(), wt.data(), 40, 7, col), want) << col;
  }
}

// The CUDA kernel's per-lane code, run on the host by the emulation in qnetwork_cuda.cu: checks
// the packing, the indexing and the phase structure on machines without a GPU, and (lanes in
// both orders, bit-identical) that no lane reads what another writes within a phase.
TEST(NetworkCuda, QNetworkKernelEmulatedOnTheHostMatchesTheCpu) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  for (QNetworkVariant v : kVariants) {
    const QNetwork net(reference::random_qnetwork(v, 40 + static_cast<int>(v)), v);
    for (int n : {1, 3, 8}) {
      const QObservation ob = reference::random_observation(n, 50 + n);
      for (const ActionSet& a : {ActionSet::code486(), random_actions(97, 60 + n)}) {
        const Tensor cpu = net.score(ob, a);
        const Tensor emu = detail::QNetworkCuda::emulate(net, ob, a, false);
        EXPECT_TRUE(QClose(emu, cpu)) << variant_name(v) << " n " << n << " A " << a.size();
        if (a.size() == 97) {
          const Tensor rev = detail::QNetworkCuda::emulate(net, ob, a, true);
          EXPECT_EQ(rev.data, emu.data) << variant_name(v) << " n " << n;
        }
      }
    }
  }
  const QNetwork net(reference::random_qnetwork(QNetworkVariant::kFusion, 45));
  const QObservation ob = reference::random_observation(8, 58);
  const ActionSet a = ActionSet::thesis729();
  EXPECT_TRUE(QClose(detail::QNetworkCuda::emulate(net, ob, a, false), net.score(ob, a)));
}

TEST(NetworkCuda, QNetworkMatchesTheCpu) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device (built with CUDA: " << built_with_cuda() << ")";
  for (QNetworkVariant v : kVariants) {
    const QNetwork net(reference::random_qnetwork(v, 70 + static_cast<int>(v)), v);
    for (int n : {1, 8}) {
      const QObservation ob = reference::random_observation(n, 80 + n);
      for (const ActionSet& a :
           {ActionSet::code486(), ActionSet::thesis729(), random_actions(1000, 90 + n)}) {
        const Tensor cpu = net.score(ob, a);
        const Tensor gpu = net.score(ob, a, QNetworkOptions{}, Device::cuda(0));
        EXPECT_TRUE(QClose(gpu, cpu)) << variant_name(v) << " n " << n << " A " << a.size();
      }
    }
  }
}

// More actions than one device chunk (2^20): the rows on both sides of the chunk boundary and the
// last ones against the CPU on just those actions.
TEST(NetworkCuda, QNetworkChunksLargeActionSets) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device (built with CUDA: " << built_with_cuda() << ")";
  const QNetwork net(reference::random_qnetwork(QNetworkVariant::kFusion, 75));
  const QObservation ob = reference::random_observation(5, 76);
  const std::int64_t A = (std::int64_t{1} << 20) + 37;
  const ActionSet all = random_actions(A, 77);
  const Tensor gpu = net.score(ob, all, QNetworkOptions{}, Device::cuda(0));
  ASSERT_EQ(gpu.shape, (std::vector<std::int64_t>{A, 2}));
  std::vector<std::int64_t> rows;
  for (std::int64_t r : {std::int64_t{0}, std::int64_t{1} << 20}) {
    for (std::int64_t k = -3; k < 3; ++k)
      if (r + k >= 0) rows.push_back(r + k);
  }
  rows.push_back(A - 1);
  std::vector<float> v, want_rows;
  for (std::int64_t r : rows) {
    v.insert(v.end(), all.values.begin() + r * 6, all.values.begin() + r * 6 + 6);
    want_rows.insert(want_rows.end(), gpu.data.begin() + r * 2, gpu.data.begin() + r * 2 + 2);
  }
  const Tensor cpu = net.score(ob, ActionSet::from_values(v));
  EXPECT_TRUE(QClose(Tensor({static_cast<std::int64_t>(rows.size()), 2}, want_rows), cpu));
}

// The code each call throws on `device` (kInvalidArgument... or -1 when it does not throw).
template <typename F>
int code_of(F&& f) {
  try {
    f();
  } catch (const Error& e) {
    return static_cast<int>(e.code());
  }
  return -1;
}

TEST(NetworkCuda, QNetworkBadInputGivesTheCpuCodesOnCuda) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device (built with CUDA: " << built_with_cuda() << ")";
  const Device gpu = Device::cuda(0);
  const QNetwork net(reference::random_qnetwork(QNetworkVariant::kFusion, 78));
  const QObservation good = reference::random_observation(3, 79);
  const ActionSet actions = ActionSet::code486();
  const Tensor before = net.score(good, actions, QNetworkOptions{}, gpu);
  QNetworkOptions bf16;
  bf16.precision = Precision::kBF16;
  EXPECT_TRUE(ThrowsError([&] { net.score(good, actions, bf16, gpu); }, ErrorCode::kUnsupported,
                          std::vector<std::string>{"kBF16", "cuda:0"}));
  std::vector<QObservation> bad(5, good);
  bad[0].heightmap.pop_back();
  bad[1].objects.push_back(1.0f);
  bad[2] = reference::random_observation(9, 82);
  bad[3] = reference::random_observation(0, 83);
  bad[4].heightmap.clear();
  for (std::size_t k = 0; k < bad.size(); ++k) {
    const QObservation copy = bad[k];
    const int cpu = code_of([&] { net.score(bad[k], actions); });
    const int cuda = code_of([&] { net.score(bad[k], actions, QNetworkOptions{}, gpu); });
    EXPECT_NE(cpu, -1) << k;
    EXPECT_EQ(cuda, cpu) << k;
    EXPECT_EQ(bad[k].heightmap, copy.heightmap) << k;
    EXPECT_EQ(bad[k].objects, copy.objects) << k;
  }
  ActionSet odd;
  odd.values = {1, 2, 3};
  for (const ActionSet& a : {ActionSet{}, odd})
    EXPECT_EQ(code_of([&] { net.score(good, a, QNetworkOptions{}, gpu); }),
              code_of([&] { net.score(good, a); }));
  QNetworkOptions nonsense;
  nonsense.precision = static_cast<Precision>(7);
  EXPECT_TRUE(ThrowsError([&] { net.score(good, actions, nonsense, gpu); },
                          ErrorCode::kInvalidArgument, "precision"));
  EXPECT_EQ(net.score(good, actions, QNetworkOptions{}, gpu).data, before.data);  // unchanged
}

// Runs everywhere: the documented errors for a CUDA device that is not there, the argument
// checks before the device check, and the CPU device meaning the overloads without one.
TEST(NetworkCuda, QNetworkOnAnUnavailableDeviceIsRejected) {
  const QNetwork net(reference::random_qnetwork(QNetworkVariant::kFusion, 85));
  const QObservation good = reference::random_observation(2, 86);
  const QObservation copy = good;
  const ActionSet actions = ActionSet::code486();
  EXPECT_TRUE(ThrowsError([&] { net.score(good, actions, QNetworkOptions{}, Device::cuda(99)); },
                          ErrorCode::kDeviceUnavailable,
                          std::vector<std::string>{"cuda:99", "not available"}));
  if (!Device::cuda(0).is_available()) {
    EXPECT_TRUE(ThrowsError([&] { net.score(good, actions, QNetworkOptions{}, Device::cuda()); },
                            ErrorCode::kDeviceUnavailable,
                            std::vector<std::string>{"device", "cuda:0", "not available"}));
    QNetworkOptions bf16;
    bf16.precision = Precision::kBF16;
    EXPECT_TRUE(ThrowsError([&] { net.score(good, actions, bf16, Device::cuda()); },
                            ErrorCode::kDeviceUnavailable, "cuda:0"));
    QObservation bad = good;
    bad.objects.push_back(0.5f);
    EXPECT_TRUE(ThrowsError([&] { net.score(bad, actions, QNetworkOptions{}, Device::cuda()); },
                            ErrorCode::kShapeMismatch, "objects"));
    EXPECT_TRUE(
        ThrowsError([&] { net.score(good, ActionSet{}, QNetworkOptions{}, Device::cuda()); },
                    ErrorCode::kInvalidArgument, "empty"));
  }
  EXPECT_EQ(good.objects, copy.objects);
  EXPECT_EQ(good.heightmap, copy.heightmap);
  EXPECT_EQ(net.score(good, actions, QNetworkOptions{}, Device::cpu()).data,
            net.score(good, actions).data);
  EXPECT_EQ(supports(Op::kQNetworkScore, Device::cuda(0)), built_with_cuda());
  EXPECT_TRUE(supports(Op::kQNetworkScore, Device::cpu()));
  EXPECT_STREQ(to_string(Op::kQNetworkScore), "qnetwork_score");
}

}  // namespace
}  // namespace pilekit
