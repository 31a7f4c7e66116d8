#include "backends/cpu/network_cpu.hpp"

#include <cblas.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "backends/cpu/parallel_for.hpp"

namespace pilekit {
namespace cpu {

namespace {
GemmBackend g_backend = GemmBackend::kHighway;
}  // namespace

void set_gemm_backend(GemmBackend b) { g_backend = b; }
GemmBackend gemm_backend() { return g_backend; }

void gemm_bt(std::int64_t M, int N, int K, const float* X, std::int64_t ldx, const float* W,
             const float* bias, float* Y, std::int64_t ldy, bool relu, bool accumulate) {
  if (M <= 0) return;
  if (g_backend == GemmBackend::kHighway) {
    std::vector<float> wt(static_cast<std::size_t>(N) * K);  // N x K -> K x N (small: weights)
    for (int n = 0; n < N; ++n)
      for (int k = 0; k < K; ++k)
        wt[static_cast<std::size_t>(k) * N + n] = W[static_cast<std::size_t>(n) * K + k];
    gemm_wt(M, N, K, X, ldx, wt.data(), bias, Y, ldy, relu, accumulate);
    return;
  }
  cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, static_cast<int>(M), N, K, 1.0f, X,
              static_cast<int>(ldx), W, K, accumulate ? 1.0f : 0.0f, Y, static_cast<int>(ldy));
  if (!bias && !relu) return;
  parallel_for(
      M,
      [&](std::int64_t r) {
        float* y = Y + r * ldy;
        for (int j = 0; j < N; ++j) {
          const float v = bias ? y[j] + bias[j] : y[j];
          y[j] = relu ? kernels::relu(v) : v;
        }
      },
      256);
}

void conv2d(const float* in, int n, const kernels::Conv2dShape& s, const float* weight,
            const float* bias, float* out, bool relu) {
  const int K = s.c_in * s.kh * s.kw;
  const std::int64_t P = static_cast<std::int64_t>(s.oh) * s.ow;
  const std::int64_t in_size = static_cast<std::int64_t>(s.c_in) * s.h * s.w;
  std::vector<float> col(static_cast<std::size_t>(K) * P);
  for (int b = 0; b < n; ++b) {
    const float* img = in + b * in_size;
    float* o = out + b * s.c_out * P;
    // col is K x P; out (c_out x P) = weight (c_out x K) col.
    parallel_for(
        K,
        [&](std::int64_t k) {
          // Row k = (ci, dy, dx) of the im2col matrix (the values of kernels::im2col_value), one
          // output row at a time: no index arithmetic per element.
          float* c = col.data() + k * P;
          const int ci = static_cast<int>(k) / (s.kh * s.kw),
                    r = static_cast<int>(k) % (s.kh * s.kw);
          const int dy = r / s.kw, dx = r % s.kw;
          const float* chan = img + static_cast<std::int64_t>(ci) * s.h * s.w;
          for (int oy = 0; oy < s.oh; ++oy) {
            float* cr = c + static_cast<std::int64_t>(oy) * s.ow;
            const int y = oy * s.stride - s.pad + dy;
            if (y < 0 || y >= s.h) {
              std::fill(cr, cr + s.ow, 0.0f);
              continue;
            }
            const float* src = chan + static_cast<std::int64_t>(y) * s.w;
            if (s.stride == 1) {  // a shifted copy of the input row, zeros where x is outside
              const int lo = std::min(s.ow, std::max(0, s.pad - dx));
              const int hi = std::max(lo, std::min(s.ow, s.w + s.pad - dx));
              std::fill(cr, cr + lo, 0.0f);
              std::copy(src + lo - s.pad + dx, src + hi - s.pad + dx, cr + lo);
              std::fill(cr + hi, cr + s.ow, 0.0f);
              continue;
            }
            for (int ox = 0; ox < s.ow; ++ox) {
              const int x = ox * s.stride - s.pad + dx;
              cr[ox] = (x >= 0 && x < s.w) ? src[x] : 0.0f;
            }
          }
        },
        1);
    if (g_backend == GemmBackend::kHighway)
      gemm_wt(s.c_out, static_cast<int>(P), K, weight, K, col.data(), nullptr, o, P, false);
    else
      cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasNoTrans, s.c_out, static_cast<int>(P), K, 1.0f,
                  weight, K, col.data(), static_cast<int>(P), 0.0f, o, static_cast<int>(P));
    parallel_for(
        s.c_out,
        [&](std::int64_t co) {
          float* y = o + co * P;
          const float bv = bias ? bias[co] : 0.0f;
          if (relu)
            for (std::int64_t p = 0; p < P; ++p) {
              const float v = y[p] + bv;
              y[p] = v < 0.0f ? 0.0f : v;  // kernels::relu: NaN stays NaN
            }
          else
            for (std::int64_t p = 0; p < P; ++p) y[p] += bv;
        },
        1);
  }
}

void pool2d(const float* in, int n, const kernels::Conv2dShape& s, bool max, float* out) {
  const std::int64_t in_size = static_cast<std::int64_t>(s.c_in) * s.h * s.w;
  const std::int64_t out_size = static_cast<std::int64_t>(s.c_in) * s.oh * s.ow;
  parallel_for(
      static_cast<std::int64_t>(n) * s.c_in,
      [&](std::int64_t bc) {
        const std::int64_t b = bc / s.c_in;
        const int c = static_cast<int>(bc % s.c_in);
        const float* img = in + b * in_size;
        float* o = out + b * out_size + static_cast<std::int64_t>(c) * s.oh * s.ow;
        if (max && s.pad == 0) {  // every window inside the image: the same max, no bound checks
          const float* ch = img + static_cast<std::int64_t>(c) * s.h * s.w;
          // Branch-free (random data makes the comparisons unpredictable): a running max plus a
          // NaN flag; a window holding a NaN gives NaN, as kernels::max_pool_at.
          for (int oy = 0; oy < s.oh; ++oy)
            for (int ox = 0; ox < s.ow; ++ox) {
              float m = -INFINITY;
              bool nan = false;
              for (int dy = 0; dy < s.kh; ++dy) {
                const float* r =
                    ch + static_cast<std::int64_t>(oy * s.stride + dy) * s.w + ox * s.stride;
                for (int dx = 0; dx < s.kw; ++dx) {
                  const float v = r[dx];
                  nan |= v != v;
                  m = v > m ? v : m;
                }
              }
              o[oy * s.ow + ox] = nan ? NAN : m;
            }
          return;
        }
        for (int oy = 0; oy < s.oh; ++oy)
          for (int ox = 0; ox < s.ow; ++ox)
            o[oy * s.ow + ox] = max ? kernels::max_pool_at(img, s, c, oy, ox)
                                    : kernels::avg_pool_at(img, s, c, oy, ox);
      },
      1);
}

void layer_norm_rows(float* x, std::int64_t rows, int width, const float* gamma, const float* beta,
                     float eps) {
  parallel_for(
      rows,
      [&](std::int64_t r) { kernels::layer_norm_row(x + r * width, width, gamma, beta, eps); },
      256);
}

void attention(const float* qkv, std::int64_t B, int L, int E, int heads, const std::uint8_t* mask,
               float* out) {
  const int d = E / heads;
  const float scale = 1.0f / std::sqrt(static_cast<float>(d));
  const std::int64_t row = 3 * static_cast<std::int64_t>(E);
  parallel_for(
      B * L,
      [&](std::int64_t t) {
        const std::int64_t b = t / L;
        const float* base = qkv + b * L * row;
        const std::uint8_t* m = mask ? mask + b * L : nullptr;
        for (int h = 0; h < heads; ++h)
          kernels::attention_row(qkv + t * row + h * d, base + E + h * d, base + 2 * E + h * d, row,
                                 d, L, m, scale, out + t * E + h * d);
      },
      64);
}

void add_inplace(float* y, const float* x, std::int64_t n, bool relu) {
  parallel_for(
      n,
      [&](std::int64_t i) {
        const float v = y[i] + x[i];
        y[i] = relu ? kernels::relu(v) : v;
      },
      1 << 14);
}

void sigmoid_inplace(float* x, std::int64_t n) {
  parallel_for(
      n, [&](std::int64_t i) { x[i] = kernels::sigmoid(x[i]); }, 1 << 14);
}

}  // namespace cpu
}  // namespace pilekit
