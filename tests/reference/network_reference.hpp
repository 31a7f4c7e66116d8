#pragma once
// Plain scalar references for the network layers and models, written from PyTorch's documented
// eval-mode formulas in double precision, without kernels/ or the BLAS, and without the
// library's per-block splits (the whole network per action / per row, padded tokens included).

#include <cstdint>
#include <vector>

#include "pilekit/pilekit.hpp"

namespace pilekit {
namespace reference {

using Vec = std::vector<double>;

/// x (rows x in) W^T + b.
Vec linear(const Vec& x, int rows, const Tensor& W, const Tensor& b);
/// Conv2d on one image (C x H x W), zero padding.
Vec conv2d(const Vec& x, int C, int H, int W, const Tensor& w, const Tensor& b, int stride, int pad,
           int* oh, int* ow);
/// Max (or average, count_include_pad) pooling of one C x H x W image.
Vec pool2d(const Vec& x, int C, int H, int W, int k, int stride, int pad, bool max, int* oh,
           int* ow);
Vec relu(Vec x);
/// LayerNorm over rows of width n.
Vec layer_norm(const Vec& x, int n, const Tensor& g, const Tensor& b, double eps);
/// Self-attention of one sequence (L x E), mask[j] != 0 = padded key.
Vec self_attention(const Vec& x, int L, int E, int heads, const std::vector<std::uint8_t>& mask,
                   const nn::AttentionWeights& w);
/// One post-norm encoder layer on one sequence (L x E).
Vec encoder_layer(const Vec& x, int L, int E, int heads, const std::vector<std::uint8_t>& mask,
                  const nn::EncoderLayerWeights& w);
/// The heightmap encoder on one C x 128 x 128 image from `encoder.*` weights.
Vec encoder(const Vec& img, int C, const TensorDict& sd);
/// The Q-network of `variant` for one action, the way PyTorch runs it: 8 token slots, absent
/// ones zero-padded and masked. Returns the 2 Q-values.
Vec qnetwork(const TensorDict& sd, QNetworkVariant variant, const QObservation& ob,
             const float* action);
/// One scorer row (91 inputs), its outputs after the heads (1 or 4 values).
Vec scorer_row(const TensorDict& sd, bool pickable, const Vec& feature, const ScorerObject& o,
               const float* grasp, const float* pose);

/// Random state_dicts with the exact names and shapes of each model (uniform in
/// +-1/sqrt(fan_in), as PyTorch initialises Linear/Conv; LayerNorm weights near 1).
TensorDict random_qnetwork(QNetworkVariant variant, unsigned seed);
TensorDict random_scorer(bool pickable, unsigned seed);
/// A random Q-network observation with n objects: heightmap in [0, 0.3] with a sparse target
/// mask, objects with a class one-hot, poses in +-0.3 and the first object grasped.
QObservation random_observation(int n, unsigned seed);

}  // namespace reference
}  // namespace pilekit
