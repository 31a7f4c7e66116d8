#pragma once
// CPU backend of the network layers. Arguments are validated by api/src. Dense products run
// pilekit's Highway GEMM (gemm_cpu.cpp) or, when selected, the BLAS (OpenBLAS through
// libblas.so.3); everything else runs the kernels/network.hpp math over oneTBB loops.

#include <cstdint>

#include "kernels/network.hpp"

namespace pilekit {
namespace cpu {

/// Y[M x N] = X[M x K] W^T (+ bias[N]) (then ReLU when `relu`); W is N x K row-major (a PyTorch
/// Linear weight). Leading dimensions ldx, ldy in floats. When `accumulate`, Y is added to.
void gemm_bt(std::int64_t M, int N, int K, const float* X, std::int64_t ldx, const float* W,
             const float* bias, float* Y, std::int64_t ldy, bool relu, bool accumulate = false);

/// Y[M x N] = X[M x K] Wt (+ bias[N]) (then ReLU), Wt K x N row-major: the Highway GEMM.
void gemm_wt(std::int64_t M, int N, int K, const float* X, std::int64_t ldx, const float* Wt,
             const float* bias, float* Y, std::int64_t ldy, bool relu, bool accumulate = false);

/// gemm_wt on the calling thread only (for callers that parallelise over independent rows).
void gemm_wt_serial(std::int64_t M, int N, int K, const float* X, std::int64_t ldx, const float* Wt,
                    const float* bias, float* Y, std::int64_t ldy, bool relu,
                    bool accumulate = false);

/// Which GEMM gemm_bt and conv2d use: pilekit's Highway kernel (default) or the BLAS. For
/// benchmarks; not thread-safe to change while layers run.
enum class GemmBackend { kHighway, kBlas };
void set_gemm_backend(GemmBackend b);
GemmBackend gemm_backend();

/// Convolution of n images (NCHW), PyTorch semantics, optional fused ReLU.
void conv2d(const float* in, int n, const kernels::Conv2dShape& s, const float* weight,
            const float* bias, float* out, bool relu);
/// One heightmap-encoder block on the calling thread (encoder_cpu.cpp): Conv3x3 stride 1
/// padding 1 (weight C_out x C x 3 x 3, bias C_out) on one C x S x S image, ReLU, MaxPool2 ->
/// out C_out x S/2 x S/2, fused and vectorised (on a SIMD target without lane shuffles, the
/// scalar kernels/network.hpp formulas). Returns false (nothing written) unless S is a multiple
/// of 8.
bool conv3x3_relu_maxpool2(const float* in, int C, int S, const float* weight, const float* bias,
                           int C_out, float* out);
/// Max or average pooling of n images (s.c_out is ignored; channels = s.c_in).
void pool2d(const float* in, int n, const kernels::Conv2dShape& s, bool max, float* out);
/// LayerNorm over the last `width` floats of each of `rows` rows, in place.
void layer_norm_rows(float* x, std::int64_t rows, int width, const float* gamma, const float* beta,
                     float eps);
/// Multi-head attention core: qkv is (B*L) x 3E (q | k | v projections), out is (B*L) x E.
/// mask is B x L (non-zero = padded key) or null.
void attention(const float* qkv, std::int64_t B, int L, int E, int heads, const std::uint8_t* mask,
               float* out);
/// attention() without a mask on the calling thread (attention_cpu.cpp): vectorised over the keys
/// (vector exp) for L <= 8 tokens per sequence, the scalar kernel otherwise.
void attention_serial(const float* qkv, std::int64_t B, int L, int E, int heads, float* out);
/// layer_norm_rows on the calling thread, vectorised; gamma and beta must not be null.
void layer_norm_rows_serial(float* x, std::int64_t rows, int width, const float* gamma,
                            const float* beta, float eps);
/// One encoder layer's parameters for qnet_lanes: products as K x N (transposed) weights.
struct QLanesLayer {
  const float *in_t, *in_b, *out_t, *out_b, *n1_g, *n1_b, *l1_t, *l1_b, *l2_t, *l2_b, *n2_g,
      *n2_b;
  float eps;
};
/// The per-action part of the Q-network (qnet_lanes_cpu.cpp): per action a,
///   act = W_act a (+ act_b) (then ReLU when act_relu)          (act_w E x 6, PyTorch layout)
///   token i = relu(obj_term_i + act) when obj_term, else act     (obj_term tokens x E)
///   x_i = relu(fuse_t^T token_i + raw_term) when fuse_t, else token_i   (fuse_t E x E, K x N)
/// then num_layers post-norm encoder layers over the tokens (no mask), the mean over the tokens
/// and Q = q_w mean + q_b (q_w 2 x E).
struct QLanesModel {
  int tokens, E, F, heads;
  const float* obj_term;
  const float* act_w;
  const float* act_b;
  bool act_relu;
  const float* fuse_t;
  const float* raw_term;
  const QLanesLayer* layers;
  int num_layers;
  const float* q_w;
  const float* q_b;
};
/// Q (rows a0 .. a1-1 of A x 2) for actions a0 .. a1-1 (actions A x 6), on the calling thread,
/// vectorised with lanes = actions. Returns false (nothing written) when the SIMD target or the
/// shapes do not fit (tokens <= 8, E <= 32 and F <= 64, both multiples of 8): use the row path.
bool qnet_lanes(const QLanesModel& m, const float* actions, std::int64_t a0, std::int64_t a1,
                float* q);
/// y[i] = relu(y[i] + x[i]) or y[i] += x[i], over n floats.
void add_inplace(float* y, const float* x, std::int64_t n, bool relu);
/// sigmoid in place over n floats.
void sigmoid_inplace(float* x, std::int64_t n);

}  // namespace cpu
}  // namespace pilekit
