// The lane primitives of kernels/lanes.hpp over Highway vectors and masks, for the lane-generic
// kernels (kernels/*_lanes.inc). Deliberately no include guard: include it inside each Highway
// target namespace (after `namespace hn = hwy::HWY_NAMESPACE;`), before the .inc files.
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
