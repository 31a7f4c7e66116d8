// The lane primitives of kernels/lanes.hpp over Highway vectors and masks, for the lane-generic
// kernels (kernels/*_lanes.inc). Include it inside each Highway target namespace (after
// `namespace hn = hwy::HWY_NAMESPACE;`), before the .inc files. Highway's per-target include
// guard: once per target, however many .inc files include it.
#if defined(PILEKIT_CPU_HWY_LANES_INC) == defined(HWY_TARGET_TOGGLE)
#ifdef PILEKIT_CPU_HWY_LANES_INC
#undef PILEKIT_CPU_HWY_LANES_INC
#else
#define PILEKIT_CPU_HWY_LANES_INC
#endif
/// hn::Iota with a first lane known only at run time: Highway 1.0's Iota writes the lanes to an
/// array on the stack and loads them as one vector, which in a loop costs a failed
/// store-to-load forward per call; Iota(d, 0) folds to a constant.
template <class D, typename T>
HWY_INLINE hn::Vec<D> IotaFrom(D d, T first) {
  return hn::Add(hn::Iota(d, 0), hn::Set(d, static_cast<hn::TFromD<D>>(first)));
}
/// float -> int32 (truncation) for lanes the caller knows to be in int32 range, e.g. indices it
/// has bounds-checked and zeroed elsewhere. On AVX2 one vcvttps2dq: Highway 1.0's ConvertTo adds
/// a saturation fix-up for out-of-range lanes (four more instructions, with a blend), which in
/// the collision loss's per-point passes measured 3-4 % of the whole loss on Zen 3.
/// AVX-512 targets (not on the machines that measured this) likewise, for 512- and 256-bit
/// vectors.
template <class DI, class VF>
HWY_INLINE hn::Vec<DI> ConvertInRange(DI di, VF v) {
#if HWY_ARCH_X86 && HWY_TARGET <= HWY_AVX3
  if constexpr (sizeof(v.raw) == 64) {
    return hn::Vec<DI>{_mm512_cvttps_epi32(v.raw)};
  } else if constexpr (sizeof(v.raw) == 32) {
    return hn::Vec<DI>{_mm256_cvttps_epi32(v.raw)};
  } else {
    return hn::ConvertTo(di, v);
  }
#elif HWY_TARGET == HWY_AVX2
  static_assert(sizeof(v.raw) == 32, "AVX2: whole 256-bit vectors");
  (void)di;
  return hn::Vec<DI>{_mm256_cvttps_epi32(v.raw)};
#else
  return hn::ConvertTo(di, v);
#endif
}
// Compress of 32-bit lanes without Highway 1.0.3's per-call table copy. On AVX2, SSE4 and SSSE3,
// Highway 1.0.3 (Debian 12's libhwy) declares the Compress index tables as non-static constexpr
// locals; indexed at run time, GCC rebuilds them on the stack on every call (1 KiB on AVX2,
// 256 bytes on SSE4, a `rep movsq` each time; google/highway#1139, fixed in 1.0.4). On an AMD
// Zen 3 that copy was two thirds of the TSDF's block finding. PkCompress keeps the same
// nibble-packed permutation (lane l of entry m: the l-th set lane of mask m, then the clear
// lanes, in order) in a static table, broadcasts the entry and shifts each lane's nibble out.
// Other targets (AVX-512's native compress, EMU128, scalar) and other lane sizes use Highway's.
#undef PILEKIT_HWY_TABLE_COMPRESS
#if HWY_TARGET == HWY_AVX2 || HWY_TARGET == HWY_SSE4 || HWY_TARGET == HWY_SSSE3
#define PILEKIT_HWY_TABLE_COMPRESS 1
struct PkCompressTable {
  std::uint32_t packed[256];
  constexpr PkCompressTable() : packed() {
    for (unsigned m = 0; m < 256; ++m) {
      std::uint32_t p = 0;
      unsigned n = 0;
      for (unsigned set = 2; set-- > 0;)  // the set lanes first, then the clear ones
        for (unsigned l = 0; l < 8; ++l)
          if (((m >> l) & 1u) == set) p |= l << (4 * n++);
      packed[m] = p;
    }
  }
};
static constexpr PkCompressTable kPkCompressTable{};
#else
#define PILEKIT_HWY_TABLE_COMPRESS 0
#endif

/// Whether PkCompress and PkCompressStore use kPkCompressTable for vectors of D: whole vectors of
/// 32-bit lanes on the table targets.
template <class D>
constexpr bool PkTableCompress() {
#if PILEKIT_HWY_TABLE_COMPRESS
  return sizeof(hn::TFromD<D>) == 4 && hn::MaxLanes(D()) * 4 == HWY_MAX_BYTES;
#else
  return false;
#endif
}

/// hn::Compress: the lanes of m first, in order (what the other lanes hold differs by target).
template <class V, class M>
HWY_INLINE V PkCompress(V v, M m) {
#if PILEKIT_HWY_TABLE_COMPRESS
  using D = hn::DFromV<V>;
  if constexpr (PkTableCompress<D>()) {
    const D d;
    const hn::RebindToUnsigned<D> du;
    std::uint8_t bits[8] = {0};
    hn::StoreMaskBits(d, m, bits);
    const auto packed = hn::Set(du, kPkCompressTable.packed[bits[0]]);
    const auto idx = hn::And(packed >> hn::ShiftLeft<2>(hn::Iota(du, 0)), hn::Set(du, 7));
    return hn::TableLookupLanes(v, hn::IndicesFromVec(d, idx));
  } else {
    return hn::Compress(v, m);
  }
#else
  return hn::Compress(v, m);
#endif
}

/// hn::CompressStore: stores the lanes of m at p and returns their count. On the table targets
/// it writes a whole vector, as Highway's own CompressStore there does (callers keep a vector
/// of slack past the stored lanes); on the others it is Highway's.
template <class V, class M, class D>
HWY_INLINE std::size_t PkCompressStore(V v, M m, D d, hn::TFromD<D>* p) {
  if constexpr (PkTableCompress<D>()) {
    hn::StoreU(PkCompress(v, m), d, p);
    return hn::CountTrue(d, m);
  } else {
    return hn::CompressStore(v, m, d, p);
  }
}
template <class V>
HWY_INLINE V lane_min(V a, V b) {
  return hn::Min(a, b);
}
template <class V>
HWY_INLINE V lane_max(V a, V b) {
  return hn::Max(a, b);
}
template <class V>
HWY_INLINE V lane_floor(V a) {
  return hn::Floor(a);
}
template <class V>
HWY_INLINE V lane_ceil(V a) {
  return hn::Ceil(a);
}
template <class V>
HWY_INLINE V lane_sqrt(V a) {
  return hn::Sqrt(a);
}
template <class M>
HWY_INLINE M lane_and(M a, M b) {
  return hn::And(a, b);
}
template <class M, class V>
HWY_INLINE V lane_select(M m, V a, V b) {
  return hn::IfThenElse(m, a, b);
}
template <class M>
HWY_INLINE M lane_andnot(M a, M b) {
  return hn::AndNot(a, b);
}
#endif  // PILEKIT_CPU_HWY_LANES_INC
