// Fuzz target: argument validation and kernels of the network API. Layers (linear, conv2d,
// pools, relu / sigmoid, layer_norm, multi-head self-attention, the encoder layer) get tensors
// of fuzzed rank and shape (incl. 0, negative and overflowing sizes, data of the wrong length)
// and parameters; QNetwork::score (all three variants) and ReorientScorer::score /
// score_encoded run random-weight models built once in memory on fuzzed observation sizes,
// object counts, action and candidate sets, with NaN / inf values. Anything other than a result
// or a pilekit::Error is a finding, and so is a result of the wrong shape.

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <limits>
#include <vector>

#include "fuzz/fuzz_input.hpp"
#include "pilekit/pilekit.hpp"
#include "reference/network_reference.hpp"

namespace {

using pilekit::Tensor;

// n values (none when n < 0), mostly in [-2, 2), sometimes NaN / inf / huge.
std::vector<float> values(fuzz::Input& in, std::int64_t n) {
  std::vector<float> v(static_cast<std::size_t>(std::max<std::int64_t>(0, n)));
  const bool wild = in.get<std::uint8_t>() < 30;
  for (float& x : v)
    x = static_cast<float>(wild ? in.real() : (in.get<std::uint8_t>() - 128) / 64.0);
  return v;
}

// A tensor of the given shape, or (sometimes) of a fuzzed rank and shape: dims 0, negative or
// overflowing, data of the wrong length.
Tensor tensor(fuzz::Input& in, std::vector<std::int64_t> shape) {
  if (in.get<std::uint8_t>() < 24) {
    shape.resize(in.small(0, 4));
    for (auto& s : shape) {
      const int k = in.small(0, 15);
      s = k < 12    ? k
          : k == 12 ? -1
          : k == 13 ? std::int64_t{1} << 32
          : k == 14 ? -(std::int64_t{1} << 62)
                    : 65536;
    }
  } else if (in.get<std::uint8_t>() < 24 && !shape.empty()) {
    shape[in.small(0, static_cast<int>(shape.size()) - 1)] += in.small(-2, 2);
  }
  std::int64_t n = 1;
  for (auto s : shape) n = (s > 0 && n <= 4096 / s) ? n * s : (s == 0 ? 0 : 4097);
  if (in.get<std::uint8_t>() < 16) n = in.small(0, 8);
  std::vector<float> v = values(in, n > 4096 ? in.small(0, 8) : n);
  switch (in.small(0, 3)) {
    case 0: {  // the checking constructors
      Tensor t(shape, std::move(v));
      if (t.numel() != static_cast<std::int64_t>(t.data.size())) std::abort();
      return t;
    }
    case 1: {
      // zero-filled: only shapes that are refused (negative, > 2^31 - 1 elements) or small,
      // not valid multi-megabyte ones that would only slow the run down
      bool refused = false;
      double product = 1;
      for (auto s : shape) {
        refused |= s < 0;
        product *= static_cast<double>(s);
      }
      refused |= product > 2147483647.0;
      if (refused) return Tensor(shape);  // must throw pilekit::Error
      if (n > 4096) return Tensor();
      Tensor t(shape);
      if (t.numel() != static_cast<std::int64_t>(t.data.size())) std::abort();
      return t;
    }
    default: {  // the public fields as anyone may set them
      Tensor t;
      t.shape = shape;
      t.data = std::move(v);
      return t;
    }
  }
}

void layers(fuzz::Input& in) {
  const std::int64_t B = in.small(1, 3), C = in.small(1, 4), H = in.small(1, 7), W = in.small(1, 7),
                     O = in.small(1, 4), K = in.small(1, 3);
  switch (in.small(0, 8)) {
    case 0: {
      const std::int64_t I = in.small(1, 6);
      pilekit::nn::linear(tensor(in, {B, I}), tensor(in, {O, I}), tensor(in, {O}));
      break;
    }
    case 1:
      pilekit::nn::conv2d(tensor(in, {B, C, H, W}), tensor(in, {O, C, K, K}), tensor(in, {O}),
                          in.small(-1, 3), in.small(-1, 2));
      break;
    case 2:
      pilekit::nn::max_pool2d(tensor(in, {B, C, H, W}), in.small(-1, 4), in.small(-1, 3),
                              in.small(-1, 2));
      break;
    case 3:
      pilekit::nn::avg_pool2d(tensor(in, {B, C, H, W}), in.small(-1, 4), in.small(-1, 3),
                              in.small(-1, 2));
      break;
    case 4: {
      const Tensor x = tensor(in, {B, C, H});
      const Tensor y = in.bit() ? pilekit::nn::relu(x) : pilekit::nn::sigmoid(x);
      if (y.shape != x.shape || y.data.size() != x.data.size()) std::abort();
      break;
    }
    case 5:
      pilekit::nn::layer_norm(tensor(in, {B, W}), tensor(in, {W}), tensor(in, {W}),
                              in.bit() ? 1e-5f : static_cast<float>(in.real()));
      break;
    default: {
      const int heads = in.small(-1, 3);
      const std::int64_t E = std::max(1, heads) * in.small(1, 3), L = in.small(1, 4),
                         F = in.small(1, 5);
      std::vector<std::uint8_t> mask(
          in.bit() ? 0 : B * L + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0));
      for (auto& m : mask) m = in.get<std::uint8_t>() < 60;
      pilekit::nn::AttentionWeights a{tensor(in, {3 * E, E}), tensor(in, {3 * E}),
                                      tensor(in, {E, E}), tensor(in, {E})};
      const Tensor x = tensor(in, {B, L, E});
      if (in.bit()) {
        pilekit::nn::multihead_self_attention(x, mask, a, heads);
      } else {
        pilekit::nn::EncoderLayerWeights w;
        w.self_attn = a;
        w.linear1_weight = tensor(in, {F, E}), w.linear1_bias = tensor(in, {F});
        w.linear2_weight = tensor(in, {E, F}), w.linear2_bias = tensor(in, {E});
        w.norm1_weight = tensor(in, {E}), w.norm1_bias = tensor(in, {E});
        w.norm2_weight = tensor(in, {E}), w.norm2_bias = tensor(in, {E});
        if (in.bit()) w.eps = static_cast<float>(in.real());
        const Tensor y = pilekit::nn::transformer_encoder_layer(x, mask, w, heads);
        if (y.shape != x.shape) std::abort();
      }
    }
  }
}

const pilekit::QNetwork& qnet(pilekit::QNetworkVariant v) {
  static const pilekit::QNetwork nets[3] = {
      pilekit::QNetwork(pilekit::reference::random_qnetwork(pilekit::QNetworkVariant::kFusion, 1),
                        pilekit::QNetworkVariant::kFusion),
      pilekit::QNetwork(
          pilekit::reference::random_qnetwork(pilekit::QNetworkVariant::kHeightmapOnly, 2),
          pilekit::QNetworkVariant::kHeightmapOnly),
      pilekit::QNetwork(pilekit::reference::random_qnetwork(pilekit::QNetworkVariant::kPoseOnly, 3),
                        pilekit::QNetworkVariant::kPoseOnly)};
  return nets[static_cast<int>(v)];
}

void q_score(fuzz::Input& in) {
  // the heightmap variants run the 128 x 128 encoder (~0.3 s per call in this build): 1 input in 64
  const auto v = in.get<std::uint8_t>() >= 252
                     ? static_cast<pilekit::QNetworkVariant>(in.small(0, 1))
                     : pilekit::QNetworkVariant::kPoseOnly;
  pilekit::QObservation ob;
  if (v != pilekit::QNetworkVariant::kPoseOnly || in.get<std::uint8_t>() >= 236) {
    std::size_t n = 2 * 128 * 128;
    if (in.get<std::uint8_t>() < 20)
      n = static_cast<std::size_t>(std::max(0, in.small(0, 3) * 128 * 128 + in.small(-1, 1)));
    ob.heightmap.assign(n, static_cast<float>(in.real()));
    if (in.bit() && !ob.heightmap.empty())
      ob.heightmap[in.get<std::uint16_t>() % n] = static_cast<float>(in.real());
  }
  const int objects = in.small(0, 10);
  ob.objects = values(in, 50 * objects + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0));
  std::vector<float> a =
      values(in, 6 * in.small(0, 5) + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0));
  const pilekit::ActionSet actions = in.get<std::uint8_t>() >= 252
                                         ? pilekit::ActionSet::code486()
                                         : pilekit::ActionSet::from_values(a);
  const Tensor q = qnet(v).score(ob, actions);
  if (q.shape != std::vector<std::int64_t>{actions.size(), 2}) std::abort();
  pilekit::argmax_q(q);
}

const pilekit::ReorientScorer& scorer(bool pickable) {
  static const pilekit::ReorientScorer s[2] = {
      pilekit::ReorientScorer(pilekit::reference::random_scorer(false, 4),
                              pilekit::ReorientScorer::Kind::kReorientable),
      pilekit::ReorientScorer(pilekit::reference::random_scorer(true, 5),
                              pilekit::ReorientScorer::Kind::kPickable)};
  return s[pickable];
}

void scorer_score(fuzz::Input& in) {
  const pilekit::ReorientScorer& s = scorer(in.bit());
  pilekit::ScorerObject object{
      values(in, 14 + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0))};
  const int G = in.small(0, 4), P = in.small(0, 4);
  const std::vector<float> grasps =
      values(in, 6 * G + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0));
  const std::vector<float> poses =
      values(in, 7 * P + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0));
  Tensor r;
  if (in.get<std::uint8_t>() >= 252) {  // with the encoder: 1 input in 64 (not on zero bytes)
    std::vector<float> hm(
        static_cast<std::size_t>(128 * 128 + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0)),
        static_cast<float>(in.real()));
    r = s.score(hm, object, grasps, poses);
  } else {
    const std::vector<float> feature =
        values(in, 64 + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0));
    r = s.score_encoded(feature, object, grasps, poses);
  }
  if (r.numel() != static_cast<std::int64_t>(r.data.size()) || r.shape.size() != 3 ||
      r.shape[0] != P || r.shape[1] != G)
    std::abort();
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size > 8192) return 0;
  fuzz::Input in{data, size};
  try {
    switch (in.small(0, 3)) {
      case 0:
      case 1:
        layers(in);
        break;
      case 2:
        q_score(in);
        break;
      default:
        scorer_score(in);
        break;
    }
  } catch (const pilekit::Error&) {
  }
  return 0;
}
