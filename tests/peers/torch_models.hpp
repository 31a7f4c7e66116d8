#pragma once
// The networks of KERNEL_SPEC section 6 as LibTorch modules, with the parameter names pilekit
// reads, for the peer tests and the benchmarks. Include only where PILEKIT_HAVE_TORCH is defined.
// Weights go through a safetensors FILE: export() writes the module's parameters with pilekit's
// writer, load_file() reads a file into the module with its own minimal reader (nlohmann-json +
// torch::from_blob, independent of pilekit's parser), so both sides run the same file's weights.

#include <torch/torch.h>

#include <cstring>
#include <fstream>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>
#include <vector>

#include "pilekit/pilekit.hpp"

namespace pilekit {
namespace torchpeer {

namespace tnn = torch::nn;

inline tnn::Sequential make_encoder(int channels) {
  tnn::Sequential s;
  const int ch[6] = {4, 8, 16, 24, 32, 64};
  int c = channels;
  for (int l = 0; l < 6; ++l) {
    s->push_back(tnn::Conv2d(tnn::Conv2dOptions(c, ch[l], 3).stride(1).padding(1)));
    s->push_back(tnn::ReLU());
    if (l < 5)
      s->push_back(tnn::MaxPool2d(tnn::MaxPool2dOptions(2)));
    else
      s->push_back(tnn::AvgPool2d(tnn::AvgPool2dOptions(4)));
    c = ch[l];
  }
  return s;
}

/// SafePicking FusionNet (and variants), run the PyTorch way: 8 token slots, key-padding mask.
struct QNetImpl : tnn::Module {
  QNetworkVariant variant;
  tnn::Sequential encoder{nullptr};
  tnn::Linear fc_raw{nullptr}, fc_obj{nullptr}, fc_fuse{nullptr}, fc_act{nullptr}, fc_q{nullptr};
  tnn::TransformerEncoder transformer{nullptr};

  explicit QNetImpl(QNetworkVariant v) : variant(v) {
    const bool hm = v != QNetworkVariant::kPoseOnly, obj = v != QNetworkVariant::kHeightmapOnly;
    if (hm) {
      encoder = register_module("encoder", make_encoder(2));
      fc_raw = register_module("fc_raw", tnn::Linear(64, 32));
      fc_fuse = register_module("fc_fuse", tnn::Linear(64, 32));
    }
    if (obj)
      fc_obj = register_module("fc_obj", tnn::Linear(56, 32));
    else
      fc_act = register_module("fc_act", tnn::Linear(6, 32));
    transformer = register_module(
        "transformer",
        tnn::TransformerEncoder(tnn::TransformerEncoderOptions(
            tnn::TransformerEncoderLayerOptions(32, 4).dim_feedforward(64).dropout(0.0), 4)));
    fc_q = register_module("fc_q", tnn::Linear(32, 2));
  }

  /// hm: (1, 2, 128, 128) or undefined; objects: (n, 50); actions: (A, 6). Returns (A, 2).
  /// When `encoder_once` is false the encoder runs once per action (the naive way).
  torch::Tensor forward(const torch::Tensor& hm, const torch::Tensor& objects,
                        const torch::Tensor& actions, bool encoder_once = true) {
    const int64_t A = actions.size(0);
    const bool has_hm = variant != QNetworkVariant::kPoseOnly;
    const bool has_obj = variant != QNetworkVariant::kHeightmapOnly;
    torch::Tensor raw;  // (A, 32)
    if (has_hm) {
      torch::Tensor h = encoder_once ? encoder->forward(hm).flatten(1).expand({A, 64})
                                     : encoder->forward(hm.expand({A, 2, 128, 128})).flatten(1);
      raw = torch::relu(fc_raw->forward(h));
    }
    torch::Tensor tokens, mask;  // tokens (L, A, 32), mask (A, L)
    int64_t L = 1;
    if (has_obj) {
      L = 8;
      const int64_t n = objects.size(0);
      torch::Tensor in = torch::zeros({L, A, 56});
      in.slice(0, 0, n).slice(2, 0, 50).copy_(objects.unsqueeze(1).expand({n, A, 50}));
      in.slice(0, 0, n).slice(2, 50, 56).copy_(actions.unsqueeze(0).expand({n, A, 6}));
      mask = torch::ones({A, L}, torch::kBool);
      mask.slice(1, 0, n).fill_(false);
      tokens = torch::relu(fc_obj->forward(in));
    } else {
      tokens = torch::relu(fc_act->forward(actions)).unsqueeze(0);
    }
    if (has_hm)
      tokens = torch::relu(
          fc_fuse->forward(torch::cat({tokens, raw.unsqueeze(0).expand({L, A, 32})}, 2)));
    torch::Tensor y =
        has_obj ? transformer->forward(tokens, {}, mask) : transformer->forward(tokens);
    torch::Tensor keep =
        has_obj ? (~mask).t().unsqueeze(2).to(torch::kFloat) : torch::ones({L, A, 1});
    torch::Tensor mean = (y * keep).sum(0) / keep.sum(0);
    return fc_q->forward(mean);
  }
};
TORCH_MODULE(QNet);

/// ReorientBot scorers: rows (P*G, 91) built by expansion, the whole MLP per row.
struct ScorerImpl : tnn::Module {
  bool pickable;
  tnn::Sequential encoder{nullptr}, mlp{nullptr};
  tnn::Linear fc_pickable{nullptr}, fc_success{nullptr}, fc_length{nullptr};
  explicit ScorerImpl(bool p) : pickable(p) {
    encoder = register_module("encoder", make_encoder(1));
    mlp = register_module("mlp",
                          tnn::Sequential(tnn::Linear(91, 128), tnn::ReLU(), tnn::Linear(128, 128),
                                          tnn::ReLU(), tnn::Linear(128, 128), tnn::ReLU()));
    if (p) {
      fc_pickable = register_module("fc_pickable", tnn::Linear(128, 1));
    } else {
      fc_success = register_module("fc_success", tnn::Linear(128, 3));
      fc_length = register_module("fc_length", tnn::Linear(128, 1));
    }
  }
  /// The 91-wide input rows for an encoded scene (1, 64), object (14), grasps (G, 6), poses (P, 7).
  static torch::Tensor rows(const torch::Tensor& f, const torch::Tensor& obj,
                            const torch::Tensor& grasps, const torch::Tensor& poses) {
    const int64_t G = grasps.size(0), P = poses.size(0);
    return torch::cat(
               {f.view({1, 1, 64}).expand({P, G, 64}), obj.view({1, 1, 14}).expand({P, G, 14}),
                grasps.unsqueeze(0).expand({P, G, 6}), poses.unsqueeze(1).expand({P, G, 7})},
               2)
        .view({P * G, 91});
  }
  /// (P*G, H) outputs: H = 1 (sigmoid) or 4 (3 sigmoid + length).
  torch::Tensor head(const torch::Tensor& rows) {
    torch::Tensor h = mlp->forward(rows);
    if (pickable) return torch::sigmoid(fc_pickable->forward(h));
    return torch::cat({torch::sigmoid(fc_success->forward(h)), fc_length->forward(h)}, 1);
  }
  torch::Tensor forward(const torch::Tensor& hm, const torch::Tensor& obj,
                        const torch::Tensor& grasps, const torch::Tensor& poses) {
    return head(rows(encoder->forward(hm).flatten(1), obj, grasps, poses));
  }
};
TORCH_MODULE(Scorer);

/// The module's parameters as a pilekit TensorDict (PyTorch names).
inline TensorDict export_params(tnn::Module& m) {
  TensorDict d;
  for (const auto& p : m.named_parameters()) {
    torch::Tensor t = p.value().detach().contiguous().to(torch::kFloat);
    Tensor out;
    out.shape.assign(t.sizes().begin(), t.sizes().end());
    out.data.assign(t.data_ptr<float>(), t.data_ptr<float>() + t.numel());
    d[p.key()] = std::move(out);
  }
  return d;
}

/// Loads a safetensors file into the module's parameters (every parameter must be present).
inline void load_file(tnn::Module& m, const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  std::vector<char> buf((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  if (buf.size() < 8) throw std::runtime_error("short file");
  std::uint64_t n = 0;
  std::memcpy(&n, buf.data(), 8);
  const nlohmann::json h = nlohmann::json::parse(buf.begin() + 8, buf.begin() + 8 + n);
  const char* data = buf.data() + 8 + n;
  torch::NoGradGuard ng;
  for (auto& p : m.named_parameters()) {
    const auto& e = h.at(p.key());
    const std::string dt = e.at("dtype");
    const auto dtype = dt == "F32"    ? torch::kFloat32
                       : dt == "BF16" ? torch::kBFloat16
                                      : torch::kFloat16;
    std::vector<int64_t> shape = e.at("shape").get<std::vector<int64_t>>();
    const std::uint64_t b = e.at("data_offsets")[0];
    torch::Tensor t =
        torch::from_blob(const_cast<char*>(data + b), shape, torch::TensorOptions().dtype(dtype))
            .to(torch::kFloat32);
    p.value().copy_(t);
  }
}

}  // namespace torchpeer
}  // namespace pilekit
