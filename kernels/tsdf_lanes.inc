// Lane-generic TSDF arithmetic (KERNEL_SPEC section 2): templates on the lane type V (float, or
// a SIMD vector with arithmetic and comparison operators) and the primitives of
// kernels/lanes.hpp (lane_min, lane_floor, ...). Deliberately no include guard and no namespace:
// kernels/tsdf.hpp includes it into pilekit::kernels, where the scalar functions (tsdf_observe,
// tsdf_fuse, tsdf_pixel_blocks: the CUDA backend and the reference) are built from it, and the
// CPU backend includes it once more inside each Highway target namespace (after
// backends/cpu/hwy_lanes.inc), so that its vector loops run the very same expressions. Constants
// come in as lanes (a vector caller broadcasts them once per block or row). Each function is one
// expression in a fixed evaluation order; the library is built without FMA contraction, so the
// scalar and the vector results are equal bit for bit.

// ---- integration: voxel -> camera -> pixel -> sdf -> running average ----------------------

/// World coordinate of the centre of the voxel with (float) index i on one axis.
template <typename V>
PK_HD V tsdf_voxel_centre(V i, V origin, V voxel_size, V half) {
  return origin + (i + half) * voxel_size;
}
/// The sum of tsdf_transform_row from its three products p_i = r_i * x_i, in its order (a caller
/// that reuses products across voxels gets the same bits).
template <typename V>
PK_HD V tsdf_transform_sum(V p0, V p1, V p2, V t) {
  return p0 + p1 + p2 + t;
}
/// One coordinate of a rigid transform: row (r0, r1, r2) of the rotation times (x, y, z), plus t.
template <typename V>
PK_HD V tsdf_transform_row(V r0, V r1, V r2, V t, V x, V y, V z) {
  return tsdf_transform_sum(r0 * x, r1 * y, r2 * z, t);
}
/// True where the camera point is in front of the camera (z > kTsdfMinCameraZ, passed as zmin).
template <typename V>
PK_HD auto tsdf_in_front(V zc, V zmin) {
  return zc > zmin;
}
/// Pixel coordinate of the nearest pixel centre, before the floor: f x / z + c + 0.5, with
/// inv_z = 1 / z computed once for both axes.
template <typename V>
PK_HD V tsdf_pixel_coord(V f, V x, V inv_z, V c, V half) {
  return f * x * inv_z + c + half;
}
/// True where the floored pixel coordinates (uf, vf) lie in the image.
template <typename V>
PK_HD auto tsdf_in_image(V uf, V vf, V zero, V cols, V rows) {
  return lane_and(lane_and(uf >= zero, vf >= zero), lane_and(uf < cols, vf < rows));
}
/// True where a float32 depth sample is a depth: > 0 and below `huge` (kTsdfFloatDepthMax), which
/// rejects NaN and infinity.
template <typename V>
PK_HD auto tsdf_float_depth_valid(V raw, V zero, V huge) {
  return lane_and(raw > zero, raw < huge);
}
/// Metres of a uint16 depth sample (as a lane value, exact in float), 0 where it is invalid: 0
/// and `invalid_max` (65535).
template <typename V>
PK_HD V tsdf_u16_depth_metres(V raw, V zero, V invalid_max, V scale) {
  return lane_select(lane_and(raw > zero, raw < invalid_max), raw * scale, zero);
}
/// Metres of a float32 depth sample, 0 where it is not a depth (tsdf_float_depth_valid).
template <typename V>
PK_HD V tsdf_float_depth_metres(V raw, V zero, V huge) {
  return lane_select(tsdf_float_depth_valid(raw, zero, huge), raw, zero);
}
/// True where a measured depth in metres (0 = invalid) is usable.
template <typename V>
PK_HD auto tsdf_depth_usable(V d, V dmin, V dmax, V zero) {
  return lane_and(lane_and(d >= dmin, d <= dmax), d != zero);
}
/// Signed distance along the camera z axis: measured depth minus the voxel's depth.
template <typename V>
PK_HD V tsdf_sdf_along_z(V d, V zc) {
  return d - zc;
}
/// The z distance scaled to the viewing ray: sdf * |c| / z.
template <typename V>
PK_HD V tsdf_sdf_along_ray(V sdf_z, V xc, V yc, V zc, V inv_z) {
  return sdf_z * (lane_sqrt(xc * xc + yc * yc + zc * zc) * inv_z);
}
/// True where the voxel is more than one truncation behind the surface (not observed).
template <typename V>
PK_HD auto tsdf_behind_band(V sdf, V neg_truncation) {
  return sdf < neg_truncation;
}
/// The normalised observation sdf / truncation clamped to [-1, 1] (a NaN sdf gives 1). The lower
/// clamp matters for sdf = -truncation exactly, whose product with the rounded 1 / truncation is
/// -1 - 2^-23 for some truncations (0.026 m, 0.052 m, ...).
template <typename V>
PK_HD V tsdf_normalised(V sdf, V inv_truncation, V one, V neg_one) {
  return lane_max(lane_min(sdf * inv_truncation, one), neg_one);
}
/// Running average with one unit of weight: (value * w + x) / (w + 1); also the colour channels.
template <typename V>
PK_HD V tsdf_average_in(V value, V w, V x, V one) {
  return (value * w + x) / (w + one);
}
/// The weight after one observation, capped.
template <typename V>
PK_HD V tsdf_weight_in(V w, V one, V max_weight) {
  return lane_min(w + one, max_weight);
}
/// Inverse of tsdf_average_in for w > 1: (value * w - x) / (w - 1), clamped to [lo, hi], the
/// range the averages stay in (in float the inverse can land a few ulps outside it: 1.00000012
/// after two observations of 1 and one of -0.005 took the last one out).
template <typename V>
PK_HD V tsdf_average_out(V value, V w, V x, V one, V lo, V hi) {
  return lane_min(lane_max((value * w - x) / (w - one), lo), hi);
}

// ---- block marking: samples of a pixel's truncation band -----------------------------------

/// Normalised image-plane coordinate of a pixel column u (or row v with cy, fy).
template <typename V>
PK_HD V tsdf_ray_coord(V pixel, V c, V f) {
  return (pixel - c) / f;
}
/// First and last depth of the band [max(d - trunc, zmin), d + trunc].
template <typename V>
PK_HD V tsdf_band_near(V d, V truncation, V zmin) {
  return lane_max(d - truncation, zmin);
}
template <typename V>
PK_HD V tsdf_band_far(V d, V truncation) {
  return d + truncation;
}
/// Number of samples of the band, every `step` from the near end and the far end last:
/// ceil((far - near) / step) + 1 (a float holding a small integer).
template <typename V>
PK_HD V tsdf_band_samples(V near_z, V far_z, V step, V one) {
  return lane_ceil((far_z - near_z) / step) + one;
}
/// Depth of sample k (as a float) before the last: near + step k.
template <typename V>
PK_HD V tsdf_band_depth(V near_z, V step, V k) {
  return near_z + step * k;
}
/// One world coordinate of a pixel's viewing ray direction (rx, ry, 1): row (r0, r1, r2) of the
/// camera-to-world rotation times it; a band sample at depth z lies at dir z + t.
template <typename V>
PK_HD V tsdf_ray_dir(V r0, V r1, V r2, V rx, V ry) {
  return r0 * rx + r1 * ry + r2;
}
/// A ray direction coordinate in blocks per metre of depth: dir / block size.
template <typename V>
PK_HD V tsdf_ray_dir_blocks(V dir, V inv_block) {
  return dir * inv_block;
}
/// The camera centre's coordinate in blocks from the grid origin: (t - origin) / block size.
template <typename V>
PK_HD V tsdf_ray_origin_blocks(V t, V origin, V inv_block) {
  return (t - origin) * inv_block;
}
/// Block coordinate (floored, as a float) on one axis of the band sample at depth z:
/// floor(dir_blocks z + origin_blocks), the sample dir z + t in blocks from the grid origin.
template <typename V>
PK_HD V tsdf_sample_block(V dir_blocks, V z, V origin_blocks) {
  return lane_floor(dir_blocks * z + origin_blocks);
}
/// True where a block coordinate on one axis lies in [-lim, lim) (kTsdfBlockLimit - 1 as lim).
template <typename V>
PK_HD auto tsdf_block_axis_in_range(V b, V neg_lim, V lim) {
  return lane_and(b >= neg_lim, b < lim);
}
