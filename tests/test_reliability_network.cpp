// Reliability of the network family (issue 8): bad-input matrices for the nn layers, Tensor,
// HeightmapEncoder, QNetwork, ReorientScorer, argmax_q and safetensors read/write, each row with
// its ErrorCode and digests of the inputs and of the model's answers before and after; concurrent
// const calls on shared models and independent models on different threads; oversized requests
// refused before allocating.
#include <gtest/gtest.h>

#include <cfenv>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "pilekit/heightmap.hpp"
#include "pilekit/network.hpp"
#include "pilekit/safetensors.hpp"
#include "reference/network_reference.hpp"
#include "support/bad_input_matrix.hpp"
#include "support/digest.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;
using testdata::BadInputRow;
using testdata::Digest;
using testdata::expect_bad_input_matrix;

namespace {

Tensor random_tensor(std::vector<std::int64_t> shape, unsigned seed) {
  Tensor t(std::move(shape));
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-0.5f, 0.5f);
  for (float& v : t.data) v = u(rng);
  return t;
}

Digest& add(Digest& d, const Tensor& t) {
  d.vec(t.shape);
  return d.vec(t.data);
}

std::uint64_t dict_digest(const TensorDict& dict) {
  Digest d;
  for (const auto& kv : dict) add(d.str(kv.first), kv.second);
  return d.value();
}

QObservation observation(int objects, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0.0f, 0.3f);
  QObservation ob;
  ob.heightmap.resize(2 * 128 * 128);
  for (float& v : ob.heightmap) v = u(rng);
  for (int i = 0; i < objects; ++i) {
    std::vector<float> o(QNetwork::kObjectFeatures);
    for (float& v : o) v = u(rng);
    o[i % 7] = 1.0f;
    ob.objects.insert(ob.objects.end(), o.begin(), o.end());
  }
  return ob;
}

// A few actions: the probe that shows a model still answers as before.
ActionSet few_actions() {
  std::vector<float> v;
  for (int a = 0; a < 5; ++a)
    for (int k = 0; k < 6; ++k) v.push_back(0.01f * (a - 2) * (k + 1));
  return ActionSet::from_values(v);
}

nn::AttentionWeights attention(int E, unsigned seed) {
  return {random_tensor({3 * E, E}, seed), random_tensor({3 * E}, seed + 1),
          random_tensor({E, E}, seed + 2), random_tensor({E}, seed + 3)};
}

nn::EncoderLayerWeights encoder_layer(int E, int F, unsigned seed) {
  nn::EncoderLayerWeights w;
  w.self_attn = attention(E, seed);
  w.linear1_weight = random_tensor({F, E}, seed + 10);
  w.linear1_bias = random_tensor({F}, seed + 11);
  w.linear2_weight = random_tensor({E, F}, seed + 12);
  w.linear2_bias = random_tensor({E}, seed + 13);
  w.norm1_weight = random_tensor({E}, seed + 14);
  w.norm1_bias = random_tensor({E}, seed + 15);
  w.norm2_weight = random_tensor({E}, seed + 16);
  w.norm2_bias = random_tensor({E}, seed + 17);
  return w;
}

ErrorCode absent_gpu_code() { return ErrorCode::kDeviceUnavailable; }

}  // namespace

TEST(ReliabilityNetwork, LayerBadInputMatrixLeavesInputsUnchanged) {
  const Tensor x = random_tensor({4, 6}, 1), w = random_tensor({5, 6}, 2),
               b = random_tensor({5}, 3);
  const Tensor img = random_tensor({1, 2, 6, 6}, 4), cw = random_tensor({3, 2, 3, 3}, 5),
               cb = random_tensor({3}, 6);
  const Tensor tokens = random_tensor({2, 3, 8}, 7), g8 = random_tensor({8}, 8),
               b8 = random_tensor({8}, 9);
  const nn::AttentionWeights att = attention(8, 10);
  const nn::EncoderLayerWeights layer = encoder_layer(8, 16, 20);
  Tensor x_short = x;
  x_short.data.pop_back();
  nn::AttentionWeights att_bad = att;
  att_bad.in_proj_weight = random_tensor({3 * 8, 7}, 11);
  nn::EncoderLayerWeights l1_bad = layer, eps_bad = layer, n2_bad = layer;
  l1_bad.linear1_weight = random_tensor({16, 7}, 21);
  nn::EncoderLayerWeights l1_short = layer;  // the right shape, one value (a review: read 16 x 8)
  l1_short.linear1_weight.data.resize(1);
  eps_bad.eps = 0.0f;
  n2_bad.norm2_weight = random_tensor({7}, 22);
  const std::vector<std::uint8_t> mask5(5, 0);
  TensorDict layer_dict;
  layer_dict["l.self_attn.in_proj_weight"] = att.in_proj_weight;  // the rest is missing
  const HeightmapEncoder empty_encoder;
  const std::vector<BadInputRow> rows = {
      {"linear x rank 3", ErrorCode::kShapeMismatch, "linear: x",
       [&] { nn::linear(tokens, w, b); }},
      {"linear x empty dimension", ErrorCode::kInvalidArgument, "linear: x",
       [&] {
         nn::linear(Tensor({0, 6}), w, b);
       }},
      {"linear x data short", ErrorCode::kShapeMismatch, "linear: x",
       [&] { nn::linear(x_short, w, b); }},
      {"linear weight columns", ErrorCode::kShapeMismatch, "weight",
       [&] {
         nn::linear(x, random_tensor({5, 7}, 30), b);
       }},
      {"linear bias size", ErrorCode::kShapeMismatch, "linear: bias",
       [&] { nn::linear(x, w, random_tensor({4}, 31)); }},
      {"conv2d stride 0", ErrorCode::kInvalidArgument, "stride",
       [&] { nn::conv2d(img, cw, cb, 0, 1); }},
      {"conv2d padding -1", ErrorCode::kInvalidArgument, "padding",
       [&] { nn::conv2d(img, cw, cb, 1, -1); }},
      {"conv2d channels", ErrorCode::kShapeMismatch, "channels",
       [&] {
         nn::conv2d(img, random_tensor({3, 3, 3, 3}, 32), cb);
       }},
      {"conv2d bias size", ErrorCode::kShapeMismatch, "conv2d: bias",
       [&] { nn::conv2d(img, cw, random_tensor({2}, 33)); }},
      {"conv2d window beyond input", ErrorCode::kInvalidArgument, "window",
       [&] {
         nn::conv2d(img, random_tensor({3, 2, 7, 7}, 34), cb);
       }},
      {"max_pool2d kernel 0", ErrorCode::kInvalidArgument, "kernel",
       [&] { nn::max_pool2d(img, 0, 1); }},
      {"avg_pool2d padding above kernel/2", ErrorCode::kInvalidArgument, "padding",
       [&] { nn::avg_pool2d(img, 2, 2, 2); }},
      {"avg_pool2d rank 3", ErrorCode::kShapeMismatch, "avg_pool2d: x",
       [&] { nn::avg_pool2d(tokens, 2, 2); }},
      {"layer_norm scalar", ErrorCode::kShapeMismatch, "scalar",
       [&] { nn::layer_norm(Tensor(std::vector<std::int64_t>{}), g8, b8); }},
      {"layer_norm gamma size", ErrorCode::kShapeMismatch, "gamma",
       [&] { nn::layer_norm(tokens, random_tensor({7}, 35), b8); }},
      {"layer_norm beta size", ErrorCode::kShapeMismatch, "beta",
       [&] { nn::layer_norm(tokens, g8, random_tensor({9}, 36)); }},
      {"layer_norm eps 0", ErrorCode::kInvalidArgument, "eps",
       [&] { nn::layer_norm(tokens, g8, b8, 0.0f); }},
      {"attention heads 3 for E = 8", ErrorCode::kInvalidArgument, "heads",
       [&] { nn::multihead_self_attention(tokens, {}, att, 3); }},
      {"attention heads 0", ErrorCode::kInvalidArgument, "heads",
       [&] { nn::multihead_self_attention(tokens, {}, att, 0); }},
      {"attention mask size", ErrorCode::kShapeMismatch, "key_padding_mask",
       [&] { nn::multihead_self_attention(tokens, mask5, att, 2); }},
      {"attention in_proj_weight", ErrorCode::kShapeMismatch, "in_proj_weight",
       [&] { nn::multihead_self_attention(tokens, {}, att_bad, 2); }},
      {"encoder layer linear1", ErrorCode::kShapeMismatch, "linear1.weight",
       [&] { nn::transformer_encoder_layer(tokens, {}, l1_bad, 2); }},
      {"encoder layer linear1 values short", ErrorCode::kShapeMismatch, "linear1.weight",
       [&] { nn::transformer_encoder_layer(tokens, {}, l1_short, 2); }},
      {"encoder layer eps 0", ErrorCode::kInvalidArgument, "eps",
       [&] { nn::transformer_encoder_layer(tokens, {}, eps_bad, 2); }},
      {"encoder layer norm2", ErrorCode::kShapeMismatch, "norm2.weight",
       [&] { nn::transformer_encoder_layer(tokens, {}, n2_bad, 2); }},
      {"encoder layer from a partial dict", ErrorCode::kParseError, "l.self_attn.in_proj_bias",
       [&] { nn::EncoderLayerWeights::from_state_dict(layer_dict, "l.", 8, 16); }},
      {"Tensor negative size", ErrorCode::kInvalidArgument, "negative",
       [&] {
         Tensor t({2, -3});
       }},
      {"Tensor values for another shape", ErrorCode::kShapeMismatch, "Tensor",
       [&] {
         Tensor t({2, 3}, std::vector<float>(5));
       }},
      {"argmax_q of a vector", ErrorCode::kShapeMismatch, "argmax_q",
       [&] { argmax_q(Tensor({6})); }},
      {"argmax_q A x 3", ErrorCode::kShapeMismatch, "argmax_q",
       [&] {
         argmax_q(Tensor({2, 3}));
       }},
      {"encoder not loaded", ErrorCode::kInvalidArgument, "not loaded",
       [&] { empty_encoder.encode(img.data.data(), 1); }},
  };
  auto state = [&] {
    Digest d;
    for (const Tensor* t : {&x, &w, &b, &img, &cw, &cb, &tokens, &g8, &b8}) add(d, *t);
    add(add(d, att.in_proj_weight), layer.linear2_weight);
    return d.value();
  };
  EXPECT_EQ(expect_bad_input_matrix(rows, state), 31);
  // NaN is not refused by the layers (documented): it propagates.
  Tensor xn = x;
  xn.data[0] = NAN;
  EXPECT_TRUE(std::isnan(nn::linear(xn, w, b).data[0]));
}

TEST(ReliabilityNetwork, ModelBadInputMatrixLeavesModelsAndInputsUnchanged) {
  const TensorDict q_dict = reference::random_qnetwork(QNetworkVariant::kFusion, 51);
  const TensorDict s_dict = reference::random_scorer(false, 52);
  const QNetwork net(q_dict);
  const QNetwork pose_only(reference::random_qnetwork(QNetworkVariant::kPoseOnly, 53),
                           QNetworkVariant::kPoseOnly);
  const ReorientScorer scorer(s_dict, ReorientScorer::Kind::kReorientable);
  const HeightmapEncoder encoder(s_dict, "encoder.", 1);
  const QObservation ob = observation(3, 54);
  const ActionSet actions = few_actions();
  std::vector<float> hm(128 * 128, 0.1f), grasps(2 * 6, 0.05f), poses(3 * 7, 0.2f);
  const ScorerObject object{std::vector<float>(14, 0.1f)};
  const std::vector<float> feature = scorer.encode(hm);
  QObservation short_hm = ob, odd_objects = ob, nine = observation(9, 55),
               none = observation(0, 56);
  short_hm.heightmap.pop_back();
  odd_objects.objects.push_back(0.5f);
  ActionSet ragged;
  ragged.values.assign(7, 0.0f);
  TensorDict missing = q_dict;
  missing.erase("fc_q.weight");
  TensorDict misshaped = s_dict;
  misshaped["mlp.2.weight"] = Tensor({128, 127});
  const Tensor img_wrong({2, 128, 128});
  const Tensor img_hwc({128, 128, 1}), img_batch2({2, 1, 64, 128});  // the right element count
  const std::vector<float> pixels(128 * 128, 0.0f);
  std::vector<BadInputRow> rows = {
      {"QNetwork missing tensor", ErrorCode::kParseError, "fc_q.weight",
       [&] { QNetwork n(missing); }},
      {"QNetwork file missing", ErrorCode::kIoError, "no_such.safetensors",
       [&] { QNetwork::from_safetensors("/nonexistent/no_such.safetensors"); }},
      {"score ragged actions", ErrorCode::kShapeMismatch, "actions",
       [&] { net.score(ob, ragged); }},
      {"score no actions", ErrorCode::kInvalidArgument, "empty", [&] { net.score(ob, {}); }},
      {"score short heightmap", ErrorCode::kShapeMismatch, "heightmap",
       [&] { net.score(short_hm, actions); }},
      {"score ragged objects", ErrorCode::kShapeMismatch, "objects",
       [&] { net.score(odd_objects, actions); }},
      {"score 9 objects", ErrorCode::kResourceLimit, "at most 8",
       [&] { net.score(nine, actions); }},
      {"score no objects", ErrorCode::kInvalidArgument, "no objects",
       [&] { net.score(none, actions); }},
      {"pose-only no objects", ErrorCode::kInvalidArgument, "no objects",
       [&] { pose_only.score(none, actions); }},
      {"scorer misshaped tensor", ErrorCode::kParseError, "mlp.2.weight",
       [&] { ReorientScorer s(misshaped, ReorientScorer::Kind::kReorientable); }},
      {"scorer file missing", ErrorCode::kIoError, "no_such.safetensors",
       [&] {
         ReorientScorer::from_safetensors("/nonexistent/no_such.safetensors",
                                          ReorientScorer::Kind::kPickable);
       }},
      {"scorer encode short", ErrorCode::kShapeMismatch, "heightmap",
       [&] { scorer.encode(std::vector<float>(100)); }},
      {"scorer object 13 values", ErrorCode::kShapeMismatch, "object",
       [&] { scorer.score(hm, ScorerObject{std::vector<float>(13)}, grasps, poses); }},
      {"scorer ragged grasps", ErrorCode::kShapeMismatch, "grasps",
       [&] { scorer.score(hm, object, std::vector<float>(7), poses); }},
      {"scorer ragged poses", ErrorCode::kShapeMismatch, "poses",
       [&] { scorer.score_encoded(feature, object, grasps, std::vector<float>(8)); }},
      {"scorer no grasps", ErrorCode::kInvalidArgument, "no grasps",
       [&] { scorer.score_encoded(feature, object, {}, poses); }},
      {"scorer no poses", ErrorCode::kInvalidArgument, "no poses",
       [&] { scorer.score(hm, object, grasps, {}); }},
      {"scorer feature 63", ErrorCode::kShapeMismatch, "scene_feature",
       [&] { scorer.score_encoded(std::vector<float>(63), object, grasps, poses); }},
      {"encoder channels 0", ErrorCode::kInvalidArgument, "channels",
       [&] { HeightmapEncoder e(s_dict, "encoder.", 0); }},
      {"encoder two channels from a one-channel dict", ErrorCode::kParseError, "encoder.0.weight",
       [&] { HeightmapEncoder e(s_dict, "encoder.", 2); }},
      {"encoder image shape", ErrorCode::kShapeMismatch, "image",
       [&] { encoder.encode(img_wrong); }},
      {"encode HWC image", ErrorCode::kShapeMismatch, "[128, 128, 1]",
       [&] { encoder.encode(img_hwc); }},
      {"encode batch of 2 halves", ErrorCode::kShapeMismatch, "[2, 1, 64, 128]",
       [&] { encoder.encode(img_batch2); }},
      {"encoder null images", ErrorCode::kNullPointer, "images",
       [&] { encoder.encode(nullptr, 1); }},
      {"encoder n = 0", ErrorCode::kInvalidArgument, "n = 0",
       [&] { encoder.encode(pixels.data(), 0); }},
      {"encoder n = -3", ErrorCode::kInvalidArgument, "n = -3",
       [&] { encoder.encode(pixels.data(), -3); }},
  };
  if (cuda_device_count() == 0)
    rows.push_back({"scorer rows on an absent GPU", absent_gpu_code(), "device",
                    [&] { scorer.score(hm, object, grasps, poses, Device::cuda(0)); }});
  auto state = [&] {
    Digest d;
    add(d, net.score(ob, actions));
    add(d, pose_only.score(ob, actions));
    add(d, scorer.score_encoded(feature, object, grasps, poses));
    d.vec(encoder.encode(Tensor({1, 128, 128}, pixels)));
    d.pod(dict_digest(q_dict)).pod(dict_digest(s_dict));
    d.vec(ob.heightmap).vec(ob.objects).vec(actions.values).vec(hm).vec(grasps).vec(poses);
    return d.value();
  };
  EXPECT_GE(expect_bad_input_matrix(rows, state), 24);
}

TEST(ReliabilityNetwork, SafetensorsBadInputMatrixLeavesTensorsAndFilesUnchanged) {
  TensorDict dict;
  dict["a.weight"] = random_tensor({3, 4}, 61);
  dict["a.bias"] = random_tensor({3}, 62);
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_reliability_net.safetensors";
  write_safetensors(path, dict);
  auto file_bytes = [&] {
    std::ifstream f(path, std::ios::binary);
    return std::vector<char>(std::istreambuf_iterator<char>(f), {});
  };
  TensorDict reserved = dict, ragged = dict, negative = dict;
  reserved["__metadata__"] = Tensor({1});
  ragged["a.bias"].data.pop_back();
  negative["c"].shape = {-1};
  std::vector<std::uint8_t> huge_header(16, 0);
  huge_header[3] = 0x10;  // header length 2^28 (256 MiB), above the 100 MiB limit
  std::vector<std::uint8_t> beyond(16, 0);
  beyond[0] = 64;  // 64 header bytes claimed, 8 present
  const std::vector<BadInputRow> rows = {
      {"reserved name", ErrorCode::kInvalidArgument, "__metadata__",
       [&] { serialize_safetensors(reserved); }},
      {"values for another shape", ErrorCode::kShapeMismatch, "a.bias",
       [&] { write_safetensors(path, ragged); }},
      {"negative size", ErrorCode::kInvalidArgument, "negative",
       [&] { write_safetensors(path, negative, StorageDtype::kBF16); }},
      {"unwritable folder", ErrorCode::kIoError, "/nonexistent/",
       [&] { write_safetensors("/nonexistent/dir/x.safetensors", dict); }},
      {"missing file", ErrorCode::kIoError, "no_such", [&] { read_safetensors("/no_such"); }},
      {"null bytes", ErrorCode::kNullPointer, "null", [&] { parse_safetensors(nullptr, 16); }},
      {"four bytes", ErrorCode::kParseError, "8-byte",
       [&] { parse_safetensors(huge_header.data(), 4); }},
      {"header above 100 MiB", ErrorCode::kResourceLimit, "header length",
       [&] { parse_safetensors(huge_header.data(), huge_header.size()); }},
      {"header beyond the file", ErrorCode::kParseError, "header length",
       [&] { parse_safetensors(beyond.data(), beyond.size()); }},
  };
  auto state = [&] { return Digest().pod(dict_digest(dict)).vec(file_bytes()).value(); };
  EXPECT_EQ(expect_bad_input_matrix(rows, state), 9);
  EXPECT_EQ(dict_digest(read_safetensors(path)), dict_digest(dict));
  std::remove(path.c_str());
}

TEST(ReliabilityNetwork, ConcurrentConstCallsAndIndependentModelsMatchSequential) {
  const TensorDict s_dict = reference::random_scorer(false, 71);
  const ReorientScorer scorer(s_dict, ReorientScorer::Kind::kReorientable);
  const HeightmapEncoder encoder(s_dict, "encoder.", 1);
  const TensorDict q_dict = reference::random_qnetwork(QNetworkVariant::kPoseOnly, 72);
  const QObservation ob = observation(4, 73);
  const ActionSet actions = ActionSet::code486();
  std::vector<float> hm(128 * 128);
  for (int i = 0; i < 128 * 128; ++i) hm[i] = 0.001f * (i % 97);
  std::vector<float> grasps(8 * 6), poses(5 * 7);
  for (std::size_t i = 0; i < grasps.size(); ++i) grasps[i] = 0.01f * (i % 13);
  for (std::size_t i = 0; i < poses.size(); ++i) poses[i] = 0.02f * (i % 11);
  const ScorerObject object{std::vector<float>(14, 0.1f)};
  const Tensor tokens = random_tensor({2, 5, 8}, 74);
  const nn::EncoderLayerWeights layer = encoder_layer(8, 16, 75);
  struct Out {
    Tensor scores, q, layer;
    std::vector<float> feature;
  };
  auto shared = [&] {
    Out o;
    o.scores = scorer.score(hm, object, grasps, poses);
    o.feature = encoder.encode(Tensor({1, 128, 128}, hm));
    o.layer = nn::transformer_encoder_layer(tokens, {}, layer, 2);
    return o;
  };
  auto independent = [&] {  // each thread builds and uses its own network
    const QNetwork net(q_dict, QNetworkVariant::kPoseOnly);
    Out o;
    o.q = net.score(ob, actions);
    return o;
  };
  const Out ref = shared(), ref_q = independent();
  ASSERT_EQ(ref.scores.numel(), 5 * 8 * 4);
  std::vector<Out> out(4);
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t)
    threads.emplace_back([&, t] { out[t] = t < 2 ? shared() : independent(); });
  for (auto& th : threads) th.join();
  for (int t = 0; t < 2; ++t) {
    EXPECT_EQ(out[t].scores.data, ref.scores.data) << t;
    EXPECT_EQ(out[t].feature, ref.feature) << t;
    EXPECT_EQ(out[t].layer.data, ref.layer.data) << t;
    EXPECT_EQ(out[t + 2].q.data, ref_q.q.data) << t;
  }
}

TEST(ReliabilityLimits, NetworkFamilyRefusesOversizedRequestsBeforeAllocating) {
  const ReorientScorer scorer(reference::random_scorer(true, 81), ReorientScorer::Kind::kPickable);
  const HeightmapEncoder encoder(reference::random_scorer(true, 82), "encoder.", 1);
  const std::vector<float> feature(64, 0.0f), hm(128 * 128, 0.0f);
  const ScorerObject object{std::vector<float>(14, 0.0f)};
  // 2^15 grasps x 2^15 poses = 2^30 candidate rows (the inputs themselves are 1.6 MB).
  const std::vector<float> grasps(6 << 15, 0.0f), poses(7 << 15, 0.0f);
  testdata::AddressSpaceCap cap(std::uint64_t{1} << 30);
  EXPECT_TRUE(testdata::ThrowsError([&] { scorer.score_encoded(feature, object, grasps, poses); },
                                    ErrorCode::kResourceLimit, "candidate rows"));
  EXPECT_TRUE(testdata::ThrowsError([&] { scorer.score(hm, object, grasps, poses); },
                                    ErrorCode::kResourceLimit, "candidate rows"));
  // 2^40 elements (4 TiB).
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        Tensor t({1 << 20, 1 << 20});
      },
      ErrorCode::kResourceLimit, "2^31 - 1"));
  // A shape whose product overflows int64 is refused too (numel saturates).
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        Tensor t({std::int64_t{1} << 40, std::int64_t{1} << 40});
      },
      ErrorCode::kResourceLimit, "2^31 - 1"));
  // 2^20 heightmaps claimed over one: refused on the count, nothing is read.
  EXPECT_TRUE(testdata::ThrowsError([&] { encoder.encode(hm.data(), 1 << 20); },
                                    ErrorCode::kResourceLimit, "n = 1048576"));
}

// Enum arguments are checked: an unknown QNetworkVariant was built as kFusion and reported as
// itself, an unknown ReorientScorer::Kind scored as reorientable (found by a review). The check
// comes before any weight is read, so an empty state_dict is enough.
TEST(ReliabilityNetwork, UnknownVariantsAndKindsAreRefused) {
  EXPECT_TRUE(testdata::ThrowsError([] { QNetwork(TensorDict{}, static_cast<QNetworkVariant>(7)); },
                                    ErrorCode::kInvalidArgument, "variant"));
  EXPECT_TRUE(testdata::ThrowsError(
      [] { ReorientScorer(TensorDict{}, static_cast<ReorientScorer::Kind>(7)); },
      ErrorCode::kInvalidArgument, "kind"));
  // (a real value gets as far as the weights)
  EXPECT_TRUE(testdata::ThrowsError([] { QNetwork(TensorDict{}, QNetworkVariant::kPoseOnly); },
                                    ErrorCode::kParseError, "missing tensor"));
  // d_model / d_ff out of range (3 * INT_MAX overflowed int before)
  EXPECT_TRUE(testdata::ThrowsError(
      [] { nn::EncoderLayerWeights::from_state_dict({}, "", 2147483647, 64); },
      ErrorCode::kInvalidArgument, "d_model"));
  EXPECT_TRUE(testdata::ThrowsError([] { nn::EncoderLayerWeights::from_state_dict({}, "", 32, 0); },
                                    ErrorCode::kInvalidArgument, "d_ff"));
}

namespace {
// A safetensors file with the given header text and 8 data bytes.
std::vector<std::uint8_t> safetensors_with_header(const std::string& header) {
  std::vector<std::uint8_t> b(8);
  for (int i = 0; i < 8; ++i) b[i] = static_cast<std::uint8_t>(header.size() >> (8 * i));
  b.insert(b.end(), header.begin(), header.end());
  b.resize(b.size() + 8, 0);
  return b;
}
}  // namespace

// A field given twice inside one entry is refused like a tensor given twice (JSON keeps the last
// of equal keys, so "data_offsets" twice silently read the second range before; found by a
// review). Keys of __metadata__ too.
TEST(ReliabilityNetwork, SafetensorsEntryFieldsGivenTwiceAreRefused) {
  const std::string good = R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},)"
                           R"("b":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})";
  const std::vector<std::uint8_t> ok = safetensors_with_header(good);
  EXPECT_EQ(parse_safetensors(ok.data(), ok.size()).size(), 2u);
  const std::vector<std::uint8_t> twice = safetensors_with_header(
      R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4],"data_offsets":[4,8]}})");
  EXPECT_TRUE(testdata::ThrowsError([&] { parse_safetensors(twice.data(), twice.size()); },
                                    ErrorCode::kParseError, "tensor 'a' has field 'data_offsets'"));
  const std::vector<std::uint8_t> meta = safetensors_with_header(
      R"({"__metadata__":{"k":"1","k":"2"},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})");
  EXPECT_TRUE(testdata::ThrowsError([&] { parse_safetensors(meta.data(), meta.size()); },
                                    ErrorCode::kParseError, "field 'k' twice"));
}

// float_to_f16 rounds to nearest even whatever the caller's rounding mode (its subnormal branch
// followed the mode through std::nearbyint; found by a review).
TEST(ReliabilityNetwork, HalfConversionIgnoresTheRoundingMode) {
  const float tie_down = std::ldexp(1.25f, -24), tie_even = std::ldexp(1.5f, -24),
              above = std::ldexp(1.75f, -24), normal = 1.0f + std::ldexp(1.0f, -12);
  const std::uint16_t expect[4] = {float_to_f16(tie_down), float_to_f16(tie_even),
                                   float_to_f16(above), float_to_f16(normal)};
  EXPECT_EQ(expect[0], 0x0001);                            // 1.25 ulp -> 1
  EXPECT_EQ(expect[1], 0x0002);                            // 1.5 ulp: tie -> 2 (even)
  EXPECT_EQ(expect[2], 0x0002);                            // 1.75 ulp -> 2
  EXPECT_EQ(float_to_f16(std::ldexp(2.5f, -24)), 0x0002);  // tie -> 2 (even)
  const int before = std::fegetround();
  for (int mode : {FE_UPWARD, FE_DOWNWARD, FE_TOWARDZERO}) {
    ASSERT_EQ(std::fesetround(mode), 0);
    const std::uint16_t got[4] = {float_to_f16(tie_down), float_to_f16(tie_even),
                                  float_to_f16(above), float_to_f16(normal)};
    std::fesetround(before);
    for (int i = 0; i < 4; ++i) EXPECT_EQ(got[i], expect[i]) << "mode " << mode << " value " << i;
  }
}

// Out of memory in the layer functions, serialize_safetensors and
// make_heightmap is kOutOfMemory naming the call (a raw std::bad_alloc escaped before; found by a
// review). A fresh process under an address-space cap of 32 MB over what it holds.
TEST(ReliabilityNetwork, LayerSerializeAndHeightmapOutOfMemoryIsAnError) {
  testdata::expect_scenario_in_fresh_process([] {
    std::string failed;
    const auto check = [&](bool ok, const char* what) {
      if (!ok) failed += std::string(what) + "; ";
    };
    const Tensor big({std::int64_t{64} << 20});  // 256 MB
    const TensorDict dict = {{"w", big}};
    testdata::AddressSpaceCap cap(std::uint64_t{32} << 20);
    if (!cap.active()) return std::string("address-space cap unavailable");
    check(testdata::ThrowsError([&] { nn::relu(big); }, ErrorCode::kOutOfMemory, "nn::relu"),
          "nn::relu");
    check(testdata::ThrowsError([&] { nn::sigmoid(big); }, ErrorCode::kOutOfMemory, "nn::sigmoid"),
          "nn::sigmoid");
    check(testdata::ThrowsError([&] { serialize_safetensors(dict); }, ErrorCode::kOutOfMemory,
                                "serialize_safetensors"),
          "serialize_safetensors");
    HeightmapSpec spec;
    spec.rows = spec.cols = 2048;  // 24 MB of cells, with the 32 MB cap's other uses
    const float p[3] = {0, 0, 0};
    {
      const Tensor hold({std::int64_t{4} << 20});  // 16 MB more held: the heightmap cannot fit
      check(testdata::ThrowsError([&] { make_heightmap(points_view<const float>(p, 1), {}, spec); },
                                  ErrorCode::kOutOfMemory, "make_heightmap"),
            "make_heightmap");
    }
    return failed;
  });
}

// An unknown StorageDtype is refused (it was written as F16; found by the session's diff review).
TEST(ReliabilityNetwork, UnknownStorageDtypeIsRefused) {
  const TensorDict d = {{"w", Tensor({2}, {1.0f, 2.0f})}};
  EXPECT_TRUE(testdata::ThrowsError([&] { serialize_safetensors(d, static_cast<StorageDtype>(9)); },
                                    ErrorCode::kInvalidArgument, "dtype"));
  EXPECT_EQ(parse_safetensors(serialize_safetensors(d, StorageDtype::kF16).data(),
                              serialize_safetensors(d, StorageDtype::kF16).size())
                .at("w")
                .data,
            d.at("w").data);
}
