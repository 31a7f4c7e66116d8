// One exact kernels::OccDda step in every lane of a SIMD ray walk. Deliberately no include guard
// and no namespace: the lane walks (occupancy_carve_cpu.cpp, instance_render_cpu.cpp,
// occupancy_alloc_cpu.cpp) include it inside each Highway target namespace, after
// `namespace hn = hwy::HWY_NAMESPACE;`, so it is compiled for that target's instruction set.
//
// The axis choice and the end test are kernels/occ_dda_lanes.inc, the text OccDda::next is built
// from; here, per lane, that axis's key advances by its step and its boundary parameter by its
// delta. Returns the lanes whose walk stops at this step: the key reached the end voxel, or every
// next boundary lies past the segment's end (t > 1).
#include "backends/cpu/hwy_lanes.inc"
#include "kernels/occ_dda_lanes.inc"

template <class DI, class VF, class VI>
HWY_INLINE hn::Mask<DI> OccDdaStepLanes(DI di, VF& vtx, VF& vty, VF& vtz, VF vdx, VF vdy, VF vdz,
                                        VI& vkx, VI& vky, VI& vkz, VI vsx, VI vsy, VI vsz, VI vex,
                                        VI vey, VI vez, VF f1) {
  using MI = hn::Mask<DI>;
  const auto ax = occ_dda_steps_x(vtx, vty, vtz), ay = occ_dda_steps_y(vtx, vty, vtz);
  const auto az = hn::Not(hn::Or(ax, ay));
  const MI iax = hn::RebindMask(di, ax), iay = hn::RebindMask(di, ay), iaz = hn::RebindMask(di, az);
  vkx = hn::IfThenElse(iax, hn::Add(vkx, vsx), vkx);
  vky = hn::IfThenElse(iay, hn::Add(vky, vsy), vky);
  vkz = hn::IfThenElse(iaz, hn::Add(vkz, vsz), vkz);
  vtx = hn::IfThenElse(ax, hn::Add(vtx, vdx), vtx);
  vty = hn::IfThenElse(ay, hn::Add(vty, vdy), vty);
  vtz = hn::IfThenElse(az, hn::Add(vtz, vdz), vtz);
  const MI at_end = hn::And(hn::And(hn::Eq(vkx, vex), hn::Eq(vky, vey)), hn::Eq(vkz, vez));
  const MI past = hn::RebindMask(di, occ_dda_past_end(vtx, vty, vtz, f1));
  return hn::Or(at_end, past);
}

// Puts walk d into the lanes of m (a one-lane mask) of a lane walk's state, in registers. Used
// by the carving and the block allocation walks, which refill single lanes every few steps:
// storing the state vectors, writing the lane with scalar stores and loading the vectors again
// made each load wait for the scalar stores (a failed store-to-load forward). The render walk
// still refills through arrays (it serves its lanes every fourth step, several at a time, and
// the blends measured no faster there).
template <class DI, class VF, class VI>
HWY_INLINE void OccDdaSetLane(DI di, hn::Mask<DI> m, const kernels::OccDda& d, VF& vtx, VF& vty,
                              VF& vtz, VF& vdx, VF& vdy, VF& vdz, VI& vkx, VI& vky, VI& vkz,
                              VI& vex, VI& vey, VI& vez, VI& vsx, VI& vsy, VI& vsz, VI& vb) {
  const hn::Rebind<float, DI> df;
  const auto mf = hn::RebindMask(df, m);
  vtx = hn::IfThenElse(mf, hn::Set(df, d.tx), vtx);
  vty = hn::IfThenElse(mf, hn::Set(df, d.ty), vty);
  vtz = hn::IfThenElse(mf, hn::Set(df, d.tz), vtz);
  vdx = hn::IfThenElse(mf, hn::Set(df, d.dx), vdx);
  vdy = hn::IfThenElse(mf, hn::Set(df, d.dy), vdy);
  vdz = hn::IfThenElse(mf, hn::Set(df, d.dz), vdz);
  vkx = hn::IfThenElse(m, hn::Set(di, d.kx), vkx);
  vky = hn::IfThenElse(m, hn::Set(di, d.ky), vky);
  vkz = hn::IfThenElse(m, hn::Set(di, d.kz), vkz);
  vex = hn::IfThenElse(m, hn::Set(di, d.ex), vex);
  vey = hn::IfThenElse(m, hn::Set(di, d.ey), vey);
  vez = hn::IfThenElse(m, hn::Set(di, d.ez), vez);
  vsx = hn::IfThenElse(m, hn::Set(di, d.sx), vsx);
  vsy = hn::IfThenElse(m, hn::Set(di, d.sy), vsy);
  vsz = hn::IfThenElse(m, hn::Set(di, d.sz), vsz);
  vb = hn::IfThenElse(m, hn::Set(di, d.budget), vb);
}
