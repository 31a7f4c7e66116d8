#pragma once
// CUDA backend of SafePicking's Q-network (QNetwork::score on a CUDA device), plain C++
// interface. The action-independent work (encoder, fc_raw, the raw half of fc_fuse, the object
// half of fc_obj) is done on the host by api/src; the GPU does everything per action: the action
// half of the token layer, token ReLU, fc_fuse (token half) + ReLU, the four post-norm encoder
// layers, the mean over the tokens and fc_q. Shapes are fixed: d_model 32, 4 heads, feed-forward
// 64, 4 layers, n <= 8 tokens per action.

#include <cstdint>

namespace pilekit {
namespace cuda {

/// One TransformerEncoderLayer's weights, host pointers in PyTorch's layouts (W is out x in).
struct QNetLayerHost {
  const float* in_proj_w;   ///< 96 x 32
  const float* in_proj_b;   ///< 96
  const float* out_proj_w;  ///< 32 x 32
  const float* out_proj_b;  ///< 32
  const float* linear1_w;   ///< 64 x 32
  const float* linear1_b;   ///< 64
  const float* linear2_w;   ///< 32 x 64
  const float* linear2_b;   ///< 32
  const float* norm1_g;     ///< 32
  const float* norm1_b;     ///< 32
  const float* norm2_g;     ///< 32
  const float* norm2_b;     ///< 32
  float eps;
};

/// Everything the per-action work needs (host pointers). For action a, token i < n:
///   t_i = relu(token_terms[i] + act_w a)                    (32 values)
///   x_i = fuse ? relu(fuse_term + fuse_w t_i) : t_i         (the encoder's input)
/// then x = layers(x), Q[a] = q_w mean_i(x_i) + q_b.
/// FusionNet: token_terms = fc_obj's object half + bias, act_w = fc_obj's action half,
/// fuse_term = fc_fuse's raw half applied to the raw feature + fc_fuse's bias.
/// Pose-only: the same without fuse. Heightmap-only: n = 1, token_terms = fc_act's bias,
/// act_w = fc_act's weight, fuse as FusionNet.
struct QNetCudaArgs {
  int n = 0;                           ///< tokens per action, 1..8
  bool fuse = false;                   ///< tokens go through fc_fuse's token half
  const float* token_terms = nullptr;  ///< n x 32
  const float* act_w = nullptr;        ///< 32 x 6
  const float* fuse_w = nullptr;       ///< 32 x 32 (token half of fc_fuse), when fuse
  const float* fuse_term = nullptr;    ///< 32, when fuse
  QNetLayerHost layers[4];
  const float* q_w = nullptr;  ///< 2 x 32
  const float* q_b = nullptr;  ///< 2
};

/// Q values of A actions (host array A x 6) into q (host array A x 2) on CUDA device `device`.
/// Weights are uploaded per call; actions are processed in chunks so that device memory stays
/// bounded (about 32 MB + the weights) for any A. Throws pilekit::Error (kInvalidArgument for
/// n outside 1..8, kOutOfMemory, kBackendError) and never exits.
void qnetwork_score(int device, const QNetCudaArgs& args, const float* actions, std::int64_t A,
                    float* q);

/// For tests without a GPU: the kernel's per-lane code on the host (same packing, same phase
/// functions), each phase run over the 32 lanes in ascending or (reverse_lanes) descending
/// order before the next, as __syncwarp orders them on the device. Touches no CUDA runtime.
void qnetwork_score_emulated(const QNetCudaArgs& args, const float* actions, std::int64_t A,
                             float* q, bool reverse_lanes);

}  // namespace cuda
}  // namespace pilekit
