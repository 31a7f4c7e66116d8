// The Q-network's per-action work on the CPU with lanes = actions (Highway, runtime dispatch).
// A block of Lanes() actions is kept feature-major: every vector holds one feature of one token
// for all actions of the block (x[(token * width + feature) * NL + lane]). In that layout
//  - the dense products broadcast a weight and multiply a vector of actions (no transposes,
//    register blocks of 2 tokens x 8 outputs),
//  - attention over the n <= 8 tokens of each action, softmax included, is vertical arithmetic,
//  - LayerNorm over the 32 features of a token is vertical arithmetic (no horizontal sums),
// and the block stays in L1/L2 through all layers, the object mean and the Q head. Only the
// action values come in (6 per action, gathered) and 2 Q values per action go out.
// Each action's arithmetic is independent of the others and of the block boundaries, so the
// result does not depend on the thread count or on how the actions are split. Every product
// sums over its inputs in order (FMA), then adds the bias, as gemm_cpu.cpp does.

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/qnet_lanes_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
#include <hwy/contrib/math/math-inl.h>
// clang-format on

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "backends/cpu/network_cpu.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

// The shared lane-generic LayerNorm steps, compiled for this target.
#include "backends/cpu/hwy_lanes.inc"
#include "kernels/network_lanes.inc"

constexpr int kMaxTok = 8, kMaxE = 32, kMaxF = 64, kMaxLanes = 16;

// y[t][j] (+)= sum_k x[t][k] wt[k][j] (+ bias[j]) (then ReLU) for tokens t < T, outputs j < N
// (N a multiple of 8), inputs k < K; x, y feature-major blocks (x row width K, y row width N).
template <class D>
HWY_INLINE void LanesGemm(D d, int T, int N, int K, const float* HWY_RESTRICT x,
                          const float* HWY_RESTRICT wt, const float* HWY_RESTRICT bias,
                          float* HWY_RESTRICT y, bool relu, bool accumulate) {
  using V = hn::Vec<D>;
  const size_t NL = hn::Lanes(d);
  const V zero = hn::Zero(d);
  auto finish = [&](V acc, float* out, int j) {
    if (accumulate) acc = hn::Add(hn::Load(d, out), acc);
    if (bias) acc = hn::Add(acc, hn::Set(d, bias[j]));
    if (relu) acc = hn::IfThenElse(hn::Lt(acc, zero), zero, acc);  // NaN stays NaN
    hn::Store(acc, d, out);
  };
  int t = 0;
  for (; t + 2 <= T; t += 2) {
    const float* x0 = x + static_cast<size_t>(t) * K * NL;
    const float* x1 = x0 + static_cast<size_t>(K) * NL;
    for (int j0 = 0; j0 < N; j0 += 8) {
      V a0[8], a1[8];
      for (int j = 0; j < 8; ++j) a0[j] = a1[j] = zero;
      for (int k = 0; k < K; ++k) {
        const V v0 = hn::Load(d, x0 + k * NL), v1 = hn::Load(d, x1 + k * NL);
        const float* w = wt + static_cast<size_t>(k) * N + j0;
        for (int j = 0; j < 8; ++j) {
          const V wv = hn::Set(d, w[j]);
          a0[j] = hn::MulAdd(wv, v0, a0[j]);
          a1[j] = hn::MulAdd(wv, v1, a1[j]);
        }
      }
      for (int j = 0; j < 8; ++j) {
        finish(a0[j], y + (static_cast<size_t>(t) * N + j0 + j) * NL, j0 + j);
        finish(a1[j], y + (static_cast<size_t>(t + 1) * N + j0 + j) * NL, j0 + j);
      }
    }
  }
  for (; t < T; ++t) {
    const float* x0 = x + static_cast<size_t>(t) * K * NL;
    for (int j0 = 0; j0 < N; j0 += 8) {
      V a0[8];
      for (int j = 0; j < 8; ++j) a0[j] = zero;
      for (int k = 0; k < K; ++k) {
        const V v0 = hn::Load(d, x0 + k * NL);
        const float* w = wt + static_cast<size_t>(k) * N + j0;
        for (int j = 0; j < 8; ++j) a0[j] = hn::MulAdd(hn::Set(d, w[j]), v0, a0[j]);
      }
      for (int j = 0; j < 8; ++j)
        finish(a0[j], y + (static_cast<size_t>(t) * N + j0 + j) * NL, j0 + j);
    }
  }
}

// LayerNorm of each of T tokens over E features (biased variance, PyTorch), in place: the steps
// of kernels::layer_norm_row (kernels/network_lanes.inc), one action per lane.
template <class D>
HWY_INLINE void LanesLayerNorm(D d, int T, int E, float* HWY_RESTRICT x,
                               const float* HWY_RESTRICT g, const float* HWY_RESTRICT b,
                               float eps) {
  using V = hn::Vec<D>;
  const size_t NL = hn::Lanes(d);
  const V ve = hn::Set(d, static_cast<float>(E));
  const V veps = hn::Set(d, eps);
  const V one = hn::Set(d, 1.0f);
  for (int t = 0; t < T; ++t) {
    float* r = x + static_cast<size_t>(t) * E * NL;
    V s = hn::Zero(d);
    for (int f = 0; f < E; ++f) s = hn::Add(s, hn::Load(d, r + f * NL));
    const V mean = ln_mean(s, ve);
    V s2 = hn::Zero(d);
    for (int f = 0; f < E; ++f) s2 = ln_add_sq_dev(s2, hn::Load(d, r + f * NL), mean);
    const V inv = ln_inv_std(s2, ve, veps, one);
    for (int f = 0; f < E; ++f)
      hn::Store(ln_apply(hn::Load(d, r + f * NL), mean, inv, hn::Set(d, g[f]), hn::Set(d, b[f])),
                d, r + f * NL);
  }
}

// Self-attention core of L tokens, no mask: qkv (L x 3E block), out (L x E block).
// LT, HT > 0: L and the head width known at compile time (the score and weight vectors stay in
// registers); 0: taken from the arguments.
template <int LT, int HT, class D>
HWY_INLINE void LanesAttentionT(D d, int L_, int E, int heads, const float* HWY_RESTRICT qkv,
                                float* HWY_RESTRICT out) {
  using V = hn::Vec<D>;
  const size_t NL = hn::Lanes(d);
  const int L = LT > 0 ? LT : L_;
  const int hd = HT > 0 ? HT : E / heads;
  const int row = 3 * E;
  const V vscale = hn::Set(d, 1.0f / std::sqrt(static_cast<float>(hd)));
  const V nan = hn::Set(d, std::numeric_limits<float>::quiet_NaN());
  V e[kMaxTok];
  for (int i = 0; i < L; ++i)
    for (int h = 0; h < heads; ++h) {
      const float* q = qkv + static_cast<size_t>(i * row + h * hd) * NL;
      // Scores s_j = q . k_j / sqrt(hd): c outer (q_c loaded once), the L sums in registers;
      // each sum still runs over c in order.
      for (int j = 0; j < L; ++j) e[j] = hn::Zero(d);
      for (int c = 0; c < hd; ++c) {
        const V qc = hn::Load(d, q + c * NL);
        for (int j = 0; j < L; ++j)
          e[j] = hn::MulAdd(qc, hn::Load(d, qkv + static_cast<size_t>(j * row + E + h * hd + c) * NL),
                            e[j]);
      }
      V m = hn::Set(d, -std::numeric_limits<float>::infinity());
      auto bad = hn::Lt(m, m);  // all false
      for (int j = 0; j < L; ++j) {
        e[j] = hn::Mul(e[j], vscale);
        bad = hn::Or(bad, hn::Ne(e[j], e[j]));
        m = hn::Max(m, e[j]);
      }
      V denom = hn::Zero(d);
      for (int j = 0; j < L; ++j) {
        e[j] = hn::Exp(d, hn::Sub(e[j], m));
        denom = hn::Add(denom, e[j]);
      }
      const V inv = hn::Div(hn::Set(d, 1.0f), denom);
      for (int c = 0; c < hd; ++c) {
        V acc = hn::Zero(d);
        for (int j = 0; j < L; ++j)
          acc = hn::MulAdd(e[j], hn::Load(d, qkv + static_cast<size_t>(j * row + 2 * E + h * hd + c) * NL),
                           acc);
        hn::Store(hn::IfThenElse(bad, nan, hn::Mul(acc, inv)), d,
                  out + static_cast<size_t>(i * E + h * hd + c) * NL);
      }
    }
}

template <class D>
HWY_INLINE void LanesAttention(D d, int L, int E, int heads, const float* HWY_RESTRICT qkv,
                               float* HWY_RESTRICT out) {
  if (E / heads == 8) {
    switch (L) {
      case 1: return LanesAttentionT<1, 8>(d, L, E, heads, qkv, out);
      case 2: return LanesAttentionT<2, 8>(d, L, E, heads, qkv, out);
      case 3: return LanesAttentionT<3, 8>(d, L, E, heads, qkv, out);
      case 4: return LanesAttentionT<4, 8>(d, L, E, heads, qkv, out);
      case 5: return LanesAttentionT<5, 8>(d, L, E, heads, qkv, out);
      case 6: return LanesAttentionT<6, 8>(d, L, E, heads, qkv, out);
      case 7: return LanesAttentionT<7, 8>(d, L, E, heads, qkv, out);
      case 8: return LanesAttentionT<8, 8>(d, L, E, heads, qkv, out);
      default: break;
    }
  }
  LanesAttentionT<0, 0>(d, L, E, heads, qkv, out);
}

bool QNetLanes(const QLanesModel& m, const float* HWY_RESTRICT actions, std::int64_t a0,
               std::int64_t a1, float* HWY_RESTRICT q) {
  const hn::ScalableTag<float> d;
  using V = hn::Vec<decltype(d)>;
  const hn::RebindToSigned<decltype(d)> di;
  const int NL = static_cast<int>(hn::Lanes(d));
  const int n = m.tokens, E = m.E, F = m.F;
  if (NL < 4 || NL > kMaxLanes || n < 1 || n > kMaxTok || E > kMaxE || F > kMaxF || E % 8 != 0 ||
      F % 8 != 0 || m.heads < 1 || E % m.heads != 0)
    return false;
  HWY_ALIGN float x[kMaxTok * kMaxE * kMaxLanes];
  HWY_ALIGN float big[kMaxTok * 3 * kMaxE * kMaxLanes];  // qkv, then the feed-forward hidden
  HWY_ALIGN float att[kMaxTok * kMaxE * kMaxLanes];
  HWY_ALIGN float tmp[kMaxE * kMaxLanes];
  HWY_ALIGN float qo[2 * kMaxLanes];
  const V zero = hn::Zero(d);
  for (std::int64_t b0 = a0; b0 < a1; b0 += NL) {
    const int nb = static_cast<int>(std::min<std::int64_t>(NL, a1 - b0));
    // Lanes past the last action repeat it (computed, never stored).
    const auto idx = hn::Mul(hn::Min(hn::Iota(di, 0), hn::Set(di, nb - 1)), hn::Set(di, 6));
    V av[6];
    for (int k = 0; k < 6; ++k) av[k] = hn::GatherIndex(d, actions + b0 * 6 + k, idx);
    // act = W_act a (+ b_act) (then ReLU): E vectors in tmp.
    for (int c = 0; c < E; ++c) {
      V acc = zero;
      for (int k = 0; k < 6; ++k) acc = hn::MulAdd(hn::Set(d, m.act_w[c * 6 + k]), av[k], acc);
      if (m.act_b) acc = hn::Add(acc, hn::Set(d, m.act_b[c]));
      if (m.act_relu) acc = hn::IfThenElse(hn::Lt(acc, zero), zero, acc);
      hn::Store(acc, d, tmp + c * NL);
    }
    // tokens: relu(obj_term_i + act) (per-object models) or act; then the fuse product.
    float* tok = m.fuse_t ? att : x;
    for (int i = 0; i < n; ++i)
      for (int c = 0; c < E; ++c) {
        V v = hn::Load(d, tmp + c * NL);
        if (m.obj_term) {
          v = hn::Add(hn::Set(d, m.obj_term[i * E + c]), v);
          v = hn::IfThenElse(hn::Lt(v, zero), zero, v);
        }
        hn::Store(v, d, tok + static_cast<size_t>(i * E + c) * NL);
      }
    if (m.fuse_t) LanesGemm(d, n, E, E, att, m.fuse_t, m.raw_term, x, true, false);
    for (int l = 0; l < m.num_layers; ++l) {
      const QLanesLayer& w = m.layers[l];
      LanesGemm(d, n, 3 * E, E, x, w.in_t, w.in_b, big, false, false);
      LanesAttention(d, n, E, m.heads, big, att);
      LanesGemm(d, n, E, E, att, w.out_t, w.out_b, x, false, true);
      LanesLayerNorm(d, n, E, x, w.n1_g, w.n1_b, w.eps);
      LanesGemm(d, n, F, E, x, w.l1_t, w.l1_b, big, true, false);
      LanesGemm(d, n, E, F, big, w.l2_t, w.l2_b, x, false, true);
      LanesLayerNorm(d, n, E, x, w.n2_g, w.n2_b, w.eps);
    }
    // Mean over the tokens, then Q = W_q mean + b_q.
    const V vn = hn::Set(d, static_cast<float>(n));
    for (int c = 0; c < E; ++c) {
      V acc = zero;
      for (int i = 0; i < n; ++i) acc = hn::Add(acc, hn::Load(d, x + static_cast<size_t>(i * E + c) * NL));
      hn::Store(hn::Div(acc, vn), d, tmp + c * NL);
    }
    for (int o = 0; o < 2; ++o) {
      V acc = zero;
      for (int c = 0; c < E; ++c) acc = hn::MulAdd(hn::Set(d, m.q_w[o * E + c]), hn::Load(d, tmp + c * NL), acc);
      hn::Store(hn::Add(acc, hn::Set(d, m.q_b[o])), d, qo + o * NL);
    }
    for (int l = 0; l < nb; ++l) {
      q[(b0 + l) * 2] = qo[l];
      q[(b0 + l) * 2 + 1] = qo[NL + l];
    }
  }
  return true;
}

}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
namespace pilekit {
namespace cpu {

HWY_EXPORT(QNetLanes);

bool qnet_lanes(const QLanesModel& m, const float* actions, std::int64_t a0, std::int64_t a1,
                float* q) {
  if (a1 <= a0) return true;
  return HWY_DYNAMIC_DISPATCH(QNetLanes)(m, actions, a0, a1, q);
}

}  // namespace cpu
}  // namespace pilekit
#endif  // HWY_ONCE
