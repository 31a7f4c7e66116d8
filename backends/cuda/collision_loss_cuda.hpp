#pragma once
// CUDA backend of the differentiable voxelization, the collision loss and the pose refinement's
// loss evaluations (plain C++ interface, no CUDA header).
// - voxelize / voxelize_backward: views hold device pointers.
// - CollisionLossCuda: a scene validated and packed on the host by api/src/pose_refinement.cpp
//   (host memory), uploaded once; every evaluate() runs the forward and backward kernels on the
//   device and returns the loss, the per-object sums and the N x 7 pose gradient, with the CPU
//   backend's per-voxel float math (kernels/collision_loss.hpp) and fixed-order double
//   reductions, so results are bit-identical run to run and agree with the CPU to rounding of
//   the double sums. The same phase functions also run on the host, in sequence, for tests on
//   machines without a GPU (`emulate`).

#include <cstdint>
#include <memory>

#include "kernels/collision_loss.hpp"
#include "pilekit/pose_refinement.hpp"

namespace pilekit {
namespace cuda {

void voxelize(int device, PointsView<const float> points, ArrayView<const float> sdf,
              float sdf_offset, const kernels::VoxGrid& g, kernels::VoxelizeMode mode,
              const VoxelizeOutput& out);
void voxelize_backward(int device, PointsView<const float> points, ArrayView<const float> sdf,
                       float sdf_offset, const kernels::VoxGrid& g, kernels::VoxelizeMode mode,
                       GridView<const float> grad_grid, GridView<const float> grad_surface,
                       GridView<const float> grad_inside, PointsView<float> grad_points);

/// A validated scene in host memory (pointers into api/src's packed scene, valid while the
/// CollisionLossCuda built from it is constructed; nothing is kept after the upload).
struct CollisionSceneView {
  int N = 0;
  kernels::VoxelizeMode mode;
  bool batch_sum = false;
  /// model frame: x, y and z of all objects' points, object after object
  const float *px = nullptr, *py = nullptr, *pz = nullptr;
  const std::int32_t* offsets = nullptr;  ///< N + 1 point offsets
  const float* w_in = nullptr;            ///< per point
  const float* w_surf = nullptr;          ///< per point
  const float* radius = nullptr;          ///< per object: bounding sphere about its origin (m)
  const kernels::VoxGrid* grids = nullptr;  ///< per object
  const float* const* self = nullptr;       ///< per object, contiguous n^3
  const float* const* other = nullptr;      ///< per object, contiguous n^3 or null (= 0)
  const float* const* free = nullptr;       ///< per object, contiguous n^3 or null (= 0)
  const double* self_sum = nullptr;         ///< per object, sum(self) (den-)
  /// the scene frame: `grids` are in world coordinates minus this, and so are the translations
  /// the evaluations cast to float (cpu::CollisionScene::shift)
  double shift[3] = {0.0, 0.0, 0.0};
};

/// The collision loss of one scene on a CUDA device (or emulated on the host), evaluated at many
/// pose sets (refine_poses). Throws pilekit::Error (kOutOfMemory, kBackendError); never exits.
class CollisionLossCuda {
 public:
  /// Uploads the scene to CUDA device `device`. With `emulate`, touches no CUDA runtime and runs
  /// the kernels' phase functions on the host instead, one element after the other, in
  /// ascending or (`reverse`) descending element and block order (the results must not depend
  /// on it: atomic arg-min, fixed reduction trees).
  CollisionLossCuda(const CollisionSceneView& scene, int device, bool emulate = false,
                    bool reverse = false);
  ~CollisionLossCuda();
  CollisionLossCuda(const CollisionLossCuda&) = delete;
  CollisionLossCuda& operator=(const CollisionLossCuda&) = delete;

  /// Loss at `poses` (N x 7: qx qy qz qw tx ty tz, quaternion unnormalised). When `grad` is not
  /// null, writes dL/dpose (N x 7). When `sums` is not null, it receives each object's sums.
  double evaluate(const double* poses, double* grad, kernels::LossSums* sums);

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace cuda
}  // namespace pilekit
