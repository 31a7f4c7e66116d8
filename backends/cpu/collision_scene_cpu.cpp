// Packing of a collision scene's inputs with Highway vectors (runtime dispatch): the value scans
// of the fused grids, and the points and weights of objects whose arrays are contiguous (the
// common case; api/src/pose_refinement.cpp keeps scalar loops for strided views). Every result
// has the same bits as the scalar loops: the sums keep their 16 partial sums in the same order,
// maxima are exact, and the weights are kernels::sdf_weights' lane functions of
// kernels/collision_lanes.inc (no FMA contraction in this library).

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/collision_scene_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <algorithm>
#include <cstdint>
#include <cstring>

#include "backends/cpu/collision_loss_cpu.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

// The shared lane-generic math, compiled for this target (see the .inc files' headers).
#include "backends/cpu/hwy_lanes.inc"
#include "kernels/collision_lanes.inc"

constexpr int kSumPartials = 16;

bool IsNonFinite(float v) {
  std::uint32_t u;
  std::memcpy(&u, &v, sizeof(u));
  return (u & 0x7f800000u) == 0x7f800000u;
}

std::int64_t FirstNonFinite(const float* HWY_RESTRICT p, std::int64_t n) {
  std::int64_t i = 0;
#if HWY_TARGET != HWY_SCALAR
  const hn::ScalableTag<float> d;
  const hn::RebindToUnsigned<decltype(d)> du;
  const std::int64_t L = static_cast<std::int64_t>(hn::Lanes(d));
  const auto expo = hn::Set(du, 0x7f800000u);
  // 4 vectors per step, one branch
  for (; i + 4 * L <= n; i += 4 * L) {
    auto bad = hn::Zero(du);
    for (int k = 0; k < 4; ++k)
      bad = hn::Or(
          bad, hn::VecFromMask(
                   du, hn::Eq(hn::And(hn::BitCast(du, hn::LoadU(d, p + i + k * L)), expo), expo)));
    if (!hn::AllFalse(du, hn::Ne(bad, hn::Zero(du)))) break;  // the scalar loop finds it
  }
#endif
  for (; i < n; ++i)
    if (IsNonFinite(p[i])) return i;
  return -1;
}

// The first of n floats outside [0, 1] (NaN included), or -1.
std::int64_t FirstOutsideUnit(const float* HWY_RESTRICT p, std::int64_t n) {
  std::int64_t i = 0;
#if HWY_TARGET != HWY_SCALAR
  const hn::ScalableTag<float> d;
  const std::int64_t L = static_cast<std::int64_t>(hn::Lanes(d));
  const auto zero = hn::Zero(d), one = hn::Set(d, 1.0f);
  // 4 vectors per step, one branch
  for (; i + 4 * L <= n; i += 4 * L) {
    auto in = hn::Ge(hn::LoadU(d, p + i), zero);
    for (int k = 0; k < 4; ++k) {
      const auto v = hn::LoadU(d, p + i + k * L);
      in = hn::And(in, hn::And(hn::Ge(v, zero), hn::Le(v, one)));
    }
    if (!hn::AllTrue(d, in)) break;  // the scalar loop finds it
  }
#endif
  for (; i < n; ++i)
    if (!(p[i] >= 0.0f && p[i] <= 1.0f)) return i;
  return -1;
}

// SumIn16, and whether every value lies in [0, 1] (one pass: the fused self grids).
double SumIn16Unit(const float* HWY_RESTRICT p, std::int64_t n, bool* in_unit) {
  double part[kSumPartials] = {};
  bool ok = true;
  std::int64_t i = 0;
#if HWY_TARGET != HWY_SCALAR
  const hn::ScalableTag<double> dd;
  const hn::Rebind<float, decltype(dd)> df;
  constexpr int kMaxL = static_cast<int>(hn::MaxLanes(dd));
  static_assert(kSumPartials % kMaxL == 0, "the partial sums are whole vectors");
  const int L = static_cast<int>(hn::Lanes(dd));
  const int groups = kSumPartials / L;
  const auto zero = hn::Zero(df), one = hn::Set(df, 1.0f);
  auto in = hn::Ge(one, zero);  // all true
  hn::Vec<decltype(dd)> acc[kSumPartials];
  for (int j = 0; j < groups; ++j) acc[j] = hn::Zero(dd);
  for (; i + kSumPartials <= n; i += kSumPartials)
    for (int j = 0; j < groups; ++j) {
      const auto v = hn::LoadU(df, p + i + j * L);
      in = hn::And(in, hn::And(hn::Ge(v, zero), hn::Le(v, one)));
      acc[j] = hn::Add(acc[j], hn::PromoteTo(dd, v));
    }
  for (int j = 0; j < groups; ++j) hn::StoreU(acc[j], dd, part + j * L);
  ok = hn::AllTrue(df, in);
#else
  for (; i + kSumPartials <= n; i += kSumPartials)
    for (int j = 0; j < kSumPartials; ++j) {
      part[j] += p[i + j];
      ok = ok && p[i + j] >= 0.0f && p[i + j] <= 1.0f;
    }
#endif
  for (; i < n; ++i) {
    part[0] += p[i];
    ok = ok && p[i] >= 0.0f && p[i] <= 1.0f;
  }
  *in_unit = ok;
  double s = 0;
  for (const double x : part) s += x;
  return s;
}

double SumIn16(const float* HWY_RESTRICT p, std::int64_t n) {
  bool in_unit;  // (the range test costs a compare per vector; one loop for both)
  return SumIn16Unit(p, n, &in_unit);
}

float MaxClampedSdf(const float* HWY_RESTRICT sdf, std::int64_t n, float offset) {
  float m = 0.0f;
  std::int64_t i = 0;
#if HWY_TARGET != HWY_SCALAR
  const hn::ScalableTag<float> d;
  const std::int64_t L = static_cast<std::int64_t>(hn::Lanes(d));
  const auto off = hn::Set(d, offset);
  auto vm = hn::Zero(d);
  for (; i + L <= n; i += L) vm = hn::Max(vm, hn::Add(hn::LoadU(d, sdf + i), off));
  m = hn::GetLane(hn::MaxOfLanes(d, vm));
#endif
  for (; i < n; ++i) m = std::max(m, std::max(sdf[i] + offset, 0.0f));
  return m;
}

void SdfWeights(const float* HWY_RESTRICT sdf, std::int64_t n, float offset, float max_in,
                float* HWY_RESTRICT w_in, float* HWY_RESTRICT w_surf, double* HWY_RESTRICT w_pair) {
  std::int64_t i = 0;
#if HWY_TARGET != HWY_SCALAR
  const hn::ScalableTag<float> d;
  const std::int64_t L = static_cast<std::int64_t>(hn::Lanes(d));
  const auto off = hn::Set(d, offset), vmax = hn::Set(d, max_in), one = hn::Set(d, 1.0f);
  const auto zero = hn::Zero(d);
  float* pair = reinterpret_cast<float*>(w_pair);  // (w_in, w_surf) float pairs
  for (; i + L <= n; i += L) {
    const auto v = hn::Add(hn::LoadU(d, sdf + i), off);
    const auto win = sdf_inside_weight(v, vmax, zero);  // kernels::sdf_weights' lanes
    const auto wsurf = sdf_surface_weight(v, win, zero, one);
    hn::StoreU(win, d, w_in + i);
    hn::StoreU(wsurf, d, w_surf + i);
    hn::StoreInterleaved2(win, wsurf, d, pair + 2 * i);
  }
#endif
  for (; i < n; ++i) {
    kernels::sdf_weights(sdf[i], offset, max_in, &w_in[i], &w_surf[i]);
    const float pr[2] = {w_in[i], w_surf[i]};
    std::memcpy(&w_pair[i], pr, sizeof(double));
  }
}

double PackPoints(const float* HWY_RESTRICT xyz, std::int64_t n, float* HWY_RESTRICT px,
                  float* HWY_RESTRICT py, float* HWY_RESTRICT pz, float* HWY_RESTRICT hom) {
  double r2 = 0;
  std::int64_t i = 0;
#if HWY_TARGET != HWY_SCALAR
  const hn::ScalableTag<float> d;
  const hn::Half<decltype(d)> dh;
  const hn::Repartition<double, decltype(d)> dd;
  const std::int64_t L = static_cast<std::int64_t>(hn::Lanes(d));
  const auto one = hn::Set(d, 1.0f);
  auto vr = hn::Zero(dd);
  const auto sq = [&](auto x, auto y, auto z) {  // (x^2 + y^2) + z^2 in double, as below
    return hn::Add(hn::Add(hn::Mul(x, x), hn::Mul(y, y)), hn::Mul(z, z));
  };
  for (; i + L <= n; i += L) {
    hn::Vec<decltype(d)> x, y, z;
    hn::LoadInterleaved3(d, xyz + 3 * i, x, y, z);
    hn::StoreU(x, d, px + i);
    hn::StoreU(y, d, py + i);
    hn::StoreU(z, d, pz + i);
    hn::StoreInterleaved4(one, x, y, z, d, hom + 4 * i);
    vr = hn::Max(
        vr, sq(hn::PromoteTo(dd, hn::LowerHalf(dh, x)), hn::PromoteTo(dd, hn::LowerHalf(dh, y)),
               hn::PromoteTo(dd, hn::LowerHalf(dh, z))));
    vr = hn::Max(
        vr, sq(hn::PromoteTo(dd, hn::UpperHalf(dh, x)), hn::PromoteTo(dd, hn::UpperHalf(dh, y)),
               hn::PromoteTo(dd, hn::UpperHalf(dh, z))));
  }
  r2 = hn::GetLane(hn::MaxOfLanes(dd, vr));
#endif
  for (; i < n; ++i) {
    const float x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
    px[i] = x, py[i] = y, pz[i] = z;
    hom[4 * i] = 1.0f, hom[4 * i + 1] = x, hom[4 * i + 2] = y, hom[4 * i + 3] = z;
    r2 = std::max(r2, double(x) * x + double(y) * y + double(z) * z);
  }
  return r2;
}

// NOLINTNEXTLINE(google-readability-namespace-comments)
}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
namespace pilekit {
namespace cpu {

HWY_EXPORT(FirstNonFinite);
HWY_EXPORT(SumIn16);
HWY_EXPORT(FirstOutsideUnit);
HWY_EXPORT(SumIn16Unit);
HWY_EXPORT(MaxClampedSdf);
HWY_EXPORT(SdfWeights);
HWY_EXPORT(PackPoints);

std::int64_t first_non_finite(const float* p, std::int64_t n) {
  return HWY_DYNAMIC_DISPATCH(FirstNonFinite)(p, n);
}
double sum_in_16(const float* p, std::int64_t n) { return HWY_DYNAMIC_DISPATCH(SumIn16)(p, n); }
std::int64_t first_outside_unit(const float* p, std::int64_t n) {
  return HWY_DYNAMIC_DISPATCH(FirstOutsideUnit)(p, n);
}
double sum_in_16_unit(const float* p, std::int64_t n, bool* in_unit) {
  return HWY_DYNAMIC_DISPATCH(SumIn16Unit)(p, n, in_unit);
}
float max_clamped_sdf(const float* sdf, std::int64_t n, float offset) {
  return HWY_DYNAMIC_DISPATCH(MaxClampedSdf)(sdf, n, offset);
}
void sdf_weights_contiguous(const float* sdf, std::int64_t n, float offset, float max_in,
                            float* w_in, float* w_surf, double* w_pair) {
  HWY_DYNAMIC_DISPATCH(SdfWeights)(sdf, n, offset, max_in, w_in, w_surf, w_pair);
}
double pack_points_contiguous(const float* xyz, std::int64_t n, float* px, float* py, float* pz,
                              float* hom) {
  return HWY_DYNAMIC_DISPATCH(PackPoints)(xyz, n, px, py, pz, hom);
}

}  // namespace cpu
}  // namespace pilekit
#endif  // HWY_ONCE
