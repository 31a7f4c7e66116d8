// Exact ray carving with SIMD lanes = rays (Highway, runtime dispatch). Each lane runs OccDda's
// stepping (same float operations, same axis choice, same stopping rule) on its own ray and takes
// the chunk's next ray when its ray ends. The voxels the lanes step into are recorded in the
// task's own bit set (CarveLocal, one bit per voxel, by cell of the window over the rays' blocks:
// the cell is vector arithmetic, so one gather reads all lanes' bits), the lanes whose voxel is
// not yet set are queued and set in batches with plain stores (no atomic read-modify-write, the
// set is the task's alone). occupancy_insert_points merges the tasks' sets afterwards into the
// shared claim bits, looking each cell's block up once, so each voxel is claimed once, after the
// hits. Voxels outside the window are claimed one by one after a hash lookup. The set of voxels
// is the one OccDda's scalar loop emits, so the update is the same.

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/occupancy_carve_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <algorithm>
#include <cstdint>
#include <vector>

#include "backends/cpu/occupancy_cpu.hpp"
#include "kernels/occupancy.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;
#include "backends/cpu/occ_dda_lanes.inc"

namespace {

constexpr std::uint64_t kMiss = 2;
constexpr int kMaxLanes = 16;
constexpr std::size_t kPending = 512;

/// Claims storage voxel v (block b, offset off) for a miss; appends it to out when first.
inline void claim_miss(std::uint64_t* bits, std::int64_t b, int off,
                       std::vector<std::int64_t>& out) {
  std::uint64_t* w = bits + b * kOccBlockWords + (off >> 5);
  const int sh = (off & 31) * 2;
  if ((__atomic_load_n(w, __ATOMIC_RELAXED) >> sh) & 3) return;
  if (((__atomic_fetch_or(w, kMiss << sh, __ATOMIC_RELAXED) >> sh) & 3) == 0)
    out.push_back(b * kernels::kOccBlockVoxels + off);
}

/// Claims voxel key k (start and end voxels); sparse voxels without a block go to overflow.
inline void claim_key(const OccupancyStore& s, std::uint64_t* bits, const int k[3],
                      bool overflow_ok, std::vector<std::int64_t>& out,
                      std::vector<std::int64_t>& overflow) {
  constexpr int S = kernels::kOccBlockShift;
  const std::int64_t b = s.block_index(k[0] >> S, k[1] >> S, k[2] >> S);
  if (b < 0) {
    if (overflow_ok && !s.dense) overflow.insert(overflow.end(), {k[0], k[1], k[2]});
    return;
  }
  claim_miss(bits, b, kernels::occ_voxel_offset(k[0], k[1], k[2]), out);
}

}  // namespace

void CarveRays(const OccupancyStore& s, const BlockWindow& win, std::uint64_t* bits,
               CarveLocal& local, const float* o, const float* q1, const std::uint8_t* hit,
               std::int64_t begin, std::int64_t end, std::vector<std::int64_t>& out,
               std::vector<std::int64_t>& overflow) {
  constexpr int S = kernels::kOccBlockShift, E = kernels::kOccBlockEdge - 1;
  const hn::CappedTag<float, kMaxLanes> df;
  const hn::RebindToSigned<decltype(df)> di;
  const hn::RebindToUnsigned<decltype(df)> du;
  using VF = hn::Vec<decltype(df)>;
  using VI = hn::Vec<decltype(di)>;
  using MI = hn::Mask<decltype(di)>;
  const int N = static_cast<int>(hn::Lanes(df));
  std::uint32_t* lw = local.words.data();
  std::uint8_t* touched = local.touched.data();

  // Scratch for the scalar parts: voxel keys of some lanes.
  alignas(64) std::int32_t kx[kMaxLanes], ky[kMaxLanes], kz[kMaxLanes];
  // Bit l set when lane l of m is true.
  auto lanes_of = [&](MI m) {
    std::uint8_t b[8] = {0};
    hn::StoreMaskBits(di, m, b);
    return static_cast<std::uint32_t>(b[0]) | (static_cast<std::uint32_t>(b[1]) << 8);
  };
  std::int64_t next = begin;
  // The chunk's next ray that has a voxel to step to, in d (claiming its start voxel and, for
  // an instance end point in the background, its end voxel); false when the chunk has none left.
  auto refill = [&](kernels::OccDda& d) {
    while (next < end) {
      const std::int64_t i = next++;
      const float* q = q1 + 3 * i;
      if (hit[i] == 2) {
        const int ke[3] = {kernels::occ_floor(q[0]), kernels::occ_floor(q[1]),
                           kernels::occ_floor(q[2])};
        claim_key(s, bits, ke, false, out, overflow);
      }
      d.init(o, q);
      if (!d.pending) continue;
      const int k0[3] = {d.kx, d.ky, d.kz};
      claim_key(s, bits, k0, true, out, overflow);
      if (d.budget <= 0) continue;
      return true;
    }
    return false;
  };
  // Queue of window voxel indices (cell * 512 + offset) still to set in `local`; kMaxLanes of
  // slack for CompressStore, which may write a whole vector.
  alignas(64) std::int32_t pend[kPending + kMaxLanes];
  std::size_t pend_n = 0;
  auto flush = [&] {
    for (std::size_t j = 0; j < pend_n; ++j) {
      const std::int32_t c = pend[j] >> (3 * S), off = pend[j] & (kernels::kOccBlockVoxels - 1);
      lw[(c << CarveLocal::kWordShift) + (off >> 5)] |= std::uint32_t{1} << (off & 31);
      if (!touched[c]) {
        touched[c] = 1;
        local.list.push_back(c);
      }
    }
    pend_n = 0;
  };

  const VI zero = hn::Zero(di), one = hn::Set(di, 1), m1 = hn::Set(di, -1), e7 = hn::Set(di, E);
  const VF f1 = hn::Set(df, 1.0f);
  const VI wx0 = hn::Set(di, win.lo[0]), wy0 = hn::Set(di, win.lo[1]), wz0 = hn::Set(di, win.lo[2]);
  const VI wnx = hn::Set(di, win.n[0]), wny = hn::Set(di, win.n[1]), wnz = hn::Set(di, win.n[2]);
  // Lane state (budget <= 0: the lane has no ray), filled lane by lane in registers.
  VF vtx = hn::Zero(df), vty = vtx, vtz = vtx, vdx = vtx, vdy = vtx, vdz = vtx;
  VI vkx = zero, vky = zero, vkz = zero, vex = zero, vey = zero, vez = zero;
  VI vsx = zero, vsy = zero, vsz = zero, vb = zero;
  const VI lane = hn::Iota(di, 0);
  kernels::OccDda d;
  for (int l = 0; l < N && refill(d); ++l)
    OccDdaSetLane(di, hn::Eq(lane, hn::Set(di, l)), d, vtx, vty, vtz, vdx, vdy, vdz, vkx, vky, vkz,
                  vex, vey, vez, vsx, vsy, vsz, vb);
  for (;;) {
    MI active = hn::Gt(vb, zero);
    if (!hn::AllTrue(di, active)) {
      // Some lanes are done: give them the chunk's next rays.
      for (std::uint32_t f = lanes_of(hn::Not(active)); f != 0 && refill(d); f &= f - 1)
        OccDdaSetLane(di, hn::Eq(lane, hn::Set(di, static_cast<int>(__builtin_ctz(f)))), d, vtx,
                      vty, vtz, vdx, vdy, vdz, vkx, vky, vkz, vex, vey, vez, vsx, vsy, vsz, vb);
      active = hn::Gt(vb, zero);
      if (hn::AllFalse(di, active)) {
        flush();
        break;
      }
    }
    vb = hn::Sub(vb, one);
    const MI stop = OccDdaStepLanes(di, vtx, vty, vtz, vdx, vdy, vdz, vkx, vky, vkz, vsx, vsy, vsz,
                                    vex, vey, vez, f1);  // occ_dda_lanes.inc
    vb = hn::IfThenElse(stop, zero, vb);
    const MI emit = hn::AndNot(stop, active);
    if (hn::AllFalse(di, emit)) continue;
    const VI bx = hn::ShiftRight<S>(vkx), by = hn::ShiftRight<S>(vky), bz = hn::ShiftRight<S>(vkz);
    // The lane's window cell (a dense store's window is its box: the cell is the block).
    const VI rx = hn::Sub(bx, wx0), ry = hn::Sub(by, wy0), rz = hn::Sub(bz, wz0);
    const MI in = hn::And(
        hn::And(hn::And(hn::Gt(rx, m1), hn::Lt(rx, wnx)), hn::And(hn::Gt(ry, m1), hn::Lt(ry, wny))),
        hn::And(hn::Gt(rz, m1), hn::Lt(rz, wnz)));
    const VI cell = hn::Add((hn::Add(rx * wny, ry)) * wnz, rz);
    const VI off =
        hn::Or(hn::Or(hn::ShiftLeft<2 * S>(hn::And(vkx, e7)), hn::ShiftLeft<S>(hn::And(vky, e7))),
               hn::And(vkz, e7));
    // The lanes' bits in the task's set, by window cell: no block lookup before the gather.
    const MI inside = hn::And(in, emit);
    const VI widx = hn::IfThenElseZero(
        inside, hn::Add(hn::ShiftLeft<CarveLocal::kWordShift>(cell), hn::ShiftRight<5>(off)));
    const auto w = hn::GatherIndex(du, lw, widx);
    const auto sh = hn::BitCast(du, hn::And(off, hn::Set(di, 31)));
    const auto mark = hn::And(w >> sh, hn::Set(du, 1));
    const MI fresh = hn::And(inside, hn::RebindMask(di, hn::Eq(mark, hn::Zero(du))));
    // Voxels not yet in the task's set are queued (no branch on the gather's result, so the
    // walk's steps keep overlapping) and set in batches; a voxel queued twice is set once.
    pend_n += PkCompressStore(hn::Add(hn::ShiftLeft<3 * S>(cell), off), fresh, di, pend + pend_n);
    if (pend_n > kPending - N) flush();
    // Lanes outside the window (float drift past its margin, or every lane of a sparse store
    // whose rays' box was too large for a window) are claimed one by one; outside a dense
    // store's box there is no block.
    if (s.dense) continue;
    if (std::uint32_t f = lanes_of(hn::AndNot(in, emit))) {
      hn::Store(vkx, di, kx), hn::Store(vky, di, ky), hn::Store(vkz, di, kz);
      for (; f != 0; f &= f - 1) {
        const int l = __builtin_ctz(f);
        const int k[3] = {kx[l], ky[l], kz[l]};
        claim_key(s, bits, k, true, out, overflow);
      }
    }
  }
}

}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
namespace pilekit {
namespace cpu {

HWY_EXPORT(CarveRays);

void carve_rays(const OccupancyStore& s, const BlockWindow& win, std::uint64_t* bits,
                CarveLocal& local, const float o[3], const float* q1, const std::uint8_t* hit,
                std::int64_t begin, std::int64_t end, std::vector<std::int64_t>& out,
                std::vector<std::int64_t>& overflow) {
  HWY_DYNAMIC_DISPATCH(CarveRays)(s, win, bits, local, o, q1, hit, begin, end, out, overflow);
}

}  // namespace cpu
}  // namespace pilekit
#endif
