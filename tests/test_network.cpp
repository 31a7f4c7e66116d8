// Network layers and models against the scalar double-precision references in
// tests/reference/network_reference.cpp (no splits, padded tokens included), plus bad input.
// Tolerance: |got - ref| <= 1e-4 * max(|ref|, 1) per element.

#include <gtest/gtest.h>
#include <hwy/targets.h>
#include <tbb/task_arena.h>

#include <cmath>
#include <iostream>
#include <limits>
#include <random>

#include "backends/cpu/bf16_cpu.hpp"
#include "backends/cpu/cpu_info.hpp"
#include "backends/cpu/network_cpu.hpp"
#include "pilekit/pilekit.hpp"
#include "reference/network_reference.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"

namespace pilekit {
namespace {

using testdata::ThrowsError;
namespace ref = reference;

constexpr double kTol = 1e-4;

::testing::AssertionResult Close(const std::vector<float>& got, const ref::Vec& want) {
  if (got.size() != want.size())
    return ::testing::AssertionFailure() << "size " << got.size() << " vs " << want.size();
  for (std::size_t i = 0; i < got.size(); ++i)
    if (!(std::fabs(got[i] - want[i]) <= kTol * std::max(std::fabs(want[i]), 1.0)))
      return ::testing::AssertionFailure()
             << "element " << i << ": " << got[i] << " vs reference " << want[i];
  return ::testing::AssertionSuccess();
}

Tensor random_tensor(std::vector<std::int64_t> shape, unsigned seed, float a = 1.0f) {
  Tensor t(std::move(shape));
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-a, a);
  for (float& v : t.data) v = u(rng);
  return t;
}

ref::Vec as_vec(const Tensor& t) { return ref::Vec(t.data.begin(), t.data.end()); }

TEST(NetworkLayers, Conv2dGeneralKernelStridePadding) {
  struct Case {
    int n, c, h, w, o, kh, kw, stride, pad;
  };
  for (const Case& k : {Case{1, 3, 9, 7, 5, 3, 3, 1, 1}, Case{2, 2, 10, 11, 4, 5, 3, 2, 2},
                        Case{1, 1, 6, 6, 2, 1, 1, 3, 0}, Case{3, 4, 8, 8, 6, 4, 2, 2, 1}}) {
    const Tensor x = random_tensor({k.n, k.c, k.h, k.w}, 1);
    const Tensor w = random_tensor({k.o, k.c, k.kh, k.kw}, 2);
    const Tensor b = random_tensor({k.o}, 3);
    const Tensor y = nn::conv2d(x, w, b, k.stride, k.pad);
    const std::int64_t per = static_cast<std::int64_t>(k.c) * k.h * k.w;
    ref::Vec want;
    int oh = 0, ow = 0;
    for (int i = 0; i < k.n; ++i) {
      const ref::Vec img(x.data.begin() + i * per, x.data.begin() + (i + 1) * per);
      const ref::Vec r = ref::conv2d(img, k.c, k.h, k.w, w, b, k.stride, k.pad, &oh, &ow);
      want.insert(want.end(), r.begin(), r.end());
    }
    EXPECT_EQ(y.shape, (std::vector<std::int64_t>{k.n, k.o, oh, ow}));
    EXPECT_TRUE(Close(y.data, want)) << k.kh << "x" << k.kw << " s" << k.stride << " p" << k.pad;
  }
}

TEST(NetworkLayers, PoolsReluSigmoid) {
  const Tensor x = random_tensor({2, 3, 9, 8}, 4);
  for (bool max : {true, false})
    for (int k : {2, 3}) {
      const int pad = k / 2;
      const Tensor y = max ? nn::max_pool2d(x, k, k, pad) : nn::avg_pool2d(x, k, k, pad);
      ref::Vec want;
      int oh, ow;
      for (int i = 0; i < 2; ++i) {
        const ref::Vec img(x.data.begin() + i * 216, x.data.begin() + (i + 1) * 216);
        const ref::Vec r = ref::pool2d(img, 3, 9, 8, k, k, pad, max, &oh, &ow);
        want.insert(want.end(), r.begin(), r.end());
      }
      EXPECT_EQ(y.shape, (std::vector<std::int64_t>{2, 3, oh, ow}));
      EXPECT_TRUE(Close(y.data, want)) << (max ? "max" : "avg") << k;
    }
  EXPECT_TRUE(Close(nn::relu(x).data, ref::relu(as_vec(x))));
  const Tensor s = nn::sigmoid(x);
  for (std::size_t i = 0; i < s.data.size(); ++i)
    EXPECT_NEAR(s.data[i], 1.0 / (1.0 + std::exp(-static_cast<double>(x.data[i]))), 1e-6);
}

// Windows far larger than the image (allowed: kernel <= size + 2 padding): the loops cover the
// image, not the window, and the mean divides by the whole window in float (kh kw in int
// overflowed past 46340; a kernel of 2^21 looped 4.4e12 times).
TEST(NetworkLayers, PoolWindowsMuchLargerThanTheImage) {
  Tensor x({1, 2, 1, 1});
  x.data = {3.0f, -2.0f};
  const int k = 46341, pad = 23170;
  const Tensor a = nn::avg_pool2d(x, k, 1, pad);
  ASSERT_EQ(a.shape, (std::vector<std::int64_t>{1, 2, 1, 1}));
  const float div = static_cast<float>(k) * static_cast<float>(k);
  EXPECT_EQ(a.data[0], 3.0f / div);
  EXPECT_EQ(a.data[1], -2.0f / div);
  const Tensor m = nn::max_pool2d(x, (1 << 21) + 1, 1, 1 << 20);
  ASSERT_EQ(m.shape, (std::vector<std::int64_t>{1, 2, 1, 1}));
  EXPECT_EQ(m.data, x.data);
  // a 5 x 4 image, kernel 9, padding 4: 25 windows each reaching past every side
  const Tensor y = random_tensor({1, 1, 5, 4}, 40);
  for (bool max : {true, false}) {
    const Tensor got = max ? nn::max_pool2d(y, 9, 1, 4) : nn::avg_pool2d(y, 9, 1, 4);
    int oh, ow;
    const ref::Vec want = ref::pool2d(as_vec(y), 1, 5, 4, 9, 1, 4, max, &oh, &ow);
    EXPECT_EQ(got.shape, (std::vector<std::int64_t>{1, 1, oh, ow}));
    EXPECT_TRUE(Close(got.data, want)) << (max ? "max" : "avg");
  }
}

TEST(NetworkLayers, LinearAndLayerNorm) {
  const Tensor x = random_tensor({37, 19}, 5, 3.0f);
  const Tensor w = random_tensor({23, 19}, 6), b = random_tensor({23}, 7);
  EXPECT_TRUE(Close(nn::linear(x, w, b).data, ref::linear(as_vec(x), 37, w, b)));
  EXPECT_TRUE(Close(nn::linear(x, w, Tensor()).data, ref::linear(as_vec(x), 37, w, Tensor())));
  const Tensor g = random_tensor({19}, 8), be = random_tensor({19}, 9);
  EXPECT_TRUE(Close(nn::layer_norm(x, g, be).data, ref::layer_norm(as_vec(x), 19, g, be, 1e-5)));
}

nn::EncoderLayerWeights random_layer(unsigned seed) {
  const TensorDict sd = ref::random_qnetwork(QNetworkVariant::kPoseOnly, seed);
  return nn::EncoderLayerWeights::from_state_dict(sd, "transformer.layers.1.", 32, 64);
}

TEST(NetworkLayers, AttentionAndEncoderLayerWithKeyPaddingMask) {
  const int B = 5, L = 8, E = 32;
  const Tensor x = random_tensor({B, L, E}, 10, 2.0f);
  std::vector<std::uint8_t> mask(B * L, 0);
  for (int b = 0; b < B; ++b)
    for (int j = b + 1; j < L; ++j) mask[b * L + j] = 1;  // sequence b has b+1 present keys
  const auto w = random_layer(11);
  const Tensor sa = nn::multihead_self_attention(x, mask, w.self_attn, 4);
  const Tensor enc = nn::transformer_encoder_layer(x, mask, w, 4);
  const Tensor enc_nomask = nn::transformer_encoder_layer(x, {}, w, 4);
  for (int b = 0; b < B; ++b) {
    const ref::Vec xs(x.data.begin() + b * L * E, x.data.begin() + (b + 1) * L * E);
    const std::vector<std::uint8_t> m(mask.begin() + b * L, mask.begin() + (b + 1) * L);
    auto slice = [&](const Tensor& t) {
      return std::vector<float>(t.data.begin() + b * L * E, t.data.begin() + (b + 1) * L * E);
    };
    EXPECT_TRUE(Close(slice(sa), ref::self_attention(xs, L, E, 4, m, w.self_attn))) << b;
    EXPECT_TRUE(Close(slice(enc), ref::encoder_layer(xs, L, E, 4, m, w))) << b;
    EXPECT_TRUE(Close(slice(enc_nomask), ref::encoder_layer(xs, L, E, 4, {}, w))) << b;
  }
}

TEST(NetworkLayers, FullyMaskedSequenceGivesNaNAsInPyTorch) {
  const Tensor x = random_tensor({1, 3, 32}, 12);
  const auto w = random_layer(13);
  const Tensor y = nn::multihead_self_attention(x, {1, 1, 1}, w.self_attn, 4);
  for (float v : y.data) EXPECT_TRUE(std::isnan(v));
}

TEST(NetworkModels, QNetworkVariantsMatchTheUnsplitReference) {
  const ActionSet actions = ActionSet::code486();
  for (QNetworkVariant v :
       {QNetworkVariant::kFusion, QNetworkVariant::kHeightmapOnly, QNetworkVariant::kPoseOnly}) {
    const TensorDict sd = ref::random_qnetwork(v, 20 + static_cast<int>(v));
    const QNetwork net(sd, v);
    for (int n : {1, 5, 8}) {
      const QObservation ob = ref::random_observation(n, 30 + n);
      const Tensor q = net.score(ob, actions);
      ASSERT_EQ(q.shape, (std::vector<std::int64_t>{486, 2}));
      for (int a : {0, 1, 200, 485}) {
        const ref::Vec want = ref::qnetwork(sd, v, ob, actions.values.data() + 6 * a);
        EXPECT_TRUE(Close({q.data[2 * a], q.data[2 * a + 1]}, want))
            << "variant " << static_cast<int>(v) << " n " << n << " action " << a;
      }
    }
  }
}

// The SIMD targets this CPU runs and this build compiled, widest first (the kernels' vector
// width: 16, 8, 4 lanes, then scalar, where the lanes kernels hand over to their fallbacks: the
// Q-network's row path, the encoder's per-element formulas). The sanitizer builds compile AVX2
// and the baseline only.
std::vector<std::int64_t> x86_targets() {
  std::vector<std::int64_t> out;
  for (std::int64_t t : {std::int64_t{HWY_AVX3}, std::int64_t{HWY_AVX2}, std::int64_t{HWY_SSE4},
                         std::int64_t{HWY_SCALAR}})
    if (hwy::SupportedTargets() & cpu::compiled_simd_targets() & t) out.push_back(t);
  return out;
}

// Runs f once per SIMD target (Highway's dispatch forced to it), then restores the default.
template <typename F>
void for_each_target(F&& f) {
  if (x86_targets().empty()) f();  // not x86: the default dispatch only
  for (std::int64_t t : x86_targets()) {
    hwy::SetSupportedTargetsForTest(t);
    SCOPED_TRACE(std::string("SIMD target ") + hwy::TargetName(t));
    f();
  }
  hwy::SetSupportedTargetsForTest(0);
}

// The per-action path keeps whole blocks of SIMD-width actions: every token count (1..8, each
// its own compiled attention), action counts around the block width, and each SIMD target.
TEST(NetworkModels, QNetworkAnyTokenAndActionCountOnEveryTarget) {
  std::mt19937 rng(90);
  std::uniform_real_distribution<float> u(-0.1f, 0.1f);
  constexpr int kA = 20;  // prefixes of 1, 3, 16, 17 and 20 actions
  std::vector<float> vals(6 * kA);
  for (float& v : vals) v = u(rng);
  for (QNetworkVariant v :
       {QNetworkVariant::kFusion, QNetworkVariant::kHeightmapOnly, QNetworkVariant::kPoseOnly}) {
    const TensorDict sd = ref::random_qnetwork(v, 91 + static_cast<int>(v));
    const QNetwork net(sd, v);
    for (int n = 1; n <= 8; ++n) {
      if (v == QNetworkVariant::kHeightmapOnly && n > 1) break;  // no object tokens
      const QObservation ob = ref::random_observation(n, 100 + n);
      std::vector<ref::Vec> want;
      for (int a = 0; a < kA; ++a) want.push_back(ref::qnetwork(sd, v, ob, vals.data() + 6 * a));
      for (int A : {1, 3, 16, 17, kA}) {
        const ActionSet actions =
            ActionSet::from_values(std::vector<float>(vals.begin(), vals.begin() + 6 * A));
        for_each_target([&] {
          const Tensor q = net.score(ob, actions);
          ASSERT_EQ(q.shape, (std::vector<std::int64_t>{A, 2}));
          for (int a = 0; a < A; ++a)
            ASSERT_TRUE(Close({q.data[2 * a], q.data[2 * a + 1]}, want[a]))
                << "variant " << static_cast<int>(v) << " n " << n << " A " << A << " a " << a;
        });
      }
    }
  }
}

// Each action's Q values are independent of the other actions in the call: a reversed action set
// gives the reversed rows, bit for bit, and a prefix gives the prefix.
TEST(NetworkModels, QNetworkRowsDoNotDependOnTheOtherActions) {
  const QNetwork net(ref::random_qnetwork(QNetworkVariant::kFusion, 95));
  const QObservation ob = ref::random_observation(7, 96);
  const ActionSet all = ActionSet::thesis729();
  std::vector<float> rev;
  for (std::int64_t a = all.size() - 1; a >= 0; --a)
    rev.insert(rev.end(), all.values.begin() + 6 * a, all.values.begin() + 6 * a + 6);
  const Tensor q = net.score(ob, all);
  const Tensor qr = net.score(ob, ActionSet::from_values(rev));
  const Tensor qp = net.score(
      ob, ActionSet::from_values(std::vector<float>(all.values.begin(), all.values.begin() + 6 * 21)));
  for (std::int64_t a = 0; a < all.size(); ++a)
    for (int c = 0; c < 2; ++c) {
      ASSERT_EQ(q.data[2 * a + c], qr.data[2 * (all.size() - 1 - a) + c]) << a;
      if (a < 21) ASSERT_EQ(q.data[2 * a + c], qp.data[2 * a + c]) << a;
    }
}

// The encoder's fused Conv3x3 + ReLU + MaxPool2 block against the scalar reference at every
// block size and a channel count that is not a multiple of 4 (the 1-channel tail), on each SIMD
// target; a NaN input pixel gives NaN exactly in the pooled outputs whose windows see it.
TEST(NetworkLayers, FusedEncoderBlockMatchesTheReference) {
  for (int S : {8, 16, 32, 64, 128})
    for (const std::pair<int, int>& cc : {std::pair<int, int>{2, 4}, {3, 7}, {8, 16}}) {
      const int C = cc.first, Co = cc.second;  // (clang 14 lambdas cannot capture bindings)
      const Tensor w = random_tensor({Co, C, 3, 3}, 110 + S + C, 0.4f);
      const Tensor b = random_tensor({Co}, 111 + S, 0.2f);
      Tensor x = random_tensor({C, S, S}, 112 + S + Co);
      int oh = 0, ow = 0;
      const ref::Vec conv = ref::relu(ref::conv2d(as_vec(x), C, S, S, w, b, 1, 1, &oh, &ow));
      const ref::Vec want = ref::pool2d(conv, Co, S, S, 2, 2, 0, true, &oh, &ow);
      for_each_target([&] {
        std::vector<float> got(static_cast<std::size_t>(Co) * (S / 2) * (S / 2));
        ASSERT_TRUE(cpu::conv3x3_relu_maxpool2(x.data.data(), C, S, w.data.data(), b.data.data(),
                                               Co, got.data()));
        ASSERT_TRUE(Close(got, want)) << "S " << S << " C " << C << " -> " << Co;
      });
      // NaN at (channel 0, 5, 6): conv outputs (4..6, 5..7) of every channel are NaN, so pooled
      // rows 2..3 and columns 2..3 are NaN, nothing else.
      x.data[5 * S + 6] = NAN;
      std::vector<float> got(static_cast<std::size_t>(Co) * (S / 2) * (S / 2));
      ASSERT_TRUE(cpu::conv3x3_relu_maxpool2(x.data.data(), C, S, w.data.data(), b.data.data(), Co,
                                             got.data()));
      for (int co = 0; co < Co; ++co)
        for (int y = 0; y < S / 2; ++y)
          for (int xx = 0; xx < S / 2; ++xx)
            EXPECT_EQ(std::isnan(got[(co * (S / 2) + y) * (S / 2) + xx]),
                      y >= 2 && y <= 3 && xx >= 2 && xx <= 3)
                << S << " " << co << " " << y << " " << xx;
    }
  std::vector<float> out(4);
  const Tensor w = random_tensor({1, 1, 3, 3}, 120);
  EXPECT_FALSE(cpu::conv3x3_relu_maxpool2(w.data.data(), 1, 4, w.data.data(), w.data.data(), 1,
                                          out.data()));  // size 4: not a multiple of 8
}

TEST(NetworkModels, ActionPresetsAndArgHelpers) {
  const ActionSet t = ActionSet::thesis729(), c = ActionSet::code486();
  EXPECT_EQ(t.size(), 729);
  EXPECT_EQ(c.size(), 486);
  for (std::int64_t a = 0; a < c.size(); ++a) EXPECT_GE(c.values[6 * a + 2], 0.0f);
  EXPECT_FLOAT_EQ(t.values[3], static_cast<float>(-22.5 * M_PI / 180));
  Tensor q({3, 2}, {0.1f, 0.5f, NAN, -1.0f, 0.7f, 0.2f});
  const QChoice best = argmax_q(q);
  EXPECT_EQ(best.action, 2);
  EXPECT_FALSE(best.terminate);
  EXPECT_FLOAT_EQ(best.value, 0.7f);
  EXPECT_EQ(argsort(q.data), (std::vector<std::int64_t>{4, 1, 5, 0, 3, 2}));
  EXPECT_EQ(argsort(q.data, false), (std::vector<std::int64_t>{3, 0, 5, 1, 4, 2}));
}

TEST(NetworkModels, ScorersMatchTheUnsplitReference) {
  std::mt19937 rng(40);
  std::uniform_real_distribution<float> u(-0.5f, 0.5f);
  std::vector<float> hm(128 * 128);
  for (float& v : hm) v = 0.25f + u(rng) * 0.5f;
  ScorerObject obj{std::vector<float>(14, 0.0f)};
  obj.values[3] = 1.0f;
  for (int k = 7; k < 14; ++k) obj.values[k] = u(rng);
  std::vector<float> grasps(5 * 6), poses(11 * 7);
  for (float& v : grasps) v = u(rng);
  for (float& v : poses) v = u(rng);
  for (bool pickable : {true, false}) {
    const TensorDict sd = ref::random_scorer(pickable, pickable ? 41 : 42);
    const ReorientScorer s(
        sd, pickable ? ReorientScorer::Kind::kPickable : ReorientScorer::Kind::kReorientable);
    const Tensor out = s.score(hm, obj, grasps, poses);
    const int H = pickable ? 1 : 4;
    ASSERT_EQ(out.shape, (std::vector<std::int64_t>{11, 5, H}));
    const ref::Vec f = ref::encoder(ref::Vec(hm.begin(), hm.end()), 1, sd);
    EXPECT_TRUE(Close(s.encode(hm), f));
    for (int p = 0; p < 11; ++p)
      for (int g = 0; g < 5; ++g) {
        const ref::Vec want =
            ref::scorer_row(sd, pickable, f, obj, grasps.data() + 6 * g, poses.data() + 7 * p);
        const std::vector<float> got(out.data.begin() + (p * 5 + g) * H,
                                     out.data.begin() + (p * 5 + g + 1) * H);
        EXPECT_TRUE(Close(got, want)) << "pose " << p << " grasp " << g;
      }
  }
}

TEST(NetworkModels, LoadsFromSafetensorsInEveryStorageType) {
  const TensorDict sd = ref::random_qnetwork(QNetworkVariant::kFusion, 50);
  const QObservation ob = ref::random_observation(4, 51);
  const ActionSet all = ActionSet::thesis729();
  const ActionSet a =
      ActionSet::from_values(std::vector<float>(all.values.begin(), all.values.begin() + 60));
  const Tensor q32 = QNetwork(sd).score(ob, a);
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_qnet.safetensors";
  for (StorageDtype dt : {StorageDtype::kF32, StorageDtype::kBF16, StorageDtype::kF16}) {
    write_safetensors(path, sd, dt);
    const Tensor q = QNetwork::from_safetensors(path).score(ob, a);
    // The half types change the weights; the expected Q is that of the rounded weights.
    const auto bytes = serialize_safetensors(sd, dt);
    const Tensor want = QNetwork(parse_safetensors(bytes.data(), bytes.size())).score(ob, a);
    EXPECT_EQ(q.data, want.data);
    if (dt == StorageDtype::kF32) EXPECT_EQ(q.data, q32.data);
  }
  std::remove(path.c_str());
}

TEST(NetworkModels, RepeatableResults) {
  const TensorDict sd = ref::random_scorer(true, 60);
  const ReorientScorer s(sd, ReorientScorer::Kind::kPickable);
  std::vector<float> hm(128 * 128, 0.1f), grasps(32 * 6, 0.2f), poses(300 * 7, -0.1f);
  const ScorerObject obj{std::vector<float>(14, 0.3f)};
  EXPECT_EQ(s.score(hm, obj, grasps, poses).data, s.score(hm, obj, grasps, poses).data);
}

TEST(NetworkModels, BitIdenticalForOneAndTwoThreads) {
  const QNetwork net(ref::random_qnetwork(QNetworkVariant::kFusion, 61));
  const QObservation ob = ref::random_observation(6, 62);
  const ReorientScorer s(ref::random_scorer(false, 63), ReorientScorer::Kind::kReorientable);
  std::vector<float> hm(128 * 128), grasps(32 * 6), poses(500 * 7);
  std::mt19937 rng(64);
  std::uniform_real_distribution<float> u(-0.5f, 0.5f);
  for (auto* v : {&hm, &grasps, &poses})
    for (float& x : *v) x = u(rng);
  const ScorerObject obj{std::vector<float>(14, 0.2f)};
  Tensor q1, s1;
  tbb::task_arena one(1);
  one.execute([&] {
    q1 = net.score(ob, ActionSet::thesis729());
    s1 = s.score(hm, obj, grasps, poses);
  });
  tbb::task_arena two(2);
  two.execute([&] {
    EXPECT_EQ(net.score(ob, ActionSet::thesis729()).data, q1.data);
    EXPECT_EQ(s.score(hm, obj, grasps, poses).data, s1.data);
  });
  // BF16 products too (the header promises it): with 2 objects the chunks' first steps hold
  // 256 tokens on one thread and 242 on two, which once took differently rounded paths
  QNetworkOptions bf;
  bf.precision = Precision::kBF16;
  const QObservation ob2 = ref::random_observation(2, 65);
  Tensor b1;
  one.execute([&] { b1 = net.score(ob2, ActionSet::thesis729(), bf); });
  two.execute([&] { EXPECT_EQ(net.score(ob2, ActionSet::thesis729(), bf).data, b1.data); });
}

TEST(NetworkBadInput, StateDictProblemsNameTheTensor) {
  const TensorDict good = ref::random_qnetwork(QNetworkVariant::kFusion, 70);
  TensorDict missing = good;
  missing.erase("transformer.layers.2.norm1.bias");
  EXPECT_TRUE(ThrowsError([&] { QNetwork n(missing); }, ErrorCode::kParseError,
                          std::vector<std::string>{"missing", "transformer.layers.2.norm1.bias"}));
  TensorDict extra = good;
  extra["fc_extra.weight"] = Tensor({2});
  EXPECT_TRUE(ThrowsError([&] { QNetwork n(extra); }, ErrorCode::kParseError,
                          std::vector<std::string>{"unexpected", "fc_extra.weight"}));
  TensorDict shape = good;
  shape["encoder.6.weight"] = Tensor({16, 8, 3, 1});
  EXPECT_TRUE(ThrowsError([&] { QNetwork n(shape); }, ErrorCode::kParseError, "encoder.6.weight"));
  // a pose-only dict is not a fusion net, and the other way round
  EXPECT_TRUE(ThrowsError([&] { QNetwork n(ref::random_qnetwork(QNetworkVariant::kPoseOnly, 1)); },
                          ErrorCode::kParseError, "missing"));
  EXPECT_TRUE(ThrowsError([&] { QNetwork n(good, QNetworkVariant::kPoseOnly); },
                          ErrorCode::kParseError, "unexpected"));
  const TensorDict sg = ref::random_scorer(true, 71);
  EXPECT_TRUE(ThrowsError([&] { ReorientScorer s(sg, ReorientScorer::Kind::kReorientable); },
                          ErrorCode::kParseError, "fc_success.weight"));
  // wrong dtype in the file
  const std::string h = R"({"fc_q.bias":{"dtype":"I64","shape":[2],"data_offsets":[0,16]}})";
  std::vector<std::uint8_t> b(8 + h.size() + 16, 0);
  b[0] = static_cast<std::uint8_t>(h.size());
  std::copy(h.begin(), h.end(), b.begin() + 8);
  EXPECT_TRUE(ThrowsError([&] { parse_safetensors(b.data(), b.size()); }, ErrorCode::kUnsupported,
                          "fc_q.bias"));
}

TEST(NetworkBadInput, WrongObservationsAreRejectedAndNothingChanges) {
  const QNetwork net(ref::random_qnetwork(QNetworkVariant::kFusion, 80));
  const QObservation good = ref::random_observation(3, 81);
  const ActionSet actions = ActionSet::code486();
  const Tensor before = net.score(good, actions);
  QObservation ob = good;
  ob.heightmap.pop_back();
  EXPECT_TRUE(ThrowsError([&] { net.score(ob, actions); }, ErrorCode::kShapeMismatch, "heightmap"));
  ob = good;
  ob.objects.push_back(1.0f);
  EXPECT_TRUE(ThrowsError([&] { net.score(ob, actions); }, ErrorCode::kShapeMismatch, "objects"));
  ob = ref::random_observation(9, 82);
  EXPECT_TRUE(ThrowsError([&] { net.score(ob, actions); }, ErrorCode::kResourceLimit, "at most 8"));
  ob = ref::random_observation(0, 83);
  EXPECT_TRUE(
      ThrowsError([&] { net.score(ob, actions); }, ErrorCode::kInvalidArgument, "no objects"));
  EXPECT_TRUE(
      ThrowsError([&] { net.score(good, ActionSet{}); }, ErrorCode::kInvalidArgument, "empty"));
  EXPECT_TRUE(ThrowsError(
      [&] {
        ActionSet::from_values({1, 2, 3});
      },
      ErrorCode::kShapeMismatch, "multiple of 6"));
  EXPECT_EQ(net.score(good, actions).data, before.data);  // the network is unchanged

  const ReorientScorer s(ref::random_scorer(true, 84), ReorientScorer::Kind::kPickable);
  std::vector<float> hm(128 * 128, 0.1f), grasps(6, 0.1f), poses(7, 0.1f);
  const ScorerObject obj{std::vector<float>(14, 0.0f)};
  EXPECT_TRUE(ThrowsError([&] { s.score(std::vector<float>(100), obj, grasps, poses); },
                          ErrorCode::kShapeMismatch, "heightmap"));
  EXPECT_TRUE(ThrowsError([&] { s.score(hm, ScorerObject{{1.0f}}, grasps, poses); },
                          ErrorCode::kShapeMismatch, "object"));
  EXPECT_TRUE(
      ThrowsError([&] { s.score(hm, obj, {}, poses); }, ErrorCode::kInvalidArgument, "grasps"));
  EXPECT_TRUE(
      ThrowsError([&] { s.score(hm, obj, grasps, {}); }, ErrorCode::kInvalidArgument, "poses"));
  EXPECT_TRUE(ThrowsError(
      [&] {
        s.score(hm, obj, {1, 2}, poses);
      },
      ErrorCode::kShapeMismatch, "grasps"));
  EXPECT_TRUE(ThrowsError([&] { s.score_encoded({1.0f}, obj, grasps, poses); },
                          ErrorCode::kShapeMismatch, "scene_feature"));
  // layer arguments
  EXPECT_TRUE(ThrowsError(
      [&] {
        nn::linear(Tensor({2, 3}), Tensor({4, 5}), Tensor());
      },
      ErrorCode::kShapeMismatch, "weight"));
  EXPECT_TRUE(ThrowsError(
      [&] {
        nn::conv2d(Tensor({1, 2, 4, 4}), Tensor({3, 2, 5, 5}), Tensor());
      },
      ErrorCode::kInvalidArgument, "window"));
  EXPECT_TRUE(ThrowsError(
      [&] {
        nn::max_pool2d(Tensor({1, 1, 4, 4}), 2, 0);
      },
      ErrorCode::kInvalidArgument, "stride"));
  // found by a review: 2 * INT_MAX padding wrapped to -2 (the output was the bias alone, or
  // -inf), and the im2col buffer had no bound (this one would be 17 TB)
  EXPECT_TRUE(ThrowsError(
      [&] {
        nn::conv2d(Tensor({1, 1, 5, 5}), Tensor({1, 1, 3, 3}), Tensor(), 1,
                   std::numeric_limits<int>::max());
      },
      ErrorCode::kInvalidArgument, "padding"));
  EXPECT_TRUE(ThrowsError(
      [&] {
        nn::max_pool2d(Tensor({1, 1, 4, 4}), 3, 1, std::numeric_limits<int>::max());
      },
      ErrorCode::kInvalidArgument, "padding"));
  EXPECT_TRUE(ThrowsError(
      [&] {
        nn::conv2d(Tensor({1, 1, 2048, 2048}), Tensor({1, 1, 1024, 1024}), Tensor(), 1, 512);
      },
      ErrorCode::kResourceLimit, "im2col"));
}

TEST(NetworkModels, NaNInputsPropagateAsDocumented) {
  const QNetwork net(ref::random_qnetwork(QNetworkVariant::kFusion, 90));
  QObservation ob = ref::random_observation(3, 91);
  ob.heightmap[1000] = NAN;
  for (float v : net.score(ob, ActionSet::code486()).data) EXPECT_TRUE(std::isnan(v));
  const ReorientScorer s(ref::random_scorer(true, 92), ReorientScorer::Kind::kPickable);
  std::vector<float> hm(128 * 128, 0.1f), grasps(2 * 6, 0.1f), poses(3 * 7, 0.1f);
  poses[7] = NAN;  // pose 1
  const Tensor out = s.score(hm, ScorerObject{std::vector<float>(14, 0.0f)}, grasps, poses);
  for (int r = 0; r < 6; ++r) EXPECT_EQ(std::isnan(out.data[r]), r / 2 == 1) << r;
}

// ---- BF16 row MLP (Precision::kBF16) against FP32 ---------------------------------------------
namespace bf16 {

struct Diff {
  double max_abs_prob = 0;  // sigmoid outputs
  double max_abs_len = 0;   // trajectory length (reorientable only)
  double max_len = 0;       // max |length| of the FP32 result
};

Diff compare(const Tensor& f32, const Tensor& b16, int H) {
  Diff d;
  for (std::size_t i = 0; i < f32.data.size(); ++i) {
    const double e = std::fabs(static_cast<double>(f32.data[i]) - b16.data[i]);
    if (H == 4 && i % 4 == 3) {
      d.max_abs_len = std::max(d.max_abs_len, e);
      d.max_len = std::max(d.max_len, std::fabs(static_cast<double>(f32.data[i])));
    } else {
      d.max_abs_prob = std::max(d.max_abs_prob, e);
    }
  }
  return d;
}

// Scene inputs of the bench's kind; `scale` multiplies the hidden layers' weights (1 =
// PyTorch-default initialisation, whose outputs sit near 0.5; 4 spreads them like a trained net).
struct Case {
  ReorientScorer scorer;
  std::vector<float> hm, grasps, poses;
  ScorerObject obj{std::vector<float>(14, 0.0f)};
};

Case make_case(bool pickable, unsigned seed, float scale, int P, int G) {
  TensorDict sd = ref::random_scorer(pickable, seed);
  for (const char* n : {"mlp.2.weight", "mlp.4.weight"})
    for (float& v : sd[n].data) v *= scale;
  Case c{ReorientScorer(
             sd, pickable ? ReorientScorer::Kind::kPickable : ReorientScorer::Kind::kReorientable),
         std::vector<float>(128 * 128), std::vector<float>(G * 6), std::vector<float>(P * 7)};
  std::mt19937 rng(seed + 1);
  std::uniform_real_distribution<float> u(0.0f, 0.3f), p(-0.5f, 0.5f);
  for (float& v : c.hm) v = u(rng);
  for (float& v : c.grasps) v = 2 * p(rng);
  for (float& v : c.poses) v = 2 * p(rng);
  c.obj.values[2] = 1.0f;
  for (int k = 7; k < 14; ++k) c.obj.values[k] = p(rng);
  return c;
}

}  // namespace bf16

TEST(NetworkBf16, ScorerAccuracyAgainstFp32) {
  ScorerOptions bf;
  bf.precision = Precision::kBF16;
  std::cout << "[ bf16     ] BF16 products on " << cpu::bf16_isa_name(cpu::bf16_isa()) << "\n";
  for (bool pickable : {true, false})
    for (float scale : {1.0f, 4.0f}) {
      // 333 x 32 = 10,656 rows: not a multiple of the 32-row blocks, so the padded tail runs.
      const bf16::Case c = bf16::make_case(pickable, pickable ? 100 : 101, scale, 333, 32);
      const int H = pickable ? 1 : 4;
      const Tensor f32 = c.scorer.score(c.hm, c.obj, c.grasps, c.poses);
      const Tensor b16 = c.scorer.score(c.hm, c.obj, c.grasps, c.poses, bf);
      ASSERT_EQ(b16.shape, f32.shape);
      const bf16::Diff d = bf16::compare(f32, b16, H);
      double spread = 0;  // how far the probabilities move across rows (the test must see them)
      for (std::size_t i = 0; i < f32.data.size(); i += H)
        spread = std::max(spread, std::fabs(static_cast<double>(f32.data[i]) - f32.data[0]));
      std::cout << "[ bf16     ] " << (pickable ? "pickable" : "reorientable") << " scale " << scale
                << ": max |dp| " << d.max_abs_prob << " (prob spread " << spread << ")";
      if (!pickable)
        std::cout << ", max |dlen| " << d.max_abs_len << " = " << d.max_abs_len / d.max_len
                  << " of max |len| " << d.max_len;
      std::cout << "\n";
      EXPECT_GT(d.max_abs_prob, 0.0) << "BF16 rounding should change something";
      EXPECT_LT(d.max_abs_prob, 5e-3);
      if (!pickable) EXPECT_LT(d.max_abs_len, 2e-2 * d.max_len);
      if (scale > 1) EXPECT_GT(spread, 0.05);
    }
}

TEST(NetworkBf16, InstructionSetsAgreeAndThreadsDoNotMatter) {
  ScorerOptions bf;
  bf.precision = Precision::kBF16;
  const bf16::Case c = bf16::make_case(false, 110, 4.0f, 97, 7);  // 679 rows
  const cpu::Bf16Isa best = cpu::bf16_isa_supported();
  cpu::set_bf16_isa_limit(cpu::Bf16Isa::kEmulated);
  const Tensor emu = c.scorer.score(c.hm, c.obj, c.grasps, c.poses, bf);
  for (int isa = 0; isa <= static_cast<int>(best); ++isa) {
    cpu::set_bf16_isa_limit(static_cast<cpu::Bf16Isa>(isa));
    Tensor one, two;
    tbb::task_arena(1).execute([&] { one = c.scorer.score(c.hm, c.obj, c.grasps, c.poses, bf); });
    tbb::task_arena(2).execute([&] { two = c.scorer.score(c.hm, c.obj, c.grasps, c.poses, bf); });
    EXPECT_EQ(one.data, two.data) << cpu::bf16_isa_name(cpu::bf16_isa());
    double worst = 0;
    std::size_t same = 0;
    for (std::size_t i = 0; i < one.data.size(); ++i) {
      worst = std::max(worst, std::fabs(static_cast<double>(one.data[i]) - emu.data[i]) /
                                  std::max(1.0, std::fabs(static_cast<double>(emu.data[i]))));
      same += one.data[i] == emu.data[i];
    }
    std::cout << "[ bf16     ] " << cpu::bf16_isa_name(cpu::bf16_isa()) << " vs emulated: max rel "
              << worst << ", " << same << " of " << one.data.size() << " outputs identical\n";
    // Only the FP32 summation order differs (and, rarely, a BF16 rounding of h2 flips).
    EXPECT_LT(worst, 1e-3) << cpu::bf16_isa_name(cpu::bf16_isa());
  }
  // The Q-network's BF16 products on every instruction set, against the emulation.
  const QNetwork net(ref::random_qnetwork(QNetworkVariant::kFusion, 111));
  const QObservation ob = ref::random_observation(5, 112);
  QNetworkOptions qbf;
  qbf.precision = Precision::kBF16;
  cpu::set_bf16_isa_limit(cpu::Bf16Isa::kEmulated);
  const Tensor qemu = net.score(ob, ActionSet::code486(), qbf);
  for (int isa = 1; isa <= static_cast<int>(best); ++isa) {
    cpu::set_bf16_isa_limit(static_cast<cpu::Bf16Isa>(isa));
    const Tensor q = net.score(ob, ActionSet::code486(), qbf);
    double worst = 0;
    for (std::size_t i = 0; i < q.data.size(); ++i)
      worst = std::max(worst, std::fabs(static_cast<double>(q.data[i]) - qemu.data[i]));
    std::cout << "[ bf16     ] QNetwork " << cpu::bf16_isa_name(cpu::bf16_isa())
              << " vs emulated: max |dQ| " << worst << "\n";
    EXPECT_LT(worst, 1e-3);
  }
  cpu::set_bf16_isa_limit(cpu::Bf16Isa::kAmx);
}

TEST(NetworkBf16, QNetworkAccuracyAgainstFp32) {
  QNetworkOptions bf;
  bf.precision = Precision::kBF16;
  const ActionSet actions = ActionSet::code486();
  for (QNetworkVariant v :
       {QNetworkVariant::kFusion, QNetworkVariant::kHeightmapOnly, QNetworkVariant::kPoseOnly}) {
    const QNetwork net(ref::random_qnetwork(v, 130 + static_cast<int>(v)), v);
    double max_abs = 0, max_range = 0;
    int argmax_changed = 0, trials = 0;
    double worst_loss = 0;  // FP32 Q of the FP32 best minus FP32 Q of the BF16 choice
    for (unsigned seed = 0; seed < 12; ++seed) {
      const QObservation ob = ref::random_observation(1 + seed % 8, 140 + seed);
      const Tensor f32 = net.score(ob, actions);
      const Tensor b16 = net.score(ob, actions, bf);
      ASSERT_EQ(b16.shape, f32.shape);
      float lo = f32.data[0], hi = f32.data[0];
      for (std::size_t i = 0; i < f32.data.size(); ++i) {
        max_abs = std::max(max_abs, std::fabs(static_cast<double>(f32.data[i]) - b16.data[i]));
        lo = std::min(lo, f32.data[i]);
        hi = std::max(hi, f32.data[i]);
      }
      max_range = std::max(max_range, static_cast<double>(hi - lo));
      const QChoice c32 = argmax_q(f32), c16 = argmax_q(b16);
      ++trials;
      if (c32.action != c16.action || c32.terminate != c16.terminate) {
        ++argmax_changed;
        worst_loss = std::max(
            worst_loss, static_cast<double>(c32.value) - f32.data[2 * c16.action + c16.terminate]);
      }
    }
    std::cout << "[ bf16     ] QNetwork variant " << static_cast<int>(v) << ": max |dQ| " << max_abs
              << " (Q range across actions up to " << max_range << "), argmax changed in "
              << argmax_changed << " of " << trials << " observations (FP32 Q lost at most "
              << worst_loss << ")\n";
    EXPECT_GT(max_abs, 0.0);
    EXPECT_LT(max_abs, 2e-2);
    EXPECT_LE(worst_loss, 2 * max_abs);  // a changed choice is a near tie
  }
}

TEST(NetworkBf16, RoundingAndBadOptions) {
  EXPECT_EQ(cpu::to_bf16(1.0f), 0x3f80);
  EXPECT_EQ(cpu::round_bf16(1.0f + 1.0f / 256), 1.0f);               // tie -> even
  EXPECT_EQ(cpu::round_bf16(1.0f + 3.0f / 256), 1.0f + 4.0f / 256);  // tie -> even (up)
  EXPECT_EQ(cpu::round_bf16(1.0f + 1.5f / 256), 1.0f + 2.0f / 256);
  EXPECT_TRUE(std::isnan(cpu::round_bf16(NAN)));
  EXPECT_EQ(cpu::round_bf16(INFINITY), INFINITY);
  const ReorientScorer s(ref::random_scorer(true, 120), ReorientScorer::Kind::kPickable);
  std::vector<float> hm(128 * 128, 0.1f), grasps(2 * 6, 0.1f), poses(3 * 7, 0.1f);
  const ScorerObject obj{std::vector<float>(14, 0.0f)};
  ScorerOptions bad;
  bad.precision = static_cast<Precision>(7);
  EXPECT_TRUE(ThrowsError([&] { s.score(hm, obj, grasps, poses, bad); },
                          ErrorCode::kInvalidArgument, "precision"));
  const QNetwork net(ref::random_qnetwork(QNetworkVariant::kFusion, 121));
  QNetworkOptions qbad;
  qbad.precision = static_cast<Precision>(9);
  EXPECT_TRUE(
      ThrowsError([&] { net.score(ref::random_observation(2, 122), ActionSet::code486(), qbad); },
                  ErrorCode::kInvalidArgument, "precision"));
  // NaN in one pose makes only its rows NaN, as in FP32.
  ScorerOptions bf;
  bf.precision = Precision::kBF16;
  poses[7] = NAN;
  const Tensor out = s.score(hm, obj, grasps, poses, bf);
  for (int r = 0; r < 6; ++r) EXPECT_EQ(std::isnan(out.data[r]), r / 2 == 1) << r;
}

}  // namespace
}  // namespace pilekit
