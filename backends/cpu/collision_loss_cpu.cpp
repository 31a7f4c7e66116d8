// CPU backend of the collision loss. One task per target grid m does, sequentially and in a fixed
// order, everything that grid needs: the arg-min voxelization of object m itself, the arg-min
// voxelization of the union of all other objects that can reach the grid (equal to the max over
// the other objects' separate voxelizations, see kernels/collision_loss.hpp), the loss sums and
// the values its backward pass needs; a second pass per grid differentiates into per-grid pose
// accumulators. The accumulators are then summed over grids in grid order, so results are
// bit-identical for any number of threads and no float atomics are needed.
//
// Work per grid is proportional to the points that reach it, not to the grid's volume:
// - the arg-min grids stay "empty" between evaluations; only the voxels a point touched are
//   reset (the self keys as the listing reads them: the centre voxels of the scattered points,
//   one bit per voxel, dilated by the window's half width; the other objects' keys by writing
//   empty keys over the rows their scatter wrote);
// - points are transformed straight into the grid's index space with Highway vectors, and the
//   other objects' points are culled there against a bit mask of the voxels whose window reaches
//   a voxel with inside weight (the only voxels whose no-entry value enters the loss);
// - the arg-min grids hold packed keys (squared distance bits << 32 | point index, as
//   kernels::pack_argmin_key), so the minimum key is the nearest point and, among equal
//   distances, the smallest index (the documented tie-break) in any update order; each point's
//   scatter is 3 x 3 rows of 3 voxels (5 x 5 of 5 for the dense variant), one short vector min
//   per row;
// - the dense arrays live in per-task scratch sets (one per concurrent grid task), which stay in
//   cache across grids and calls; so do a grid task's lists with the per-object mean, whose
//   backward runs in the task;
// - the loss sums and the backward run as vectors over the list of touched voxels, with float
//   math per voxel and double accumulators kept as 16 fixed partial sums for this object's
//   points, and one sum in list order per other object (the same summation order on every SIMD
//   target, and independent of the thread count).
// Per-voxel float math is the same sequence of IEEE operations as kernels/collision_loss.hpp (no
// FMA contraction), so the arg-min grids equal the scalar definition bit for bit.

#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/collision_loss_cpu.cpp"
#include "backends/cpu/collision_loss_cpu.hpp"

#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

#ifndef PILEKIT_COLLISION_LOSS_CPU_SHARED
#define PILEKIT_COLLISION_LOSS_CPU_SHARED
namespace pilekit {
namespace cpu {
namespace collision_detail {

constexpr float kFar = kernels::kTruncationVoxels * kernels::kTruncationVoxels;
/// Partial sums of every double accumulator (fixed, so the order does not depend on the target).
constexpr int kPartials = 16;
/// Slack after every array a vector pass writes or reads past its end.
constexpr int kSlack = 64;
/// Keys per window row span of the scatter: 4 for the 3-voxel rows, 8 for the 5-voxel rows.
template <int H>
constexpr int kSpanKeys = H == 1 ? 4 : 8;
/// ScatterPoints' per-point arrays in its scratch: kScatterArrays arrays, array i at
/// i * scatter_stride(count) (kind first, then base: UnscatterPoints reads those two).
constexpr int kScatterArrays = 8;
inline std::size_t scatter_stride(std::int32_t count) { return std::size_t(count) + kSlack; }
/// The arg-min key arrays hold voxel (x, y, z) at x * key_slab(n) + y * n + z: each x slab is
/// padded by kKeySlabPad keys. Unpadded, the rows of one window that are one x apart lie n^2 keys
/// apart, which for n = 32 (and every multiple of 16) is a multiple of 4 KiB: a row's load then
/// looks like the store just made to the row one slab over (same address bits 0-11), and waits.
/// 40 keys (5 cache lines, so rows keep their alignment) moves nearby rows' distances off 4 KiB
/// multiples. A stand-alone model of the scatter's row updates on Zen 3 (ns per point, best of 3):
/// points in lattice order 9.1 unpadded, 7.7-8.4 with pads of 8 to 264 keys; points shuffled
/// 10.2 unpadded, 9.2 with 8, 6.6-7.5 with 24 to 264. A pad of 4 was slower than none.
constexpr int kKeySlabPad = 40;
inline std::ptrdiff_t key_slab(int n) { return std::ptrdiff_t(n) * n + kKeySlabPad; }
/// The key of the voxel with linear index k (x n^2 + y n + z) of an n^3 grid.
inline std::ptrdiff_t key_of_voxel(int n, std::ptrdiff_t k) {
  return k + k / (std::ptrdiff_t(n) * n) * kKeySlabPad;
}
/// The key of the first voxel (z = 0) of row r = x n + y.
inline std::ptrdiff_t key_of_row(int n, std::size_t r) {
  return std::ptrdiff_t(r / n) * key_slab(n) + std::ptrdiff_t(r % n) * n;
}
/// Offsets of a window's (2H + 1)^2 rows from its first voxel in the key arrays.
template <int H>
void window_row_offsets(int n, std::ptrdiff_t* off) {
  for (int a = 0; a <= 2 * H; ++a)
    for (int b = 0; b <= 2 * H; ++b)
      off[a * (2 * H + 1) + b] = a * key_slab(n) + std::ptrdiff_t(b) * n;
}
/// Key of an empty voxel: distance 4 voxels^2 (the truncation), index 0.
constexpr std::uint64_t kEmptyKey = std::uint64_t{0x40800000u} << 32;

/// A rigid transform (row-major R, t) from model points to world, then world to grid index
/// space, exactly as kernels::continuous_index does it.
struct Frame {
  float R[9], t[3];
  kernels::VoxGrid g;
};

/// Arguments of the culling pass: points whose window reaches a set bit of `need`.
struct CullArgs {
  const float *x, *y, *z;  // model frame
  std::int32_t count, first_id, slot;
  const std::uint32_t* need;  // (n * n) rows of `words` words
  int words, h;
  // outputs (room for count + kSlack)
  float *lx, *ly, *lz;
  std::int32_t *id, *slot_out;
};

/// Arguments of the fused listing + pass 1 (ListPass1).
struct ListPass1Args {
  int n, words, dense;
  const std::uint32_t* touch;
  std::uint64_t* key_self;           // reset to empty where read
  const std::uint64_t* key_other;    // the other objects' keys
  const float *w_in, *w_surf;        // of this object's points (local index)
  const double* w_pair;              // the same as pairs (each pair's bytes as one double)
  const float *self, *other, *free;  // contiguous n^3 grids; other and free nullable
  // outputs: the list (room for the touched bits + kSlack)
  // vqo: the other objects' arg-min point where its occupancy sets the no-entry value (beats
  // the fused value strictly), else kNoPoint
  std::int32_t *vq, *vqo;
  float *cx, *cy, *cz;
  float *occ, *win, *wsurf, *noentry, *selfv;
  float* dist;  // the own arg-min point's distance in voxels (pass 2 reads it)
};

/// Arguments of the block test (BlocksReach): an object's culling blocks (model-frame box
/// centre c, half extent e, and |c| + e per axis) against need's box [lo, hi] (voxel indices).
struct BlockArgs {
  const double *c[3], *e[3], *m[3];
  std::int32_t count;
  int lo[3], hi[3];
  std::uint64_t* pass;  // out: bit b set where block b can hold a point that matters
};

struct Pass2Args {
  std::int32_t count, padded;
  int dense;
  float pitch, a, b, c;  // loss coefficients dL/dnum+, dL/dden+, dL/dnum-
  const std::int32_t *vq, *vqo;
  const float *occ, *win, *wsurf, *noentry, *selfv;
  const float* dist;             // the own arg-min point's distance (ListPass1)
  const float *cx, *cy, *cz;     // voxel coordinates
  const float *lsx, *lsy, *lsz;  // own points, index space
  const float *px, *py, *pz;     // own points, model frame
  const float *lox, *loy, *loz;  // other points kept for this grid, index space
  float *gx, *gy, *gz, *mx, *my, *mz;
  float *ogx, *ogy, *ogz;
  std::int32_t* oq;
  std::int32_t points;  // own points (local indices 0 .. points - 1)
  float* rows;  // AVX2 scratch: own points as rows of 8 (lsx, lsy, lsz, px, py, pz, 2 unused)
};

}  // namespace collision_detail
}  // namespace cpu
}  // namespace pilekit
#endif

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

// The shared lane-generic math, compiled for this target (see the .inc files' headers).
#include "backends/cpu/hwy_lanes.inc"
#include "kernels/collision_lanes.inc"
using collision_detail::CullArgs;
using collision_detail::Frame;
using collision_detail::kFar;
using collision_detail::kPartials;
using collision_detail::ListPass1Args;
using collision_detail::Pass2Args;

// round(l) = floor(l + 0.5) as int32, for lanes the caller has zeroed where l is out of range.
template <class DI, class VF>
HWY_INLINE hn::Vec<DI> RoundInRange(DI di, VF l) {
  return ConvertInRange(di, hn::Floor(hn::Add(l, hn::Set(hn::RebindToFloat<DI>(), 0.5f))));
}

// Model points -> continuous grid indices (world = R x + t, l = (world - o) / s - 0.5), for
// `count` points; writes whole vectors (outputs need kSlack room).
void ToIndexSpace(const float* HWY_RESTRICT x, const float* HWY_RESTRICT y,
                  const float* HWY_RESTRICT z, std::int32_t count, const Frame& f,
                  float* HWY_RESTRICT lx, float* HWY_RESTRICT ly, float* HWY_RESTRICT lz) {
  const hn::ScalableTag<float> d;
  const std::int32_t L = static_cast<std::int32_t>(hn::Lanes(d));
  const float inv = 1.0f / f.g.pitch;
  const float o[3] = {f.g.ox, f.g.oy, f.g.oz};
  float* out[3] = {lx, ly, lz};
  std::int32_t i = 0;
  for (; i + L <= count; i += L) {
    const auto vx = hn::LoadU(d, x + i), vy = hn::LoadU(d, y + i), vz = hn::LoadU(d, z + i);
    for (int a = 0; a < 3; ++a) {
      const auto w = hn::Add(hn::Add(hn::Add(hn::Mul(hn::Set(d, f.R[3 * a]), vx),
                                             hn::Mul(hn::Set(d, f.R[3 * a + 1]), vy)),
                                     hn::Mul(hn::Set(d, f.R[3 * a + 2]), vz)),
                             hn::Set(d, f.t[a]));
      hn::StoreU(hn::Sub(hn::Mul(hn::Sub(w, hn::Set(d, o[a])), hn::Set(d, inv)), hn::Set(d, 0.5f)),
                 d, out[a] + i);
    }
  }
  for (; i < count; ++i) {
    for (int a = 0; a < 3; ++a) {
      const float w = f.R[3 * a] * x[i] + f.R[3 * a + 1] * y[i] + f.R[3 * a + 2] * z[i] + f.t[a];
      out[a][i] = (w - o[a]) * inv - 0.5f;
    }
  }
}

// Transforms points into grid index space and keeps (in order) those whose window can reach a
// voxel marked in `need` (tests as in the scalar kernels: window_reaches_grid, centre voxel in
// [-h, n + h), clamped centre marked). Returns how many were kept.
std::int32_t CullPoints(const Frame& f, const CullArgs& c) {
  const hn::ScalableTag<float> d;
  const hn::RebindToSigned<decltype(d)> di;
  const hn::RebindToUnsigned<decltype(d)> du;
  const std::int32_t L = static_cast<std::int32_t>(hn::Lanes(d));
  const int n = f.g.n, h = c.h;
  const float inv = 1.0f / f.g.pitch;
  const float o[3] = {f.g.ox, f.g.oy, f.g.oz};
  const auto lo = hn::Set(d, float(-h - 1)), hi = hn::Set(d, float(n + h));
  const auto cmin = hn::Set(di, -h - 1), cmax = hn::Set(di, n + h);  // exclusive bounds
  const auto zero = hn::Zero(di), nm1 = hn::Set(di, n - 1), vn = hn::Set(di, n);
  const auto vwords = hn::Set(di, c.words);
  std::int32_t kept = 0, i = 0;
  for (; i < c.count; i += L) {
    const std::int32_t m = std::min(L, c.count - i);
    auto valid = hn::FirstN(d, static_cast<std::size_t>(m));
    hn::Vec<decltype(d)> vx, vy, vz;
    if (m == L) {
      vx = hn::LoadU(d, c.x + i), vy = hn::LoadU(d, c.y + i), vz = hn::LoadU(d, c.z + i);
    } else {
      alignas(64) float bx[hn::MaxLanes(d)] = {}, by[hn::MaxLanes(d)] = {},
                        bz[hn::MaxLanes(d)] = {};
      for (std::int32_t j = 0; j < m; ++j)
        bx[j] = c.x[i + j], by[j] = c.y[i + j], bz[j] = c.z[i + j];
      vx = hn::Load(d, bx), vy = hn::Load(d, by), vz = hn::Load(d, bz);
    }
    hn::Vec<decltype(d)> l[3];
    hn::Vec<decltype(di)> k[3];
    for (int a = 0; a < 3; ++a) {
      const auto w = hn::Add(hn::Add(hn::Add(hn::Mul(hn::Set(d, f.R[3 * a]), vx),
                                             hn::Mul(hn::Set(d, f.R[3 * a + 1]), vy)),
                                     hn::Mul(hn::Set(d, f.R[3 * a + 2]), vz)),
                             hn::Set(d, f.t[a]));
      l[a] = hn::Sub(hn::Mul(hn::Sub(w, hn::Set(d, o[a])), hn::Set(d, inv)), hn::Set(d, 0.5f));
      valid = hn::And(valid, hn::And(hn::Gt(l[a], lo), hn::Lt(l[a], hi)));
      // garbage lanes (outside the window range) are clamped to keep the conversion in range
      const auto lc = hn::IfThenElse(valid, l[a], hn::Zero(d));
      const auto ci = RoundInRange(di, lc);
      valid = hn::And(valid, hn::RebindMask(d, hn::And(hn::Gt(ci, cmin), hn::Lt(ci, cmax))));
      k[a] = hn::Min(hn::Max(ci, zero), nm1);
    }
    const auto row = hn::Add(hn::Mul(k[0], vn), k[1]);
    const auto word = hn::Add(hn::Mul(row, vwords), hn::ShiftRight<5>(k[2]));
    const auto safe_word = hn::IfThenElse(hn::RebindMask(di, valid), word, zero);
    const auto bits = hn::BitCast(
        du, hn::GatherIndex(di, reinterpret_cast<const std::int32_t*>(c.need), safe_word));
    const auto bit = hn::BitCast(du, hn::And(k[2], hn::Set(di, 31)));
    const auto set = hn::Ne(hn::And(hn::operator>>(bits, bit), hn::Set(du, 1u)), hn::Zero(du));
    const auto keep = hn::And(valid, hn::RebindMask(d, set));
    if (hn::AllFalse(d, keep)) continue;
    const std::size_t nk = PkCompressStore(l[0], keep, d, c.lx + kept);
    PkCompressStore(l[1], keep, d, c.ly + kept);
    PkCompressStore(l[2], keep, d, c.lz + kept);
    PkCompressStore(IotaFrom(di, c.first_id + i), hn::RebindMask(di, keep), di, c.id + kept);
    PkCompressStore(hn::Set(di, c.slot), hn::RebindMask(di, keep), di, c.slot_out + kept);
    kept += static_cast<std::int32_t>(nk);
  }
  return kept;
}

// Which culling blocks can hold a point whose clamped centre voxel lies in need's box, with
// lanes = blocks: each block's index-space box (from its model-frame box, in double) widened by a
// bound on the float rounding of the points' own transform in CullPoints.
void BlocksReach(const Frame& f, const collision_detail::BlockArgs& b) {
  const hn::ScalableTag<double> d;
  const int L = static_cast<int>(hn::Lanes(d));  // divides 64
  const int n = f.g.n;
  const double inv = 1.0 / double(f.g.pitch);
  const double go[3] = {f.g.ox, f.g.oy, f.g.oz};
  const auto half = hn::Set(d, 0.5), vinv = hn::Set(d, inv);
  for (std::int32_t i = 0; i < b.count; i += L) {
    auto ok = hn::FirstN(d, static_cast<std::size_t>(std::min(L, b.count - i)));
    for (int a = 0; a < 3; ++a) {
      auto wc = hn::Set(d, double(f.t[a]));
      auto we = hn::Zero(d);
      auto mag = hn::Set(d, std::fabs(double(f.t[a])));
      for (int j = 0; j < 3; ++j) {
        const auto r = hn::Set(d, double(f.R[3 * a + j]));
        const auto ra = hn::Set(d, std::fabs(double(f.R[3 * a + j])));
        wc = hn::Add(wc, hn::Mul(r, hn::LoadU(d, b.c[j] + i)));
        we = hn::Add(we, hn::Mul(ra, hn::LoadU(d, b.e[j] + i)));
        mag = hn::Add(mag, hn::Mul(ra, hn::LoadU(d, b.m[j] + i)));
      }
      const auto lc = hn::Sub(hn::Mul(hn::Sub(wc, hn::Set(d, go[a])), vinv), half);
      const auto le = hn::Mul(we, vinv);
      const auto margin =
          hn::Add(hn::Set(d, 0.01),
                  hn::Mul(hn::Add(mag, hn::Set(d, std::fabs(go[a]))), hn::Set(d, 1e-6 * inv)));
      // clamped centre round(l) in [lo, hi] needs l + 0.5 >= lo (when lo > 0) and
      // l + 0.5 < hi + 1 (when hi < n - 1)
      if (b.lo[a] > 0)
        ok = hn::And(ok, hn::Ge(hn::Add(hn::Add(hn::Add(lc, le), margin), half),
                                hn::Set(d, double(b.lo[a]))));
      if (b.hi[a] < n - 1)
        ok = hn::And(ok, hn::Lt(hn::Add(hn::Sub(hn::Sub(lc, le), margin), half),
                                hn::Set(d, double(b.hi[a] + 1))));
    }
    std::uint8_t bits[8] = {};
    hn::StoreMaskBits(d, ok, bits);
    std::uint64_t v = 0;
    for (int k = 0; k < (L + 7) / 8; ++k) v |= std::uint64_t{bits[k]} << (8 * k);
    if (L < 64) v &= (std::uint64_t{1} << L) - 1;
    std::uint64_t& w = b.pass[i / 64];
    if (i % 64 == 0) w = 0;
    w |= v << (i % 64);
  }
}

#if HWY_TARGET != HWY_SCALAR
// The vectors that read and write a window row's span of kSpanKeys<H> keys (ScatterPoints,
// UnscatterPoints): kChunks vectors of D64, each of at most kL keys.
template <int H>
struct SpanVectors {
  static constexpr int kRow = collision_detail::kSpanKeys<H>;
  using D64 = hn::CappedTag<std::uint64_t, kRow>;
  static constexpr int kL = static_cast<int>(hn::MaxLanes(D64()));
  static constexpr int kChunks = kRow / kL > 0 ? kRow / kL : 1;
};
#endif

// Arg-min scatter of points (grid index space, local indices 0..count-1) into packed keys
// (squared distance bits << 32 | index, kernels::pack_argmin_key): the smallest key is the
// smallest distance and, among equal distances, the smallest index, whatever the order of the
// updates. Empty voxels hold kEmptyKey (distance 4 = the truncation, index 0), which every point
// closer than the truncation beats and no other point does. Sets the (clamped) centre voxel's bit
// in `centre` (when not null) for every point that reaches the grid; every voxel a point can
// update lies within h of that voxel. UnscatterPoints reads the kind and base arrays this leaves
// in `scratch` (its layout below).
template <int H>
void ScatterPoints(const float* HWY_RESTRICT lx, const float* HWY_RESTRICT ly,
                   const float* HWY_RESTRICT lz, std::int32_t count, const kernels::VoxGrid& g,
                   std::uint64_t* HWY_RESTRICT key, std::uint32_t* HWY_RESTRICT centre, int words,
                   std::int32_t* HWY_RESTRICT scratch, const float* HWY_RESTRICT w_in,
                   std::uint32_t* HWY_RESTRICT centre_in) {
  const int n = g.n;
  kernels::VoxelizeMode mode;
  mode.dense = H == 2 ? 1 : 0;
  constexpr int kSpan = collision_detail::kSpanKeys<H>;
  static_assert(2 * H + 1 <= kSpan / 2 + 1, "a window row fits a span from a multiple of kSpan/2");
  // 1. Per point, as vectors: the tests of the scalar kernels (window_reaches_grid, centre in
  // [-H, n + H)), whether the whole window is inside the grid, its first row's span (below), the
  // centre voxel's mask word and bit, and l - centre. That difference is exact (Sterbenz: c =
  // floor(l + 0.5) is within 0.5 of l, and c = 0 or |c| >= 1), except for the one float
  // l = 0.5 - 2^-25, where l + 0.5 rounds up to 1. l = fl(t - 0.5f) (ToIndexSpace, CullPoints) is
  // never that value: for l in [0.25, 0.5), t is in [0.75, 1), a multiple of 2^-24, and so is
  // t - 0.5. VoxelPass2 relies on this too (its distances are the keys').
  // scratch: collision_detail::kScatterArrays arrays of scatter_stride(count), written out here
  // (with the call and a shared span helper, GCC laid out this function's loop differently and
  // the loss measured 3-6 % slower single-threaded).
  const std::size_t stride = std::size_t(count) + collision_detail::kSlack;
  std::int32_t* kind = scratch;                // 0 skip, 1 whole window inside, 2 partial window
  std::int32_t* base = scratch + stride;       // first key of the window's first row's span
  std::int32_t* zspan = scratch + 7 * stride;  // centre z - the span's first z
  std::int32_t* word = scratch + 2 * stride;
  std::uint32_t* bit = reinterpret_cast<std::uint32_t*>(scratch + 3 * stride);
  float* frac[3] = {reinterpret_cast<float*>(scratch + 4 * stride),
                    reinterpret_cast<float*>(scratch + 5 * stride),
                    reinterpret_cast<float*>(scratch + 6 * stride)};
  {
    const hn::ScalableTag<float> d;
    const hn::RebindToSigned<decltype(d)> di;
    const hn::RebindToUnsigned<decltype(d)> du;
    const std::int32_t L = static_cast<std::int32_t>(hn::Lanes(d));
    const auto lo = hn::Set(d, float(-H - 1)), hi = hn::Set(d, float(n + H));
    const auto cmin = hn::Set(di, -H - 1), cmax = hn::Set(di, n + H);  // exclusive
    const auto imin = hn::Set(di, H - 1), imax = hn::Set(di, n - H);   // exclusive
    const auto zero = hn::Zero(di), nm1 = hn::Set(di, n - 1), vn = hn::Set(di, n);
    const auto vslab = hn::Set(di, static_cast<std::int32_t>(collision_detail::key_slab(n)));
    const float* in[3] = {lx, ly, lz};
    for (std::int32_t i = 0; i < count; i += L) {
      // lanes past count read the slack (finite garbage) and are never used
      auto reach = hn::RebindMask(d, hn::Lt(IotaFrom(di, i), hn::Set(di, count)));
      auto inner = hn::RebindMask(di, reach);
      hn::Vec<decltype(di)> c[3], k[3];
      for (int a = 0; a < 3; ++a) {
        const auto l = hn::LoadU(d, in[a] + i);
        reach = hn::And(reach, hn::And(hn::Gt(l, lo), hn::Lt(l, hi)));
        const auto lc = hn::IfThenElseZero(reach, l);
        c[a] = RoundInRange(di, lc);
        reach = hn::And(reach, hn::RebindMask(d, hn::And(hn::Gt(c[a], cmin), hn::Lt(c[a], cmax))));
        inner = hn::And(inner, hn::And(hn::Gt(c[a], imin), hn::Lt(c[a], imax)));
        k[a] = hn::Min(hn::Max(c[a], zero), nm1);
        hn::StoreU(hn::Sub(lc, hn::ConvertTo(d, c[a])), d, frac[a] + i);
      }
      inner = hn::And(inner, hn::RebindMask(di, reach));
      const auto one = hn::Set(di, 1);
      const auto kd =
          hn::IfThenElseZero(hn::RebindMask(di, reach), hn::IfThenElse(inner, one, hn::Set(di, 2)));
      hn::StoreU(kd, di, kind + i);
      const auto h = hn::Set(di, H);
      // each window row is read and written as the kSpan keys from s, the multiple of kSpan / 2
      // whose span holds the row (not from the row's first voxel: aligned spans split cache
      // lines less often, and two points' spans are more often the same keys or disjoint, which
      // store-to-load forwarding handles; 2-4 % faster loss than unaligned spans on machine A)
      const auto z0 = hn::Sub(c[2], h);
      const auto zl = hn::And(z0, hn::Set(di, kSpan - 1));
      const auto zs = hn::Add(
          hn::Sub(z0, zl),
          hn::IfThenElseZero(hn::Gt(zl, hn::Set(di, kSpan - 2 * H - 1)), hn::Set(di, kSpan / 2)));
      hn::StoreU(
          hn::Add(hn::Add(hn::Mul(hn::Sub(c[0], h), vslab), hn::Mul(hn::Sub(c[1], h), vn)), zs), di,
          base + i);
      hn::StoreU(hn::Sub(c[2], zs), di, zspan + i);
      hn::StoreU(hn::Add(hn::Mul(hn::Add(hn::Mul(k[0], vn), k[1]), hn::Set(di, words)),
                         hn::ShiftRight<5>(k[2])),
                 di, word + i);
      hn::StoreU(hn::operator<<(hn::Set(du, 1u), hn::BitCast(du, hn::And(k[2], hn::Set(di, 31)))),
                 du, bit + i);
    }
  }
  // 2. The scatter, in point order (the key minimum does not depend on the order).
#if HWY_TARGET != HWY_SCALAR   // (no 64-bit keys as 32-bit lane pairs there: scalar path)
  const typename SpanVectors<H>::D64 d64;  // keys covering one window row of 2H + 1 voxels
  // the same vector as (index, distance) 32-bit lane pairs: little-endian, the low word of key
  // t is lane 2t, the high word lane 2t + 1
  const hn::Repartition<float, decltype(d64)> d;
  const hn::RebindToUnsigned<decltype(d)> du;
  constexpr int kChunks = SpanVectors<H>::kChunks;
  const int L = static_cast<int>(hn::Lanes(d64));
  const auto inf = hn::Set(d, std::numeric_limits<float>::infinity());
  const auto lane = hn::ShiftRight<1>(hn::Iota(du, 0u));  // key index t of each 32-bit lane
  const auto high =
      hn::RebindMask(d, hn::Ne(hn::And(hn::Iota(du, 0u), hn::Set(du, 1u)), hn::Zero(du)));
  // key t of chunk j covers voxel s + j * L + t: dz = (l - c2) + (c2 - s - j * L - t)
  const auto tlane = hn::ConvertTo(d, hn::BitCast(hn::RebindToSigned<decltype(d)>(), lane));
  const auto hwin = hn::Set(d, float(H));
  std::ptrdiff_t row_off[(2 * H + 1) * (2 * H + 1)];
  collision_detail::window_row_offsets<H>(n, row_off);
#endif
  for (std::int32_t q = 0; q < count; ++q) {
    {
      const std::int32_t kd = kind[q];
      if (kd == 0) continue;
      if (centre != nullptr) centre[word[q]] |= bit[q];
      if (centre_in != nullptr && w_in[q] > 0) centre_in[word[q]] |= bit[q];
#if HWY_TARGET != HWY_SCALAR
      if (kd == 1) {
        // whole window inside the grid: one vector key-min per row. Per key: low word q, high
        // word dz^2, to which each row adds dx^2 + dy^2 (keys of the span outside the window's
        // 2H + 1 get +inf and never win; the arrays have slack past the last voxel). The low words
        // never go through arithmetic. l - (c + o) = (l - c) - o, rounded once either way, as
        // kernels:: computes it.
        const auto vq = hn::BitCast(d, hn::Set(du, static_cast<std::uint32_t>(q)));
        hn::Vec<decltype(d)> dz2[kChunks];
        const auto fz = hn::Set(d, frac[2][q]);
        for (int j = 0; j < kChunks; ++j) {
          const auto off = hn::Sub(hn::Set(d, float(zspan[q] - j * L)), tlane);  // c2 - z
          const auto dz = hn::Add(fz, off);
          dz2[j] = hn::IfThenElse(
              high, hn::IfThenElse(hn::Le(hn::Abs(off), hwin), hn::Mul(dz, dz), inf), vq);
        }
        float dx2[2 * H + 1], dy2[2 * H + 1];
        const float fx = frac[0][q], fy = frac[1][q];
        for (int a = 0; a <= 2 * H; ++a) {
          const float dx = fx + float(H - a), dy = fy + float(H - a);
          dx2[a] = dx * dx;
          dy2[a] = dy * dy;
        }
        std::uint64_t* p0 = key + base[q];
        for (int a = 0; a <= 2 * H; ++a) {
          for (int b = 0; b <= 2 * H; ++b) {
            const auto vxy = hn::Set(d, dx2[a] + dy2[b]);
            std::uint64_t* p = p0 + row_off[a * (2 * H + 1) + b];
            for (int j = 0; j < kChunks; ++j) {
              const auto k = hn::BitCast(d64, hn::IfThenElse(high, hn::Add(vxy, dz2[j]), dz2[j]));
              hn::StoreU(hn::Min(k, hn::LoadU(d64, p + j * L)), d64, p + j * L);
            }
          }
        }
        continue;
      }
#endif
      const float l[3] = {lx[q], ly[q], lz[q]};
      kernels::for_each_window_voxel(g, mode, l, [&](int k, float dd) {
        const std::uint64_t v = kernels::pack_argmin_key(dd, q);
        std::uint64_t& kk = key[collision_detail::key_of_voxel(n, k)];
        if (v < kk) kk = v;
      });
    }
  }
}

void ScatterWindowed(const float* lx, const float* ly, const float* lz, std::int32_t count,
                     const kernels::VoxGrid& g, std::uint64_t* key, std::uint32_t* centre,
                     int words, std::int32_t* scratch, const float* w_in,
                     std::uint32_t* centre_in) {
  ScatterPoints<1>(lx, ly, lz, count, g, key, centre, words, scratch, w_in, centre_in);
}
void ScatterDense(const float* lx, const float* ly, const float* lz, std::int32_t count,
                  const kernels::VoxGrid& g, std::uint64_t* key, std::uint32_t* centre, int words,
                  std::int32_t* scratch, const float* w_in, std::uint32_t* centre_in) {
  ScatterPoints<2>(lx, ly, lz, count, g, key, centre, words, scratch, w_in, centre_in);
}

// Back to empty keys after a scatter: every key the scatter of these points wrote (the same
// window rows and spans, from ScatterPoints' per-point arrays in `scratch`, as it left them).
// The grids are "empty" between uses, so emptying each point's keys empties the grid.
template <int H>
void UnscatterPoints(const float* HWY_RESTRICT lx, const float* HWY_RESTRICT ly,
                     const float* HWY_RESTRICT lz, std::int32_t count, const kernels::VoxGrid& g,
                     std::uint64_t* HWY_RESTRICT key, const std::int32_t* HWY_RESTRICT scratch) {
  kernels::VoxelizeMode mode;
  mode.dense = H == 2 ? 1 : 0;
  const std::int32_t* kind = scratch;
#if HWY_TARGET != HWY_SCALAR
  const int n = g.n;
  const std::int32_t* base = scratch + collision_detail::scatter_stride(count);
  const typename SpanVectors<H>::D64 d64;  // ScatterPoints' span vectors
  constexpr int kChunks = SpanVectors<H>::kChunks;
  const int L = static_cast<int>(hn::Lanes(d64));
  const auto empty = hn::Set(d64, collision_detail::kEmptyKey);
  std::ptrdiff_t row_off[(2 * H + 1) * (2 * H + 1)];
  collision_detail::window_row_offsets<H>(n, row_off);
  std::int32_t last = -1;  // the previous whole window's first span (the same rows: done)
#endif
  for (std::int32_t q = 0; q < count; ++q) {
    const std::int32_t kd = kind[q];
    if (kd == 0) continue;
#if HWY_TARGET != HWY_SCALAR
    if (kd == 1) {
      if (base[q] == last) continue;
      last = base[q];
      std::uint64_t* p0 = key + base[q];
      for (int r = 0; r < (2 * H + 1) * (2 * H + 1); ++r)
        for (int j = 0; j < kChunks; ++j) hn::StoreU(empty, d64, p0 + row_off[r] + j * L);
      continue;
    }
#endif
    const float l[3] = {lx[q], ly[q], lz[q]};
    kernels::for_each_window_voxel(g, mode, l, [&](int k, float) {
      key[collision_detail::key_of_voxel(g.n, k)] = collision_detail::kEmptyKey;
    });
  }
}

void UnscatterWindowed(const float* lx, const float* ly, const float* lz, std::int32_t count,
                       const kernels::VoxGrid& g, std::uint64_t* key, const std::int32_t* scratch) {
  UnscatterPoints<1>(lx, ly, lz, count, g, key, scratch);
}
void UnscatterDense(const float* lx, const float* ly, const float* lz, std::int32_t count,
                    const kernels::VoxGrid& g, std::uint64_t* key, const std::int32_t* scratch) {
  UnscatterPoints<2>(lx, ly, lz, count, g, key, scratch);
}

// Occupancy of a distance in voxels (kernels::occupancy_from_distance: the same .inc text).
template <class D, class V>
HWY_INLINE V Occupancy(D d, V dist, int dense) {
  const auto two = hn::Set(d, kernels::kTruncationVoxels), one = hn::Set(d, 1.0f);
  const auto half = hn::Set(d, kernels::kInvTruncationVoxels);
  return dense ? occ_dense(dist, hn::Zero(d), one, two)
               : occ_windowed(dist, hn::Zero(d), one, two, half);
}

// Slope d occupancy / d distance (kernels::occupancy_slope: the same .inc text).
template <class D, class V>
HWY_INLINE V Slope(D d, V dist, int dense) {
  const auto two = hn::Set(d, kernels::kTruncationVoxels), one = hn::Set(d, 1.0f);
  const auto minus_one = hn::Set(d, -1.0f);
  return dense ? occ_slope_dense(dist, hn::Zero(d), one, minus_one, two)
               : occ_slope_windowed(dist, hn::Zero(d), minus_one, two,
                                    hn::Set(d, kernels::kInvTruncationVoxels));
}

// The touched voxels (bit set in `touch`, self key not empty), in increasing voxel order, with
// the per-voxel values the sums and the backward need: one pass over the rows of the grid,
// vectors of 32-bit lanes along z. The keys of a chunk
// are split into index (low) and distance (high) words; the fused grids and the other objects'
// keys are read as contiguous rows; the touched lanes are compressed into the lists. The self
// keys read are reset to empty. Returns the list's length.
// Compressed (mask-true lanes first) then stored as a whole vector: the arrays have slack, and
// a compress in registers plus a plain store is cheaper than the masked compress-store.
template <class D, class V, class M>
HWY_INLINE void CompressTo(V v, M m, D d, hwy::HWY_NAMESPACE::TFromD<D>* p) {
  hn::StoreU(PkCompress(v, m), d, p);
}

std::int32_t ListPass1(const ListPass1Args& a) {
  const int n = a.n, words = a.words;
  std::int32_t count = 0;
#if HWY_TARGET == HWY_SCALAR
  for (std::size_t r = 0; r < std::size_t(n) * n; ++r) {
    const std::ptrdiff_t row_key = collision_detail::key_of_row(n, r);
    for (int i = 0; i < words; ++i) {
      std::uint32_t bits = a.touch[r * words + i];
      while (bits) {
        const int z = 32 * i + __builtin_ctz(bits);
        bits &= bits - 1;
        const std::int32_t k = static_cast<std::int32_t>(r * n + z);
        const std::ptrdiff_t kk = row_key + z;
        const std::uint64_t v = a.key_self[kk];
        if (v == collision_detail::kEmptyKey) continue;
        a.key_self[kk] = collision_detail::kEmptyKey;
        const std::uint32_t q = static_cast<std::uint32_t>(v);
        const std::uint32_t dbits = static_cast<std::uint32_t>(v >> 32);
        float d2s, d2o;
        std::memcpy(&d2s, &dbits, sizeof(float));
        const std::uint64_t vo = a.key_other[kk];
        const std::uint32_t dob = static_cast<std::uint32_t>(vo >> 32);
        std::memcpy(&d2o, &dob, sizeof(float));
        const bool has_other = d2o < kFar;
        const kernels::VoxelizeMode mode{a.dense};
        const float dist = std::sqrt(d2s);
        const float occ = kernels::occupancy_from_distance(dist, mode);
        const float nt = kernels::occupancy_from_distance(std::sqrt(d2o), mode);
        const float win = a.w_in[q], wsurf = a.w_surf[q];
        float impen = a.other ? a.other[k] : 0.0f;
        if (a.free) impen = std::max(impen, a.free[k]);
        const float selfv = a.self[k];
        a.vq[count] = static_cast<std::int32_t>(q);
        a.vqo[count] = has_other && nt > impen
                           ? static_cast<std::int32_t>(static_cast<std::uint32_t>(vo))
                           : kernels::kNoPoint;
        a.cx[count] = float(r / n);
        a.cy[count] = float(r % n);
        a.cz[count] = float(z);
        a.occ[count] = occ;
        a.win[count] = win;
        a.wsurf[count] = wsurf;
        a.noentry[count] = kernels::occ_noentry(nt, impen);
        a.selfv[count] = selfv;
        a.dist[count] = dist;
        ++count;
      }
    }
  }
#else
  const hn::CappedTag<std::uint32_t, 32> du;
  const hn::RebindToSigned<decltype(du)> di;
  const hn::RebindToFloat<decltype(du)> df;
  const hn::Repartition<std::uint64_t, decltype(du)> d64;
  const int L = static_cast<int>(hn::Lanes(du));  // divides 32
  const int L64 = static_cast<int>(hn::Lanes(d64));
  const auto lane = hn::Iota(du, 0u);
  const auto one = hn::Set(du, 1u), zero = hn::Zero(du);
  const auto empty_hi = hn::Set(du, static_cast<std::uint32_t>(collision_detail::kEmptyKey >> 32));
  const auto empty_lo = hn::Set(du, static_cast<std::uint32_t>(collision_detail::kEmptyKey));
  const auto empty64 = hn::Set(d64, collision_detail::kEmptyKey);
  const auto far = hn::Set(df, kFar);
  const auto nopoint = hn::Set(di, kernels::kNoPoint);
  float tail[3][32];  // a partial chunk's fused values (the grids have no slack)
  for (std::size_t r = 0; r < std::size_t(n) * n; ++r) {
    const auto fr0 = hn::Set(df, float(r / n)), fr1 = hn::Set(df, float(r % n));
    // the row's first key (the key arrays' slabs are padded)
    const std::ptrdiff_t row_key = collision_detail::key_of_row(n, r);
    std::uint64_t* const ks = a.key_self + row_key;
    const std::uint64_t* const ko = a.key_other + row_key;
    for (int i = 0; i < words; ++i) {
      const std::uint32_t bits = a.touch[r * words + i];
      if (!bits) continue;
      for (int c = 0; c < 32; c += L) {
        const std::uint32_t cb = L == 32 ? bits : (bits >> c) & ((1u << L) - 1u);
        if (!cb) continue;
        const int z0 = 32 * i + c;
        const std::size_t k0 = r * n + z0;
        const bool whole = z0 + L <= n;
        const auto t = hn::Ne(hn::And(hn::Set(du, cb), hn::Shl(one, lane)), zero);
        // keys z0 .. z0 + L - 1 of the row as two halves of 64-bit lanes (the key arrays have
        // slack)
        const auto lo = hn::BitCast(du, hn::LoadU(d64, ks + z0));
        const auto hi = hn::BitCast(du, hn::LoadU(d64, ks + z0 + L64));
        const auto q = hn::ConcatEven(du, hi, lo);
        const auto dbits = hn::ConcatOdd(du, hi, lo);
        const auto m = hn::And(t, hn::Or(hn::Ne(dbits, empty_hi), hn::Ne(q, empty_lo)));
        if (hn::AllFalse(du, m)) continue;
        if (whole) {
          hn::StoreU(empty64, d64, ks + z0);
          hn::StoreU(empty64, d64, ks + z0 + L64);
        } else {
          for (int z = z0; z < n; ++z) ks[z] = collision_detail::kEmptyKey;
        }
        const auto olo = hn::BitCast(du, hn::LoadU(d64, ko + z0));
        const auto ohi = hn::BitCast(du, hn::LoadU(d64, ko + z0 + L64));
        const auto qo = hn::BitCast(di, hn::ConcatEven(du, ohi, olo));
        const auto d2o = hn::BitCast(df, hn::ConcatOdd(du, ohi, olo));
        const auto mf = hn::RebindMask(df, m);
        const auto mi = hn::RebindMask(di, m);
        const auto d2s = hn::BitCast(df, dbits);
        const auto has_other = hn::And(mi, hn::RebindMask(di, hn::Lt(d2o, far)));
        const auto qs = hn::BitCast(di, hn::IfThenElseZero(m, q));
        const auto dist = hn::Sqrt(d2s);
        const auto occ = hn::IfThenElseZero(mf, Occupancy(df, dist, a.dense));
        const auto nt = hn::IfThenElseZero(mf, Occupancy(df, hn::Sqrt(d2o), a.dense));
#if HWY_TARGET == HWY_AVX2
        // (w_in, w_surf) of the 8 lanes' points as 8 pair loads, deinterleaved, instead of two
        // gathers (slow on Zen 3)
        hn::Vec<decltype(df)> win_all, wsurf_all;
        {
          alignas(32) std::int32_t qi[8];
          hn::Store(qs, di, qi);
          const double* w = a.w_pair;
          const auto pair2 = [&](int i, int j) {  // the pairs of points qi[i], qi[j]
            return _mm_loadh_pd(_mm_load_sd(w + qi[i]), w + qi[j]);
          };
          // lanes (pairs) 0, 1 | 4, 5 and 2, 3 | 6, 7, so that one shuffle per output orders them
          const __m256 p0 = _mm256_castpd_ps(
              _mm256_insertf128_pd(_mm256_castpd128_pd256(pair2(0, 1)), pair2(4, 5), 1));
          const __m256 p1 = _mm256_castpd_ps(
              _mm256_insertf128_pd(_mm256_castpd128_pd256(pair2(2, 3)), pair2(6, 7), 1));
          win_all = hn::Vec<decltype(df)>{_mm256_shuffle_ps(p0, p1, 0x88)};
          wsurf_all = hn::Vec<decltype(df)>{_mm256_shuffle_ps(p0, p1, 0xDD)};
        }
        const auto win = hn::IfThenElseZero(mf, win_all);
        const auto wsurf = hn::IfThenElseZero(mf, wsurf_all);
#else
        const auto win = hn::IfThenElseZero(mf, hn::GatherIndex(df, a.w_in, qs));
        const auto wsurf = hn::IfThenElseZero(mf, hn::GatherIndex(df, a.w_surf, qs));
#endif
        const float* fs = a.self + k0;
        const float* fo = a.other ? a.other + k0 : nullptr;
        const float* ff = a.free ? a.free + k0 : nullptr;
        if (!whole) {
          const int valid = n - z0;
          const float* src[3] = {fs, fo, ff};
          for (int g = 0; g < 3; ++g) {
            if (!src[g]) continue;
            for (int j = 0; j < L; ++j) tail[g][j] = j < valid ? src[g][j] : 0.0f;
          }
          fs = tail[0];
          fo = fo ? tail[1] : nullptr;
          ff = ff ? tail[2] : nullptr;
        }
        auto impen = fo ? hn::LoadU(df, fo) : hn::Zero(df);
        if (ff) impen = hn::Max(impen, hn::LoadU(df, ff));
        impen = hn::IfThenElseZero(mf, impen);
        const auto selfv = hn::IfThenElseZero(mf, hn::LoadU(df, fs));
        const auto noentry = occ_noentry(nt, impen);
        const auto vqo =
            hn::IfThenElse(hn::And(has_other, hn::RebindMask(di, hn::Gt(nt, impen))), qo, nopoint);
        const auto cz =
            hn::ConvertTo(df, hn::BitCast(di, hn::Add(hn::Set(du, std::uint32_t(z0)), lane)));
        CompressTo(qs, mi, di, a.vq + count);
        CompressTo(vqo, mi, di, a.vqo + count);
        hn::StoreU(fr0, df, a.cx + count);  // the same in every lane: no compress needed
        hn::StoreU(fr1, df, a.cy + count);
        CompressTo(cz, mf, df, a.cz + count);
        CompressTo(occ, mf, df, a.occ + count);
        CompressTo(win, mf, df, a.win + count);
        CompressTo(wsurf, mf, df, a.wsurf + count);
        CompressTo(noentry, mf, df, a.noentry + count);
        CompressTo(selfv, mf, df, a.selfv + count);
        CompressTo(dist, mf, df, a.dist + count);
        count += static_cast<std::int32_t>(hn::CountTrue(df, mf));
      }
    }
  }
#endif
  return count;
}

// Bit masks: (n * n) rows (x, y) of `words` 32-bit words, bit z % 32 of word z / 32.
// out = in dilated by h voxels along every axis (Chebyshev); tmp: scratch of the same size.
// Plain loops over whole rows and row blocks, which the compiler vectorizes, for each Highway
// target (its instruction set: this file's baseline build would use 16-byte vectors only).
void Dilate(const std::uint32_t* in, std::uint32_t* out, std::uint32_t* tmp, int n, int words,
            int h) {
  const std::size_t rows = std::size_t(n) * n, W = words, nW = std::size_t(n) * W;
  const std::uint32_t last = (n % 32) ? ((1u << (n % 32)) - 1u) : ~0u;
  // along z (within and across the words of a row) into out
  if (words == 1) {
    // shift by shift over all rows (the shift count outside: the row loop vectorizes)
    for (std::size_t r = 0; r < rows; ++r) out[r] = in[r];
    for (int s = 1; s <= h; ++s)
      for (std::size_t r = 0; r < rows; ++r) out[r] |= (in[r] << s) | (in[r] >> s);
    for (std::size_t r = 0; r < rows; ++r) out[r] &= last;
  } else {
    for (std::size_t r = 0; r < rows; ++r) {
      const std::uint32_t* w = in + r * W;
      std::uint32_t* o = out + r * W;
      for (std::size_t i = 0; i < W; ++i) {
        std::uint32_t v = w[i];
        for (int s = 1; s <= h; ++s) {
          v |= (w[i] << s) | (w[i] >> s);
          if (i > 0) v |= w[i - 1] >> (32 - s);
          if (i + 1 < W) v |= w[i + 1] << (32 - s);
        }
        o[i] = i + 1 == W ? (v & last) : v;
      }
    }
  }
  // along y (rows of one x slab) into tmp
  for (int a = 0; a < n; ++a) {
    const std::uint32_t* t = out + a * nW;
    std::uint32_t* o = tmp + a * nW;
    std::copy_n(t, nW, o);
    for (int s = 1; s <= h && std::size_t(s) * W < nW; ++s) {
      const std::size_t sh = s * W;
      for (std::size_t i = sh; i < nW; ++i) o[i] |= t[i - sh];
      for (std::size_t i = 0; i + sh < nW; ++i) o[i] |= t[i + sh];
    }
  }
  // along x (whole slabs) into out
  const std::size_t all = rows * W;
  std::copy_n(tmp, all, out);
  for (int s = 1; s <= h && s < n; ++s) {
    const std::size_t sh = std::size_t(s) * nW;
    for (std::size_t i = sh; i < all; ++i) out[i] |= tmp[i - sh];
    for (std::size_t i = 0; i + sh < all; ++i) out[i] |= tmp[i + sh];
  }
}

// The other objects' points' gradients into their slots' accumulators (12 per slot: dL/dt,
// then dL/dR row-major), entry after entry in list order. Row i of a slot, (t_i, R_i0, R_i1,
// R_i2), gets g_i * (1, x0, x1, x2) from the point's homogeneous coordinates (`hom`, 4 floats
// per point): g_i * 1 is g_i exactly, so every accumulator sees the same additions in the same
// order as the scalar a[i] += g_i, a[3 + 3i + j] += g_i x_j. A run of entries of one slot keeps
// its rows in registers (on the benchmark scene the slot changes about 56 times in a list of about
// 1,300 entries; short runs only cost the loads and stores of the rows).
void AccumulateOthers(const float* HWY_RESTRICT gx, const float* HWY_RESTRICT gy,
                      const float* HWY_RESTRICT gz, const std::int32_t* HWY_RESTRICT oq,
                      const std::int32_t* HWY_RESTRICT oslot, const std::int32_t* HWY_RESTRICT oid,
                      const float* HWY_RESTRICT hom, std::int32_t no, double* HWY_RESTRICT acc) {
  const hn::CappedTag<double, 4> dd;
  const hn::Rebind<float, decltype(dd)> df;
  constexpr int kL = static_cast<int>(hn::MaxLanes(dd));
  constexpr int kChunks = 4 / kL > 0 ? 4 / kL : 1;
  const int L = static_cast<int>(hn::Lanes(dd));
  const float* g[3] = {gx, gy, gz};
  std::int32_t e = 0;
  while (e < no) {
    const std::int32_t slot = oslot[oq[e]];
    double* a = acc + 12 * std::size_t(slot);
    // the slot's rows as (t_i, R_i0, R_i1, R_i2)
    alignas(32) double rows[3][4];
    for (int i = 0; i < 3; ++i) {
      rows[i][0] = a[i];
      for (int j = 0; j < 3; ++j) rows[i][1 + j] = a[3 + 3 * i + j];
    }
    hn::Vec<decltype(dd)> r[3][kChunks];
    for (int i = 0; i < 3; ++i)
      for (int c = 0; c < kChunks; ++c) r[i][c] = hn::Load(dd, rows[i] + c * L);
    for (; e < no; ++e) {
      const std::int32_t qo = oq[e];
      if (oslot[qo] != slot) break;
      const float* x = hom + 4 * std::size_t(oid[qo]);
      hn::Vec<decltype(dd)> vx[kChunks];
      for (int c = 0; c < kChunks; ++c) vx[c] = hn::PromoteTo(dd, hn::LoadU(df, x + c * L));
      for (int i = 0; i < 3; ++i) {
        const auto vg = hn::Set(dd, double(g[i][e]));
        for (int c = 0; c < kChunks; ++c) r[i][c] = hn::Add(r[i][c], hn::Mul(vg, vx[c]));
      }
    }
    for (int i = 0; i < 3; ++i)
      for (int c = 0; c < kChunks; ++c) hn::Store(r[i][c], dd, rows[i] + c * L);
    for (int i = 0; i < 3; ++i) {
      a[i] = rows[i][0];
      for (int j = 0; j < 3; ++j) a[3 + 3 * i + j] = rows[i][1 + j];
    }
  }
}

// The loss sums of a grid's list as kPartials partial sums each, over blocks of kPartials
// (count a multiple of kPartials): part[0][j] += double(occ win) * double(noentry),
// part[1][j] += double(occ win), part[2][j] += double(occ wsurf) * double(selfv) (the products of
// two weights in float). Every partial adds its terms in list order; the partials' vectors are
// independent chains, so the loop is not bound by the add latency.
void AccumulateLossSums(const float* HWY_RESTRICT occ, const float* HWY_RESTRICT win,
                        const float* HWY_RESTRICT noentry, const float* HWY_RESTRICT wsurf,
                        const float* HWY_RESTRICT selfv, std::int32_t count,
                        double (*HWY_RESTRICT part)[kPartials]) {
  const hn::ScalableTag<double> dd;
  const hn::Rebind<float, decltype(dd)> df;
  constexpr int kL = static_cast<int>(hn::MaxLanes(dd));
  constexpr int kGroups = kPartials / kL > 0 ? kPartials / kL : 1;
  const int L = static_cast<int>(hn::Lanes(dd));
  const int groups = kPartials / L;
  hn::Vec<decltype(dd)> acc[3][kGroups];
  for (int k = 0; k < 3; ++k)
    for (int j = 0; j < groups; ++j) acc[k][j] = hn::LoadU(dd, part[k] + j * L);
  for (std::int32_t i = 0; i < count; i += kPartials) {
    for (int j = 0; j < groups; ++j) {
      const std::int32_t e = i + j * L;
      const auto o = hn::LoadU(df, occ + e);
      const auto t = hn::PromoteTo(dd, hn::Mul(o, hn::LoadU(df, win + e)));
      acc[0][j] = hn::Add(acc[0][j], hn::Mul(t, hn::PromoteTo(dd, hn::LoadU(df, noentry + e))));
      acc[1][j] = hn::Add(acc[1][j], t);
      const auto u = hn::PromoteTo(dd, hn::Mul(o, hn::LoadU(df, wsurf + e)));
      acc[2][j] = hn::Add(acc[2][j], hn::Mul(u, hn::PromoteTo(dd, hn::LoadU(df, selfv + e))));
    }
  }
  for (int k = 0; k < 3; ++k)
    for (int j = 0; j < groups; ++j) hn::StoreU(acc[k][j], dd, part[k] + j * L);
}

// The 12 pose accumulators of one object's points: part[i] (t) += g_i, part[3 + 3i + j] (R) +=
// g_i * m_j, each as kPartials partial sums (count a multiple of kPartials).
void Accumulate12(const float* const* HWY_RESTRICT g, const float* const* HWY_RESTRICT m,
                  std::int32_t count, double (*HWY_RESTRICT part)[kPartials]) {
  const hn::ScalableTag<double> dd;
  const hn::Rebind<float, decltype(dd)> df;
  const int L = static_cast<int>(hn::Lanes(dd));
  for (int j = 0; j < kPartials; j += L) {
    hn::Vec<decltype(dd)> acc[12];
    for (int a = 0; a < 12; ++a) acc[a] = hn::LoadU(dd, part[a] + j);
    for (std::int32_t i = 0; i < count; i += kPartials) {
      hn::Vec<decltype(dd)> vm[3];
      for (int b = 0; b < 3; ++b) vm[b] = hn::PromoteTo(dd, hn::LoadU(df, m[b] + i + j));
      for (int a = 0; a < 3; ++a) {
        const auto vg = hn::PromoteTo(dd, hn::LoadU(df, g[a] + i + j));
        acc[a] = hn::Add(acc[a], vg);
        for (int b = 0; b < 3; ++b)
          acc[3 + 3 * a + b] = hn::Add(acc[3 + 3 * a + b], hn::Mul(vg, vm[b]));
      }
    }
    for (int a = 0; a < 12; ++a) hn::StoreU(acc[a], dd, part[a] + j);
  }
}

// Pass 2: gradient of the loss with respect to the arg-min points' world positions, per voxel:
// the object's own point (always; written to gx/gy/gz with its model coordinates to mx/my/mz,
// zeros where there is no gradient) and the other object's point where the no-entry value came
// from it (compressed to og*, oq). Returns the number of other entries.

// kernels::occupancy_point_gradient, lane-wise (the same .inc text; the early returns there are
// the `ok` mask here), from the differences dx, dy, dz (point - voxel centre) and their distance
// (occ_window_distance).
template <class D, class V>
HWY_INLINE void GradientAtDistance(D d, V dx, V dy, V dz, V dist, V up, int dense, float pitch,
                                   V& gx, V& gy, V& gz) {
  const auto slope = Slope(d, dist, dense);
  const auto ok = hn::And(hn::Gt(dist, hn::Zero(d)), hn::Ne(slope, hn::Zero(d)));
  const auto safe = hn::IfThenElse(ok, dist, hn::Set(d, 1.0f));
  const auto f = hn::IfThenElseZero(ok, occ_gradient_factor(up, slope, safe, hn::Set(d, pitch)));
  gx = hn::Mul(f, dx);
  gy = hn::Mul(f, dy);
  gz = hn::Mul(f, dz);
}

// The same from the point (index space) and the voxel centre.
template <class D, class V>
HWY_INLINE void PointGradient(D d, V lx, V ly, V lz, V cx, V cy, V cz, V up, int dense, float pitch,
                              V& gx, V& gy, V& gz) {
  const auto dx = hn::Sub(lx, cx), dy = hn::Sub(ly, cy), dz = hn::Sub(lz, cz);
  GradientAtDistance(d, dx, dy, dz, occ_window_distance(dx, dy, dz), up, dense, pitch, gx, gy, gz);
}

std::int32_t VoxelPass2(const Pass2Args& p) {
  const hn::ScalableTag<float> d;
  const hn::RebindToSigned<decltype(d)> di;
  const std::int32_t L = static_cast<std::int32_t>(hn::Lanes(d));
  const auto va = hn::Set(d, p.a), vb = hn::Set(d, p.b), vc = hn::Set(d, p.c);
  std::int32_t no = 0;
#if HWY_TARGET == HWY_AVX2
  // the own points' rows, read below instead of six gathers
  for (std::int32_t q = 0; q < p.points; ++q) {
    float* r = p.rows + 8 * std::size_t(q);
    r[0] = p.lsx[q], r[1] = p.lsy[q], r[2] = p.lsz[q];
    r[3] = p.px[q], r[4] = p.py[q], r[5] = p.pz[q];
    r[6] = r[7] = 0.0f;
  }
#endif
  for (std::int32_t i = 0; i < p.padded; i += L) {
    const auto q = hn::LoadU(di, p.vq + i);
    const auto occ = hn::LoadU(d, p.occ + i), win = hn::LoadU(d, p.win + i);
    const auto noentry = hn::LoadU(d, p.noentry + i);
    const auto up = occ_own_upstream(win, noentry, hn::LoadU(d, p.wsurf + i),
                                     hn::LoadU(d, p.selfv + i), va, vb, vc);
    const auto cx = hn::LoadU(d, p.cx + i), cy = hn::LoadU(d, p.cy + i),
               cz = hn::LoadU(d, p.cz + i);
    // the arg-min points' index-space and model coordinates
    hn::Vec<decltype(d)> pt[6];
#if HWY_TARGET == HWY_AVX2
    {
      // AVX2 (8 lanes): the points' rows of 8 floats, transposed (22 shuffles), instead of six
      // gathers (on Zen 3 three of them took 6 % of the whole loss)
      alignas(32) std::int32_t qi[8];
      hn::Store(q, di, qi);
      hn::Vec<decltype(d)> r[8];
      for (int j = 0; j < 8; ++j) r[j] = hn::Load(d, p.rows + 8 * std::size_t(qi[j]));
      const hn::Repartition<double, decltype(d)> dd;
      hn::Vec<decltype(d)> s[8];  // s[4h + k]: field k (low block) and k + 4 (high) of rows 4h..
      for (int h = 0; h < 2; ++h) {
        const auto t0 = hn::InterleaveLower(d, r[4 * h], r[4 * h + 1]);
        const auto t1 = hn::InterleaveUpper(d, r[4 * h], r[4 * h + 1]);
        const auto t2 = hn::InterleaveLower(d, r[4 * h + 2], r[4 * h + 3]);
        const auto t3 = hn::InterleaveUpper(d, r[4 * h + 2], r[4 * h + 3]);
        s[4 * h] =
            hn::BitCast(d, hn::InterleaveLower(dd, hn::BitCast(dd, t0), hn::BitCast(dd, t2)));
        s[4 * h + 1] =
            hn::BitCast(d, hn::InterleaveUpper(dd, hn::BitCast(dd, t0), hn::BitCast(dd, t2)));
        s[4 * h + 2] =
            hn::BitCast(d, hn::InterleaveLower(dd, hn::BitCast(dd, t1), hn::BitCast(dd, t3)));
        s[4 * h + 3] =
            hn::BitCast(d, hn::InterleaveUpper(dd, hn::BitCast(dd, t1), hn::BitCast(dd, t3)));
      }
      for (int k = 0; k < 4; ++k) pt[k] = hn::ConcatLowerLower(d, s[4 + k], s[k]);
      for (int k = 0; k < 2; ++k) pt[4 + k] = hn::ConcatUpperUpper(d, s[4 + k], s[k]);
    }
#else
    pt[0] = hn::GatherIndex(d, p.lsx, q);
    pt[1] = hn::GatherIndex(d, p.lsy, q);
    pt[2] = hn::GatherIndex(d, p.lsz, q);
    pt[3] = hn::GatherIndex(d, p.px, q);
    pt[4] = hn::GatherIndex(d, p.py, q);
    pt[5] = hn::GatherIndex(d, p.pz, q);
#endif
    // the own point's distance as ListPass1 took it from the key: the key's squared distance
    // is (dx^2 + dy^2) + dz^2 of these same differences (the scatter's l - (c + o), rounded
    // once as l - cx is), so this is occ_window_distance(dx, dy, dz) bit for bit
    hn::Vec<decltype(d)> gx, gy, gz;
    GradientAtDistance(d, hn::Sub(pt[0], cx), hn::Sub(pt[1], cy), hn::Sub(pt[2], cz),
                       hn::LoadU(d, p.dist + i), up, p.dense, p.pitch, gx, gy, gz);
    // padding lanes have win = wsurf = 0, so up = 0 and the gradient is 0 there
    hn::StoreU(gx, d, p.gx + i);
    hn::StoreU(gy, d, p.gy + i);
    hn::StoreU(gz, d, p.gz + i);
    hn::StoreU(pt[3], d, p.mx + i);
    hn::StoreU(pt[4], d, p.my + i);
    hn::StoreU(pt[5], d, p.mz + i);
    // the no-entry value came from another object's point
    const auto qo = hn::LoadU(di, p.vqo + i);
    const auto up_nt = occ_other_upstream(occ, win, va);
    const auto from_other =
        hn::And(hn::RebindMask(d, hn::Gt(qo, hn::Set(di, -1))), hn::Ne(up_nt, hn::Zero(d)));
    if (hn::AllFalse(d, from_other)) continue;
    const auto qs = hn::IfThenElseZero(hn::RebindMask(di, from_other), qo);
    hn::Vec<decltype(d)> ox, oy, oz;
    PointGradient(d, hn::GatherIndex(d, p.lox, qs), hn::GatherIndex(d, p.loy, qs),
                  hn::GatherIndex(d, p.loz, qs), cx, cy, cz, up_nt, p.dense, p.pitch, ox, oy, oz);
    PkCompressStore(ox, from_other, d, p.ogx + no);
    PkCompressStore(oy, from_other, d, p.ogy + no);
    PkCompressStore(oz, from_other, d, p.ogz + no);
    no += static_cast<std::int32_t>(
        PkCompressStore(qs, hn::RebindMask(di, from_other), di, p.oq + no));
  }
  return no;
}

// NOLINTNEXTLINE(google-readability-namespace-comments)
}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
#include "backends/cpu/parallel_for.hpp"

namespace pilekit {
namespace cpu {

HWY_EXPORT(ToIndexSpace);
HWY_EXPORT(CullPoints);
HWY_EXPORT(BlocksReach);
HWY_EXPORT(ScatterWindowed);
HWY_EXPORT(ScatterDense);
HWY_EXPORT(UnscatterWindowed);
HWY_EXPORT(UnscatterDense);
HWY_EXPORT(AccumulateLossSums);
HWY_EXPORT(Accumulate12);
HWY_EXPORT(ListPass1);
HWY_EXPORT(VoxelPass2);
HWY_EXPORT(Dilate);
HWY_EXPORT(AccumulateOthers);

using collision_detail::kFar;
using collision_detail::kPartials;
using collision_detail::kSlack;
using kernels::kNoPoint;
using kernels::VoxGrid;

namespace {

std::int64_t voxels(const VoxGrid& g) { return std::int64_t{g.n} * g.n * g.n; }

std::int32_t round_up(std::int32_t v, std::int32_t m) { return (v + m - 1) / m * m; }

template <class T, class A>
void ensure(std::vector<T, A>& v, std::size_t n) {
  if (v.size() < n) v.resize(n);
}

// Bounding box (voxel indices, inclusive; lo > hi where empty) of the set bits of a mask of
// (n * n) rows of `words` words, from the ORs of the words of every x slab, every y row and every
// z word (branch-free loops over the mask, then short scans). any: room for 2n + words words.
void mask_box(const std::uint32_t* __restrict mask, int n, int words, std::uint32_t* __restrict any,
              int lo[3], int hi[3]) {
  std::uint32_t* __restrict any_x = any;
  std::uint32_t* __restrict any_y = any + n;
  std::uint32_t* __restrict any_z = any + 2 * n;
  std::fill_n(any, 2 * n + words, 0u);
  for (int x = 0; x < n; ++x) {
    const std::uint32_t* slab = mask + std::size_t(x) * n * words;
    std::uint32_t sx = 0;
    if (words == 1) {
      for (int y = 0; y < n; ++y) {
        sx |= slab[y];
        any_y[y] |= slab[y];
      }
      any_z[0] |= sx;
    } else {
      for (int y = 0; y < n; ++y) {
        std::uint32_t sy = 0;
        for (int i = 0; i < words; ++i) {
          sy |= slab[y * words + i];
          any_z[i] |= slab[y * words + i];
        }
        any_y[y] |= sy;
        sx |= sy;
      }
    }
    any_x[x] = sx;
  }
  for (int a = 0; a < 3; ++a) lo[a] = n, hi[a] = -1;
  for (int a = 0; a < 2; ++a)
    for (int x = 0; x < n; ++x)
      if ((a ? any_y : any_x)[x]) lo[a] = std::min(lo[a], x), hi[a] = x;
  for (int i = 0; i < words; ++i)
    if (any_z[i]) {
      lo[2] = std::min(lo[2], 32 * i + __builtin_ctz(any_z[i]));
      hi[2] = 32 * i + 31 - __builtin_clz(any_z[i]);
    }
}

double sum_partials(const double* part) {
  double s = 0;
  for (int j = 0; j < kPartials; ++j) s += part[j];
  return s;
}

}  // namespace

// Backward of grid m into its own accumulators (slot 0: object m, then G.reach), from the
// per-voxel values of pass 1 and the loss coefficients of grid m.
static void backward_grid(const CollisionScene& s, CollisionWorkspace::Grid& G, int m,
                          const kernels::LossCoefficients& c) {
  const std::int32_t b = s.offsets[m];
  const std::int32_t count = G.count, padded = round_up(count, kPartials);
  G.acc.assign((G.reach.size() + 1) * 12, 0.0);
  LineVector<float>* t = G.tmpf;
  const std::int32_t P = s.offsets[m + 1] - b;
  ensure(G.rows, 8 * std::size_t(P));  // (filled by the AVX2 pass only)
  const std::int32_t no = HWY_DYNAMIC_DISPATCH(VoxelPass2)({count,
                                                            padded,
                                                            s.mode.dense,
                                                            s.grids[m].pitch,
                                                            float(c.a),
                                                            float(c.b),
                                                            float(c.c),
                                                            G.vq.data(),
                                                            G.vqo.data(),
                                                            G.occ.data(),
                                                            G.win.data(),
                                                            G.wsurf.data(),
                                                            G.noentry.data(),
                                                            G.selfv.data(),
                                                            G.dist.data(),
                                                            G.vc[0].data(),
                                                            G.vc[1].data(),
                                                            G.vc[2].data(),
                                                            G.lsx.data(),
                                                            G.lsy.data(),
                                                            G.lsz.data(),
                                                            &s.px[b],
                                                            &s.py[b],
                                                            &s.pz[b],
                                                            G.lox.data(),
                                                            G.loy.data(),
                                                            G.loz.data(),
                                                            t[0].data(),
                                                            t[1].data(),
                                                            t[2].data(),
                                                            t[3].data(),
                                                            t[4].data(),
                                                            t[5].data(),
                                                            t[6].data(),
                                                            t[7].data(),
                                                            t[8].data(),
                                                            G.tmpi.data(),
                                                            P,
                                                            G.rows.data()});
  // this object's points: 16 partial sums per accumulator, then summed in order
  double part[12][kPartials] = {};
  const float* gv[3] = {t[0].data(), t[1].data(), t[2].data()};
  const float* mv[3] = {t[3].data(), t[4].data(), t[5].data()};
  HWY_DYNAMIC_DISPATCH(Accumulate12)(gv, mv, padded, part);
  for (int i = 0; i < 12; ++i) G.acc[i] = sum_partials(part[i]);
  // the other objects' points, in voxel order
  HWY_DYNAMIC_DISPATCH(AccumulateOthers)
  (t[6].data(), t[7].data(), t[8].data(), G.tmpi.data(), G.oslot.data(), G.oid.data(), s.hom.data(),
   no, G.acc.data());
}

// Coefficients of object m's terms for the per-object mean (batch sums: see collision_loss).
static kernels::LossCoefficients mean_coefficients(const kernels::LossSums& S, int N) {
  kernels::LossCoefficients c;
  if (S.pos_den > 0) {
    c.a = 1.0 / (S.pos_den * N);
    c.b = -S.pos_num / (S.pos_den * S.pos_den * N);
  }
  if (S.neg_den > 0) c.c = -1.0 / (S.neg_den * N);
  return c;
}

void layout_scene(CollisionScene& s) {
  const std::size_t P = s.px.size();
  s.hom.resize(4 * P);
  s.w_pair.resize(P);
  const int B = CollisionScene::kCullBlock;
  s.block_offsets.assign(s.N + 1, 0);
  for (int n = 0; n < s.N; ++n)
    s.block_offsets[n + 1] = s.block_offsets[n] + (s.offsets[n + 1] - s.offsets[n] + B - 1) / B;
  // slack: the vector pass over an object's blocks reads whole vectors (up to lanes - 1 past
  // its last block)
  constexpr std::size_t kBlockSlack = 16;
  static_assert(HWY_MAX_BYTES / sizeof(double) <= kBlockSlack, "block slack < a double vector");
  const std::size_t nb = std::size_t(s.block_offsets[s.N]) + kBlockSlack;
  for (int a = 0; a < 3; ++a)
    for (auto* v : {&s.block_c[a], &s.block_e[a], &s.block_m[a]}) v->assign(nb, 0.0);
}

void finish_object(CollisionScene& s, int n, bool packed) {
  const float* p[3] = {s.px.data(), s.py.data(), s.pz.data()};
  for (std::int32_t q = s.offsets[n]; !packed && q < s.offsets[n + 1]; ++q) {
    const float pair[2] = {s.w_in[q], s.w_surf[q]};
    std::memcpy(&s.w_pair[q], pair, sizeof(double));
    s.hom[4 * std::size_t(q)] = 1.0f;
    for (int a = 0; a < 3; ++a) s.hom[4 * std::size_t(q) + 1 + a] = p[a][q];
  }
  const int B = CollisionScene::kCullBlock;
  std::int32_t bl = s.block_offsets[n];
  for (std::int32_t b = s.offsets[n]; b < s.offsets[n + 1]; b += B, ++bl) {
    const std::int32_t e = std::min(b + B, s.offsets[n + 1]);
    float lo[3], hi[3];
    for (int a = 0; a < 3; ++a) lo[a] = hi[a] = p[a][b];
    for (std::int32_t q = b; q < e; ++q)
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], p[a][q]);
        hi[a] = std::max(hi[a], p[a][q]);
      }
    for (int a = 0; a < 3; ++a) {
      const double c = 0.5 * (double(lo[a]) + hi[a]), ext = 0.5 * (double(hi[a]) - lo[a]);
      s.block_c[a][bl] = c;
      s.block_e[a][bl] = ext;
      s.block_m[a][bl] = std::fabs(c) + ext;
    }
  }
}

void CollisionWorkspace::prepare(const CollisionScene& s) {
  grids.resize(s.N);
  // one scratch set per grid at most (allocated when first used)
  while (scratch.size() < static_cast<std::size_t>(s.N))
    scratch.push_back(std::make_unique<Scratch>());
}

CollisionWorkspace::Scratch& CollisionWorkspace::acquire(int n) {
  for (auto& p : scratch) {
    bool expected = false;
    if (!p->busy.compare_exchange_strong(expected, true, std::memory_order_acquire)) continue;
    Scratch& S = *p;
    if (S.n != n || S.dirty) {
      // slack past the last voxel: vector rows of the scatter read and write (unchanged) a few
      // lanes past the window
      const std::size_t nv = std::size_t(n) * collision_detail::key_slab(n) + kSlack;
      S.n = n;
      S.words = (n + 31) / 32;
      S.key_self.assign(nv, collision_detail::kEmptyKey);
      S.key_other.assign(nv, collision_detail::kEmptyKey);
      const std::size_t nb = std::size_t(n) * n * S.words;
      for (auto* b : {&S.centre_self, &S.touch, &S.inside, &S.need, &S.tmp})
        b->assign(nb, 0);
      S.dirty = false;
    }
    return S;
  }
  // unreachable: each of the N grid tasks holds at most one set
  return *scratch.front();
}

double collision_loss(const CollisionScene& s, const double* poses, double* grad,
                      kernels::LossSums* sums, CollisionWorkspace& ws) {
  const int N = s.N;
  ws.prepare(s);
  const kernels::VoxelizeMode mode = s.mode;
  const int h = mode.half_window();
  // 1. Rotation and translation of every object (float, as the kernels; the translation in the
  // scene frame).
  std::vector<collision_detail::Frame> pose(N);
  for (int n = 0; n < N; ++n) {
    const float q[4] = {float(poses[7 * n]), float(poses[7 * n + 1]), float(poses[7 * n + 2]),
                        float(poses[7 * n + 3])};
    kernels::rotation_from_quaternion(q, pose[n].R);
    for (int a = 0; a < 3; ++a) pose[n].t[a] = float(poses[7 * n + 4 + a] - s.shift[a]);
  }

  // 2. Per grid: voxelize this object and the others that matter, loss sums, backward inputs.
  // The grid tasks are taken from one queue, longest first by their times in the previous call
  // (in a refinement, poses change little between iterations): the last task to finish is then a
  // short one, where a fixed split left one thread idle for up to a long task's time. The order
  // changes which thread and scratch set run a grid, never a result (a workspace handed to
  // another scene of as many objects just starts from that scene's order).
  std::vector<int>& order = ws.order;
  if (order.size() != static_cast<std::size_t>(N)) {
    order.resize(N);
    for (int m = 0; m < N; ++m) order[m] = m;
    ws.task_seconds.assign(N, 0.0);
  } else {
    std::stable_sort(order.begin(), order.end(),
                     [&](int a, int b) { return ws.task_seconds[a] > ws.task_seconds[b]; });
  }
  std::atomic<int> next_task{0};
  const auto grid_task =
      [&](const int m) {
        const auto started = std::chrono::steady_clock::now();
        struct Timer {
          double& seconds;
          std::chrono::steady_clock::time_point start;
          ~Timer() {
            seconds =
                std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
          }
        } timer{ws.task_seconds[m], started};
        const VoxGrid& g = s.grids[m];
        CollisionWorkspace::Scratch& X = ws.acquire(g.n);
        struct Release {
          CollisionWorkspace& ws;
          CollisionWorkspace::Scratch& X;
          ~Release() { ws.release(X); }
        } release{ws, X};
        // The per-object mean differentiates the grid within this task: its lists and points
        // then live in the scratch set (a few sets, which stay in cache, instead of one per
        // grid); the batch sums keep them in the grid's own set for step 4.
        CollisionWorkspace::Grid& G = s.batch_sum ? ws.grids[m] : X.work;
        X.dirty = true;  // until the grids are reset below
        const int n = g.n, words = X.words;
        const std::size_t nb = std::size_t(n) * n * words;
        const std::int32_t b = s.offsets[m], P = s.offsets[m + 1] - b;
        collision_detail::Frame f = pose[m];
        f.g = g;
        // this object
        for (auto* v : {&G.lsx, &G.lsy, &G.lsz}) ensure(*v, std::size_t(P) + kSlack);
        HWY_DYNAMIC_DISPATCH(ToIndexSpace)
        (&s.px[b], &s.py[b], &s.pz[b], P, f, G.lsx.data(), G.lsy.data(), G.lsz.data());
        auto scatter =
            mode.dense ? HWY_DYNAMIC_DISPATCH(ScatterDense) : HWY_DYNAMIC_DISPATCH(ScatterWindowed);
        ensure(X.scatter_tmp,
               collision_detail::kScatterArrays * collision_detail::scatter_stride(P));
        const float* w_in = &s.w_in[b];
        // centres of all points, and of those with inside weight (X.inside)
        scatter(G.lsx.data(), G.lsy.data(), G.lsz.data(), P, g, X.key_self.data(),
                X.centre_self.data(), words, X.scatter_tmp.data(), w_in, X.inside.data());
        // touched voxels: in the centres dilated by h, with an arg-min point
        HWY_DYNAMIC_DISPATCH(Dilate)
        (X.centre_self.data(), X.touch.data(), X.tmp.data(), n, words, h);
        std::size_t bound = 0;  // >= touched voxels: 32 per non-empty mask word
        for (std::size_t i = 0; i < nb; ++i) bound += X.touch[i] ? 32 : 0;
        const std::size_t cap = round_up(static_cast<std::int32_t>(bound), kPartials) + kSlack;
        for (auto* v : {&G.vq, &G.vqo, &G.tmpi}) ensure(*v, cap);
        for (auto& v : G.vc) ensure(v, cap);
        for (auto* v : {&G.occ, &G.win, &G.wsurf, &G.noentry, &G.selfv, &G.dist}) ensure(*v, cap);
        for (auto& v : G.tmpf) ensure(v, cap);
        // Voxels whose no-entry value can enter the loss: those with inside weight. Their arg-min
        // point has inside weight and its clamped centre lies within h, so every other point
        // that can reach one has its clamped centre within 2h of an inside point's centre: the
        // mask of those (in X.need, via X.inside) keeps every point that matters. (It may keep a
        // few more, which only reach voxels without inside weight, where they change nothing.)
        std::uint32_t any_in = 0;
        for (std::size_t i = 0; i < nb; ++i) any_in |= X.inside[i];
        const bool any_inside = any_in != 0;
        // other objects whose windows reach an inside voxel
        G.reach.clear();
        std::int32_t kept = 0;
        if (any_inside) {
          // dilating by h twice = dilating by 2h once (a Chebyshev box; clipping to the grid
          // drops nothing, as the grid is convex)
          HWY_DYNAMIC_DISPATCH(Dilate)
          (X.inside.data(), X.need.data(), X.tmp.data(), n, words, 2 * h);
          // bounding box of `need` (voxel indices, inclusive)
          int nlo[3], nhi[3];
          ensure(X.tmp, 2 * std::size_t(n) + words);  // free until the next dilation
          mask_box(X.need.data(), n, words, X.tmp.data(), nlo, nhi);
          for (int o = 0; o < N; ++o) {
            if (o == m) continue;
            const double c[3] = {pose[o].t[0], pose[o].t[1], pose[o].t[2]};
            if (!kernels::sphere_reaches_grid(g, c, s.radius[o], h)) continue;
            const std::int32_t ob = s.offsets[o], OP = s.offsets[o + 1] - ob;
            const std::size_t ocap = std::size_t(kept) + OP + kSlack;
            for (auto* v : {&G.lox, &G.loy, &G.loz}) ensure(*v, ocap);
            ensure(G.oid, ocap);
            ensure(G.oslot, ocap);
            collision_detail::Frame fo = pose[o];
            fo.g = g;
            collision_detail::CullArgs ca;
            ca.first_id = ob;
            ca.slot = static_cast<std::int32_t>(G.reach.size()) + 1;
            ca.need = X.need.data();
            ca.words = words;
            ca.h = h;
            const std::int32_t kept_before = kept;
            // Runs of blocks whose index-space box can hold a point whose clamped centre voxel
            // lies in need's box (BlocksReach); the rest are skipped.
            const std::int32_t nbl = s.block_offsets[o + 1] - s.block_offsets[o];
            ensure(X.block_pass, std::size_t(nbl) / 64 + 2);
            {
              collision_detail::BlockArgs ba;
              for (int a = 0; a < 3; ++a) {
                const std::size_t b0 = s.block_offsets[o];
                ba.c[a] = s.block_c[a].data() + b0;
                ba.e[a] = s.block_e[a].data() + b0;
                ba.m[a] = s.block_m[a].data() + b0;
                ba.lo[a] = nlo[a];
                ba.hi[a] = nhi[a];
              }
              ba.count = nbl;
              ba.pass = X.block_pass.data();
              if (ws.block_culling)
                HWY_DYNAMIC_DISPATCH(BlocksReach)(fo, ba);
              else
                std::fill(X.block_pass.begin(), X.block_pass.end(), ~std::uint64_t{0});
            }
            const std::uint64_t* pass = X.block_pass.data();
            auto cull_run = [&](std::int32_t rb, std::int32_t re) {
              if (re <= rb) return;
              ca.x = &s.px[rb];
              ca.y = &s.py[rb];
              ca.z = &s.pz[rb];
              ca.count = re - rb;
              ca.first_id = rb;
              ca.lx = G.lox.data() + kept;
              ca.ly = G.loy.data() + kept;
              ca.lz = G.loz.data() + kept;
              ca.id = G.oid.data() + kept;
              ca.slot_out = G.oslot.data() + kept;
              kept += HWY_DYNAMIC_DISPATCH(CullPoints)(fo, ca);
            };
            std::int32_t run_b = ob, run_e = ob;
            for (std::int32_t bl = 0; bl < nbl; ++bl) {
              const std::int32_t pb = ob + bl * CollisionScene::kCullBlock;
              const std::int32_t pe = std::min(pb + CollisionScene::kCullBlock, ob + OP);
              if ((pass[bl / 64] >> (bl % 64)) & 1u) {
                if (run_e != pb) {
                  cull_run(run_b, run_e);
                  run_b = pb;
                }
                run_e = pe;
              }
            }
            cull_run(run_b, run_e);
            if (kept > kept_before) G.reach.push_back(o);
          }
          if (kept > 0) {
            ensure(X.scatter_tmp,
                   collision_detail::kScatterArrays * collision_detail::scatter_stride(kept));
            scatter(G.lox.data(), G.loy.data(), G.loz.data(), kept, g, X.key_other.data(),
                    nullptr, words, X.scatter_tmp.data(), nullptr, nullptr);
          }
        }
        // the touched voxels and their per-voxel values (list padded to kPartials with zeros);
        // the self keys go back to empty
        collision_detail::ListPass1Args la;
        la.n = n;
        la.words = words;
        la.dense = mode.dense;
        la.touch = X.touch.data();
        la.key_self = X.key_self.data();
        la.key_other = X.key_other.data();
        la.w_in = w_in;
        la.w_surf = &s.w_surf[b];
        la.w_pair = &s.w_pair[b];
        la.self = s.self[m];
        la.other = s.other[m];
        la.free = s.free[m];
        la.vq = G.vq.data();
        la.vqo = G.vqo.data();
        la.cx = G.vc[0].data();
        la.cy = G.vc[1].data();
        la.cz = G.vc[2].data();
        la.occ = G.occ.data();
        la.win = G.win.data();
        la.wsurf = G.wsurf.data();
        la.noentry = G.noentry.data();
        la.selfv = G.selfv.data();
        la.dist = G.dist.data();
        const std::int32_t count = HWY_DYNAMIC_DISPATCH(ListPass1)(la);
        const std::int32_t padded = round_up(count, kPartials);
        std::fill(G.vq.begin() + count, G.vq.begin() + padded, 0);
        std::fill(G.vqo.begin() + count, G.vqo.begin() + padded, kernels::kNoPoint);
        for (auto& v : G.vc) std::fill(v.begin() + count, v.begin() + padded, 0.0f);
        for (auto* v : {&G.occ, &G.win, &G.wsurf, &G.noentry, &G.selfv, &G.dist})
          std::fill(v->begin() + count, v->begin() + padded, 0.0f);
        G.count = count;
        double part[3][kPartials] = {};
        // num+ = sum (occ win) noentry, den+ = sum occ win, num- = sum (occ wsurf) self
        HWY_DYNAMIC_DISPATCH(AccumulateLossSums)
        (G.occ.data(), G.win.data(), G.noentry.data(), G.wsurf.data(), G.selfv.data(), padded,
         part);
        kernels::LossSums& S = G.sums;
        S = kernels::LossSums{};
        S.pos_num = sum_partials(part[0]);
        S.pos_den = sum_partials(part[1]);
        S.neg_num = sum_partials(part[2]);
        S.neg_den = s.self_sum[m];
        if (grad && !s.batch_sum) backward_grid(s, G, m, mean_coefficients(S, N));
        if (&G != &ws.grids[m]) {
          // what steps 3 and 5 read
          CollisionWorkspace::Grid& T = ws.grids[m];
          T.sums = G.sums;
          T.count = G.count;
          std::swap(T.acc, G.acc);
          std::swap(T.reach, G.reach);
        }
        // back to empty grids: the self keys were emptied by the listing; the other objects'
        // keys are emptied over the rows their scatter wrote (its per-point arrays are still in
        // X.scatter_tmp)
        if (kept > 0)
          (mode.dense ? HWY_DYNAMIC_DISPATCH(UnscatterDense)
                      : HWY_DYNAMIC_DISPATCH(UnscatterWindowed))(
              G.lox.data(), G.loy.data(), G.loz.data(), kept, g, X.key_other.data(),
              X.scatter_tmp.data());
        std::fill_n(X.centre_self.data(), nb, 0u);
        std::fill_n(X.inside.data(), nb, 0u);
        X.dirty = false;
      };
  parallel_for(
      std::min<std::int64_t>(N, thread_count()),
      [&](std::int64_t) {
        for (int i; (i = next_task.fetch_add(1, std::memory_order_relaxed)) < N;)
          grid_task(order[i]);
      },
      1);

  // 3. Loss and its coefficients.
  double loss = 0;
  std::vector<kernels::LossCoefficients> coef(N);
  if (s.batch_sum) {
    kernels::LossSums T;
    for (int m = 0; m < N; ++m) {
      T.pos_num += ws.grids[m].sums.pos_num;
      T.pos_den += ws.grids[m].sums.pos_den;
      T.neg_num += ws.grids[m].sums.neg_num;
      T.neg_den += ws.grids[m].sums.neg_den;
    }
    kernels::LossCoefficients c;
    if (T.pos_den > 0) {
      loss += T.pos_num / T.pos_den;
      c.a = 1.0 / T.pos_den;
      c.b = -T.pos_num / (T.pos_den * T.pos_den);
    }
    if (T.neg_den > 0) {
      loss -= T.neg_num / T.neg_den;
      c.c = -1.0 / T.neg_den;
    }
    for (int m = 0; m < N; ++m) coef[m] = c;
  } else {
    for (int m = 0; m < N; ++m) {
      const kernels::LossSums& S = ws.grids[m].sums;
      if (S.pos_den > 0) loss += S.pos_num / S.pos_den / N;
      if (S.neg_den > 0) loss -= S.neg_num / S.neg_den / N;
      coef[m] = mean_coefficients(S, N);
    }
  }
  if (sums)
    for (int m = 0; m < N; ++m) sums[m] = ws.grids[m].sums;
  if (!grad) return loss;

  // 4. Backward per grid into its own accumulators (done in step 2 for the per-object mean,
  // whose coefficients depend on the grid's own sums only).
  if (s.batch_sum)
    parallel_for(
        N, [&](std::int64_t m) { backward_grid(s, ws.grids[m], static_cast<int>(m), coef[m]); }, 1);

  // 5. Sum accumulators over grids (grid order), chain to quaternion and translation.
  std::vector<double> total(12 * std::size_t(N), 0.0);
  for (int m = 0; m < N; ++m) {
    const CollisionWorkspace::Grid& G = ws.grids[m];
    for (int i = 0; i < 12; ++i) total[12 * m + i] += G.acc[i];
    for (std::size_t r = 0; r < G.reach.size(); ++r)
      for (int i = 0; i < 12; ++i) total[12 * G.reach[r] + i] += G.acc[12 * (r + 1) + i];
  }
  for (int n = 0; n < N; ++n) {
    const double* acc = &total[12 * n];
    const double q[4] = {poses[7 * n], poses[7 * n + 1], poses[7 * n + 2], poses[7 * n + 3]};
    double gq[4] = {0, 0, 0, 0};
    kernels::quaternion_gradient(q, acc + 3, gq);
    for (int i = 0; i < 4; ++i) grad[7 * n + i] = gq[i];
    for (int i = 0; i < 3; ++i) grad[7 * n + 4 + i] = acc[i];
  }
  return loss;
}

namespace {
// The scalar arg-min voxelization of the standalone voxelize / voxelize_backward: per voxel the
// smallest squared distance (kFar where no point reaches) and its point (kNoPoint).
void argmin_grid(const float* points, std::int64_t ps, std::int64_t n, const VoxGrid& g,
                 kernels::VoxelizeMode mode, std::vector<float>& d2,
                 std::vector<std::int32_t>& arg) {
  const std::int64_t nv = voxels(g);
  d2.assign(static_cast<std::size_t>(nv), kFar);
  arg.assign(static_cast<std::size_t>(nv), kNoPoint);
  for (std::int64_t q = 0; q < n; ++q) {
    float l[3];
    kernels::continuous_index(g, points[q * ps], points[q * ps + 1], points[q * ps + 2], l);
    kernels::for_each_window_voxel(g, mode, l, [&](int k, float dd) {
      kernels::argmin_update(d2.data(), arg.data(), k, dd, static_cast<std::int32_t>(q));
    });
  }
}
}  // namespace

void voxelize(const float* points, std::int64_t ps, std::int64_t n, const float* w_in,
              const float* w_surf, const VoxGrid& g, kernels::VoxelizeMode mode, float* grid,
              float* surface, float* inside) {
  const std::int64_t nv = voxels(g);
  std::vector<float> d2;
  std::vector<std::int32_t> arg;
  argmin_grid(points, ps, n, g, mode, d2, arg);
  parallel_for(nv, [&](std::int64_t k) {
    const std::int32_t q = arg[k];
    const float occ = kernels::occupancy_from_argmin(d2[k], q, mode);
    grid[k] = occ;
    if (surface) surface[k] = q == kNoPoint ? 0.0f : occ * w_surf[q];
    if (inside) inside[k] = q == kNoPoint ? 0.0f : occ * w_in[q];
  });
}

void voxelize_backward(const float* points, std::int64_t ps, std::int64_t n, const float* w_in,
                       const float* w_surf, const VoxGrid& g, kernels::VoxelizeMode mode,
                       const float* g_grid, const float* g_surface, const float* g_inside,
                       float* grad, std::int64_t gs) {
  std::vector<float> d2;
  std::vector<std::int32_t> arg;
  argmin_grid(points, ps, n, g, mode, d2, arg);
  // Gather: each point sums over its own window the voxels whose arg-min it is (no atomics).
  parallel_for(n, [&](std::int64_t q) {
    float l[3], gp[3] = {0, 0, 0};
    kernels::continuous_index(g, points[q * ps], points[q * ps + 1], points[q * ps + 2], l);
    kernels::for_each_window_voxel(g, mode, l, [&](int k, float) {
      if (arg[k] != q) return;
      float up = g_grid ? g_grid[k] : 0.0f;
      if (g_surface) up += g_surface[k] * w_surf[q];
      if (g_inside) up += g_inside[k] * w_in[q];
      kernels::occupancy_point_gradient(g, mode, l, k, up, gp);
    });
    for (int a = 0; a < 3; ++a) grad[q * gs + a] = gp[a];
  });
}

}  // namespace cpu
}  // namespace pilekit
#endif  // HWY_ONCE
