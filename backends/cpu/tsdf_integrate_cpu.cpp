// TSDF integration of one block with SIMD lanes = voxels (Highway, runtime dispatch): the
// projection, the depth test, the sdf and the running average of kernels/tsdf.hpp
// (tsdf_observe, tsdf_fuse) as vectors over 16 (8, 4) consecutive voxels of the block, the same
// float operations in the same order (the library is built without FMA contraction), so the
// result is bit-identical to the scalar tsdf_update_voxel. The depth samples are read per lane
// (a 16-bit image has no 32-bit gather that stays inside the buffer); colour and labels, when
// present, are fused per observed voxel by kernels::tsdf_fuse_extras.

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/tsdf_integrate_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <cstdint>

#include "backends/cpu/tsdf_cpu.hpp"
#include "kernels/tsdf.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

template <typename DepthT>
void IntegrateBlockT(const kernels::TsdfFrameParams& p, const kernels::TsdfFrameData<DepthT>& f,
                     const kernels::TsdfBlockRef& blk) {
#if HWY_TARGET == HWY_SCALAR
  for (int l = 0; l < kernels::kTsdfBlockVoxels; ++l) kernels::tsdf_update_voxel(p, f, blk, l, 1);
#else
  constexpr int kMax = 16;
  const hn::CappedTag<float, kMax> d;
  const hn::RebindToSigned<decltype(d)> di;
  const int L = static_cast<int>(hn::Lanes(d));
  alignas(64) std::int32_t uu[kMax], vv[kMax], ok[kMax];
  alignas(64) float dep[kMax], wb[kMax];
  const bool extras = (blk.color != nullptr && f.color != nullptr) ||
                      (blk.label != nullptr && f.labels != nullptr);
  const auto half = hn::Set(d, 0.5f), one = hn::Set(d, 1.0f), zero = hn::Zero(d);
  const auto vs = hn::Set(d, p.voxel_size);
  const auto seven = hn::Set(di, 7);
  const hn::Vec<decltype(d)> org[3] = {hn::Set(d, p.origin[0]), hn::Set(d, p.origin[1]),
                                       hn::Set(d, p.origin[2])};
  const hn::Vec<decltype(di)> base[3] = {hn::Set(di, blk.b[0] * kernels::kTsdfBlockSide),
                                         hn::Set(di, blk.b[1] * kernels::kTsdfBlockSide),
                                         hn::Set(di, blk.b[2] * kernels::kTsdfBlockSide)};
  hn::Vec<decltype(d)> R[9], T[3];
  for (int i = 0; i < 9; ++i) R[i] = hn::Set(d, p.r_cw[i]);
  for (int i = 0; i < 3; ++i) T[i] = hn::Set(d, p.t_cw[i]);
  const auto fx = hn::Set(d, p.fx), fy = hn::Set(d, p.fy), cx = hn::Set(d, p.cx),
             cy = hn::Set(d, p.cy);
  const auto cols = hn::Set(d, static_cast<float>(p.cols)),
             rows = hn::Set(d, static_cast<float>(p.rows));
  const auto zmin = hn::Set(d, 1e-4f), dmin = hn::Set(d, p.min_depth),
             dmax = hn::Set(d, p.max_depth);
  const auto ntrunc = hn::Set(d, -p.truncation), inv_trunc = hn::Set(d, p.inv_truncation);
  const auto wmax = hn::Set(d, p.max_weight);
  for (int l0 = 0; l0 < kernels::kTsdfBlockVoxels; l0 += L) {
    const auto local = hn::Iota(di, l0);
    const hn::Vec<decltype(di)> li[3] = {hn::ShiftRight<6>(local),
                                         hn::And(hn::ShiftRight<3>(local), seven),
                                         hn::And(local, seven)};
    hn::Vec<decltype(d)> w[3];
    for (int a = 0; a < 3; ++a)
      w[a] = hn::Add(org[a],
                     hn::Mul(hn::Add(hn::ConvertTo(d, hn::Add(base[a], li[a])), half), vs));
    hn::Vec<decltype(d)> c[3];
    for (int a = 0; a < 3; ++a)
      c[a] = hn::Add(hn::Add(hn::Add(hn::Mul(R[3 * a], w[0]), hn::Mul(R[3 * a + 1], w[1])),
                             hn::Mul(R[3 * a + 2], w[2])),
                     T[a]);
    auto valid = hn::Gt(c[2], zmin);
    if (hn::AllFalse(d, valid)) continue;
    const auto inv_z = hn::Div(one, c[2]);
    const auto uf = hn::Floor(hn::Add(hn::Add(hn::Mul(hn::Mul(fx, c[0]), inv_z), cx), half));
    const auto vf = hn::Floor(hn::Add(hn::Add(hn::Mul(hn::Mul(fy, c[1]), inv_z), cy), half));
    valid = hn::And(valid, hn::And(hn::And(hn::Ge(uf, zero), hn::Ge(vf, zero)),
                                   hn::And(hn::Lt(uf, cols), hn::Lt(vf, rows))));
    if (hn::AllFalse(d, valid)) continue;
    hn::Store(hn::ConvertTo(di, hn::IfThenElseZero(valid, uf)), di, uu);
    hn::Store(hn::ConvertTo(di, hn::IfThenElseZero(valid, vf)), di, vv);
    hn::Store(hn::VecFromMask(di, hn::RebindMask(di, valid)), di, ok);
    for (int j = 0; j < L; ++j)
      dep[j] = ok[j] ? kernels::tsdf_depth_value(
                           f.depth[static_cast<std::int64_t>(vv[j]) * f.depth_stride + uu[j]],
                           p.depth_scale)
                     : 0.0f;
    const auto dv = hn::Load(d, dep);
    valid = hn::And(valid, hn::And(hn::And(hn::Ge(dv, dmin), hn::Le(dv, dmax)), hn::Ne(dv, zero)));
    auto sdf = hn::Sub(dv, c[2]);
    if (p.along_ray)
      sdf = hn::Mul(sdf, hn::Mul(hn::Sqrt(hn::Add(hn::Add(hn::Mul(c[0], c[0]), hn::Mul(c[1], c[1])),
                                                  hn::Mul(c[2], c[2]))),
                                 inv_z));
    valid = hn::AndNot(hn::Lt(sdf, ntrunc), valid);
    if (hn::AllFalse(d, valid)) continue;
    const auto t = hn::Min(one, hn::Mul(sdf, inv_trunc));
    float* pv = reinterpret_cast<float*>(blk.tsdf + l0);
    hn::Vec<decltype(d)> ts, ws;
    hn::LoadInterleaved2(d, pv, ts, ws);
    const auto nt = hn::Div(hn::Add(hn::Mul(ts, ws), t), hn::Add(ws, one));
    const auto nw = hn::Min(hn::Add(ws, one), wmax);
    hn::StoreInterleaved2(hn::IfThenElse(valid, nt, ts), hn::IfThenElse(valid, nw, ws), d, pv);
    if (extras) {
      hn::Store(ws, d, wb);
      hn::Store(hn::VecFromMask(di, hn::RebindMask(di, valid)), di, ok);
      for (int j = 0; j < L; ++j)
        if (ok[j]) kernels::tsdf_fuse_extras(p, f, blk, l0 + j, 1, wb[j], uu[j], vv[j]);
    }
  }
#endif
}

void IntegrateBlockU16(const kernels::TsdfFrameParams& p,
                       const kernels::TsdfFrameData<std::uint16_t>& f,
                       const kernels::TsdfBlockRef& blk) {
  IntegrateBlockT(p, f, blk);
}
void IntegrateBlockF32(const kernels::TsdfFrameParams& p, const kernels::TsdfFrameData<float>& f,
                       const kernels::TsdfBlockRef& blk) {
  IntegrateBlockT(p, f, blk);
}

// NOLINTNEXTLINE(google-readability-namespace-comments)
}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
namespace pilekit {
namespace cpu {

HWY_EXPORT(IntegrateBlockU16);
HWY_EXPORT(IntegrateBlockF32);

void tsdf_integrate_block(const kernels::TsdfFrameParams& p,
                          const kernels::TsdfFrameData<std::uint16_t>& f,
                          const kernels::TsdfBlockRef& blk) {
  HWY_DYNAMIC_DISPATCH(IntegrateBlockU16)(p, f, blk);
}
void tsdf_integrate_block(const kernels::TsdfFrameParams& p,
                          const kernels::TsdfFrameData<float>& f,
                          const kernels::TsdfBlockRef& blk) {
  HWY_DYNAMIC_DISPATCH(IntegrateBlockF32)(p, f, blk);
}

}  // namespace cpu
}  // namespace pilekit
#endif
