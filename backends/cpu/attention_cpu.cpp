// Vectorised pieces of the Q-network's transformer on the CPU (Highway, runtime dispatch): the
// attention core of short unmasked sequences (lanes = keys, vector exp) and LayerNorm rows. The
// scalar kernels/network.hpp functions remain the reference and the fallback (long sequences,
// key-padding masks). Each output is computed by one thread in a fixed order, so results do not
// depend on the thread count.

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/attention_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
#include <hwy/contrib/math/math-inl.h>
// clang-format on

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "kernels/network.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

// B sequences of L tokens; qkv (B*L) x 3E, out (B*L) x E. Lanes = keys (at most 8 here).
void AttentionShort(const float* HWY_RESTRICT qkv, std::int64_t B, int L, int E, int heads,
                    float* HWY_RESTRICT out) {
  const hn::CappedTag<float, 8> dk;
  const int NK = static_cast<int>(hn::Lanes(dk));
  const int d = E / heads;
  const float scale = 1.0f / std::sqrt(static_cast<float>(d));
  const std::int64_t row = 3 * static_cast<std::int64_t>(E);
  if (L > NK || E > 128) {  // not for this kernel: the scalar reference per row
    for (std::int64_t t = 0; t < B * L; ++t) {
      const float* base = qkv + (t / L) * L * row;
      for (int h = 0; h < heads; ++h)
        kernels::attention_row(qkv + t * row + h * d, base + E + h * d, base + 2 * E + h * d, row,
                               d, L, nullptr, scale, out + t * E + h * d);
    }
    return;
  }
  HWY_ALIGN float kt[128 * 8];  // K transposed: kt[c * NK + j] = k_j[c]
  HWY_ALIGN float e[8];
  const auto valid = hn::FirstN(dk, static_cast<size_t>(L));
  const auto vscale = hn::Set(dk, scale);
  const auto ninf = hn::Set(dk, -std::numeric_limits<float>::infinity());
  for (std::int64_t b = 0; b < B; ++b) {
    const float* base = qkv + b * L * row;
    for (int c = 0; c < E; ++c)
      for (int j = 0; j < NK; ++j) kt[c * NK + j] = j < L ? base[j * row + E + c] : 0.0f;
    for (int i = 0; i < L; ++i) {
      const float* q = base + i * row;
      float* o = out + (b * L + i) * E;
      for (int h = 0; h < heads; ++h) {
        auto s = hn::Zero(dk);
        for (int c = 0; c < d; ++c)
          s = hn::MulAdd(hn::Set(dk, q[h * d + c]), hn::Load(dk, kt + (h * d + c) * NK), s);
        s = hn::IfThenElse(valid, hn::Mul(s, vscale), ninf);
        if (!hn::AllFalse(dk, hn::Ne(s, s))) {  // NaN score: NaN out, as in PyTorch
          for (int c = 0; c < d; ++c) o[h * d + c] = std::numeric_limits<float>::quiet_NaN();
          continue;
        }
        const float m = hn::GetLane(hn::MaxOfLanes(dk, s));
        const auto ev = hn::IfThenElseZero(valid, hn::Exp(dk, hn::Sub(s, hn::Set(dk, m))));
        const float inv = 1.0f / hn::GetLane(hn::SumOfLanes(dk, ev));
        hn::Store(ev, dk, e);
        const float* v = base + 2 * E + h * d;
        int c = 0;
        for (; c + NK <= d; c += NK) {
          auto acc = hn::Zero(dk);
          for (int j = 0; j < L; ++j)
            acc = hn::MulAdd(hn::Set(dk, e[j]), hn::LoadU(dk, v + j * row + c), acc);
          hn::StoreU(hn::Mul(acc, hn::Set(dk, inv)), dk, o + h * d + c);
        }
        for (; c < d; ++c) {
          float acc = 0.0f;
          for (int j = 0; j < L; ++j) acc += e[j] * v[j * row + c];
          o[h * d + c] = acc * inv;
        }
      }
    }
  }
}

// Lanes = sequences: a block of Lanes(d) sequences of L <= 8 tokens (E <= 32) is transposed so
// that each vector holds one feature of one token across the block; scores, softmax (over
// vectors, no horizontal reductions) and the weighted sum of values then run on full vectors.
// Returns false (nothing written) when the shapes do not fit.
bool AttentionSeqLanes(const float* HWY_RESTRICT qkv, std::int64_t B, int L, int E, int heads,
                       float* HWY_RESTRICT out) {
  const hn::ScalableTag<float> d;
  const hn::RebindToSigned<decltype(d)> di;
  const int NL = static_cast<int>(hn::Lanes(d));
  if (L > 8 || E > 32 || NL > 16 || NL < 4) return false;
  const int hd = E / heads;
  const float scale = 1.0f / std::sqrt(static_cast<float>(hd));
  const int row = 3 * E;
  HWY_ALIGN float t[8 * 96 * 16];  // t[(token * 3E + feature) * NL + lane]
  HWY_ALIGN float o[8 * 32 * 16];  // o[(token * E + feature) * NL + lane]
  HWY_ALIGN float e[8 * 16];
  const auto vscale = hn::Set(d, scale);
  const auto nan = hn::Set(d, std::numeric_limits<float>::quiet_NaN());
  for (std::int64_t b0 = 0; b0 < B; b0 += NL) {
    const int nb = static_cast<int>(std::min<std::int64_t>(NL, B - b0));
    // Lanes past the last sequence repeat it (computed, never stored).
    const auto lane = hn::Min(hn::Iota(di, 0), hn::Set(di, nb - 1));
    const auto idx = hn::Mul(lane, hn::Set(di, L * row));
    const float* base = qkv + b0 * L * row;
    for (int f = 0; f < L * row; ++f) hn::Store(hn::GatherIndex(d, base + f, idx), d, t + f * NL);
    for (int i = 0; i < L; ++i)
      for (int h = 0; h < heads; ++h) {
        const float* q = t + (i * row + h * hd) * NL;
        auto m = hn::Set(d, -std::numeric_limits<float>::infinity());
        auto bad = hn::Lt(m, m);  // all false
        for (int j = 0; j < L; ++j) {
          const float* k = t + (j * row + E + h * hd) * NL;
          auto sj = hn::Zero(d);
          for (int c = 0; c < hd; ++c)
            sj = hn::MulAdd(hn::Load(d, q + c * NL), hn::Load(d, k + c * NL), sj);
          sj = hn::Mul(sj, vscale);
          bad = hn::Or(bad, hn::Ne(sj, sj));
          m = hn::Max(m, sj);
          hn::Store(sj, d, e + j * NL);
        }
        auto denom = hn::Zero(d);
        for (int j = 0; j < L; ++j) {
          const auto ej = hn::Exp(d, hn::Sub(hn::Load(d, e + j * NL), m));
          denom = hn::Add(denom, ej);
          hn::Store(ej, d, e + j * NL);
        }
        const auto inv = hn::Div(hn::Set(d, 1.0f), denom);
        for (int c = 0; c < hd; ++c) {
          auto acc = hn::Zero(d);
          for (int j = 0; j < L; ++j)
            acc = hn::MulAdd(hn::Load(d, e + j * NL),
                             hn::Load(d, t + (j * row + 2 * E + h * hd + c) * NL), acc);
          hn::Store(hn::IfThenElse(bad, nan, hn::Mul(acc, inv)), d, o + (i * E + h * hd + c) * NL);
        }
      }
    for (int l = 0; l < nb; ++l) {
      float* y = out + (b0 + l) * L * E;
      for (int f = 0; f < L * E; ++f) y[f] = o[f * NL + l];
    }
  }
  return true;
}

// LayerNorm of `rows` rows of `width` floats in place (biased variance, PyTorch).
void LayerNormRows(float* HWY_RESTRICT x, std::int64_t rows, int width,
                   const float* HWY_RESTRICT gamma, const float* HWY_RESTRICT beta, float eps) {
  const hn::ScalableTag<float> d;
  const int N = static_cast<int>(hn::Lanes(d));
  const int full = width / N * N;
  if (full == 0) {
    for (std::int64_t r = 0; r < rows; ++r)
      kernels::layer_norm_row(x + r * width, width, gamma, beta, eps);
    return;
  }
  for (std::int64_t r = 0; r < rows; ++r) {
    float* y = x + r * width;
    auto acc = hn::Zero(d);
    for (int j = 0; j < full; j += N) acc = hn::Add(acc, hn::LoadU(d, y + j));
    float sum = hn::GetLane(hn::SumOfLanes(d, acc));
    for (int j = full; j < width; ++j) sum += y[j];
    const float mean = sum / static_cast<float>(width);
    const auto vm = hn::Set(d, mean);
    auto acc2 = hn::Zero(d);
    for (int j = 0; j < full; j += N) {
      const auto t = hn::Sub(hn::LoadU(d, y + j), vm);
      acc2 = hn::MulAdd(t, t, acc2);
    }
    float var = hn::GetLane(hn::SumOfLanes(d, acc2));
    for (int j = full; j < width; ++j) var += (y[j] - mean) * (y[j] - mean);
    var /= static_cast<float>(width);
    const float inv = 1.0f / std::sqrt(var + eps);
    const auto vi = hn::Set(d, inv);
    for (int j = 0; j < full; j += N) {
      const auto t = hn::Mul(hn::Sub(hn::LoadU(d, y + j), vm), vi);
      hn::StoreU(hn::MulAdd(t, hn::LoadU(d, gamma + j), hn::LoadU(d, beta + j)), d, y + j);
    }
    for (int j = full; j < width; ++j) y[j] = (y[j] - mean) * inv * gamma[j] + beta[j];
  }
}

}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
#include "backends/cpu/network_cpu.hpp"

namespace pilekit {
namespace cpu {

HWY_EXPORT(AttentionShort);
HWY_EXPORT(LayerNormRows);

HWY_EXPORT(AttentionSeqLanes);

void attention_serial(const float* qkv, std::int64_t B, int L, int E, int heads, float* out) {
  if (!HWY_DYNAMIC_DISPATCH(AttentionSeqLanes)(qkv, B, L, E, heads, out))
    HWY_DYNAMIC_DISPATCH(AttentionShort)(qkv, B, L, E, heads, out);
}

void layer_norm_rows_serial(float* x, std::int64_t rows, int width, const float* gamma,
                            const float* beta, float eps) {
  HWY_DYNAMIC_DISPATCH(LayerNormRows)(x, rows, width, gamma, beta, eps);
}

}  // namespace cpu
}  // namespace pilekit
#endif  // HWY_ONCE
