#pragma once
// Per-element math of the network layers (PyTorch inference semantics), shared by the CPU and
// CUDA backends. Plain functions over raw pointers: no allocation, no containers, no I/O.
// Layouts: images NCHW row-major; token batches (rows, features) row-major.

#include <cmath>
#include <cstdint>

#include "kernels/lanes.hpp"
#include "kernels/pk_hd.hpp"

namespace pilekit {
namespace kernels {

#include "kernels/network_lanes.inc"

/// ReLU with PyTorch's NaN behaviour (NaN stays NaN).
PK_HD float relu(float x) { return x < 0.0f ? 0.0f : x; }

/// Logistic sigmoid 1 / (1 + exp(-x)) (NaN stays NaN; +-inf give 1 and 0).
PK_HD float sigmoid(float x) { return 1.0f / (1.0f + expf(-x)); }

/// Geometry of a 2-D convolution or pooling window over one C x H x W image.
struct Conv2dShape {
  int c_in, h, w;   ///< input channels and size
  int c_out;        ///< output channels (convolution only)
  int kh, kw;       ///< window
  int stride, pad;  ///< same along both axes
  int oh, ow;       ///< output size: (h + 2 pad - kh) / stride + 1
};

/// One element of the im2col matrix: row k = (ci, dy, dx) in PyTorch's weight order, column
/// p = (oy, ox); zero outside the image (zero padding).
PK_HD float im2col_value(const float* img, const Conv2dShape& s, int k, int p) {
  const int ci = k / (s.kh * s.kw), r = k % (s.kh * s.kw);
  const int dy = r / s.kw, dx = r % s.kw;
  const int oy = p / s.ow, ox = p % s.ow;
  const int y = oy * s.stride - s.pad + dy, x = ox * s.stride - s.pad + dx;
  if (y < 0 || y >= s.h || x < 0 || x >= s.w) return 0.0f;
  return img[(static_cast<std::int64_t>(ci) * s.h + y) * s.w + x];
}

/// Direct convolution of one output element (co, oy, ox): bias + sum over (ci, dy, dx) in
/// PyTorch's weight order (weight c_out x c_in x kh x kw).
PK_HD float conv2d_at(const float* img, const float* weight, const float* bias,
                      const Conv2dShape& s, int co, int oy, int ox) {
  float acc = 0.0f;
  const int K = s.c_in * s.kh * s.kw;
  const float* wr = weight + static_cast<std::int64_t>(co) * K;
  for (int k = 0; k < K; ++k) acc += wr[k] * im2col_value(img, s, k, oy * s.ow + ox);
  return acc + (bias ? bias[co] : 0.0f);
}

/// The part of the pooling window of output (oy, ox) that lies inside the image: rows
/// top + dy for dy in [y0, y1), columns left + dx for dx in [x0, x1) (the padding holds nothing
/// to read; clipped, the loops visit the same elements in the same order, and a window much
/// larger than the image costs the image, not the window; found by a review: a kernel of 2^21
/// over a 1 x 1 input looped 4.4e12 times).
struct PoolWindow {
  int top, left, y0, y1, x0, x1;
};

PK_HD PoolWindow pool_window(const Conv2dShape& s, int oy, int ox) {
  const std::int64_t top = std::int64_t{oy} * s.stride - s.pad,
                     left = std::int64_t{ox} * s.stride - s.pad;
  const std::int64_t ye = std::int64_t{s.h} - top, xe = std::int64_t{s.w} - left;
  PoolWindow w;
  w.top = static_cast<int>(top);  // (in [-pad, h): pools have pad <= kernel / 2)
  w.left = static_cast<int>(left);
  w.y0 = top < 0 ? static_cast<int>(-top) : 0;
  w.x0 = left < 0 ? static_cast<int>(-left) : 0;
  w.y1 = ye < s.kh ? static_cast<int>(ye) : s.kh;
  w.x1 = xe < s.kw ? static_cast<int>(xe) : s.kw;
  return w;
}

/// Max over one pooling window of channel c (padding counts as -inf, as in PyTorch); NaN wins.
PK_HD float max_pool_at(const float* img, const Conv2dShape& s, int c, int oy, int ox) {
  float m = -INFINITY;
  const PoolWindow w = pool_window(s, oy, ox);
  for (int dy = w.y0; dy < w.y1; ++dy)
    for (int dx = w.x0; dx < w.x1; ++dx) {
      const float v =
          img[(static_cast<std::int64_t>(c) * s.h + (w.top + dy)) * s.w + (w.left + dx)];
      if (v > m || v != v) m = v;
      if (m != m) return m;
    }
  return m;
}

/// Mean over one pooling window of channel c; padding counts as zeros and the divisor is the
/// full window (PyTorch's default count_include_pad=True), formed in float (kh kw in int
/// overflowed for kernels above 46340).
PK_HD float avg_pool_at(const float* img, const Conv2dShape& s, int c, int oy, int ox) {
  float acc = 0.0f;
  const PoolWindow w = pool_window(s, oy, ox);
  for (int dy = w.y0; dy < w.y1; ++dy)
    for (int dx = w.x0; dx < w.x1; ++dx)
      acc += img[(static_cast<std::int64_t>(c) * s.h + (w.top + dy)) * s.w + (w.left + dx)];
  return acc / (static_cast<float>(s.kh) * static_cast<float>(s.kw));
}

/// Dot product of two length-n rows.
PK_HD float dot(const float* a, const float* b, int n) {
  float acc = 0.0f;
  for (int i = 0; i < n; ++i) acc += a[i] * b[i];
  return acc;
}

/// Dot product of a row x (n values) with column `col` of a row-major matrix wt (n x stride):
/// sum_k x[k] * wt[k * stride + col], summed in order k = 0 .. n-1. One output of x W^T when wt
/// is W transposed (the CUDA Q-network: lane `col` reads consecutive addresses across a warp).
PK_HD float dot_column(const float* x, const float* wt, int n, int stride, int col) {
  float acc = 0.0f;
  for (int k = 0; k < n; ++k) acc += x[k] * wt[static_cast<std::int64_t>(k) * stride + col];
  return acc;
}

/// LayerNorm of one row of n values, in place: (x - mean) / sqrt(var + eps) * gamma + beta with
/// the biased variance (PyTorch). `gamma`/`beta` may be null (identity).
/// (The steps are kernels/network_lanes.inc's, which the CPU's lanes Q-network also runs.)
PK_HD void layer_norm_row(float* x, int n, const float* gamma, const float* beta, float eps) {
  const float fn = static_cast<float>(n);
  float sum = 0.0f;
  for (int i = 0; i < n; ++i) sum += x[i];
  const float mean = ln_mean(sum, fn);
  float ssd = 0.0f;
  for (int i = 0; i < n; ++i) ssd = ln_add_sq_dev(ssd, x[i], mean);
  const float inv = ln_inv_std(ssd, fn, eps, 1.0f);
  for (int i = 0; i < n; ++i)
    x[i] = ln_apply(x[i], mean, inv, gamma ? gamma[i] : 1.0f, beta ? beta[i] : 0.0f);
}

/// Scaled dot-product attention of one query row of one head. q, k, v point at the head's first
/// feature of token 0; consecutive tokens are `row` floats apart; head width d; L tokens;
/// `masked[j]` != 0 removes key j (a null mask keeps all). out gets d values. When every key is
/// masked the softmax has no terms and out is NaN, as in PyTorch.
PK_HD void attention_row(const float* q, const float* k, const float* v, std::int64_t row, int d,
                         int L, const std::uint8_t* masked, float scale, float* out) {
  float m = -INFINITY;
  for (int j = 0; j < L; ++j) {
    if (masked && masked[j]) continue;
    const float s = dot(q, k + j * row, d) * scale;
    if (s > m || s != s) m = s;
  }
  float denom = 0.0f;
  for (int c = 0; c < d; ++c) out[c] = 0.0f;
  for (int j = 0; j < L; ++j) {
    if (masked && masked[j]) continue;
    const float e = expf(dot(q, k + j * row, d) * scale - m);
    denom += e;
    const float* vj = v + j * row;
    for (int c = 0; c < d; ++c) out[c] += e * vj[c];
  }
  const float inv = 1.0f / denom;
  for (int c = 0; c < d; ++c) out[c] = (m == -INFINITY) ? NAN : out[c] * inv;
}

}  // namespace kernels
}  // namespace pilekit
