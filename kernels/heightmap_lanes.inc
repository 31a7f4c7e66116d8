// Lane-generic heightmap arithmetic: templates on the lane type V (float, or a SIMD vector with
// arithmetic operators). Deliberately no include guard and no namespace: kernels/heightmap.hpp
// includes it into pilekit::kernels, and the CPU backend includes it once more inside each
// Highway target namespace, so that the compiler generates it with that target's instruction set
// (GCC takes a template's target attributes from where it is defined). One text, every backend.

/// Camera-to-world rotation of the ray (ray_x, ray_y, 1): one world component from one row of R.
/// Written as ray_x * r0 + (ray_y * r1 + r2) so the bracket can be hoisted out of a pixel row.
template <typename V>
PK_HD V ray_row_term(V ray_y, V r1, V r2) {
  return ray_y * r1 + r2;
}
template <typename V>
PK_HD V world_ray(V ray_x, V r0, V row_term) {
  return ray_x * r0 + row_term;
}
/// World coordinate of the back-projected point: (R ray) * z + t.
template <typename V>
PK_HD V world_coord(V world_ray_component, V z, V t) {
  return world_ray_component * z + t;
}
/// Continuous grid coordinate of a world coordinate (floor of it is the cell index).
template <typename V>
PK_HD V grid_coord(V w, V w_min, V inv_cell) {
  return (w - w_min) * inv_cell;
}
