// Lane-generic choices of one 3-D DDA step (kernels::OccDda, OctoMap's rules): templates on the
// lane type V (float, or a SIMD vector with comparison operators) and the mask primitives of
// kernels/lanes.hpp. Deliberately no include guard and no namespace: kernels/occupancy.hpp
// includes it into pilekit::kernels, where OccDda::next is built from it (CPU scalar walks, CUDA,
// the reference), and the CPU's lane walks include it once more inside each Highway target
// namespace (backends/cpu/occ_dda_lanes.inc, after backends/cpu/hwy_lanes.inc).

/// The step crosses the x boundary: tx < ty and tx < tz.
template <typename V>
PK_HD auto occ_dda_steps_x(V tx, V ty, V tz) {
  return lane_and(tx < ty, tx < tz);
}
/// The step crosses the y boundary: not tx < ty, and ty < tz. Otherwise (neither x nor y) z.
template <typename V>
PK_HD auto occ_dda_steps_y(V tx, V ty, V tz) {
  return lane_andnot(tx < ty, ty < tz);
}
/// The walk ends after this step: every next boundary lies past the segment's end (t > one).
template <typename V>
PK_HD auto occ_dda_past_end(V tx, V ty, V tz, V one) {
  return lane_min(lane_min(tx, ty), tz) > one;
}
