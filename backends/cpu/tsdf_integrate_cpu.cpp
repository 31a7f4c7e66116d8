// TSDF integration of one block with SIMD lanes = voxels (Highway, runtime dispatch): the
// projection, the depth test, the sdf and the running average as vectors over 16 (8, 4)
// consecutive voxels of the block, written with the lane-generic functions of
// kernels/tsdf_lanes.inc that the scalar tsdf_observe / tsdf_fuse are built from (the library is
// built without FMA contraction), so the result is bit-identical to tsdf_update_voxel. Depth in
// metres (float images, and 16-bit images converted once per frame by tsdf_cpu.cpp) is read with
// one gather per vector; images too large for 32-bit gather indices are read per lane. Colour and
// labels, when present, are fused per observed voxel by kernels::tsdf_fuse_extras.

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/tsdf_integrate_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>
#include <vector>

#include "backends/cpu/tsdf_cpu.hpp"
#include "kernels/tsdf.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

// The shared lane-generic math, compiled for this target (see the .inc files' headers).
#include "backends/cpu/hwy_lanes.inc"
#include "kernels/tsdf_lanes.inc"

void IntegrateBlockF32(const kernels::TsdfFrameParams& p, const kernels::TsdfFrameData<float>& f,
                       const kernels::TsdfBlockRef& blk, const kernels::TsdfVoxel* next) {
#if HWY_TARGET == HWY_SCALAR
  (void)next;
  for (int l = 0; l < kernels::kTsdfBlockVoxels; ++l) kernels::tsdf_update_voxel(p, f, blk, l, 1);
#else
  constexpr int kMax = 16;
  const hn::CappedTag<float, kMax> d;
  const hn::RebindToSigned<decltype(d)> di;
  const int L = static_cast<int>(hn::Lanes(d));
  alignas(64) std::int32_t uu[kMax], vv[kMax], ok[kMax];
  alignas(64) float dep[kMax], wb[kMax];
  const bool extras =
      (blk.color != nullptr && f.color != nullptr) || (blk.label != nullptr && f.labels != nullptr);
  const auto half = hn::Set(d, 0.5f), one = hn::Set(d, 1.0f), zero = hn::Zero(d);
  const auto neg_one = hn::Set(d, -1.0f);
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
  const auto zmin = hn::Set(d, kernels::kTsdfMinCameraZ), dmin = hn::Set(d, p.min_depth),
             dmax = hn::Set(d, p.max_depth);
  const auto ntrunc = hn::Set(d, -p.truncation), inv_trunc = hn::Set(d, p.inv_truncation);
  const auto wmax = hn::Set(d, p.max_weight);
  // 32-bit gather indices v * stride + u must not overflow
  const bool gather_ok =
      static_cast<std::int64_t>(p.rows) * f.depth_stride < (std::int64_t{1} << 31);
  // The camera point r0 w0 + r1 w1 + r2 w2 + t (kernels' tsdf_transform_row) as
  // tsdf_transform_sum of products computed once per block: a vector's lanes are consecutive
  // local indices (x << 6 | y << 3 | z), so the vectors of one x slab (64 voxels) hold the same w1
  // and w2 patterns in every slab, and w0 changes from slab to slab only. The same operations on
  // the same values as per voxel, so the same bits.
  constexpr int kSlab = 64;  // voxels of one x slab
  const int per_slab = kSlab / L;
  static_assert(kSlab % kMax == 0, "the vectors of a block never straddle two x slabs");
  hn::Vec<decltype(d)> py[3][kSlab / 4], pz[3][kSlab / 4];  // L >= 4 on the vector targets
  hn::Vec<decltype(d)> px[3] = {hn::Zero(d), hn::Zero(d), hn::Zero(d)};  // set at k == 0
  for (int k = 0; k < per_slab; ++k) {
    const auto local = IotaFrom(di, k * L);
    const auto w1 = tsdf_voxel_centre(
        hn::ConvertTo(d, hn::Add(base[1], hn::And(hn::ShiftRight<3>(local), seven))), org[1], vs,
        half);
    const auto w2 = tsdf_voxel_centre(hn::ConvertTo(d, hn::Add(base[2], hn::And(local, seven))),
                                      org[2], vs, half);
    for (int a = 0; a < 3; ++a) {
      py[a][k] = hn::Mul(R[3 * a + 1], w1);
      pz[a][k] = hn::Mul(R[3 * a + 2], w2);
    }
  }
  // kG vectors per step: all are projected and all depth reads issued before the
  // data-dependent branches on which voxels are observed (a mispredicted branch then no longer
  // holds back the other vectors' gathers).
  // (4 vectors per step: 3-6 % faster than 2, which was 7-10 % faster than 1)
  constexpr int kG = 4;
  static_assert((kSlab / kMax) % kG == 0, "a group of vectors never straddles two x slabs");
  using V = hn::Vec<decltype(d)>;
  using VI = hn::Vec<decltype(di)>;
  using M = hn::Mask<decltype(d)>;
  const auto vstride = hn::Set(di, static_cast<std::int32_t>(f.depth_stride));
  const auto huge = hn::Set(d, kernels::kTsdfFloatDepthMax);
  // The loop, compiled for gathered depth or not and with or without colour and labels
  // (std::integral_constant tags), so that the common case carries no code of the others.
  const auto run = [&](auto gather_tag, auto extras_tag) {
    constexpr bool kGather = decltype(gather_tag)::value, kExtras = decltype(extras_tag)::value;
    // The measured depth of each valid lane's pixel (0 elsewhere): float depth with one gather
    // (the indices of the masked-off lanes are pixel 0), images too large for 32-bit indices per
    // lane.
    const auto depth_at = [&](M valid, VI ui, VI vi) -> V {
      if constexpr (kGather) {
        const auto raw = hn::GatherIndex(d, reinterpret_cast<const float*>(f.depth),
                                         hn::Add(hn::Mul(vi, vstride), ui));
        return tsdf_float_depth_metres(raw, zero, huge);  // kernels::tsdf_depth_value(float)
      }
      hn::Store(ui, di, uu);
      hn::Store(vi, di, vv);
      hn::Store(hn::VecFromMask(di, hn::RebindMask(di, valid)), di, ok);
      for (int j = 0; j < L; ++j)
        dep[j] = ok[j] ? kernels::tsdf_depth_value(
                             f.depth[static_cast<std::int64_t>(vv[j]) * f.depth_stride + uu[j]],
                             p.depth_scale)
                       : 0.0f;
      return hn::Load(d, dep);
    };
    // The running average of the observed lanes (then colour and labels per lane).
    const auto update = [&](int l, M valid, V sdf, VI ui, VI vi) {
      if (hn::AllFalse(d, valid)) return;
      const auto t = tsdf_normalised(sdf, inv_trunc, one, neg_one);
      float* pv = reinterpret_cast<float*>(blk.tsdf + l);
      V ts, ws;
      hn::LoadInterleaved2(d, pv, ts, ws);
      const auto nt = tsdf_average_in(ts, ws, t, one);
      const auto nw = tsdf_weight_in(ws, one, wmax);
      hn::StoreInterleaved2(hn::IfThenElse(valid, nt, ts), hn::IfThenElse(valid, nw, ws), d, pv);
      if constexpr (kExtras) {
        hn::Store(ui, di, uu);
        hn::Store(vi, di, vv);
        hn::Store(ws, d, wb);
        hn::Store(hn::VecFromMask(di, hn::RebindMask(di, valid)), di, ok);
        for (int j = 0; j < L; ++j)
          if (ok[j]) kernels::tsdf_fuse_extras(p, f, blk, l + j, 1, wb[j], uu[j], vv[j]);
      }
    };
    const auto none_valid = [&](const M* valid) {
      M any = valid[0];
      for (int h = 1; h < kG; ++h) any = hn::Or(any, valid[h]);
      return hn::AllFalse(d, any);
    };
    for (int l0 = 0; l0 < kernels::kTsdfBlockVoxels; l0 += kG * L) {
      if (next != nullptr) {  // the next block's voxels at these offsets, before any early exit
        const char* q = reinterpret_cast<const char*>(next + l0);
        for (int b = 0; b < kG * L * static_cast<int>(sizeof(kernels::TsdfVoxel)); b += 64)
          __builtin_prefetch(q + b);
      }
      const int k = (l0 % kSlab) / L;
      if (k == 0) {
        const auto w0 = tsdf_voxel_centre(
            hn::ConvertTo(d, hn::Add(base[0], hn::Set(di, l0 / kSlab))), org[0], vs, half);
        for (int a = 0; a < 3; ++a) px[a] = hn::Mul(R[3 * a], w0);
      }
      V c[kG][3];
      M valid[kG];
      for (int h = 0; h < kG; ++h) {
        for (int a = 0; a < 3; ++a)
          c[h][a] = tsdf_transform_sum(px[a], py[a][k + h], pz[a][k + h], T[a]);
        valid[h] = tsdf_in_front(c[h][2], zmin);
      }
      if (none_valid(valid)) continue;
      V inv_z[kG];
      VI ui[kG], vi[kG];
      for (int h = 0; h < kG; ++h) {
        inv_z[h] = hn::Div(one, c[h][2]);
        const auto uf = lane_floor(tsdf_pixel_coord(fx, c[h][0], inv_z[h], cx, half));
        const auto vf = lane_floor(tsdf_pixel_coord(fy, c[h][1], inv_z[h], cy, half));
        valid[h] = hn::And(valid[h], tsdf_in_image(uf, vf, zero, cols, rows));
        ui[h] = ConvertInRange(di, hn::IfThenElseZero(valid[h], uf));
        vi[h] = ConvertInRange(di, hn::IfThenElseZero(valid[h], vf));
      }
      if (none_valid(valid)) continue;
      V dv[kG];
      for (int h = 0; h < kG; ++h) dv[h] = depth_at(valid[h], ui[h], vi[h]);
      for (int h = 0; h < kG; ++h) {
        valid[h] = hn::And(valid[h], tsdf_depth_usable(dv[h], dmin, dmax, zero));
        auto sdf = tsdf_sdf_along_z(dv[h], c[h][2]);
        if (p.along_ray) sdf = tsdf_sdf_along_ray(sdf, c[h][0], c[h][1], c[h][2], inv_z[h]);
        update(l0 + h * L, hn::AndNot(tsdf_behind_band(sdf, ntrunc), valid[h]), sdf, ui[h], vi[h]);
      }
    }
  };
  using Yes = std::true_type;
  using No = std::false_type;
  if (gather_ok && extras)
    run(Yes{}, Yes{});
  else if (gather_ok)
    run(Yes{}, No{});
  else if (extras)
    run(No{}, Yes{});
  else
    run(No{}, No{});
#endif
}

// The box (block coordinates from the grid origin, per axis) of the band samples of every usable
// pixel of row v: a sample is dir(rx) z + t with rx in the row's range and z in
// [0, max_depth + truncation], bilinear in (rx, z), so its extremes are at the four corners,
// evaluated here in double. False when the depth range is too large or a corner is not finite.
bool RowSampleBox(const kernels::TsdfFrameParams& p, int v, int cols, double lo[3], double hi[3]) {
  const double zmax = double(p.max_depth) + double(p.truncation);
  if (!(zmax < 1e6)) return false;
  const double ry = (double(v) - p.cy) / p.fy;
  const double rxs[2] = {(0.0 - p.cx) / p.fx, (double(cols - 1) - p.cx) / p.fx};
  for (int a = 0; a < 3; ++a) {
    lo[a] = std::numeric_limits<double>::infinity(), hi[a] = -lo[a];
    for (const double rx : rxs)
      for (const double z : {0.0, zmax}) {
        const double dir = p.r_wc[3 * a] * rx + p.r_wc[3 * a + 1] * ry + p.r_wc[3 * a + 2];
        const double b = (dir * z + p.t_wc[a] - p.origin[a]) * p.inv_block;
        if (!std::isfinite(b)) return false;
        lo[a] = std::min(lo[a], b);
        hi[a] = std::max(hi[a], b);
      }
  }
  return true;
}

// True when row v's samples (RowSampleBox) lie within kTsdfBlockLimit - 1 - 1024 blocks of the
// origin on every axis. The margin covers the float rounding of the samples' block coordinates
// (dir_blocks z + origin_blocks: near 2^20 blocks one float ulp is 1/8 block, and the error bound
// is under two blocks) and of sample depths a few ulps past the band's far end.
bool RowSamplesInRange(const kernels::TsdfFrameParams& p, int v, int cols) {
  double lo[3], hi[3];
  if (!RowSampleBox(p, v, cols, lo, hi)) return false;
  const double lim = double(kernels::kTsdfBlockLimit - 1 - 1024);
  for (int a = 0; a < 3; ++a)
    if (!(lo[a] > -lim && hi[a] < lim)) return false;
  return true;
}

// True when the samples of rows v and v - stride (when >= 0) lie within 1000 blocks of each other
// on every axis (the union of their RowSampleBox; the margin to 1024 covers the samples' float
// rounding). Two such samples have the same block exactly when their coordinates agree mod
// 1024, so RowBlocksT compares them as one packed 30-bit key instead of three coordinates.
bool RowSamplesPackable(const kernels::TsdfFrameParams& p, int v, int stride, int cols) {
  double lo[3], hi[3], alo[3], ahi[3];
  if (!RowSampleBox(p, v, cols, lo, hi)) return false;
  if (v - stride >= 0 && !RowSampleBox(p, v - stride, cols, alo, ahi)) return false;
  for (int a = 0; a < 3; ++a) {
    if (v - stride >= 0) lo[a] = std::min(lo[a], alo[a]), hi[a] = std::max(hi[a], ahi[a]);
    if (!(hi[a] - lo[a] < 1000.0)) return false;
  }
  return true;
}

// The blocks the truncation bands of one image row pass through (kernels::tsdf_pixel_blocks for
// every valid pixel whose column is a multiple of p.block_stride), with SIMD lanes = pixels: the
// samples' block coordinates as vectors (the kernels/tsdf_lanes.inc functions tsdf_pixel_blocks is
// built from), then vector compares drop the lanes whose left neighbour, own previous sample or
// (with memo) the same sample of the pixel above had the same block; the others meet the caller's
// direct-mapped cache and `out`.
template <typename DepthT>
void RowBlocksT(const kernels::TsdfFrameParams& p, const DepthT* row, int v, int cols,
                const int* dense_nb, std::uint64_t* cache, int cache_mask,
                std::vector<std::uint64_t>& out, TsdfRowMemo* memo) {
  const auto emit = [&](int bx, int by, int bz) {
    if (dense_nb &&
        (bx < 0 || by < 0 || bz < 0 || bx >= dense_nb[0] || by >= dense_nb[1] || bz >= dense_nb[2]))
      return;
    const std::uint64_t k = kernels::tsdf_block_key(bx, by, bz);
    const std::size_t slot =
        static_cast<std::size_t>((k * 0x9E3779B97F4A7C15ull) >> 54) & std::size_t(cache_mask);
    if (cache[slot] == k) return;
    cache[slot] = k;
    out.push_back(k);
  };
  const int stride = p.block_stride;
#if HWY_TARGET == HWY_SCALAR
  (void)memo;
  for (int u = 0; u < cols; u += stride) {
    const float d = kernels::tsdf_depth_value(row[u], p.depth_scale);
    if (!kernels::tsdf_depth_usable(d, p.min_depth, p.max_depth, 0.0f)) continue;
    kernels::tsdf_pixel_blocks(p, u, v, d, emit);
  }
#else
  constexpr int kMax = 16;
  const hn::CappedTag<float, kMax> df;
  const hn::RebindToSigned<decltype(df)> di;
  const int L = static_cast<int>(hn::Lanes(df));
  alignas(64) float dep[kMax];
  // block coordinates of every sample vector, stored whole into a buffer with one bit per lane
  // (fm) set where the lane goes on to the cache; the set lanes are emitted in order when the
  // buffer is full and at the end of the row. (A branch per sample vector on whether any lane
  // goes on was taken about half the time, unpredictably; compressing the lanes instead cost
  // three permutes and a table lookup per vector on AVX2.) Element i of fb is bit i % 64 of
  // fm[i / 64].
  constexpr int kBuf = 512;
  // (lane counts are powers of two up to kMax, so they divide 64 too)
  static_assert(kBuf % 64 == 0 && 64 % kMax == 0, "a vector's bits never straddle two words");
  alignas(64) std::int32_t fb[3][kBuf];
  std::uint64_t fm[kBuf / 64] = {};
  int nfb = 0;
  const auto flush = [&]() {
    for (int w = 0; w < (nfb + 63) / 64; ++w) {
      for (std::uint64_t bits = fm[w]; bits; bits &= bits - 1) {
        const int i = 64 * w + __builtin_ctzll(bits);
        emit(fb[0][i], fb[1][i], fb[2][i]);
      }
      fm[w] = 0;
    }
    nfb = 0;
  };
  // stores one sample vector's blocks and the bits of its lanes that go on
  const auto keep = [&](const hn::Vec<decltype(di)>* b, hn::Mask<decltype(di)> fresh) {
    for (int a = 0; a < 3; ++a) hn::StoreU(b[a], di, fb[a] + nfb);
    std::uint8_t bits[8] = {};
    hn::StoreMaskBits(di, fresh, bits);
    const std::uint64_t m = std::uint64_t{bits[0]} | std::uint64_t{bits[1]} << 8;
    fm[nfb / 64] |= m << (nfb % 64);
    nfb += L;
    if (nfb == kBuf) flush();
  };
  // In registers, each lane's left neighbour: the vector moved up one lane, and lane 0 from
  // the last lane of the previous sample's vector (a store and an unaligned reload one lane
  // over would stall on store forwarding).
  alignas(64) std::int32_t up_idx[kMax], last_idx[kMax];
  for (int j = 0; j < kMax; ++j) {
    up_idx[j] = j == 0 ? 0 : j - 1;
    last_idx[j] = L - 1;
  }
  const auto tup = hn::SetTableIndices(di, up_idx), tlast = hn::SetTableIndices(di, last_idx);
  const auto lane0 = hn::FirstN(di, 1);
  const float lim = static_cast<float>(kernels::kTsdfBlockLimit - 1);
  const auto vstep = hn::Set(df, kernels::tsdf_band_step(p.voxel_size));
  const auto vlim = hn::Set(df, lim), nlim = hn::Set(df, -lim);
  const auto ry =
      tsdf_ray_coord(hn::Set(df, static_cast<float>(v)), hn::Set(df, p.cy), hn::Set(df, p.fy));
  const auto cx = hn::Set(df, p.cx), fx = hn::Set(df, p.fx);
  const auto trunc = hn::Set(df, p.truncation), zfloor = hn::Set(df, kernels::kTsdfMinCameraZ);
  const auto one = hn::Set(df, 1.0f), zero = hn::Zero(df);
  const auto dmin = hn::Set(df, p.min_depth), dmax = hn::Set(df, p.max_depth);
  hn::Vec<decltype(df)> R[9], O[3];  // O: the camera centre in blocks from the grid origin
  for (int i = 0; i < 9; ++i) R[i] = hn::Set(df, p.r_wc[i]);
  for (int i = 0; i < 3; ++i)
    O[i] = hn::Set(df, tsdf_ray_origin_blocks(p.t_wc[i], p.origin[i], p.inv_block));
  const auto inv_block = hn::Set(df, p.inv_block);
  // Whether every band sample of this row's usable pixels is in the key range on every axis, so
  // the per-sample range tests can be left out (the same blocks either way).
  const bool row_in_range = RowSamplesInRange(p, v, cols);
  // Whether this row's samples and the row above's compare as packed keys (one vector per
  // comparison instead of three; the same blocks go on).
  const bool packed = RowSamplesPackable(p, v, stride, cols);
  // Lanes are the pixels u = (u0 + lane) * stride, u0 < n (the row's pixels at that stride).
  const int n = (cols + stride - 1) / stride;
  // The row above's samples (memo): usable when it was row v - stride with the same layout.
  const int groups = (n + L - 1) / L;
  bool above = false;
  std::int32_t* mb = nullptr;
  std::int32_t* mn = nullptr;
  int ms = 0, mstride = 0;
  if (memo) {
    const int mst = groups * L;
    above =
        memo->v == v - stride && memo->cols == n && memo->stride == mst && memo->packed == packed;
    if (!above) {
      memo->cols = n;
      memo->stride = mst;
      memo->packed = packed;
      const std::size_t size = std::size_t(TsdfRowMemo::kSamples) * 4 * mst;
      if (memo->b.size() < size) memo->b.resize(size);
      memo->n.assign(groups, 0);
    }
    memo->v = v;
    mb = memo->b.data();
    mn = memo->n.data();
    ms = TsdfRowMemo::kSamples;
    mstride = mst;
  }
  for (int u0 = 0; u0 < n; u0 += L) {
    const int g = u0 / L;
    const int held = above ? mn[g] : 0;  // samples of the row above held for these lanes
    if (mn) mn[g] = 0;
    hn::Vec<decltype(df)> d;
    if (stride == 1 && u0 + L <= cols) {
      // kernels::tsdf_depth_value as vectors (the same kernels/tsdf_lanes.inc functions)
      if constexpr (std::is_same<DepthT, std::uint16_t>::value) {
        const hn::Rebind<std::uint16_t, decltype(df)> d16;
        const auto raw = hn::ConvertTo(df, hn::PromoteTo(di, hn::LoadU(d16, row + u0)));
        d = tsdf_u16_depth_metres(raw, zero, hn::Set(df, 65535.0f), hn::Set(df, p.depth_scale));
      } else {
        d = tsdf_float_depth_metres(hn::LoadU(df, row + u0), zero,
                                    hn::Set(df, kernels::kTsdfFloatDepthMax));
      }
    } else {
      for (int j = 0; j < L; ++j)
        dep[j] =
            u0 + j < n ? kernels::tsdf_depth_value(row[(u0 + j) * stride], p.depth_scale) : 0.0f;
      d = hn::Load(df, dep);
    }
    const auto valid = tsdf_depth_usable(d, dmin, dmax, zero);
    if (hn::AllFalse(df, valid)) continue;
    const auto pu = stride == 1 ? IotaFrom(di, u0) : hn::Mul(IotaFrom(di, u0), hn::Set(di, stride));
    const auto rx = tsdf_ray_coord(hn::ConvertTo(df, pu), cx, fx);
    const auto z0 = tsdf_band_near(d, trunc, zfloor), z1 = tsdf_band_far(d, trunc);
    hn::Vec<decltype(df)> dir[3];
    for (int a = 0; a < 3; ++a)
      dir[a] = tsdf_ray_dir_blocks(tsdf_ray_dir(R[3 * a], R[3 * a + 1], R[3 * a + 2], rx, ry),
                                   inv_block);
    // samples per pixel (as float, exact for these small counts); 0 for invalid pixels
    const auto nf = hn::IfThenElseZero(valid, tsdf_band_samples(z0, z1, vstep, one));
    const int nmax = static_cast<int>(hn::GetLane(hn::MaxOfLanes(df, nf)));
    if (mn) mn[g] = std::min(nmax, ms);
    // the same lane's block at the previous sample (half a block nearer: often the same block)
    hn::Vec<decltype(di)> pb[3] = {hn::Zero(di), hn::Zero(di), hn::Zero(di)};
    auto pok = hn::FirstN(di, 0);  // no lane yet
    const auto nokey = hn::Set(di, std::int32_t{1} << 30), m10 = hn::Set(di, 1023);
    auto pkey = nokey;  // packed: the previous sample's keys
    for (int k = 0; k < nmax; ++k) {
      const auto fk = hn::Set(df, static_cast<float>(k));
      const auto live = hn::Lt(fk, nf);
      const auto last = hn::Eq(fk, hn::Sub(nf, one));
      const auto z = hn::IfThenElse(last, z1, tsdf_band_depth(z0, vstep, fk));
      hn::Vec<decltype(df)> bf[3];
      auto ok = live;
      for (int a = 0; a < 3; ++a) {
        bf[a] = tsdf_sample_block(dir[a], z, O[a]);
        if (!row_in_range) ok = hn::And(ok, tsdf_block_axis_in_range(bf[a], nlim, vlim));
      }
      hn::Vec<decltype(di)> b[3];
      for (int a = 0; a < 3; ++a) b[a] = ConvertInRange(di, hn::IfThenElseZero(ok, bf[a]));
      if (packed) {
        // the same tests as below on one key per lane (lanes without a block hold nokey, which
        // no block's key equals)
        const auto oki = hn::RebindMask(di, ok);
        const auto key =
            hn::IfThenElse(oki,
                           hn::Or(hn::Or(hn::And(b[0], m10), hn::ShiftLeft<10>(hn::And(b[1], m10))),
                                  hn::ShiftLeft<20>(hn::And(b[2], m10))),
                           nokey);
        auto same_up = hn::FirstN(di, 0);
        if (mb && k < ms) {
          std::int32_t* slot = mb + std::size_t(k) * mstride + u0;
          if (k < held) same_up = hn::Eq(key, hn::LoadU(di, slot));
          hn::StoreU(key, di, slot);
        }
        if (hn::AllFalse(df, ok)) {
          pkey = key;
          continue;
        }
        const auto left = hn::IfThenElse(lane0, hn::TableLookupLanes(pkey, tlast),
                                         hn::TableLookupLanes(key, tup));
        const auto fresh =
            hn::AndNot(hn::Or(hn::Or(hn::Eq(key, left), hn::Eq(key, pkey)), same_up), oki);
        pkey = key;
        keep(b, fresh);
        continue;
      }
      // the same sample of the pixel above, then this one in its place
      auto same_up = hn::FirstN(di, 0);
      if (mb && k < ms) {
        std::int32_t* slot = mb + std::size_t(k) * 4 * mstride + u0;
        if (k < held) {
          same_up = hn::Ne(hn::LoadU(di, slot + 3 * mstride), hn::Zero(di));
          for (int a = 0; a < 3; ++a)
            same_up = hn::And(same_up, hn::Eq(b[a], hn::LoadU(di, slot + a * mstride)));
        }
        for (int a = 0; a < 3; ++a) hn::StoreU(b[a], di, slot + a * mstride);
        hn::StoreU(hn::VecFromMask(di, hn::RebindMask(di, ok)), di, slot + 3 * mstride);
      }
      if (hn::AllFalse(df, ok)) continue;
      // A lane adds nothing when its left neighbour (lane 0: the last lane of the previous
      // sample) or its own previous sample was active with the same block: that block is in
      // `out` already. Only the other lanes go on to the cache. Which duplicates are dropped
      // here does not matter: the caller sorts and deduplicates.
      const auto oki = hn::VecFromMask(di, hn::RebindMask(di, ok));
      const auto left_act =
          hn::IfThenElse(lane0, hn::TableLookupLanes(hn::VecFromMask(di, pok), tlast),
                         hn::TableLookupLanes(oki, tup));
      auto same = hn::Ne(left_act, hn::Zero(di));
      auto same_prev = pok;
      for (int a = 0; a < 3; ++a) {
        const auto left = hn::IfThenElse(lane0, hn::TableLookupLanes(pb[a], tlast),
                                         hn::TableLookupLanes(b[a], tup));
        same = hn::And(same, hn::Eq(b[a], left));
        same_prev = hn::And(same_prev, hn::Eq(b[a], pb[a]));
      }
      pok = hn::RebindMask(di, ok);
      const auto fresh = hn::AndNot(hn::Or(hn::Or(same, same_prev), same_up), pok);
      keep(b, fresh);
      for (int a = 0; a < 3; ++a) pb[a] = b[a];
    }
  }
  flush();
#endif
}

void DepthMetresU16(const std::uint16_t* HWY_RESTRICT raw, std::int64_t n, float scale,
                    float* HWY_RESTRICT out) {
  std::int64_t i = 0;
#if HWY_TARGET != HWY_SCALAR
  const hn::ScalableTag<float> df;
  const hn::RebindToSigned<decltype(df)> di;
  const hn::Rebind<std::uint16_t, decltype(df)> d16;
  const std::int64_t L = static_cast<std::int64_t>(hn::Lanes(df));
  const auto zero = hn::Zero(df), invalid = hn::Set(df, 65535.0f), vs = hn::Set(df, scale);
  for (; i + L <= n; i += L) {
    const auto r = hn::ConvertTo(df, hn::PromoteTo(di, hn::LoadU(d16, raw + i)));
    hn::StoreU(tsdf_u16_depth_metres(r, zero, invalid, vs), df, out + i);
  }
#endif
  for (; i < n; ++i) out[i] = kernels::tsdf_depth_value(raw[i], scale);
}

void RowBlocksU16(const kernels::TsdfFrameParams& p, const std::uint16_t* row, int v, int cols,
                  const int* dense_nb, std::uint64_t* cache, int cache_mask,
                  std::vector<std::uint64_t>& out, TsdfRowMemo* memo) {
  RowBlocksT(p, row, v, cols, dense_nb, cache, cache_mask, out, memo);
}
void RowBlocksF32(const kernels::TsdfFrameParams& p, const float* row, int v, int cols,
                  const int* dense_nb, std::uint64_t* cache, int cache_mask,
                  std::vector<std::uint64_t>& out, TsdfRowMemo* memo) {
  RowBlocksT(p, row, v, cols, dense_nb, cache, cache_mask, out, memo);
}

// Per column (x, y) of a block (64 columns, local index (x << 3 | y) * 8 + z): bit z of obs is
// weight > 0, of neg tsdf < 0 (marching cubes' corner tests).
void ColumnMasks(const kernels::TsdfVoxel* blk, std::uint8_t* obs, std::uint8_t* neg) {
#if HWY_TARGET == HWY_SCALAR
  for (int c = 0; c < 64; ++c) {
    unsigned o = 0, n = 0;
    for (int z = 0; z < 8; ++z) {
      o |= (blk[c * 8 + z].weight > 0.0f ? 1u : 0u) << z;
      n |= (blk[c * 8 + z].tsdf < 0.0f ? 1u : 0u) << z;
    }
    obs[c] = static_cast<std::uint8_t>(o);
    neg[c] = static_cast<std::uint8_t>(n);
  }
#else
  const hn::CappedTag<float, 8> d;
  const int L = static_cast<int>(hn::Lanes(d));  // 8 or 4
  const auto zero = hn::Zero(d);
  const float* f = reinterpret_cast<const float*>(blk);
  for (int c = 0; c < 64; ++c) {
    unsigned o = 0, n = 0;
    for (int z = 0; z < 8; z += L) {
      hn::Vec<decltype(d)> t, w;
      hn::LoadInterleaved2(d, f + 2 * (c * 8 + z), t, w);
      std::uint8_t bo[8] = {0}, bn[8] = {0};
      hn::StoreMaskBits(d, hn::Gt(w, zero), bo);
      hn::StoreMaskBits(d, hn::Lt(t, zero), bn);
      o |= static_cast<unsigned>(bo[0] & ((1u << L) - 1u)) << z;
      n |= static_cast<unsigned>(bn[0] & ((1u << L) - 1u)) << z;
    }
    obs[c] = static_cast<std::uint8_t>(o);
    neg[c] = static_cast<std::uint8_t>(n);
  }
#endif
}

// NOLINTNEXTLINE(google-readability-namespace-comments)
}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
namespace pilekit {
namespace cpu {

HWY_EXPORT(IntegrateBlockF32);
HWY_EXPORT(RowBlocksU16);
HWY_EXPORT(ColumnMasks);
HWY_EXPORT(RowBlocksF32);
HWY_EXPORT(DepthMetresU16);

void tsdf_depth_metres(const std::uint16_t* raw, std::int64_t n, float scale, float* out) {
  HWY_DYNAMIC_DISPATCH(DepthMetresU16)(raw, n, scale, out);
}

void tsdf_column_masks(const kernels::TsdfVoxel* blk, std::uint8_t* obs, std::uint8_t* neg) {
  HWY_DYNAMIC_DISPATCH(ColumnMasks)(blk, obs, neg);
}
void tsdf_row_blocks(const kernels::TsdfFrameParams& p, const std::uint16_t* row, int v, int cols,
                     const int* dense_nb, std::uint64_t* cache, int cache_mask,
                     std::vector<std::uint64_t>& out, TsdfRowMemo* memo) {
  HWY_DYNAMIC_DISPATCH(RowBlocksU16)(p, row, v, cols, dense_nb, cache, cache_mask, out, memo);
}
void tsdf_row_blocks(const kernels::TsdfFrameParams& p, const float* row, int v, int cols,
                     const int* dense_nb, std::uint64_t* cache, int cache_mask,
                     std::vector<std::uint64_t>& out, TsdfRowMemo* memo) {
  HWY_DYNAMIC_DISPATCH(RowBlocksF32)(p, row, v, cols, dense_nb, cache, cache_mask, out, memo);
}

void tsdf_integrate_block(const kernels::TsdfFrameParams& p, const kernels::TsdfFrameData<float>& f,
                          const kernels::TsdfBlockRef& blk, const kernels::TsdfVoxel* next) {
  HWY_DYNAMIC_DISPATCH(IntegrateBlockF32)(p, f, blk, next);
}

}  // namespace cpu
}  // namespace pilekit
#endif
