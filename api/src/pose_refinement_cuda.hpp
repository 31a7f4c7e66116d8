#pragma once
// collision_loss / refine_poses with the CUDA backend's kernels run on the host (the phase
// functions of backends/cuda/collision_loss_cuda.cu, one element after the other), for tests on
// machines without a GPU. Same validation and scene packing as the public functions; the CPU
// threads are not used for the loss. Also the CPU loss with its block culling off, for a test of
// that culling. Not part of the public API.

#include <vector>

#include "pilekit/pose_refinement.hpp"

namespace pilekit {
namespace detail {

/// collision_loss through the emulated CUDA kernels; `reverse` runs every phase's elements and
/// blocks in descending order (results must be bit-identical to ascending). kUnsupported in a
/// build without CUDA.
CollisionLossResult collision_loss_cuda_emulated(const std::vector<CollisionObject>& objects,
                                                 const std::vector<FusedGrids>& grids,
                                                 const CollisionLossOptions& options,
                                                 bool reverse = false);

/// refine_poses through the emulated CUDA kernels (Adam on the host, as on a GPU).
RefineResult refine_poses_cuda_emulated(const std::vector<CollisionObject>& objects,
                                        const std::vector<FusedGrids>& grids,
                                        const RefineOptions& options, bool reverse = false);

/// A CollisionProblem whose evaluate() takes the CUDA branch, with the CUDA backend's kernels
/// emulated on the host: the scene is packed and "uploaded" once by the constructor and reused by
/// every evaluate(), as on a GPU. kUnsupported in a build without CUDA.
CollisionProblem collision_problem_cuda_emulated(const std::vector<CollisionObject>& objects,
                                                 const std::vector<FusedGrids>& grids,
                                                 const CollisionLossOptions& options,
                                                 bool reverse = false);

/// collision_loss on the CPU with the block test of the other objects' points switched off
/// (every block's points go to the per-point cull), for tests: the block test may only skip
/// points the per-point cull drops, so the result must be bit-identical to collision_loss's.
CollisionLossResult collision_loss_without_block_culling(
    const std::vector<CollisionObject>& objects, const std::vector<FusedGrids>& grids,
    const CollisionLossOptions& options);

}  // namespace detail
}  // namespace pilekit
