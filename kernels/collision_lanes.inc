// Lane-generic arithmetic of the occupancy voxelization and the collision loss (KERNEL_SPEC
// section 3): templates on the lane type V (float or double, or a SIMD vector with arithmetic and
// comparison operators) and the primitives of kernels/lanes.hpp. Deliberately no include guard
// and no namespace: kernels/collision_loss.hpp includes it into pilekit::kernels, where the
// scalar functions (occupancy_from_distance, voxel_terms, occupancy_point_gradient, ...: the
// CUDA backend and the CPU's scalar target) are built from it, and the CPU backend includes it
// once more inside each Highway target namespace (after backends/cpu/hwy_lanes.inc), so that its
// vector passes run the very same expressions. Constants come in as lanes. No FMA contraction
// (library build flag): scalar and vector results are equal bit for bit.

/// Windowed occupancy of a distance d in voxels: 1 - d / 2 below the truncation (2), else 0.
/// inv_trunc = 1 / trunc: the truncation is a power of two (kernels::kTruncationVoxels asserts
/// it), so d * inv_trunc is d / trunc exactly, without a division.
template <typename V>
PK_HD V occ_windowed(V d, V zero, V one, V trunc, V inv_trunc) {
  return lane_select(d >= trunc, zero, one - d * inv_trunc);
}
/// Dense occupancy: min(relu(2 - d), 1).
template <typename V>
PK_HD V occ_dense(V d, V zero, V one, V trunc) {
  return lane_min(lane_max(trunc - d, zero), one);
}
/// d occupancy / d distance of the windowed form: -1 / 2 below the truncation, else 0.
template <typename V>
PK_HD V occ_slope_windowed(V d, V zero, V minus_one, V trunc, V inv_trunc) {
  return lane_select(d >= trunc, zero, minus_one * inv_trunc);
}
/// d occupancy / d distance of the dense form: -1 on the ramp 0 < 2 - d < 1, else 0.
template <typename V>
PK_HD V occ_slope_dense(V d, V zero, V one, V minus_one, V trunc) {
  const V r = trunc - d;
  return lane_select(lane_and(r > zero, r < one), minus_one, zero);
}
/// The no-entry value of a voxel: max(nontarget, impenetrable).
template <typename V>
PK_HD V occ_noentry(V nontarget, V impen) {
  return lane_max(nontarget, impen);
}
/// dL / d occupancy of a voxel's own arg-min point for the upstream coefficients a = dL/dnum+,
/// b = dL/dden+, c = dL/dnum-: inside = occ w_in enters num+ (times noentry) and den+, surface =
/// occ w_surf enters num- (times self).
template <typename V>
PK_HD V occ_own_upstream(V w_in, V noentry, V w_surf, V selfv, V a, V b, V c) {
  return w_in * (a * noentry + b) + w_surf * c * selfv;
}
/// dL / d nontarget where the no-entry value came from another object's point.
template <typename V>
PK_HD V occ_other_upstream(V occ, V w_in, V a) {
  return a * occ * w_in;
}
/// Distance in voxels between a continuous index and a voxel centre, from the differences.
template <typename V>
PK_HD V occ_window_distance(V dx, V dy, V dz) {
  return lane_sqrt(dx * dx + dy * dy + dz * dz);
}
/// The factor of (dx, dy, dz) in d occupancy / d p (world metres) times the upstream value:
/// upstream * slope / (d * pitch); the callers skip d = 0 and slope = 0.
template <typename V>
PK_HD V occ_gradient_factor(V upstream, V slope, V d, V pitch) {
  return upstream * slope / (d * pitch);
}

/// Per-point weights from the signed distance (positive inside): v = sdf + offset, and `max_in`
/// the largest max(v, 0) of the object's points. Inside weight max(v, 0) / max_in (0 when no
/// point is inside), surface weight 1 - inside weight where v >= 0, else 0.
template <typename V>
PK_HD V sdf_inside_weight(V v, V max_in, V zero) {
  return lane_select(max_in > zero, lane_select(v > zero, v, zero) / max_in, zero);
}
template <typename V>
PK_HD V sdf_surface_weight(V v, V w_in, V zero, V one) {
  return lane_select(v >= zero, one - w_in, zero);
}
