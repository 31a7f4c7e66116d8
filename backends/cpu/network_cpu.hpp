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
/// y[i] = relu(y[i] + x[i]) or y[i] += x[i], over n floats.
void add_inplace(float* y, const float* x, std::int64_t n, bool relu);
/// sigmoid in place over n floats.
void sigmoid_inplace(float* x, std::int64_t n);

}  // namespace cpu
}  // namespace pilekit
