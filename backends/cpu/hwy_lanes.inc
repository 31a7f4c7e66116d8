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
