#pragma once
// CUDA backend of the differentiable voxelization (plain C++ interface; views hold device
// pointers). The collision loss and refinement run on the CPU backend only for now.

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

}  // namespace cuda
}  // namespace pilekit
