#include "pilekit/network.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <new>
#include <numeric>
#include <set>

#include "api/src/network_qnet_cuda.hpp"
#include "api/src/validate.hpp"
#include "backends/cpu/bf16_cpu.hpp"
#include "backends/cpu/network_cpu.hpp"
#include "backends/cpu/parallel_for.hpp"
#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/network_cuda.hpp"
#endif

namespace pilekit {

using detail::fail;
using detail::str;

namespace {

std::string shape_string(const std::vector<std::int64_t>& s) {
  Tensor t;
  t.shape = s;
  return t.shape_str();
}

void expect_shape(const Tensor& t, const std::vector<std::int64_t>& shape, const std::string& who) {
  if (t.shape != shape)
    fail(ErrorCode::kShapeMismatch,
         who + " has shape " + t.shape_str() + ", expected " + shape_string(shape));
  if (static_cast<std::int64_t>(t.data.size()) != t.numel())
    fail(ErrorCode::kShapeMismatch,
         who + " holds " + str(t.data.size()) + " values for shape " + t.shape_str());
}

/// Takes named parameters out of a state_dict, checking shapes, and finally that nothing is left
/// over: the message names the tensor.
class ParamReader {
 public:
  ParamReader(const TensorDict& d, std::string what) : dict_(d), what_(std::move(what)) {}
  const Tensor& get(const std::string& name, const std::vector<std::int64_t>& shape) {
    auto it = dict_.find(name);
    if (it == dict_.end())
      fail(ErrorCode::kParseError,
           what_ + ": missing tensor '" + name + "' (expected shape " + shape_string(shape) + ")");
    if (it->second.shape != shape)
      fail(ErrorCode::kParseError, what_ + ": tensor '" + name + "' has shape " +
                                       it->second.shape_str() + ", expected " +
                                       shape_string(shape));
    if (static_cast<std::int64_t>(it->second.data.size()) != it->second.numel())
      fail(ErrorCode::kParseError,
           what_ + ": tensor '" + name + "' holds the wrong number of values");
    used_.insert(name);
    return it->second;
  }
  void finish() const {
    for (const auto& kv : dict_)
      if (!used_.count(kv.first))
        fail(ErrorCode::kParseError, what_ + ": unexpected tensor '" + kv.first + "' (shape " +
                                         kv.second.shape_str() + ")");
  }
  void mark(const std::string& name) { used_.insert(name); }

 private:
  const TensorDict& dict_;
  std::string what_;
  std::set<std::string> used_;
};

// Splits the columns [c0, c1) of a row-major (rows x cols) weight into a new (rows x (c1-c0)).
Tensor columns(const Tensor& w, std::int64_t c0, std::int64_t c1) {
  const std::int64_t rows = w.shape[0], cols = w.shape[1];
  Tensor out({rows, c1 - c0});
  for (std::int64_t r = 0; r < rows; ++r)
    for (std::int64_t c = c0; c < c1; ++c) out.data[r * (c1 - c0) + c - c0] = w.data[r * cols + c];
  return out;
}

// y (n) = W (m x k) x (k) [+ y when accumulate], plain loop (tiny matrices).
void matvec(const Tensor& W, const float* x, float* y, bool accumulate) {
  const std::int64_t m = W.shape[0], k = W.shape[1];
  for (std::int64_t i = 0; i < m; ++i) {
    const float v = kernels::dot(W.data.data() + i * k, x, static_cast<int>(k));
    y[i] = accumulate ? y[i] + v : v;
  }
}

// One post-norm encoder layer over x (B*L x E), in place.
void encoder_layer_inplace(float* x, std::int64_t B, int L, const nn::EncoderLayerWeights& w,
                           int heads, const std::uint8_t* mask) {
  const int E = static_cast<int>(w.norm1_weight.shape[0]);
  const int F = static_cast<int>(w.linear1_weight.shape[0]);
  const std::int64_t T = B * L;
  std::vector<float> qkv(static_cast<std::size_t>(T) * 3 * E), att(static_cast<std::size_t>(T) * E),
      hid(static_cast<std::size_t>(T) * F);
  cpu::gemm_bt(T, 3 * E, E, x, E, w.self_attn.in_proj_weight.data.data(),
               w.self_attn.in_proj_bias.data.data(), qkv.data(), 3 * E, false);
  cpu::attention(qkv.data(), B, L, E, heads, mask, att.data());
  cpu::gemm_bt(T, E, E, att.data(), E, w.self_attn.out_proj_weight.data.data(),
               w.self_attn.out_proj_bias.data.data(), x, E, false, /*accumulate=*/true);
  cpu::layer_norm_rows(x, T, E, w.norm1_weight.data.data(), w.norm1_bias.data.data(), w.eps);
  cpu::gemm_bt(T, F, E, x, E, w.linear1_weight.data.data(), w.linear1_bias.data.data(), hid.data(),
               F, true);
  cpu::gemm_bt(T, E, F, hid.data(), F, w.linear2_weight.data.data(), w.linear2_bias.data.data(), x,
               E, false, /*accumulate=*/true);
  cpu::layer_norm_rows(x, T, E, w.norm2_weight.data.data(), w.norm2_bias.data.data(), w.eps);
}

std::vector<float> transposed(const Tensor& W) {  // N x K -> K x N
  const std::int64_t N = W.shape[0], K = W.shape[1];
  std::vector<float> t(static_cast<std::size_t>(N * K));
  for (std::int64_t n = 0; n < N; ++n)
    for (std::int64_t k = 0; k < K; ++k) t[k * N + n] = W.data[n * K + k];
  return t;
}

// An encoder layer's weights transposed for gemm_wt (K x N), views of the transposes the model
// packs once at construction.
struct PackedLayer {
  const nn::EncoderLayerWeights* w;
  const float *in_t, *out_t, *l1_t, *l2_t;
};

// The same layer as encoder_layer_inplace on one thread (the caller parallelises over
// independent sequences); scratch holds T * (3E + E + F) floats.
void encoder_layer_serial(float* x, std::int64_t B, int L, const PackedLayer& p, int heads,
                          float* scratch) {
  const nn::EncoderLayerWeights& w = *p.w;
  const int E = static_cast<int>(w.norm1_weight.shape[0]);
  const int F = static_cast<int>(w.linear1_weight.shape[0]);
  const std::int64_t T = B * L;
  float* qkv = scratch;
  float* att = qkv + T * 3 * E;
  float* hid = att + T * E;
  cpu::gemm_wt_serial(T, 3 * E, E, x, E, p.in_t, w.self_attn.in_proj_bias.data.data(), qkv, 3 * E,
                      false);
  cpu::attention_serial(qkv, B, L, E, heads, att);
  cpu::gemm_wt_serial(T, E, E, att, E, p.out_t, w.self_attn.out_proj_bias.data.data(), x, E, false,
                      true);
  cpu::layer_norm_rows_serial(x, T, E, w.norm1_weight.data.data(), w.norm1_bias.data.data(), w.eps);
  cpu::gemm_wt_serial(T, F, E, x, E, p.l1_t, w.linear1_bias.data.data(), hid, F, true);
  cpu::gemm_wt_serial(T, E, F, hid, F, p.l2_t, w.linear2_bias.data.data(), x, E, false, true);
  cpu::layer_norm_rows_serial(x, T, E, w.norm2_weight.data.data(), w.norm2_bias.data.data(), w.eps);
}

// An encoder layer's four products packed in BF16 (QNetworkOptions::precision = kBF16).
struct Bf16Layer {
  cpu::Bf16Weight in, out, l1, l2;
};

std::int64_t round_up32(std::int64_t n) { return (n + 31) / 32 * 32; }

// y[t] (+)= c[t] + bias over T rows of n floats.
void add_bias_rows(std::int64_t T, int n, const float* __restrict c, const float* __restrict bias,
                   float* __restrict y, bool accumulate) {
  if (accumulate)
    for (std::int64_t t = 0; t < T; ++t)
      for (int j = 0; j < n; ++j) y[t * n + j] += c[t * n + j] + bias[j];
  else
    for (std::int64_t t = 0; t < T; ++t)
      for (int j = 0; j < n; ++j) y[t * n + j] = c[t * n + j] + bias[j];
}

// encoder_layer_serial with BF16 products. scratch: round_up32(T) * (3E + E) floats; a:
// round_up32(T) * max(E, F) BF16 values (zeroed once: rows past T only feed unused outputs);
// c: round_up32(T) * max(3E, F) floats.
void encoder_layer_serial_bf16(float* x, std::int64_t B, int L, const nn::EncoderLayerWeights& w,
                               const Bf16Layer& p, int heads, float* scratch, std::uint16_t* a,
                               float* c) {
  const int E = static_cast<int>(w.norm1_weight.shape[0]);
  const int F = static_cast<int>(w.linear1_weight.shape[0]);
  const std::int64_t T = B * L, Tp = round_up32(T);
  float* qkv = scratch;
  float* att = qkv + Tp * 3 * E;
  // Products that add into x, always through c: x + (product + bias). (Straight into x when T
  // filled whole 32-row blocks, (x + bias) + product, rounded differently, and T depends on how
  // the actions are chunked, i.e. on the thread count; found by a review.)
  auto add_into_x = [&](const cpu::Bf16Weight& wt, const float* bias) {
    cpu::bf16_gemm_serial(Tp, a, wt, c, E);
    add_bias_rows(T, E, c, bias, x, true);
  };
  cpu::bf16_round_rows(T, E, x, E, nullptr, false, a, E);
  const float* in_b = w.self_attn.in_proj_bias.data.data();
  for (std::int64_t t = 0; t < Tp; ++t) std::copy(in_b, in_b + 3 * E, qkv + t * 3 * E);
  cpu::bf16_gemm_serial(Tp, a, p.in, qkv, 3 * E, true);
  cpu::attention_serial(qkv, B, L, E, heads, att);
  cpu::bf16_round_rows(T, E, att, E, nullptr, false, a, E);
  add_into_x(p.out, w.self_attn.out_proj_bias.data.data());
  cpu::layer_norm_rows_serial(x, T, E, w.norm1_weight.data.data(), w.norm1_bias.data.data(), w.eps);
  cpu::bf16_round_rows(T, E, x, E, nullptr, false, a, E);
  cpu::bf16_gemm_serial(Tp, a, p.l1, c, F);
  cpu::bf16_round_rows(T, F, c, F, w.linear1_bias.data.data(), true, a, F);
  add_into_x(p.l2, w.linear2_bias.data.data());
  cpu::layer_norm_rows_serial(x, T, E, w.norm2_weight.data.data(), w.norm2_bias.data.data(), w.eps);
}

void check_positive_dims(const Tensor& t, std::size_t rank, const std::string& who) {
  if (t.shape.size() != rank)
    fail(ErrorCode::kShapeMismatch,
         who + " has rank " + str(t.shape.size()) + ", expected " + str(rank));
  for (std::int64_t s : t.shape)
    if (s <= 0) fail(ErrorCode::kInvalidArgument, who + " has an empty dimension " + t.shape_str());
  if (static_cast<std::int64_t>(t.data.size()) != t.numel())
    fail(ErrorCode::kShapeMismatch,
         who + " holds " + str(t.data.size()) + " values for shape " + t.shape_str());
  if (t.numel() > detail::kMaxViewElements)
    fail(ErrorCode::kResourceLimit, who + " has more than 2^31-1 elements");
}

kernels::Conv2dShape window_shape(const Tensor& x, int kh, int kw, int stride, int pad,
                                  const char* who) {
  if (stride < 1) fail(ErrorCode::kInvalidArgument, std::string(who) + ": stride must be >= 1");
  if (pad < 0) fail(ErrorCode::kInvalidArgument, std::string(who) + ": padding must be >= 0");
  // (2 * pad in int overflowed for pad near INT_MAX, and the window test then passed; found by a
  // review)
  if (pad > (1 << 20))
    fail(ErrorCode::kInvalidArgument,
         std::string(who) + ": padding must be <= 2^20, got " + str(pad));
  kernels::Conv2dShape s{};
  s.c_in = static_cast<int>(x.shape[1]);
  s.h = static_cast<int>(x.shape[2]);
  s.w = static_cast<int>(x.shape[3]);
  s.kh = kh;
  s.kw = kw;
  s.stride = stride;
  s.pad = pad;
  if (std::int64_t{s.h} + 2 * pad < kh || std::int64_t{s.w} + 2 * pad < kw)
    fail(ErrorCode::kInvalidArgument, std::string(who) + ": window " + str(kh) + " x " + str(kw) +
                                          " larger than the padded input " + x.shape_str());
  const std::int64_t oh = (std::int64_t{s.h} + 2 * pad - kh) / stride + 1,
                     ow = (std::int64_t{s.w} + 2 * pad - kw) / stride + 1;
  if (oh * ow > detail::kMaxViewElements)
    fail(ErrorCode::kResourceLimit, std::string(who) + ": output of " + str(oh) + " x " + str(ow) +
                                        " per channel is more than 2^31-1 elements");
  s.oh = static_cast<int>(oh);
  s.ow = static_cast<int>(ow);
  return s;
}

}  // namespace

// ---- layers ----------------------------------------------------------------------------------
namespace nn {

Tensor linear(const Tensor& x, const Tensor& weight, const Tensor& bias) {
  return detail::out_of_memory_as_error("nn::linear", [&] {
    check_positive_dims(x, 2, "linear: x");
    check_positive_dims(weight, 2, "linear: weight");
    if (weight.shape[1] != x.shape[1])
      fail(ErrorCode::kShapeMismatch,
           "linear: weight " + weight.shape_str() + " does not match x " + x.shape_str());
    if (!bias.data.empty() || !bias.shape.empty())
      expect_shape(bias, {weight.shape[0]}, "linear: bias");
    Tensor y({x.shape[0], weight.shape[0]});
    cpu::gemm_bt(x.shape[0], static_cast<int>(weight.shape[0]), static_cast<int>(x.shape[1]),
                 x.data.data(), x.shape[1], weight.data.data(),
                 bias.data.empty() ? nullptr : bias.data.data(), y.data.data(), weight.shape[0],
                 false);
    return y;
  });
}

Tensor conv2d(const Tensor& x, const Tensor& weight, const Tensor& bias, int stride, int padding) {
  return detail::out_of_memory_as_error("nn::conv2d", [&] {
    check_positive_dims(x, 4, "conv2d: x");
    check_positive_dims(weight, 4, "conv2d: weight");
    if (weight.shape[1] != x.shape[1])
      fail(ErrorCode::kShapeMismatch, "conv2d: weight " + weight.shape_str() +
                                          " does not match the channels of x " + x.shape_str());
    if (!bias.data.empty() || !bias.shape.empty())
      expect_shape(bias, {weight.shape[0]}, "conv2d: bias");
    kernels::Conv2dShape s =
        window_shape(x, static_cast<int>(weight.shape[2]), static_cast<int>(weight.shape[3]),
                     stride, padding, "conv2d");
    s.c_out = static_cast<int>(weight.shape[0]);
    // the output and the im2col matrix (c_in kh kw x oh ow floats) are bounded like views
    const std::int64_t P = std::int64_t{s.oh} * s.ow;
    const std::int64_t K = std::int64_t{s.c_in} * s.kh * s.kw;
    const double limit = static_cast<double>(detail::kMaxViewElements);  // (double: no overflow)
    if (static_cast<double>(x.shape[0]) * s.c_out * P > limit || static_cast<double>(K) * P > limit)
      fail(ErrorCode::kResourceLimit,
           "conv2d: x " + x.shape_str() + " with weight " + weight.shape_str() +
               " needs more than 2^31-1 elements of output or im2col buffer");
    Tensor y({x.shape[0], s.c_out, s.oh, s.ow});
    cpu::conv2d(x.data.data(), static_cast<int>(x.shape[0]), s, weight.data.data(),
                bias.data.empty() ? nullptr : bias.data.data(), y.data.data(), false);
    return y;
  });
}

static Tensor pool(const Tensor& x, int kernel, int stride, int padding, bool max) {
  return detail::out_of_memory_as_error(max ? "nn::max_pool2d" : "nn::avg_pool2d", [&] {
    const char* who = max ? "max_pool2d" : "avg_pool2d";
    check_positive_dims(x, 4, std::string(who) + ": x");
    if (kernel < 1) fail(ErrorCode::kInvalidArgument, std::string(who) + ": kernel must be >= 1");
    if (2 * std::int64_t{padding} > kernel)
      fail(ErrorCode::kInvalidArgument, std::string(who) + ": padding must be <= kernel / 2");
    kernels::Conv2dShape s = window_shape(x, kernel, kernel, stride, padding, who);
    Tensor y({x.shape[0], x.shape[1], s.oh, s.ow});
    cpu::pool2d(x.data.data(), static_cast<int>(x.shape[0]), s, max, y.data.data());
    return y;
  });
}

Tensor max_pool2d(const Tensor& x, int kernel, int stride, int padding) {
  return pool(x, kernel, stride, padding, true);
}
Tensor avg_pool2d(const Tensor& x, int kernel, int stride, int padding) {
  return pool(x, kernel, stride, padding, false);
}

Tensor relu(const Tensor& x) {
  return detail::out_of_memory_as_error("nn::relu", [&] {
    Tensor y = x;
    for (float& v : y.data) v = kernels::relu(v);
    return y;
  });
}

Tensor sigmoid(const Tensor& x) {
  return detail::out_of_memory_as_error("nn::sigmoid", [&] {
    Tensor y = x;
    cpu::sigmoid_inplace(y.data.data(), static_cast<std::int64_t>(y.data.size()));
    return y;
  });
}

Tensor layer_norm(const Tensor& x, const Tensor& gamma, const Tensor& beta, float eps) {
  return detail::out_of_memory_as_error("nn::layer_norm", [&] {
    if (x.shape.empty()) fail(ErrorCode::kShapeMismatch, "layer_norm: x is a scalar");
    check_positive_dims(x, x.shape.size(), "layer_norm: x");
    const std::int64_t n = x.shape.back();
    expect_shape(gamma, {n}, "layer_norm: gamma");
    expect_shape(beta, {n}, "layer_norm: beta");
    if (!(eps > 0)) fail(ErrorCode::kInvalidArgument, "layer_norm: eps must be > 0");
    Tensor y = x;
    cpu::layer_norm_rows(y.data.data(), y.numel() / n, static_cast<int>(n), gamma.data.data(),
                         beta.data.data(), eps);
    return y;
  });
}

static void check_attention(const AttentionWeights& w, std::int64_t E, const std::string& who) {
  expect_shape(w.in_proj_weight, {3 * E, E}, who + "in_proj_weight");
  expect_shape(w.in_proj_bias, {3 * E}, who + "in_proj_bias");
  expect_shape(w.out_proj_weight, {E, E}, who + "out_proj.weight");
  expect_shape(w.out_proj_bias, {E}, who + "out_proj.bias");
}

static void check_tokens(const Tensor& x, const std::vector<std::uint8_t>& mask, int heads,
                         const char* who) {
  check_positive_dims(x, 3, std::string(who) + ": x");
  if (heads < 1 || x.shape[2] % heads != 0)
    fail(ErrorCode::kInvalidArgument, std::string(who) + ": heads = " + str(heads) +
                                          " does not divide the embedding " + str(x.shape[2]));
  if (!mask.empty() && static_cast<std::int64_t>(mask.size()) != x.shape[0] * x.shape[1])
    fail(ErrorCode::kShapeMismatch,
         std::string(who) + ": key_padding_mask has " + str(mask.size()) +
             " entries, expected B * L = " + str(x.shape[0] * x.shape[1]));
}

Tensor multihead_self_attention(const Tensor& x, const std::vector<std::uint8_t>& mask,
                                const AttentionWeights& w, int heads) {
  return detail::out_of_memory_as_error("nn::multihead_self_attention", [&] {
    check_tokens(x, mask, heads, "multihead_self_attention");
    const std::int64_t B = x.shape[0], L = x.shape[1], E = x.shape[2];
    check_attention(w, E, "multihead_self_attention: ");
    std::vector<float> qkv(static_cast<std::size_t>(B * L * 3 * E)),
        att(static_cast<std::size_t>(B * L * E));
    cpu::gemm_bt(B * L, static_cast<int>(3 * E), static_cast<int>(E), x.data.data(), E,
                 w.in_proj_weight.data.data(), w.in_proj_bias.data.data(), qkv.data(), 3 * E,
                 false);
    cpu::attention(qkv.data(), B, static_cast<int>(L), static_cast<int>(E), heads,
                   mask.empty() ? nullptr : mask.data(), att.data());
    Tensor y(x.shape);
    cpu::gemm_bt(B * L, static_cast<int>(E), static_cast<int>(E), att.data(), E,
                 w.out_proj_weight.data.data(), w.out_proj_bias.data.data(), y.data.data(), E,
                 false);
    return y;
  });
}

EncoderLayerWeights EncoderLayerWeights::from_state_dict(const TensorDict& dict,
                                                         const std::string& prefix, int E, int F) {
  // (3 * E overflowed int for E near INT_MAX; found by a review)
  if (E < 1 || F < 1 || E > (1 << 20) || F > (1 << 20))
    fail(ErrorCode::kInvalidArgument, "EncoderLayerWeights::from_state_dict: d_model = " + str(E) +
                                          " and d_ff = " + str(F) + " must be in [1, 2^20]");
  ParamReader r(dict, "TransformerEncoderLayer '" + prefix + "'");
  EncoderLayerWeights w;
  w.self_attn.in_proj_weight = r.get(prefix + "self_attn.in_proj_weight", {3 * E, E});
  w.self_attn.in_proj_bias = r.get(prefix + "self_attn.in_proj_bias", {3 * E});
  w.self_attn.out_proj_weight = r.get(prefix + "self_attn.out_proj.weight", {E, E});
  w.self_attn.out_proj_bias = r.get(prefix + "self_attn.out_proj.bias", {E});
  w.linear1_weight = r.get(prefix + "linear1.weight", {F, E});
  w.linear1_bias = r.get(prefix + "linear1.bias", {F});
  w.linear2_weight = r.get(prefix + "linear2.weight", {E, F});
  w.linear2_bias = r.get(prefix + "linear2.bias", {E});
  w.norm1_weight = r.get(prefix + "norm1.weight", {E});
  w.norm1_bias = r.get(prefix + "norm1.bias", {E});
  w.norm2_weight = r.get(prefix + "norm2.weight", {E});
  w.norm2_bias = r.get(prefix + "norm2.bias", {E});
  return w;
}

Tensor transformer_encoder_layer(const Tensor& x, const std::vector<std::uint8_t>& mask,
                                 const EncoderLayerWeights& w, int heads) {
  return detail::out_of_memory_as_error("nn::transformer_encoder_layer", [&] {
    check_tokens(x, mask, heads, "transformer_encoder_layer");
    const std::int64_t B = x.shape[0], L = x.shape[1], E = x.shape[2];
    check_attention(w.self_attn, E, "transformer_encoder_layer: self_attn.");
    if (w.linear1_weight.shape.size() != 2 || w.linear1_weight.shape[1] != E)
      fail(ErrorCode::kShapeMismatch,
           "transformer_encoder_layer: linear1.weight has shape " + w.linear1_weight.shape_str());
    const std::int64_t F = w.linear1_weight.shape[0];
    // (also the value count: Tensor's fields are public, and gemm reads F x E of them)
    expect_shape(w.linear1_weight, {F, E}, "transformer_encoder_layer: linear1.weight");
    expect_shape(w.linear1_bias, {F}, "transformer_encoder_layer: linear1.bias");
    expect_shape(w.linear2_weight, {E, F}, "transformer_encoder_layer: linear2.weight");
    expect_shape(w.linear2_bias, {E}, "transformer_encoder_layer: linear2.bias");
    expect_shape(w.norm1_weight, {E}, "transformer_encoder_layer: norm1.weight");
    expect_shape(w.norm1_bias, {E}, "transformer_encoder_layer: norm1.bias");
    expect_shape(w.norm2_weight, {E}, "transformer_encoder_layer: norm2.weight");
    expect_shape(w.norm2_bias, {E}, "transformer_encoder_layer: norm2.bias");
    if (!(w.eps > 0))
      fail(ErrorCode::kInvalidArgument, "transformer_encoder_layer: eps must be > 0");
    Tensor y = x;
    encoder_layer_inplace(y.data.data(), B, static_cast<int>(L), w, heads,
                          mask.empty() ? nullptr : mask.data());
    return y;
  });
}

}  // namespace nn

// ---- heightmap encoder ---------------------------------------------------------------------
namespace {
constexpr int kEncoderChannels[6] = {4, 8, 16, 24, 32, 64};
std::string encoder_name(const std::string& prefix, int layer, const char* what) {
  return prefix + str(3 * layer) + "." + what;
}
}  // namespace

HeightmapEncoder::HeightmapEncoder(const TensorDict& dict, const std::string& prefix, int channels)
    : channels_(channels) {
  if (channels < 1) fail(ErrorCode::kInvalidArgument, "HeightmapEncoder: channels must be >= 1");
  ParamReader r(dict, "HeightmapEncoder");
  int c = channels;
  for (int l = 0; l < 6; ++l) {
    const int o = kEncoderChannels[l];
    w_.push_back(r.get(encoder_name(prefix, l, "weight"), {o, c, 3, 3}));
    b_.push_back(r.get(encoder_name(prefix, l, "bias"), {o}));
    c = o;
  }
}

Tensor HeightmapEncoder::encode(const float* images, int n) const {
  if (w_.empty()) fail(ErrorCode::kInvalidArgument, "HeightmapEncoder: not loaded");
  if (images == nullptr) fail(ErrorCode::kNullPointer, "HeightmapEncoder::encode: images is null");
  if (n < 1) fail(ErrorCode::kInvalidArgument, "HeightmapEncoder::encode: n = " + str(n) + " < 1");
  // The first convolution's output (n x 4 x 128 x 128) is the largest intermediate.
  if (static_cast<std::int64_t>(n) * kEncoderChannels[0] * kHeightmapSize * kHeightmapSize >
      detail::kMaxViewElements)
    fail(ErrorCode::kResourceLimit, "HeightmapEncoder::encode: n = " + str(n) +
                                        " images exceed the limit of 2^31-1 activations");
  // One image per task, each on one thread: the five fused Conv3x3 + ReLU + MaxPool2 blocks
  // (cpu::conv3x3_relu_maxpool2), then Conv3x3 32->64 + ReLU (im2col, 16 x 288, and the GEMM)
  // and AvgPool4. No intermediate is larger than the first block's pooled output.
  const std::int64_t in_size =
      static_cast<std::int64_t>(channels_) * kHeightmapSize * kHeightmapSize;
  // Out of host memory (the output, a task's activations) is kOutOfMemory, not std::bad_alloc.
  try {
    Tensor out({n, kEncoderFeatures});
    cpu::parallel_for(
        n,
        [&](std::int64_t b) {
          int c = channels_, size = kHeightmapSize;
          std::vector<float> cur(images + b * in_size, images + (b + 1) * in_size), next;
          for (int l = 0; l < 5; ++l) {
            next.resize(static_cast<std::size_t>(kEncoderChannels[l]) * (size / 2) * (size / 2));
            if (!cpu::conv3x3_relu_maxpool2(cur.data(), c, size, w_[l].data.data(),
                                            b_[l].data.data(), kEncoderChannels[l], next.data()))
              fail(ErrorCode::kBackendError,  // sizes 128 .. 8: cannot happen
                   "HeightmapEncoder::encode: no encoder block for size " + str(size));
            cur.swap(next);
            c = kEncoderChannels[l];
            size /= 2;
          }
          // Last block: size 4, c = 32 -> 64 channels, then the mean of the 16 positions.
          kernels::Conv2dShape s{c, size, size, kEncoderFeatures, 3, 3, 1, 1, size, size};
          const int K = c * 9, P = size * size;
          std::vector<float> col(static_cast<std::size_t>(K) * P), y(kEncoderFeatures * P);
          for (int k = 0; k < K; ++k)
            for (int p = 0; p < P; ++p) col[k * P + p] = kernels::im2col_value(cur.data(), s, k, p);
          cpu::gemm_wt_serial(kEncoderFeatures, P, K, w_[5].data.data(), K, col.data(), nullptr,
                              y.data(), P, false);
          for (int co = 0; co < kEncoderFeatures; ++co) {
            float acc = 0.0f;
            for (int p = 0; p < P; ++p) acc += kernels::relu(y[co * P + p] + b_[5].data[co]);
            out.data[b * kEncoderFeatures + co] = acc / static_cast<float>(P);
          }
        },
        1);
    return out;
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory,
         "HeightmapEncoder::encode: out of memory for " + str(n) + " images");
  }
}

std::vector<float> HeightmapEncoder::encode(const Tensor& image) const {
  const std::int64_t expect =
      static_cast<std::int64_t>(channels_) * kHeightmapSize * kHeightmapSize;
  const std::vector<std::int64_t>& sh = image.shape;
  const std::size_t lead = sh.size() == 4 ? 1 : 0;  // an optional leading batch of 1
  const bool chw = (sh.size() == 3 || (sh.size() == 4 && sh[0] == 1)) && sh[lead] == channels_ &&
                   sh[lead + 1] == kHeightmapSize && sh[lead + 2] == kHeightmapSize;
  if (!chw || static_cast<std::int64_t>(image.data.size()) != expect)
    fail(ErrorCode::kShapeMismatch, "HeightmapEncoder::encode: image " + image.shape_str() +
                                        " is not " + str(channels_) + " x 128 x 128");
  return encode(image.data.data(), 1).data;
}

// ---- Q-network ---------------------------------------------------------------------------
ActionSet ActionSet::from_values(std::vector<float> v) {
  if (v.size() % 6 != 0)
    fail(ErrorCode::kShapeMismatch,
         "ActionSet::from_values: " + str(v.size()) + " values is not a multiple of 6");
  ActionSet a;
  a.values = std::move(v);
  return a;
}

static ActionSet make_actions(bool z_down) {
  const float t[3] = {-0.05f, 0.0f, 0.05f};
  const float r = static_cast<float>(22.5 * M_PI / 180.0);
  const float rot[3] = {-r, 0.0f, r};
  ActionSet a;
  for (int dx = 0; dx < 3; ++dx)
    for (int dy = 0; dy < 3; ++dy)
      for (int dz = z_down ? 0 : 1; dz < 3; ++dz)
        for (int rx = 0; rx < 3; ++rx)
          for (int ry = 0; ry < 3; ++ry)
            for (int rz = 0; rz < 3; ++rz)
              a.values.insert(a.values.end(), {t[dx], t[dy], t[dz], rot[rx], rot[ry], rot[rz]});
  return a;
}
ActionSet ActionSet::thesis729() { return make_actions(true); }
ActionSet ActionSet::code486() { return make_actions(false); }

namespace detail {
// The Q-network's products packed once at construction: BF16 tiles (kBF16) and FP32 transposes
// (K x N, for the lanes path and the FP32 row path).
struct QNetworkPackedWeights {
  std::vector<Bf16Layer> layers;
  std::vector<std::vector<float>> in_t, out_t, l1_t, l2_t;
  std::vector<float> fuse_t;
};
}  // namespace detail

QNetwork::QNetwork(const TensorDict& sd, QNetworkVariant variant) : variant_(variant) {
  // (an unknown variant was built as kFusion and reported as itself; found by a review)
  if (variant != QNetworkVariant::kFusion && variant != QNetworkVariant::kHeightmapOnly &&
      variant != QNetworkVariant::kPoseOnly)
    fail(ErrorCode::kInvalidArgument, "QNetwork: variant is not a QNetworkVariant (value " +
                                          str(static_cast<int>(variant)) + ")");
  ParamReader r(sd, "QNetwork");
  const int E = kModel;
  const bool hm = variant != QNetworkVariant::kPoseOnly;
  const bool obj = variant != QNetworkVariant::kHeightmapOnly;
  if (hm) {
    encoder_ = HeightmapEncoder(sd, "encoder.", 2);
    for (int l = 0; l < 6; ++l) {
      r.mark(encoder_name("encoder.", l, "weight"));
      r.mark(encoder_name("encoder.", l, "bias"));
    }
    raw_w_ = r.get("fc_raw.weight", {E, kEncoderFeatures});
    raw_b_ = r.get("fc_raw.bias", {E});
    const Tensor& fw = r.get("fc_fuse.weight", {E, 2 * E});
    fuse_w_tok_ = columns(fw, 0, E);
    fuse_w_raw_ = columns(fw, E, 2 * E);
    fuse_b_ = r.get("fc_fuse.bias", {E});
  }
  if (obj) {
    const Tensor& ow = r.get("fc_obj.weight", {E, kTokenInputs});
    obj_w_obj_ = columns(ow, 0, kObjectFeatures);
    obj_w_act_ = columns(ow, kObjectFeatures, kTokenInputs);
    obj_b_ = r.get("fc_obj.bias", {E});
  } else {
    act_w_ = r.get("fc_act.weight", {E, 6});
    act_b_ = r.get("fc_act.bias", {E});
  }
  for (int l = 0; l < kLayers; ++l) {
    const std::string p = "transformer.layers." + str(l) + ".";
    layers_.push_back(nn::EncoderLayerWeights::from_state_dict(sd, p, E, kFeedForward));
    for (const char* n :
         {"self_attn.in_proj_weight", "self_attn.in_proj_bias", "self_attn.out_proj.weight",
          "self_attn.out_proj.bias", "linear1.weight", "linear1.bias", "linear2.weight",
          "linear2.bias", "norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias"})
      r.mark(p + n);
  }
  q_w_ = r.get("fc_q.weight", {2, E});
  q_b_ = r.get("fc_q.bias", {2});
  r.finish();
  auto bf = std::make_shared<detail::QNetworkPackedWeights>();
  for (const auto& l : layers_) {
    Bf16Layer b;
    b.in = cpu::Bf16Weight::pack(l.self_attn.in_proj_weight.data.data(), 3 * E, E);
    b.out = cpu::Bf16Weight::pack(l.self_attn.out_proj_weight.data.data(), E, E);
    b.l1 = cpu::Bf16Weight::pack(l.linear1_weight.data.data(), kFeedForward, E);
    b.l2 = cpu::Bf16Weight::pack(l.linear2_weight.data.data(), E, kFeedForward);
    bf->layers.push_back(std::move(b));
  }
  for (const auto& l : layers_) {
    bf->in_t.push_back(transposed(l.self_attn.in_proj_weight));
    bf->out_t.push_back(transposed(l.self_attn.out_proj_weight));
    bf->l1_t.push_back(transposed(l.linear1_weight));
    bf->l2_t.push_back(transposed(l.linear2_weight));
  }
  if (hm) bf->fuse_t = transposed(fuse_w_tok_);
  packed_ = std::move(bf);
}

QNetwork QNetwork::from_safetensors(const std::string& path, QNetworkVariant variant) {
  return QNetwork(read_safetensors(path), variant);
}

Tensor QNetwork::score(const QObservation& ob, const ActionSet& actions) const {
  return score(ob, actions, QNetworkOptions{});
}

namespace {
// Every check of QNetwork::score, the same for every device and before any work. Returns the
// tokens per action: the present objects, or 1 for kHeightmapOnly.
std::int64_t check_score_args(QNetworkVariant variant, const QObservation& ob,
                              const ActionSet& actions, const QNetworkOptions& options) {
  if (options.precision != Precision::kFP32 && options.precision != Precision::kBF16)
    fail(ErrorCode::kInvalidArgument, "QNetwork::score: options.precision is not a Precision");
  const bool hm = variant != QNetworkVariant::kPoseOnly;
  const bool obj = variant != QNetworkVariant::kHeightmapOnly;
  const std::int64_t A = actions.size();
  if (actions.values.size() % 6 != 0)
    fail(ErrorCode::kShapeMismatch,
         "QNetwork::score: actions hold " + str(actions.values.size()) + " values, not A x 6");
  if (A == 0) fail(ErrorCode::kInvalidArgument, "QNetwork::score: the action set is empty");
  if (A > (std::int64_t{1} << 24))
    fail(ErrorCode::kResourceLimit, "QNetwork::score: more than 2^24 actions");
  const std::int64_t hm_size = 2 * kHeightmapSize * kHeightmapSize;
  if (hm && static_cast<std::int64_t>(ob.heightmap.size()) != hm_size)
    fail(ErrorCode::kShapeMismatch, "QNetwork::score: observation.heightmap has " +
                                        str(ob.heightmap.size()) +
                                        " values, expected 2 x 128 x 128 = " + str(hm_size));
  std::int64_t n = 1;
  if (obj) {
    if (ob.objects.size() % QNetwork::kObjectFeatures != 0)
      fail(ErrorCode::kShapeMismatch, "QNetwork::score: observation.objects has " +
                                          str(ob.objects.size()) + " values, not n x 50");
    n = ob.num_objects();
    if (n == 0) fail(ErrorCode::kInvalidArgument, "QNetwork::score: observation has no objects");
    if (n > QNetwork::kMaxObjects)
      fail(ErrorCode::kResourceLimit, "QNetwork::score: observation has " + str(n) +
                                          " objects, the model allows at most " +
                                          str(QNetwork::kMaxObjects));
  }
  return n;
}
}  // namespace

Tensor QNetwork::score(const QObservation& ob, const ActionSet& actions,
                       const QNetworkOptions& options, Device device) const {
  const std::int64_t n = check_score_args(variant_, ob, actions, options);
  detail::check_device_usable(Op::kQNetworkScore, device, "QNetwork::score: device");
  if (options.precision == Precision::kBF16 && !device.is_cpu())
    fail(ErrorCode::kUnsupported,
         "QNetwork::score: options.precision = kBF16 runs on the CPU only, device is " +
             device.str());
  if (device.is_cuda()) {
    try {  // (host buffers: the output and the per-call preparation)
      return detail::QNetworkCuda::score(*this, ob, actions, n, device);
    } catch (const std::bad_alloc&) {
      fail(ErrorCode::kOutOfMemory,
           "QNetwork::score: out of host memory for " + str(actions.size()) + " actions");
    }
  }
  return score(ob, actions, options);
}

Tensor QNetwork::score(const QObservation& ob, const ActionSet& actions,
                       const QNetworkOptions& options) const {
  const std::int64_t n = check_score_args(variant_, ob, actions, options);
  // Out of host memory in any buffer (the inputs' sizes are bounded by the checks above, the
  // buffers they need only by the machine) is kOutOfMemory, not std::bad_alloc.
  try {
    const bool bf16 = options.precision == Precision::kBF16;
    const int E = kModel;
    const bool hm = variant_ != QNetworkVariant::kPoseOnly;
    const bool obj = variant_ != QNetworkVariant::kHeightmapOnly;
    const std::int64_t A = actions.size();
    // ---- action-independent work, once per observation
    float raw_term[kModel] = {};
    if (hm) {
      const Tensor h = encoder_.encode(ob.heightmap.data(), 1);
      float raw[kModel];
      matvec(raw_w_, h.data.data(), raw, false);
      for (int i = 0; i < E; ++i) raw[i] = kernels::relu(raw[i] + raw_b_.data[i]);
      matvec(fuse_w_raw_, raw, raw_term, false);
      for (int i = 0; i < E; ++i) raw_term[i] += fuse_b_.data[i];
    }
    std::vector<float> obj_term;
    if (obj) {
      obj_term.resize(static_cast<std::size_t>(n) * E);
      for (std::int64_t i = 0; i < n; ++i) {
        matvec(obj_w_obj_, ob.objects.data() + i * kObjectFeatures, obj_term.data() + i * E, false);
        for (int c = 0; c < E; ++c) obj_term[i * E + c] += obj_b_.data[c];
      }
    }
    // (GemmBackend::kBlas, the benchmarks' OpenBLAS comparison, keeps the row path below.)
    if (!bf16 && cpu::gemm_backend() == cpu::GemmBackend::kHighway) {
      // ---- FP32: everything per action in blocks of SIMD-width actions, lanes = actions, each
      // block through every layer on one thread (cpu::qnet_lanes).
      std::vector<cpu::QLanesLayer> lw;
      for (std::size_t l = 0; l < layers_.size(); ++l) {
        const nn::EncoderLayerWeights& w = layers_[l];
        lw.push_back({packed_->in_t[l].data(), w.self_attn.in_proj_bias.data.data(),
                      packed_->out_t[l].data(), w.self_attn.out_proj_bias.data.data(),
                      w.norm1_weight.data.data(), w.norm1_bias.data.data(), packed_->l1_t[l].data(),
                      w.linear1_bias.data.data(), packed_->l2_t[l].data(),
                      w.linear2_bias.data.data(), w.norm2_weight.data.data(),
                      w.norm2_bias.data.data(), w.eps});
      }
      cpu::QLanesModel m{};
      m.tokens = static_cast<int>(n);
      m.E = E;
      m.F = kFeedForward;
      m.heads = kHeads;
      m.obj_term = obj ? obj_term.data() : nullptr;
      m.act_w = obj ? obj_w_act_.data.data() : act_w_.data.data();
      m.act_b = obj ? nullptr : act_b_.data.data();
      m.act_relu = !obj;
      m.fuse_t = hm ? packed_->fuse_t.data() : nullptr;
      m.raw_term = raw_term;
      m.layers = lw.data();
      m.num_layers = static_cast<int>(lw.size());
      m.q_w = q_w_.data.data();
      m.q_b = q_b_.data.data();
      Tensor q({A, 2});
      // Fixed parts, whole 16-action blocks: each action's arithmetic is independent of the
      // split.
      const std::int64_t blocks = (A + 15) / 16;
      const int chunks =
          static_cast<int>(std::min<std::int64_t>(blocks, std::max(1, cpu::thread_count())));
      std::atomic<bool> ok{true};
      cpu::parallel_chunks(blocks, chunks, [&](int, std::int64_t b, std::int64_t e) {
        if (!cpu::qnet_lanes(m, actions.values.data(), b * 16, std::min(A, e * 16), q.data.data()))
          ok = false;
      });
      if (ok) return q;
      // else: a SIMD target without the lanes kernel, the row path below.
    }
    const std::int64_t T = A * n;
    std::vector<float> x(static_cast<std::size_t>(T) * E), act(static_cast<std::size_t>(A) * E);
    if (obj) {
      // ---- per action: the action half of fc_obj, then the tokens
      cpu::gemm_bt(A, E, 6, actions.values.data(), 6, obj_w_act_.data.data(), nullptr, act.data(),
                   E, false);
      float* tok = hm ? act.data() : x.data();
      std::vector<float> tokens;
      if (hm) {
        tokens.resize(static_cast<std::size_t>(T) * E);
        tok = tokens.data();
      }
      cpu::parallel_for(
          T,
          [&](std::int64_t t) {
            const std::int64_t a = t / n, i = t % n;
            for (int c = 0; c < E; ++c)
              tok[t * E + c] = kernels::relu(obj_term[i * E + c] + act[a * E + c]);
          },
          512);
      if (hm) cpu::gemm_bt(T, E, E, tok, E, fuse_w_tok_.data.data(), raw_term, x.data(), E, true);
    } else {
      cpu::gemm_bt(A, E, 6, actions.values.data(), 6, act_w_.data.data(), act_b_.data.data(),
                   act.data(), E, true);
      cpu::gemm_bt(A, E, E, act.data(), E, fuse_w_tok_.data.data(), raw_term, x.data(), E, true);
    }
    // ---- the transformer, mean and head: fixed chunks of actions, each on one thread through
    // every layer (cache-resident, no synchronisation between layers).
    std::vector<PackedLayer> packed;
    for (std::size_t l = 0; l < layers_.size(); ++l)
      packed.push_back({&layers_[l], packed_->in_t[l].data(), packed_->out_t[l].data(),
                        packed_->l1_t[l].data(), packed_->l2_t[l].data()});
    const std::vector<float> q_t = transposed(q_w_);
    Tensor q({A, 2});
    const std::int64_t per_sub = std::max<std::int64_t>(1, 256 / n);  // ~256 tokens per step
    const int chunks = static_cast<int>(
        std::min<std::int64_t>((A + per_sub - 1) / per_sub, 4 * cpu::thread_count()));
    const std::int64_t Tp = round_up32(per_sub * n);
    cpu::parallel_chunks(A, chunks, [&](int, std::int64_t b, std::int64_t e) {
      // Written before read: no need to zero (a measurable memset per chunk otherwise).
      std::unique_ptr<float[]> scratch(
          new float[static_cast<std::size_t>(Tp) * (4 * E + kFeedForward)]);
      std::vector<float> mean(static_cast<std::size_t>(per_sub) * E);
      std::vector<std::uint16_t> abuf;
      std::vector<float> cbuf;
      if (bf16) {
        abuf.assign(static_cast<std::size_t>(Tp) * std::max(E, kFeedForward), 0);
        cbuf.resize(static_cast<std::size_t>(Tp) * std::max(3 * E, kFeedForward));
      }
      for (std::int64_t a0 = b; a0 < e; a0 += per_sub) {
        const std::int64_t m = std::min(per_sub, e - a0);
        float* xs = x.data() + a0 * n * E;
        if (bf16)
          for (std::size_t l = 0; l < layers_.size(); ++l)
            encoder_layer_serial_bf16(xs, m, static_cast<int>(n), layers_[l], packed_->layers[l],
                                      kHeads, scratch.get(), abuf.data(), cbuf.data());
        else
          for (const PackedLayer& p : packed)
            encoder_layer_serial(xs, m, static_cast<int>(n), p, kHeads, scratch.get());
        for (std::int64_t a = 0; a < m; ++a)
          for (int c = 0; c < E; ++c) {
            float acc = 0.0f;
            for (std::int64_t i = 0; i < n; ++i) acc += xs[(a * n + i) * E + c];
            mean[a * E + c] = acc / static_cast<float>(n);
          }
        cpu::gemm_wt_serial(m, 2, E, mean.data(), E, q_t.data(), q_b_.data.data(),
                            q.data.data() + a0 * 2, 2, false);
      }
    });
    return q;
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory,
         "QNetwork::score: out of memory for " + str(actions.size()) + " actions");
  }
}

QChoice argmax_q(const Tensor& q) {
  if (q.shape.size() != 2 || q.shape[1] != 2 ||
      static_cast<std::int64_t>(q.data.size()) != q.numel())
    fail(ErrorCode::kShapeMismatch, "argmax_q: q has shape " + q.shape_str() + ", expected A x 2");
  QChoice best;
  for (std::int64_t i = 0; i < q.numel(); ++i) {
    const float v = q.data[i];
    if (v != v) continue;
    if (best.action < 0 || v > best.value) {
      best.action = i / 2;
      best.terminate = (i % 2) == 1;
      best.value = v;
    }
  }
  return best;
}

std::vector<std::int64_t> argsort(const std::vector<float>& v, bool descending) {
  std::vector<std::int64_t> idx(v.size());
  std::iota(idx.begin(), idx.end(), 0);
  std::stable_sort(idx.begin(), idx.end(), [&](std::int64_t a, std::int64_t b) {
    const float x = v[a], y = v[b];
    if (x != x) return false;
    if (y != y) return true;
    return descending ? x > y : x < y;
  });
  return idx;
}

// ---- ReorientBot scorers -----------------------------------------------------------------
namespace detail {
struct ScorerBf16Weights {
  cpu::Bf16Weight w2, w3;
};
}  // namespace detail

ReorientScorer::ReorientScorer(const TensorDict& sd, Kind kind) : kind_(kind) {
  if (kind != Kind::kPickable && kind != Kind::kReorientable)
    fail(ErrorCode::kInvalidArgument, "ReorientScorer: kind is not a ReorientScorer::Kind (value " +
                                          str(static_cast<int>(kind)) + ")");
  ParamReader r(sd, kind == Kind::kPickable ? "PickableScorer" : "ReorientableScorer");
  encoder_ = HeightmapEncoder(sd, "encoder.", 1);
  for (int l = 0; l < 6; ++l) {
    r.mark(encoder_name("encoder.", l, "weight"));
    r.mark(encoder_name("encoder.", l, "bias"));
  }
  const Tensor& w1 = r.get("mlp.0.weight", {kHidden, kInputs});
  w1_scene_ = columns(w1, 0, 64);
  w1_obj_ = columns(w1, 64, 78);
  w1_grasp_ = columns(w1, 78, 84);
  w1_pose_ = columns(w1, 84, 91);
  b1_ = r.get("mlp.0.bias", {kHidden});
  w2_ = r.get("mlp.2.weight", {kHidden, kHidden});
  b2_ = r.get("mlp.2.bias", {kHidden});
  w3_ = r.get("mlp.4.weight", {kHidden, kHidden});
  b3_ = r.get("mlp.4.bias", {kHidden});
  if (kind == Kind::kPickable) {
    head_w_ = r.get("fc_pickable.weight", {1, kHidden});
    head_b_ = r.get("fc_pickable.bias", {1});
  } else {
    const Tensor& sw = r.get("fc_success.weight", {3, kHidden});
    const Tensor& lw = r.get("fc_length.weight", {1, kHidden});
    head_w_ = Tensor({4, kHidden});
    std::copy(sw.data.begin(), sw.data.end(), head_w_.data.begin());
    std::copy(lw.data.begin(), lw.data.end(), head_w_.data.begin() + 3 * kHidden);
    const Tensor& sb = r.get("fc_success.bias", {3});
    const Tensor& lb = r.get("fc_length.bias", {1});
    head_b_ = Tensor({4}, {sb.data[0], sb.data[1], sb.data[2], lb.data[0]});
  }
  r.finish();
  auto bf = std::make_shared<detail::ScorerBf16Weights>();
  bf->w2 = cpu::Bf16Weight::pack(w2_.data.data(), kHidden, kHidden);
  bf->w3 = cpu::Bf16Weight::pack(w3_.data.data(), kHidden, kHidden);
  bf16_ = std::move(bf);
}

ReorientScorer ReorientScorer::from_safetensors(const std::string& path, Kind kind) {
  return ReorientScorer(read_safetensors(path), kind);
}

std::vector<float> ReorientScorer::encode(const std::vector<float>& heightmap) const {
  if (heightmap.size() != static_cast<std::size_t>(kHeightmapSize) * kHeightmapSize)
    fail(ErrorCode::kShapeMismatch, "ReorientScorer::encode: heightmap has " +
                                        str(heightmap.size()) + " values, expected 128 x 128");
  return encoder_.encode(heightmap.data(), 1).data;
}

namespace {
void check_scorer_rows(const ScorerObject& object, const std::vector<float>& grasps,
                       const std::vector<float>& poses, const char* who) {
  if (object.values.size() != 14)
    fail(ErrorCode::kShapeMismatch,
         std::string(who) + ": object has " + str(object.values.size()) + " values, expected 14");
  if (grasps.size() % 6 != 0)
    fail(ErrorCode::kShapeMismatch,
         std::string(who) + ": grasps hold " + str(grasps.size()) + " values, not G x 6");
  if (poses.size() % 7 != 0)
    fail(ErrorCode::kShapeMismatch,
         std::string(who) + ": poses hold " + str(poses.size()) + " values, not P x 7");
  if (grasps.empty()) fail(ErrorCode::kInvalidArgument, std::string(who) + ": no grasps");
  if (poses.empty()) fail(ErrorCode::kInvalidArgument, std::string(who) + ": no poses");
  const std::uint64_t rows = static_cast<std::uint64_t>(grasps.size() / 6) * (poses.size() / 7);
  if (rows > static_cast<std::uint64_t>(detail::kMaxViewElements) / 4)
    fail(ErrorCode::kResourceLimit,
         std::string(who) + ": " + str(rows) + " candidate rows exceed the limit of 2^29");
}
}  // namespace

Tensor ReorientScorer::score(const std::vector<float>& heightmap, const ScorerObject& object,
                             const std::vector<float>& grasps, const std::vector<float>& poses,
                             Device device) const {
  return score(heightmap, object, grasps, poses, ScorerOptions{}, device);
}

Tensor ReorientScorer::score_encoded(const std::vector<float>& f, const ScorerObject& object,
                                     const std::vector<float>& grasps,
                                     const std::vector<float>& poses, Device device) const {
  return score_encoded(f, object, grasps, poses, ScorerOptions{}, device);
}

namespace {
void check_scorer_options(const ScorerOptions& options, Device device, const char* who) {
  if (options.precision != Precision::kFP32 && options.precision != Precision::kBF16)
    fail(ErrorCode::kInvalidArgument, std::string(who) + ": options.precision is not a Precision");
  if (options.precision == Precision::kBF16 && !device.is_cpu())
    fail(ErrorCode::kUnsupported,
         std::string(who) + ": options.precision = kBF16 runs on the CPU only, device is " +
             device.str());
}
}  // namespace

Tensor ReorientScorer::score(const std::vector<float>& heightmap, const ScorerObject& object,
                             const std::vector<float>& grasps, const std::vector<float>& poses,
                             const ScorerOptions& options, Device device) const {
  if (heightmap.size() != static_cast<std::size_t>(kHeightmapSize) * kHeightmapSize)
    fail(ErrorCode::kShapeMismatch, "ReorientScorer::score: heightmap has " +
                                        str(heightmap.size()) + " values, expected 128 x 128");
  check_scorer_rows(object, grasps, poses, "ReorientScorer::score");
  detail::check_device_usable(Op::kReorientScorerRows, device, "ReorientScorer::score: device");
  check_scorer_options(options, device, "ReorientScorer::score");
  return score_rows("ReorientScorer::score", encode(heightmap), object, grasps, poses, options,
                    device);
}

Tensor ReorientScorer::score_encoded(const std::vector<float>& f, const ScorerObject& object,
                                     const std::vector<float>& grasps,
                                     const std::vector<float>& poses, const ScorerOptions& options,
                                     Device device) const {
  if (f.size() != static_cast<std::size_t>(kEncoderFeatures))
    fail(ErrorCode::kShapeMismatch, "ReorientScorer::score_encoded: scene_feature has " +
                                        str(f.size()) + " values, expected 64");
  check_scorer_rows(object, grasps, poses, "ReorientScorer::score_encoded");
  detail::check_device_usable(Op::kReorientScorerRows, device,
                              "ReorientScorer::score_encoded: device");
  check_scorer_options(options, device, "ReorientScorer::score_encoded");
  return score_rows("ReorientScorer::score_encoded", f, object, grasps, poses, options, device);
}

Tensor ReorientScorer::score_rows(const char* who, const std::vector<float>& f,
                                  const ScorerObject& object, const std::vector<float>& grasps,
                                  const std::vector<float>& poses, const ScorerOptions& options,
                                  Device device) const {
  // Out of host memory in any buffer (the inputs' sizes are bounded by the checks above, the
  // buffers they need only by the machine) is kOutOfMemory, not std::bad_alloc.
  try {
    const int H = kHidden;
    const std::int64_t G = static_cast<std::int64_t>(grasps.size() / 6);
    const std::int64_t P = static_cast<std::int64_t>(poses.size() / 7);
    const int outs = kind_ == Kind::kPickable ? 1 : 4;
    // First layer, split per input block: scene + object once, grasps G times, poses P times.
    std::vector<float> c(H), gt(static_cast<std::size_t>(G) * H),
        pt(static_cast<std::size_t>(P) * H);
    matvec(w1_scene_, f.data(), c.data(), false);
    matvec(w1_obj_, object.values.data(), c.data(), true);
    for (int i = 0; i < H; ++i) c[i] += b1_.data[i];
    cpu::gemm_bt(G, H, 6, grasps.data(), 6, w1_grasp_.data.data(), nullptr, gt.data(), H, false);
    cpu::gemm_bt(P, H, 7, poses.data(), 7, w1_pose_.data.data(), c.data(), pt.data(), H, false);
    Tensor out(kind_ == Kind::kPickable ? std::vector<std::int64_t>{P, G, 1}
                                        : std::vector<std::int64_t>{P, G, 4});
    const std::int64_t rows = P * G;
#ifdef PILEKIT_HAS_CUDA
    if (device.is_cuda()) {
      cuda::scorer_mlp(device.index(), pt.data(), P, gt.data(), G, w2_.data.data(), b2_.data.data(),
                       w3_.data.data(), b3_.data.data(), head_w_.data.data(), head_b_.data.data(),
                       outs, kind_ == Kind::kPickable ? 1 : 3, out.data.data());
      return out;
    }
#endif
    if (options.precision == Precision::kBF16) {
      cpu::scorer_mlp_bf16(pt.data(), P, gt.data(), G, H, bf16_->w2, b2_.data.data(), bf16_->w3,
                           b3_.data.data(), head_w_.data.data(), head_b_.data.data(), outs,
                           kind_ == Kind::kPickable ? 1 : 3, out.data.data());
      return out;
    }
    // Fixed chunks of rows, each on one thread through every layer, in sub-blocks of 1024 rows
    // (two 512 KB activation buffers that stay in L2).
    constexpr std::int64_t kSub = 1024;
    const std::vector<float> w2t = transposed(w2_), w3t = transposed(w3_), ht = transposed(head_w_);
    const int chunks =
        static_cast<int>(std::min<std::int64_t>((rows + kSub - 1) / kSub, 4 * cpu::thread_count()));
    cpu::parallel_chunks(rows, chunks, [&](int, std::int64_t b, std::int64_t e) {
      std::vector<float> h1(static_cast<std::size_t>(kSub) * H), h2(h1.size());
      for (std::int64_t r0 = b; r0 < e; r0 += kSub) {
        const std::int64_t m = std::min(kSub, e - r0);
        for (std::int64_t i = 0; i < m; ++i) {
          const std::int64_t r = r0 + i, p = r / G, g = r % G;
          const float* pa = pt.data() + p * H;
          const float* gb = gt.data() + g * H;
          float* y = h1.data() + i * H;
          for (int j = 0; j < H; ++j) y[j] = kernels::relu(pa[j] + gb[j]);
        }
        cpu::gemm_wt_serial(m, H, H, h1.data(), H, w2t.data(), b2_.data.data(), h2.data(), H, true);
        cpu::gemm_wt_serial(m, H, H, h2.data(), H, w3t.data(), b3_.data.data(), h1.data(), H, true);
        float* o = out.data.data() + r0 * outs;
        cpu::gemm_wt_serial(m, outs, H, h1.data(), H, ht.data(), head_b_.data.data(), o, outs,
                            false);
        const int sig = kind_ == Kind::kPickable ? 1 : 3;
        for (std::int64_t i = 0; i < m; ++i)
          for (int k = 0; k < sig; ++k) o[i * outs + k] = kernels::sigmoid(o[i * outs + k]);
      }
    });
    return out;
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory, std::string(who) + ": out of memory for " +
                                      str(grasps.size() / 6) + " grasps x " +
                                      str(poses.size() / 7) + " poses");
  }
}

}  // namespace pilekit
