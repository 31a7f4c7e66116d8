// The heightmap encoder's convolution blocks on the CPU (Highway, runtime dispatch): a direct
// 3x3 convolution (stride 1, padding 1) with bias, ReLU and 2x2 max pooling fused, computed on
// one thread. Each register block holds two output rows x two vectors of columns x four output
// channels; the pooled result is formed in registers (vertical max, then the max of even and
// odd lanes), so neither the im2col matrix nor the full-resolution activation is written.
// Every output sums over (input channel, dy, dx) in that order, then adds the bias: the result
// does not depend on the SIMD target's width other than through FMA contraction, which all
// targets use. A NaN in a pooling window gives NaN (PyTorch, kernels::max_pool_at).

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/encoder_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <algorithm>
#include <cstdint>
#include <vector>

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

// max(a, b), NaN when either is NaN.
template <class D, class V>
HWY_INLINE V MaxNaN(D, V a, V b) {
  const V m = hn::Max(a, b);
  return hn::IfThenElse(hn::Or(hn::IsNaN(a), hn::IsNaN(b)), hn::Add(a, b), m);
}

// pad: C x (S + 2) x (S + 2) zero-bordered input; w: C_out x C x 9; out: C_out x S/2 x S/2.
// R output channels at a time (R divides C_out, or the tail with R = 1).
#if HWY_TARGET != HWY_SCALAR
template <int R, class D>
HWY_INLINE void ConvPoolChannels(D d, const float* HWY_RESTRICT pad, int C, int S,
                                 const float* HWY_RESTRICT w, const float* HWY_RESTRICT bias,
                                 int co0, float* HWY_RESTRICT out) {
  using V = hn::Vec<D>;
  const int N = static_cast<int>(hn::Lanes(d));
  const int P = S + 2;
  const int half = S / 2;
  const V zero = hn::Zero(d);
  for (int py = 0; py < half; ++py) {
    const int oy = 2 * py;  // output rows oy, oy + 1 read padded rows oy .. oy + 3
    for (int x0 = 0; x0 < S; x0 += 2 * N) {
      V acc[2][2][R];
      for (int r = 0; r < 2; ++r)
        for (int v = 0; v < 2; ++v)
          for (int c = 0; c < R; ++c) acc[r][v][c] = zero;
      for (int ci = 0; ci < C; ++ci) {
        const float* plane = pad + static_cast<std::int64_t>(ci) * P * P;
        const float* wc = w + (static_cast<std::int64_t>(co0) * C + ci) * 9;
        for (int iy = 0; iy < 4; ++iy) {
          const float* row = plane + static_cast<std::int64_t>(oy + iy) * P + x0;
          for (int dx = 0; dx < 3; ++dx) {
            const V a = hn::LoadU(d, row + dx);
            const V b = hn::LoadU(d, row + dx + N);
            if (iy < 3) {  // output row oy, dy = iy
              for (int c = 0; c < R; ++c) {
                const V wv = hn::Set(d, wc[static_cast<std::int64_t>(c) * C * 9 + iy * 3 + dx]);
                acc[0][0][c] = hn::MulAdd(wv, a, acc[0][0][c]);
                acc[0][1][c] = hn::MulAdd(wv, b, acc[0][1][c]);
              }
            }
            if (iy > 0) {  // output row oy + 1, dy = iy - 1
              for (int c = 0; c < R; ++c) {
                const V wv =
                    hn::Set(d, wc[static_cast<std::int64_t>(c) * C * 9 + (iy - 1) * 3 + dx]);
                acc[1][0][c] = hn::MulAdd(wv, a, acc[1][0][c]);
                acc[1][1][c] = hn::MulAdd(wv, b, acc[1][1][c]);
              }
            }
          }
        }
      }
      for (int c = 0; c < R; ++c) {
        const V bv = hn::Set(d, bias[co0 + c]);
        V m[2];
        for (int v = 0; v < 2; ++v) {
          V r0 = hn::Add(acc[0][v][c], bv), r1 = hn::Add(acc[1][v][c], bv);
          r0 = hn::IfThenElse(hn::Lt(r0, zero), zero, r0);  // ReLU, NaN stays NaN
          r1 = hn::IfThenElse(hn::Lt(r1, zero), zero, r1);
          m[v] = MaxNaN(d, r0, r1);
        }
        // Columns x0 .. x0 + 2N - 1 -> pooled columns x0/2 .. x0/2 + N - 1.
        const V ev = hn::ConcatEven(d, m[1], m[0]), od = hn::ConcatOdd(d, m[1], m[0]);
        float* o = out + (static_cast<std::int64_t>(co0 + c) * half + py) * half + x0 / 2;
        hn::StoreU(MaxNaN(d, ev, od), d, o);
      }
    }
  }
}

template <class D>
HWY_INLINE void ConvPoolWith(D d, const float* pad, int C, int S, const float* w,
                             const float* bias, int C_out, float* out) {
  int co = 0;
  for (; co + 4 <= C_out; co += 4) ConvPoolChannels<4>(d, pad, C, S, w, bias, co, out);
  for (; co < C_out; ++co) ConvPoolChannels<1>(d, pad, C, S, w, bias, co, out);
}
#endif

// Returns false (nothing written) when S is not a multiple of 8 or is below 8.
bool ConvReluMaxPool2(const float* HWY_RESTRICT pad, int C, int S, const float* HWY_RESTRICT w,
                      const float* HWY_RESTRICT bias, int C_out, float* HWY_RESTRICT out) {
#if HWY_TARGET == HWY_SCALAR
  (void)pad, (void)C, (void)S, (void)w, (void)bias, (void)C_out, (void)out;
  return false;  // no lane shuffles: the caller's scalar path
#else
  const hn::ScalableTag<float> full;
  const int N = static_cast<int>(hn::Lanes(full));
  if (N >= 4 && S % (2 * N) == 0) {
    ConvPoolWith(full, pad, C, S, w, bias, C_out, out);
    return true;
  }
  const hn::CappedTag<float, 8> d8;
  if (hn::Lanes(d8) == 8 && S % 16 == 0) {
    ConvPoolWith(d8, pad, C, S, w, bias, C_out, out);
    return true;
  }
  const hn::CappedTag<float, 4> d4;
  if (hn::Lanes(d4) == 4 && S % 8 == 0) {
    ConvPoolWith(d4, pad, C, S, w, bias, C_out, out);
    return true;
  }
  return false;
#endif
}

}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
#include "backends/cpu/network_cpu.hpp"

namespace pilekit {
namespace cpu {

HWY_EXPORT(ConvReluMaxPool2);

bool conv3x3_relu_maxpool2(const float* in, int C, int S, const float* weight, const float* bias,
                           int C_out, float* out) {
  if (S < 8 || S % 8 != 0) return false;
  const int P = S + 2;
  // Zero border plus one vector of slack past the last row (LoadU of the last columns).
  std::vector<float> pad(static_cast<std::size_t>(C) * P * P + 64, 0.0f);
  for (int c = 0; c < C; ++c)
    for (int y = 0; y < S; ++y)
      std::copy(in + (static_cast<std::int64_t>(c) * S + y) * S,
                in + (static_cast<std::int64_t>(c) * S + y + 1) * S,
                pad.data() + (static_cast<std::int64_t>(c) * P + y + 1) * P + 1);
  if (HWY_DYNAMIC_DISPATCH(ConvReluMaxPool2)(pad.data(), C, S, weight, bias, C_out, out))
    return true;
  // A target without lane shuffles (scalar): the kernels/network.hpp formulas per element.
  const kernels::Conv2dShape cs{C, S, S, C_out, 3, 3, 1, 1, S, S};
  std::vector<float> conv(static_cast<std::size_t>(C_out) * S * S);
  for (int co = 0; co < C_out; ++co)
    for (int y = 0; y < S; ++y)
      for (int x = 0; x < S; ++x)
        conv[(static_cast<std::size_t>(co) * S + y) * S + x] =
            kernels::relu(kernels::conv2d_at(in, weight, bias, cs, co, y, x));
  const int h = S / 2;
  const kernels::Conv2dShape ps{C_out, S, S, 0, 2, 2, 2, 0, h, h};
  for (int co = 0; co < C_out; ++co)
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < h; ++x)
        out[(static_cast<std::size_t>(co) * h + y) * h + x] =
            kernels::max_pool_at(conv.data(), ps, co, y, x);
  return true;
}

}  // namespace cpu
}  // namespace pilekit
#endif  // HWY_ONCE
