#pragma once
/// @file network.hpp
/// Network inference with PyTorch's eval-mode semantics (KERNEL_SPEC section 6): the layers
/// (namespace pilekit::nn), the heightmap encoder, SafePicking's Q-network (FusionNet and its
/// heightmap-only and pose-only variants) and ReorientBot's pickable and reorientable scorers.
/// Weights are PyTorch state_dicts (parameter names as listed per class) read from safetensors.
///
/// Everything runs on the CPU (oneTBB + pilekit's Highway kernels), float32 throughout by default
/// (the scorers' row MLP and the Q-network's transformer products have an opt-in BF16 path:
/// Precision::kBF16), except two paths that can also run on a CUDA device, FP32 only: the
/// scorers' row MLP (Op::kReorientScorerRows) and QNetwork::score's per-action work
/// (Op::kQNetworkScore). The layers (pilekit::nn) and the heightmap encoder are CPU only
/// (Op::kNetworkInference). Results agree
/// with LibTorch to a relative difference <= 1e-4 (tests/peers/test_network_torch.cpp), not bit
/// for bit (the GEMM uses FMA and its own summation order). The CPU results are bit-identical
/// for any thread count and run to run (every output is summed in a fixed order).
///
/// NaN inputs: NaN propagates as in PyTorch (ReLU, max-pool, sums and softmax keep NaN); a NaN
/// anywhere in an observation's heightmap makes every Q / score of that call NaN, a NaN in one
/// object makes all Q NaN (attention mixes objects), a NaN in one candidate row makes only that
/// row NaN. Inputs are not rejected for being non-finite.
///
/// Thread safety: the model classes are immutable after construction; concurrent const calls
/// on one object are safe.

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "pilekit/device.hpp"
#include "pilekit/safetensors.hpp"

namespace pilekit {
namespace nn {

/// y = x W^T + b for x (rows x in), W (out x in), b (out) or empty. Returns rows x out.
Tensor linear(const Tensor& x, const Tensor& weight, const Tensor& bias);
/// Conv2d on x (N x C x H x W) with weight (O x C x kh x kw), bias (O) or empty; zero padding.
Tensor conv2d(const Tensor& x, const Tensor& weight, const Tensor& bias, int stride = 1,
              int padding = 0);
/// MaxPool2d(kernel, stride, padding) on N x C x H x W (floor mode, -inf padding).
Tensor max_pool2d(const Tensor& x, int kernel, int stride, int padding = 0);
/// AvgPool2d(kernel, stride, padding) on N x C x H x W (count_include_pad = true).
Tensor avg_pool2d(const Tensor& x, int kernel, int stride, int padding = 0);
/// ReLU, elementwise (any shape).
Tensor relu(const Tensor& x);
/// Logistic sigmoid, elementwise (any shape).
Tensor sigmoid(const Tensor& x);
/// LayerNorm over the last dimension (size of gamma and beta), biased variance.
Tensor layer_norm(const Tensor& x, const Tensor& gamma, const Tensor& beta, float eps = 1e-5f);

/// Weights of torch.nn.MultiheadAttention (batch_first) with embed dim E.
struct AttentionWeights {
  Tensor in_proj_weight;   ///< 3E x E (q, k, v stacked)
  Tensor in_proj_bias;     ///< 3E
  Tensor out_proj_weight;  ///< E x E
  Tensor out_proj_bias;    ///< E
};

/// Self-attention of x (B x L x E) with `heads` heads; key_padding_mask is B x L (non-zero =
/// padded key, PyTorch's True) or empty. Returns B x L x E (the attention output only).
Tensor multihead_self_attention(const Tensor& x, const std::vector<std::uint8_t>& key_padding_mask,
                                const AttentionWeights& w, int heads);

/// Weights of torch.nn.TransformerEncoderLayer (post-norm, ReLU): self_attn.*, linear1.*,
/// linear2.*, norm1.*, norm2.*.
struct EncoderLayerWeights {
  AttentionWeights self_attn;
  Tensor linear1_weight, linear1_bias;  ///< F x E, F
  Tensor linear2_weight, linear2_bias;  ///< E x F, E
  Tensor norm1_weight, norm1_bias;      ///< E, E
  Tensor norm2_weight, norm2_bias;      ///< E, E
  float eps = 1e-5f;
  /// Reads the layer's tensors named `prefix` + "self_attn.in_proj_weight" etc. from `dict`.
  static EncoderLayerWeights from_state_dict(const TensorDict& dict, const std::string& prefix,
                                             int d_model, int d_ff);
};

/// One post-norm TransformerEncoderLayer in eval mode (dropout off):
/// x = norm1(x + SA(x)); x = norm2(x + linear2(relu(linear1(x)))). x is B x L x E.
Tensor transformer_encoder_layer(const Tensor& x, const std::vector<std::uint8_t>& key_padding_mask,
                                 const EncoderLayerWeights& w, int heads);

}  // namespace nn

/// Input side of the heightmap encoder.
constexpr int kHeightmapSize = 128;
/// Width of the encoder's output feature.
constexpr int kEncoderFeatures = 64;

/// The heightmap encoder of both systems: five [Conv3x3 s1 p1 -> ReLU -> MaxPool2] blocks,
/// channels C->4->8->16->24->32, then Conv3x3 32->64 -> ReLU -> AvgPool4 -> 64 values.
/// Parameters (torch.nn.Sequential indices): `<prefix>{0,3,6,9,12,15}.{weight,bias}`.
class HeightmapEncoder {
 public:
  HeightmapEncoder() = default;
  /// Reads and checks the six convolutions under `prefix` for `channels` input channels.
  HeightmapEncoder(const TensorDict& dict, const std::string& prefix, int channels);
  /// Input channels C.
  int channels() const { return channels_; }
  /// Encodes n images (n x C x 128 x 128 floats, contiguous) into n x 64 features. Throws
  /// kNullPointer (images null), kInvalidArgument (n < 1), kResourceLimit (n x 4 x 128 x 128
  /// activations beyond 2^31-1), kOutOfMemory.
  Tensor encode(const float* images, int n) const;
  /// Encodes one C x 128 x 128 (or 1 x C x 128 x 128) tensor into a 64-vector; other shapes
  /// (a 128 x 128 x C image, say) are kShapeMismatch.
  std::vector<float> encode(const Tensor& image) const;

 private:
  int channels_ = 0;
  std::vector<Tensor> w_, b_;
};

/// Arithmetic of the scorers' candidate-row MLPs (ScorerOptions) and of the Q-network's
/// transformer (QNetworkOptions).
enum class Precision {
  /// float32 throughout (the default): agrees with LibTorch to a relative 1e-4, bit-identical for
  /// any thread count.
  kFP32,
  /// Opt-in, CPU only: the large dense products (listed per options struct) take BF16 inputs
  /// (weights rounded to BF16 once when the model is built, activations rounded to nearest even)
  /// and sum in FP32; everything else stays FP32. Runs on AMX tiles when the CPU and OS allow
  /// them (Linux: the process asks once for the tile state with arch_prctl), else AVX512-BF16,
  /// else an FP32 emulation of the same rounding on any CPU. Results depend on which of the
  /// three runs (FP32 sums rounded differently, which now and then flips the BF16 rounding of a
  /// later activation: measured <= 3e-5 relative on scorer outputs, <= 2e-4 on Q values), not on
  /// the thread count.
  kBF16,
};

/// Options of ReorientScorer::score / score_encoded. precision = kBF16: the two hidden
/// 128 x 128 layers of the row MLP run in BF16; the first-layer block terms, biases, ReLU, the
/// last hidden activation and the heads stay FP32. Accuracy against kFP32 (tests/test_network.cpp,
/// NetworkBf16, PyTorch-initialised random weights and the same with the hidden weights x4):
/// sigmoid outputs within 5e-3 absolute (measured <= 7.2e-4), the trajectory length within 2% of
/// its largest magnitude (measured 0.65%). Trained weights may differ more: check on your model.
struct ScorerOptions {
  Precision precision = Precision::kFP32;
};

/// Options of QNetwork::score. precision = kBF16: the four products of each transformer layer
/// (in_proj, out_proj, linear1, linear2) run in BF16; the encoder, the token layers, the attention
/// softmax, residual sums, LayerNorms and fc_q stay FP32. Accuracy against kFP32
/// (tests/test_network.cpp, NetworkBf16.QNetworkAccuracyAgainstFp32, random weights, 12
/// observations x 486 actions per variant): |dQ| <= 2e-2 asserted (measured <= 5.2e-3, against Q
/// ranges of 0.5-0.75 across actions); argmax changed in 6 of 36 observations, always between near
/// ties (FP32 Q given up <= 6e-4).
/// Speed: the FP32 default runs the per-action work with SIMD lanes = actions (every product,
/// the attention and the LayerNorms vectorised across 16 actions on AVX-512, no transposes) and
/// is faster than kBF16, which keeps the row layout for its AMX/BF16 products
/// (bench/RESULTS.md); kBF16 is kept for users who study its accuracy or run CPUs where it wins.
struct QNetworkOptions {
  Precision precision = Precision::kFP32;
};

namespace detail {
struct ScorerBf16Weights;    // the BF16-packed hidden layers (backends/cpu/bf16_cpu.hpp)
struct QNetworkPackedWeights;  // the transformer products packed (BF16 tiles, FP32 transposes)
struct QNetworkCuda;         // QNetwork::score's host side on a CUDA device
}  // namespace detail

/// SafePicking Q-network variants.
enum class QNetworkVariant {
  kFusion,         ///< heightmap + object tokens (the thesis' FusionNet)
  kHeightmapOnly,  ///< heightmap + action only: one token per action
  kPoseOnly,       ///< object tokens only, no heightmap
};

/// Candidate actions of the Q-network: A rows of 6 values (dx, dy, dz [m], droll, dpitch, dyaw
/// [rad]), residual motions of the end effector.
struct ActionSet {
  std::vector<float> values;  ///< A x 6, row-major
  std::int64_t size() const { return static_cast<std::int64_t>(values.size() / 6); }
  /// The thesis' 3^6 = 729 actions: each translation in {-0.05, 0, +0.05} m and each rotation in
  /// {-22.5, 0, +22.5} degrees, enumerated like itertools.product (dx slowest, dyaw fastest).
  static ActionSet thesis729();
  /// The code's 486 actions: as thesis729 but dz in {0, +0.05} only.
  static ActionSet code486();
  /// An arbitrary set (values.size() must be a multiple of 6).
  static ActionSet from_values(std::vector<float> values);
};

/// One SafePicking observation.
struct QObservation {
  /// C x 128 x 128 (C = 2: heightmap relative to z_min, target mask), row-major. Unused by
  /// kPoseOnly (may be empty there).
  std::vector<float> heightmap;
  /// n x 50 per present object: class one-hot 7, pose 7 (x, y relative to the grasp point, z,
  /// quaternion xyzw), grasped flag 1, end-effector history 5 x 7 = 35. 1 <= n <= 8 objects
  /// (absent objects are simply left out: they are the key-padding mask). Unused by
  /// kHeightmapOnly.
  std::vector<float> objects;
  std::int64_t num_objects() const { return static_cast<std::int64_t>(objects.size() / 50); }
};

/// The SafePicking Q-network (KERNEL_SPEC section 6, thesis fig. 4.3).
///
/// kFusion parameters: `encoder.*` (HeightmapEncoder, C = 2), `fc_raw.{weight,bias}` (64->32),
/// `fc_obj.*` (56->32, inputs [object 50, action 6]), `fc_fuse.*` (64->32, inputs [object token
/// 32, raw 32]), `transformer.layers.{0..3}.*` (TransformerEncoderLayer d_model 32, 4 heads,
/// feed-forward 64), `fc_q.*` (32->2).
/// kPoseOnly: no encoder, fc_raw or fc_fuse; tokens are relu(fc_obj(.)).
/// kHeightmapOnly: no fc_obj; `fc_act.*` (6->32); one token per action
/// relu(fc_fuse([relu(fc_act(a)), raw])).
/// Q = fc_q(mean over present tokens of transformer(tokens)); column 0 = continue, 1 = terminate.
///
/// Computation: the encoder, fc_raw, the raw half of fc_fuse and the object half of fc_obj run
/// once per observation; per action only fc_obj's action half (6 inputs) and the rest. Absent
/// objects are never computed (they are masked keys, and PyTorch's output for present tokens
/// does not depend on them).
class QNetwork {
 public:
  static constexpr int kMaxObjects = 8;
  static constexpr int kObjectFeatures = 50;
  static constexpr int kTokenInputs = 56;
  static constexpr int kModel = 32, kHeads = 4, kFeedForward = 64, kLayers = 4;

  /// Builds the network from a state_dict; throws kParseError naming the missing, extra or
  /// mis-shaped tensor.
  QNetwork(const TensorDict& state_dict, QNetworkVariant variant = QNetworkVariant::kFusion);
  /// Reads the state_dict from a safetensors file.
  static QNetwork from_safetensors(const std::string& path,
                                   QNetworkVariant variant = QNetworkVariant::kFusion);

  QNetworkVariant variant() const { return variant_; }

  /// Q-values, A x 2 (row a: continue, terminate for action a). Throws kShapeMismatch for a
  /// heightmap or object array of the wrong size, kResourceLimit for more than 8 objects or
  /// 2^24 actions, kInvalidArgument for zero objects (variants that read objects; kHeightmapOnly
  /// ignores them) or an empty action set, kOutOfMemory.
  Tensor score(const QObservation& observation, const ActionSet& actions) const;
  /// The same with options (options.precision = Precision::kBF16: see QNetworkOptions).
  Tensor score(const QObservation& observation, const ActionSet& actions,
               const QNetworkOptions& options) const;
  /// The same on `device` (host inputs and output in every case; the overloads without a device
  /// run on the CPU). On Device::cuda(i) (Op::kQNetworkScore) the encoder, fc_raw, the raw half
  /// of fc_fuse and the object half of fc_obj run once on the host, and GPU i does the per-action
  /// work (tokens, relu(fc_fuse)'s token half, the 4 encoder layers, the mean, fc_q), FP32 without
  /// FMA contraction; it agrees with the CPU to a relative 1e-4, not bit for bit. The arguments
  /// are checked as on the CPU (same codes) before any work, then the device:
  /// kDeviceUnavailable when it is not available (no GPU, or a build without CUDA; the message
  /// names the device), then kUnsupported for options.precision = kBF16 on a CUDA device.
  Tensor score(const QObservation& observation, const ActionSet& actions,
               const QNetworkOptions& options, Device device) const;

 private:
  QNetworkVariant variant_;
  HeightmapEncoder encoder_;
  Tensor raw_w_, raw_b_, obj_w_obj_, obj_w_act_, obj_b_, act_w_, act_b_;
  Tensor fuse_w_tok_, fuse_w_raw_, fuse_b_, q_w_, q_b_;
  std::vector<nn::EncoderLayerWeights> layers_;
  std::shared_ptr<const detail::QNetworkPackedWeights> packed_;  // built at construction, shared
  friend struct detail::QNetworkCuda;  // the CUDA path of score (api/src/network_qnet_cuda.cpp)
};

/// The best entry of a Q table (A x 2): its action row, whether it is the terminate column.
struct QChoice {
  std::int64_t action = -1;
  bool terminate = false;
  float value = 0.0f;
};
/// Largest finite-or-not entry of q (NaN entries are skipped; all NaN gives action = -1).
QChoice argmax_q(const Tensor& q);
/// Flat indices of `values` sorted by value, descending when `descending` (stable; NaN last).
std::vector<std::int64_t> argsort(const std::vector<float>& values, bool descending = true);

/// One object of a ReorientBot scorer query: class one-hot 7 then pose 7 (xyz, quat xyzw).
struct ScorerObject {
  std::vector<float> values;  ///< 14 values
};

/// ReorientBot's MLP scorers over candidate rows: input [encoder 64, class 7, object pose 7,
/// grasp 6, reorientation pose 7] = 91 -> Linear 128 -> ReLU -> Linear 128 -> ReLU -> Linear
/// 128 -> ReLU -> heads. Parameters: `encoder.*` (C = 1), `mlp.{0,2,4}.{weight,bias}`, and the
/// heads `fc_pickable.*` (1, sigmoid) or `fc_success.*` (3, sigmoid) + `fc_length.*` (1).
/// Rows are the cross product of P reorientation poses and G grasps, row r = p * G + g. The
/// first layer is split per input block: the scene and object terms once, grasp terms G times,
/// pose terms P times, then each row is relu(sum of its three terms).
class ReorientScorer {
 public:
  enum class Kind { kPickable, kReorientable };
  static constexpr int kInputs = 91, kHidden = 128;

  ReorientScorer(const TensorDict& state_dict, Kind kind);
  static ReorientScorer from_safetensors(const std::string& path, Kind kind);
  Kind kind() const { return kind_; }

  /// Encodes a 1 x 128 x 128 heightmap (absolute z) once per scene.
  std::vector<float> encode(const std::vector<float>& heightmap) const;

  /// Scores for an encoded scene on `device` (host inputs and output in every case; on a CUDA
  /// device the rows are formed and the MLP run there, cuBLAS FP32 without TF32, and the
  /// outputs copied back; the encoder and first-layer block terms stay on the host). Outputs
  /// P x G x H with H = 1 (pickable probability) or
  /// H = 4 (graspable, placeable, reorientable probabilities, trajectory length [rad]).
  /// grasps G x 6, poses P x 7 (row-major). Throws kShapeMismatch / kInvalidArgument for wrong
  /// sizes or empty sets, kResourceLimit for 2^29 rows (P x G) or more.
  Tensor score_encoded(const std::vector<float>& scene_feature, const ScorerObject& object,
                       const std::vector<float>& grasps, const std::vector<float>& poses,
                       Device device = Device::cpu()) const;
  /// encode() then score_encoded().
  Tensor score(const std::vector<float>& heightmap, const ScorerObject& object,
               const std::vector<float>& grasps, const std::vector<float>& poses,
               Device device = Device::cpu()) const;
  /// The same with options: `options.precision = Precision::kBF16` runs the row MLP in BF16 on
  /// the CPU (see Precision; kUnsupported on a CUDA device).
  Tensor score_encoded(const std::vector<float>& scene_feature, const ScorerObject& object,
                       const std::vector<float>& grasps, const std::vector<float>& poses,
                       const ScorerOptions& options, Device device = Device::cpu()) const;
  Tensor score(const std::vector<float>& heightmap, const ScorerObject& object,
               const std::vector<float>& grasps, const std::vector<float>& poses,
               const ScorerOptions& options, Device device = Device::cpu()) const;

 private:
  // The rows' scores for validated arguments; `who` names the public function in errors.
  Tensor score_rows(const char* who, const std::vector<float>& scene_feature,
                    const ScorerObject& object, const std::vector<float>& grasps,
                    const std::vector<float>& poses, const ScorerOptions& options,
                    Device device) const;
  Kind kind_;
  HeightmapEncoder encoder_;
  Tensor w1_scene_, w1_obj_, w1_grasp_, w1_pose_, b1_, w2_, b2_, w3_, b3_, head_w_, head_b_;
  std::shared_ptr<const detail::ScorerBf16Weights> bf16_;  // packed at construction, shared
};

}  // namespace pilekit
