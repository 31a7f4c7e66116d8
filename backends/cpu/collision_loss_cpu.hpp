#pragma once
// CPU backend of the differentiable voxelization and the collision loss.

#include <cstdint>
#include <vector>

#include "kernels/collision_loss.hpp"

namespace pilekit {
namespace cpu {

/// A scene prepared (validated, weights formed, points packed) by api/src/pose_refinement.cpp.
struct CollisionScene {
  int N = 0;
  kernels::VoxelizeMode mode;
  bool batch_sum = false;
  std::vector<float> points;          // model frame, xyz of all objects, object after object
  std::vector<std::int32_t> offsets;  // N + 1
  std::vector<std::int32_t> point_object;
  std::vector<float> w_in, w_surf;      // per point
  std::vector<float> radius;            // max |x_M| per object (bounding sphere about the origin)
  std::vector<kernels::VoxGrid> grids;  // per object
  std::vector<const float*> self, other, free;  // contiguous n^3 host grids; other/free nullable
  std::vector<double> self_sum;                 // sum(self) per object (den-)
};

/// Scratch memory reused across evaluations (refinement iterations). Not thread-safe.
class CollisionWorkspace {
 public:
  void prepare(const CollisionScene& s);
  std::vector<float> world;  // transformed points, xyz
  struct Grid {
    std::vector<float> d2_self, d2_other;
    std::vector<std::int32_t> arg_self, arg_other;
    std::vector<std::int32_t> touched_self, touched_other;
    std::vector<std::uint8_t> mask_tmp, mask_need;  // see mark_needed()
    int mask_lo[3] = {0, 0, 0}, mask_hi[3] = {-1, -1, -1};
    std::vector<double> acc;  // N x 12: dL/dt (3), dL/dR (9, row-major) per object
    kernels::LossSums sums;
  };
  std::vector<Grid> grids;
};

/// Loss at `poses` (N x 7: qx qy qz qw tx ty tz). When `grad` is not null, writes dL/dpose
/// (N x 7). `sums` (N) receives each object's loss sums.
double collision_loss(const CollisionScene& s, const double* poses, double* grad,
                      kernels::LossSums* sums, CollisionWorkspace& ws);

/// voxelize_points on host memory (contiguous n^3 outputs; surface/inside may be null).
void voxelize(const float* points, std::int64_t ps, std::int64_t n, const float* w_in,
              const float* w_surf, const kernels::VoxGrid& g, kernels::VoxelizeMode mode,
              float* grid, float* surface, float* inside);
/// Backward: gradients (contiguous n^3, each may be null) to dL/dpoints (n x 3, stride gs).
void voxelize_backward(const float* points, std::int64_t ps, std::int64_t n, const float* w_in,
                       const float* w_surf, const kernels::VoxGrid& g, kernels::VoxelizeMode mode,
                       const float* g_grid, const float* g_surface, const float* g_inside,
                       float* grad, std::int64_t gs);

}  // namespace cpu
}  // namespace pilekit
