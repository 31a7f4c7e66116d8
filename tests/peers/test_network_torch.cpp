// pilekit's networks against the same modules in LibTorch (tests/peers/torch_models.hpp): random
// PyTorch-initialised weights, exported through pilekit's safetensors writer to ONE file that
// both sides load (LibTorch with its own reader), every output compared:
// |pilekit - torch| <= 1e-4 * max(|torch|, 1).

#include <gtest/gtest.h>

#ifdef PILEKIT_HAVE_TORCH
#include <cstdio>
#include <random>

#include "peers/torch_models.hpp"
#include "pilekit/pilekit.hpp"
#include "support/file_bytes.hpp"
#endif

namespace pilekit {
namespace {

#ifdef PILEKIT_HAVE_TORCH
namespace tp = torchpeer;

double g_worst = 0;  // largest relative difference seen by Close(), printed per test

::testing::AssertionResult Close(const std::vector<float>& got, const torch::Tensor& want_t) {
  const torch::Tensor w = want_t.contiguous().to(torch::kFloat);
  if (static_cast<int64_t>(got.size()) != w.numel())
    return ::testing::AssertionFailure() << "size " << got.size() << " vs " << w.numel();
  const float* want = w.data_ptr<float>();
  double worst = 0;
  for (std::size_t i = 0; i < got.size(); ++i) {
    const double rel = std::fabs(got[i] - want[i]) / std::max(std::fabs(double(want[i])), 1.0);
    if (!(rel <= 1e-4))
      return ::testing::AssertionFailure()
             << "element " << i << ": " << got[i] << " vs torch " << want[i];
    worst = std::max(worst, rel);
  }
  g_worst = std::max(g_worst, worst);
  return ::testing::AssertionSuccess() << "worst relative difference " << worst;
}

std::string temp_file(const char* name) {
  return testdata::unique_temp_path(::testing::TempDir(), name);
}

QObservation observation(int n, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0.0f, 0.3f), p(-0.3f, 0.3f);
  QObservation ob;
  ob.heightmap.resize(2 * 128 * 128);
  for (int i = 0; i < 128 * 128; ++i) {
    ob.heightmap[i] = u(rng);
    ob.heightmap[128 * 128 + i] = (rng() % 5 == 0) ? 1.0f : 0.0f;
  }
  for (int i = 0; i < n; ++i)
    for (int k = 0; k < 50; ++k) ob.objects.push_back(k < 7 ? (k == i % 7 ? 1.0f : 0.0f) : p(rng));
  return ob;
}

torch::Tensor as_torch(const std::vector<float>& v, std::vector<int64_t> shape) {
  return torch::from_blob(const_cast<float*>(v.data()), shape, torch::kFloat).clone();
}

TEST(NetworkTorch, QNetworkAllVariantsAndStorageTypes) {
  torch::manual_seed(1);
  for (QNetworkVariant v :
       {QNetworkVariant::kFusion, QNetworkVariant::kHeightmapOnly, QNetworkVariant::kPoseOnly}) {
    tp::QNet tnet(v);
    tnet->eval();
    const TensorDict params = tp::export_params(*tnet);
    for (StorageDtype dt : {StorageDtype::kF32, StorageDtype::kBF16}) {
      const std::string path = temp_file("pilekit_torch_qnet.safetensors");
      write_safetensors(path, params, dt);
      tp::load_file(*tnet, path);  // both sides now hold the file's (possibly rounded) weights
      const QNetwork net = QNetwork::from_safetensors(path, v);
      for (int n : {1, 3, 8}) {
        const QObservation ob = observation(n, 10 + n);
        for (const ActionSet& a : {ActionSet::code486(), ActionSet::thesis729()}) {
          const Tensor q = net.score(ob, a);
          torch::NoGradGuard ng;
          const torch::Tensor tq =
              tnet->forward(as_torch(ob.heightmap, {1, 2, 128, 128}), as_torch(ob.objects, {n, 50}),
                            as_torch(a.values, {a.size(), 6}));
          EXPECT_TRUE(Close(q.data, tq))
              << "variant " << int(v) << " dtype " << int(dt) << " n " << n << " A " << a.size();
        }
      }
      std::remove(path.c_str());
    }
  }
  std::printf("worst relative difference pilekit vs LibTorch (Q-networks): %.3g\n", g_worst);
}

TEST(NetworkTorch, NaiveAndEncoderOnceTorchAgree) {
  torch::manual_seed(2);
  tp::QNet tnet(QNetworkVariant::kFusion);
  tnet->eval();
  const QObservation ob = observation(4, 3);
  const ActionSet all = ActionSet::code486();
  const ActionSet a =
      ActionSet::from_values(std::vector<float>(all.values.begin(), all.values.begin() + 60));
  torch::NoGradGuard ng;
  const auto hm = as_torch(ob.heightmap, {1, 2, 128, 128});
  const auto objs = as_torch(ob.objects, {4, 50});
  const auto acts = as_torch(a.values, {10, 6});
  EXPECT_TRUE(torch::allclose(tnet->forward(hm, objs, acts, true),
                              tnet->forward(hm, objs, acts, false), 1e-5, 1e-6));
}

TEST(NetworkTorch, ScorersAndLayers) {
  torch::manual_seed(3);
  std::mt19937 rng(4);
  std::uniform_real_distribution<float> u(-0.5f, 0.5f);
  std::vector<float> hm(128 * 128), grasps(32 * 6), poses(97 * 7);
  for (float& v : hm) v = 0.25f + 0.5f * u(rng);
  for (float& v : grasps) v = u(rng);
  for (float& v : poses) v = u(rng);
  ScorerObject obj{std::vector<float>(14, 0.0f)};
  obj.values[2] = 1.0f;
  for (int k = 7; k < 14; ++k) obj.values[k] = u(rng);
  for (bool pickable : {true, false}) {
    tp::Scorer ts(pickable);
    ts->eval();
    const std::string path = temp_file("pilekit_torch_scorer.safetensors");
    write_safetensors(path, tp::export_params(*ts), StorageDtype::kF16);
    tp::load_file(*ts, path);
    const ReorientScorer s = ReorientScorer::from_safetensors(
        path, pickable ? ReorientScorer::Kind::kPickable : ReorientScorer::Kind::kReorientable);
    torch::NoGradGuard ng;
    const auto thm = as_torch(hm, {1, 1, 128, 128});
    EXPECT_TRUE(Close(s.encode(hm), ts->encoder->forward(thm).flatten(1)));
    const Tensor out = s.score(hm, obj, grasps, poses);
    EXPECT_TRUE(Close(out.data, ts->forward(thm, as_torch(obj.values, {14}),
                                            as_torch(grasps, {32, 6}), as_torch(poses, {97, 7}))))
        << (pickable ? "pickable" : "reorientable");
    std::remove(path.c_str());
  }
  // Layers with shapes the models do not use.
  torch::NoGradGuard ng;
  auto conv = torch::nn::Conv2d(torch::nn::Conv2dOptions(3, 5, {5, 3}).stride(2).padding(2));
  const torch::Tensor x = torch::randn({2, 3, 13, 11});
  auto to_pk = [](const torch::Tensor& t) {
    Tensor o;
    torch::Tensor c = t.contiguous();
    o.shape.assign(c.sizes().begin(), c.sizes().end());
    o.data.assign(c.data_ptr<float>(), c.data_ptr<float>() + c.numel());
    return o;
  };
  EXPECT_TRUE(Close(nn::conv2d(to_pk(x), to_pk(conv->weight), to_pk(conv->bias), 2, 2).data,
                    conv->forward(x)));
  EXPECT_TRUE(Close(nn::max_pool2d(to_pk(x), 3, 2, 1).data, torch::max_pool2d(x, 3, 2, 1)));
  EXPECT_TRUE(Close(nn::avg_pool2d(to_pk(x), 3, 2, 1).data, torch::avg_pool2d(x, 3, 2, 1)));
  auto mha = torch::nn::MultiheadAttention(torch::nn::MultiheadAttentionOptions(16, 4));
  const torch::Tensor seq = torch::randn({6, 3, 16});  // (L, B, E)
  torch::Tensor mask = torch::zeros({3, 6}, torch::kBool);
  mask.index_put_({1, torch::indexing::Slice(3, 6)}, true);
  const torch::Tensor ty = std::get<0>(mha->forward(seq, seq, seq, mask));
  nn::AttentionWeights w{to_pk(mha->in_proj_weight), to_pk(mha->in_proj_bias),
                         to_pk(mha->out_proj->weight), to_pk(mha->out_proj->bias)};
  std::vector<std::uint8_t> m(mask.data_ptr<bool>(), mask.data_ptr<bool>() + 18);
  const Tensor y = nn::multihead_self_attention(to_pk(seq.transpose(0, 1)), m, w, 4);
  EXPECT_TRUE(Close(y.data, ty.transpose(0, 1)));
  std::printf("worst relative difference pilekit vs LibTorch (so far, scorers + layers): %.3g\n",
              g_worst);
}
#else
TEST(NetworkTorch, Skipped) { GTEST_SKIP() << "LibTorch not found: network peer tests skipped"; }
#endif

}  // namespace
}  // namespace pilekit
