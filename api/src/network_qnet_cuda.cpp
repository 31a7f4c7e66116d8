// QNetwork::score on a CUDA device: the host-side preparation. The action-independent terms
// (encoder, fc_raw, fc_fuse's raw half, fc_obj's object half) are computed here once, as the
// CPU path does, and backends/cuda/qnetwork_cuda.cu does the per-action work. The arguments and
// the device were checked by QNetwork::score (api/src/network.cpp).

#include "api/src/network_qnet_cuda.hpp"

#include <algorithm>
#include <vector>

#include "api/src/validate.hpp"
#include "kernels/network.hpp"

namespace pilekit {
namespace detail {

#ifdef PILEKIT_HAS_CUDA
namespace {

// y (m) = W (m x k) x (k) + b (m), plain loop (tiny matrices).
void affine(const Tensor& W, const float* x, const float* b, float* y) {
  const std::int64_t m = W.shape[0], k = W.shape[1];
  for (std::int64_t i = 0; i < m; ++i)
    y[i] = kernels::dot(W.data.data() + i * k, x, static_cast<int>(k)) + b[i];
}

}  // namespace

// Shapes the kernel is written for.
static_assert(QNetwork::kModel == 32 && QNetwork::kHeads == 4 && QNetwork::kFeedForward == 64 &&
                  QNetwork::kLayers == 4 && QNetwork::kMaxObjects == 8,
              "backends/cuda/qnetwork_cuda.cu is written for these shapes");

void QNetworkCuda::prepare(const QNetwork& net, const QObservation& ob, std::int64_t n,
                           Prepared& p) {
  constexpr int E = QNetwork::kModel;
  const bool hm = net.variant_ != QNetworkVariant::kPoseOnly;
  const bool obj = net.variant_ != QNetworkVariant::kHeightmapOnly;
  cuda::QNetCudaArgs& a = p.args;
  a.n = static_cast<int>(n);
  a.fuse = hm;
  p.fuse_term.assign(E, 0.0f);
  p.token_terms.assign(static_cast<std::size_t>(n) * E, 0.0f);
  if (hm) {  // raw = relu(fc_raw(encoder(heightmap))); fuse_term = fc_fuse's raw half + bias
    const Tensor f = net.encoder_.encode(ob.heightmap.data(), 1);
    float raw[E];
    affine(net.raw_w_, f.data.data(), net.raw_b_.data.data(), raw);
    for (float& v : raw) v = kernels::relu(v);
    affine(net.fuse_w_raw_, raw, net.fuse_b_.data.data(), p.fuse_term.data());
    a.fuse_w = net.fuse_w_tok_.data.data();
    a.fuse_term = p.fuse_term.data();
  }
  if (obj) {  // token_terms[i] = fc_obj's object half on object i + bias
    for (std::int64_t i = 0; i < n; ++i)
      affine(net.obj_w_obj_, ob.objects.data() + i * QNetwork::kObjectFeatures,
             net.obj_b_.data.data(), p.token_terms.data() + i * E);
    a.act_w = net.obj_w_act_.data.data();
  } else {  // one token per action: relu(fc_act(a)) = relu(bias + W a)
    std::copy(net.act_b_.data.begin(), net.act_b_.data.end(), p.token_terms.begin());
    a.act_w = net.act_w_.data.data();
  }
  a.token_terms = p.token_terms.data();
  for (int l = 0; l < QNetwork::kLayers; ++l) {
    const nn::EncoderLayerWeights& w = net.layers_[l];
    a.layers[l] = cuda::QNetLayerHost{w.self_attn.in_proj_weight.data.data(),
                                      w.self_attn.in_proj_bias.data.data(),
                                      w.self_attn.out_proj_weight.data.data(),
                                      w.self_attn.out_proj_bias.data.data(),
                                      w.linear1_weight.data.data(),
                                      w.linear1_bias.data.data(),
                                      w.linear2_weight.data.data(),
                                      w.linear2_bias.data.data(),
                                      w.norm1_weight.data.data(),
                                      w.norm1_bias.data.data(),
                                      w.norm2_weight.data.data(),
                                      w.norm2_bias.data.data(),
                                      w.eps};
  }
  a.q_w = net.q_w_.data.data();
  a.q_b = net.q_b_.data.data();
}

Tensor QNetworkCuda::score(const QNetwork& net, const QObservation& ob, const ActionSet& actions,
                           std::int64_t n, Device device) {
  Prepared p;
  prepare(net, ob, n, p);
  Tensor q({actions.size(), 2});
  cuda::qnetwork_score(device.index(), p.args, actions.values.data(), actions.size(),
                       q.data.data());
  return q;
}

Tensor QNetworkCuda::emulate(const QNetwork& net, const QObservation& ob, const ActionSet& actions,
                             bool reverse_lanes) {
  const std::int64_t n = net.variant_ == QNetworkVariant::kHeightmapOnly ? 1 : ob.num_objects();
  Prepared p;
  prepare(net, ob, n, p);
  Tensor q({actions.size(), 2});
  cuda::qnetwork_score_emulated(p.args, actions.values.data(), actions.size(), q.data.data(),
                                reverse_lanes);
  return q;
}

#else  // without the CUDA backend

Tensor QNetworkCuda::score(const QNetwork&, const QObservation&, const ActionSet&, std::int64_t,
                           Device device) {
  // Unreachable: QNetwork::score refuses CUDA devices in a build without CUDA.
  fail(ErrorCode::kDeviceUnavailable,
       "QNetwork::score: device is on " + device.str() +
           ", which is not available on this machine (pilekit was built without CUDA)");
}

Tensor QNetworkCuda::emulate(const QNetwork&, const QObservation&, const ActionSet&, bool) {
  fail(ErrorCode::kUnsupported, "QNetworkCuda::emulate: pilekit was built without CUDA");
}

#endif

}  // namespace detail
}  // namespace pilekit
