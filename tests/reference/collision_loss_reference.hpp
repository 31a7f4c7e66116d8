#pragma once
// Scalar references for the collision loss (KERNEL_SPEC.md section 3), written independently of
// kernels/: the naive formulation that voxelizes every object separately into every grid by
// testing every voxel against every point (O(N^2 P G^3)), then takes the max over objects.
// Templated on the scalar so finite differences can run in double. Plus a random scene builder
// shared by tests, peer tests and benchmarks.

#include <cstdint>
#include <vector>

#include "pilekit/pose_refinement.hpp"

namespace pilekit {
namespace reference {

/// A scene that owns its arrays (the CollisionObject/FusedGrids views point into it).
struct Scene {
  int N = 0;
  int G = 32;
  std::vector<std::vector<float>> points, sdf;  // model frame
  std::vector<std::vector<float>> self, other, free;
  std::vector<Eigen::Vector4d> q;
  std::vector<Eigen::Vector3d> t;
  std::vector<VoxelGridSpec> grids;
  bool use_other = true, use_free = true;
  std::vector<CollisionObject> objects() const;
  std::vector<FusedGrids> fused() const;
};

/// N objects of `points_per_object` points (solid balls/boxes of random size, sdf positive
/// inside), placed so that neighbours interpenetrate, each with a G^3 grid centred on it whose
/// pitch is its diameter * 1.25 / G; self = the object voxelized at a nearby "observed" pose,
/// other/free = sparse random binary grids. Deterministic for a seed.
Scene random_scene(int N, int points_per_object, int G, std::uint32_t seed);

/// Naive voxelization of points (world, n x 3) into a grid: value, and the arg-min point id
/// (-1 none), per voxel; variant and tie-break as documented in pose_refinement.hpp.
template <typename T>
void naive_voxelize(const std::vector<T>& world, const VoxelGridSpec& g, bool dense,
                    std::vector<T>& value, std::vector<int>& arg);

/// Naive collision loss at the given poses (N x 7 as qx qy qz qw tx ty tz).
template <typename T>
T naive_collision_loss(const Scene& s, const std::vector<T>& poses,
                       const CollisionLossOptions& options);

/// Poses of a scene packed as N x 7.
std::vector<double> scene_poses(const Scene& s);

}  // namespace reference
}  // namespace pilekit
