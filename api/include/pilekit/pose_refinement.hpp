#pragma once
/// @file pose_refinement.hpp
/// Differentiable occupancy voxelization, the MoreFusion intersection (collision) loss and
/// joint multi-object pose refinement ("ICC", thesis §3.3.3, KERNEL_SPEC.md section 3), plus the
/// helpers around it: model points from a mesh, ICP against observed points, and pose metrics
/// (ADD, ADD-S, AUC).
///
/// Frames: every pose is T_W_M (model points x_M to world x_W = R(q/|q|) x_M + t). Grids are in
/// the world frame: voxel index floor((p - origin)/pitch), centre origin + (i + 0.5) pitch.
/// Units: metres. Quaternions (x, y, z, w); the loss accepts unnormalised quaternions (it uses
/// q/|q|) and its gradient is with respect to the unnormalised components.

#include <Eigen/Core>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "pilekit/device.hpp"
#include "pilekit/view.hpp"

namespace pilekit {

/// A cubic voxel grid in the world frame: `size`^3 voxels of edge `pitch` (m) whose corner is
/// `origin` (m). Linear index (ix * size + iy) * size + iz, as grid_view(data, size, size, size).
struct VoxelGridSpec {
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  double pitch = 0.01;
  int size = 32;
  /// The grid of `size`^3 voxels of `pitch` centred on `center` (MoreFusion: origin =
  /// center - size/2 * pitch in our corner convention, i.e. its c - 15.5 s voxel-centre origin).
  static VoxelGridSpec centered(const Eigen::Vector3d& center, double pitch, int size = 32);
};

/// Windowed (MoreFusion's default): each point reaches the 3x3x3 voxels around its nearest voxel
/// centre, occupancy 1 - d/2 (d in voxels, truncated at 2). Dense: every point against every
/// voxel, occupancy min(relu(2 - d), 1).
enum class VoxelizeVariant { kWindowed, kDense };

/// Normalisation of the loss over objects: the thesis's mean over objects of (L+ - L-), or the
/// authors' code, which sums numerators and denominators over the batch before dividing.
enum class LossNormalization { kPerObjectMean, kBatchSum };

/// Options of the voxelization and the loss.
struct CollisionLossOptions {
  VoxelizeVariant variant = VoxelizeVariant::kWindowed;
  LossNormalization normalization = LossNormalization::kPerObjectMean;
  /// Offset (m) added to the signed distance before the inside/surface weights are formed;
  /// within +-1e3 m (the weights are formed in float).
  double sdf_offset = 0.0;
};

/// Outputs of voxelize_points: occupancy, occupancy x surface weight, occupancy x inside weight of
/// the arg-min point (each size^3, contiguous or strided, on the device of the call). `surface`
/// and `inside` may be left empty.
struct VoxelizeOutput {
  GridView<float> grid, surface, inside;
};

/// Differentiable occupancy voxelization of world points (n x 3) with per-point signed distance
/// `sdf` (n, m, positive inside; may be empty when surface/inside are not requested) into
/// `grid`. Voxel value: occupancy of the nearest point (arg-min distance; ties go to the smallest
/// point index), so the result does not depend on thread scheduling. All views on `device`.
/// Non-finite points or sdf values are kInvalidArgument on the CPU; on a CUDA device the values
/// of device-resident views are not scanned (that would take a pass over device memory): a
/// non-finite point reaches no voxel there, and non-finite gradients pass into grad_points.
void voxelize_points(PointsView<const float> points, ArrayView<const float> sdf,
                     const VoxelGridSpec& grid, const CollisionLossOptions& options,
                     const VoxelizeOutput& out, Device device = Device::cpu());

/// Backward pass of voxelize_points: given dL/d grid, dL/d surface, dL/d inside (each may be
/// empty = zero), writes dL/d points (n x 3, m^-1 units of L) into `grad_points` (overwritten).
/// Only the arg-min point of each voxel receives its gradient.
void voxelize_points_backward(PointsView<const float> points, ArrayView<const float> sdf,
                              const VoxelGridSpec& grid, const CollisionLossOptions& options,
                              GridView<const float> grad_grid, GridView<const float> grad_surface,
                              GridView<const float> grad_inside, PointsView<float> grad_points,
                              Device device = Device::cpu());

/// One object of the scene: model points in its model frame, their signed distance (positive
/// inside), its pose T_W_M (unnormalised quaternion xyzw, translation) and its target grid.
struct CollisionObject {
  PointsView<const float> points;  ///< model frame, n x 3, m; n >= 1
  ArrayView<const float> sdf;      ///< n, m, finite
  Eigen::Vector4d quaternion_xyzw = Eigen::Vector4d(0, 0, 0, 1);
  Eigen::Vector3d translation = Eigen::Vector3d::Zero();
  VoxelGridSpec grid;  ///< the object's own grid (self, other, free and the loss live here)
};

/// Fused grids of one object, each grid.size^3 in that object's grid: `self` (occupied by this
/// object), `other` (occupied by other instances) and `free` (free space), values in [0, 1]
/// (others, NaN and inf are refused with kInvalidArgument naming the grid and voxel).
/// Impenetrable = max(other, free). `other` and `free` may be empty (= 0). Host memory.
struct FusedGrids {
  GridView<const float> self, other, free;
  /// Pitch (m) the grids were fused at; when > 0 it must equal the object's grid.pitch (relative
  /// 1e-6), which catches grids built for another object or resolution. 0 = not checked.
  double pitch = 0;
};

/// Loss value and gradients of collision_loss.
struct CollisionLossResult {
  double loss = 0;
  Eigen::VectorXd positive;  ///< per object L+ = sum(inside * noentry) / sum(inside)
  Eigen::VectorXd negative;  ///< per object L- = sum(surface * self) / sum(self)
  /// N x 7: d loss / d (qx, qy, qz, qw, tx, ty, tz) of each object's pose.
  Eigen::MatrixXd gradient;
};

/// The MoreFusion intersection loss of N objects at once: object m's L+ penalises its inside
/// points in no-entry space (other objects voxelized in m's grid, max with impenetrable fused
/// space), L- rewards its surface points on the observed self grid; loss = mean_m (L+ - L-)
/// (or batch sums, see LossNormalization). Gradients cover every object's pose, including
/// through the other objects' grids. An object whose sum(inside) or sum(self) is 0 contributes 0
/// for that term. Deterministic: bit-identical for any thread count.
///
/// Precision: the kernels work in float32 in the scene's frame, world coordinates minus the
/// first object's grid origin (formed in double), so a pile far from the world's 0 computes as
/// one near it. Model points must lie within 1e6 m of their model origin. Running out of memory
/// is kOutOfMemory naming the call, as for every function of this header.
///
/// Inputs (points, sdf, fused grids) are host memory on every device; `device` says where the
/// work runs. On Device::cuda(i) (supports(Op::kCollisionLoss, cuda)) the validated scene is
/// uploaded once and the forward and backward passes run on that GPU with the CPU backend's
/// per-voxel float math and fixed-order double reductions: bit-identical run to run, equal to
/// the CPU result up to the rounding of the double sums (summed in another order).
CollisionLossResult collision_loss(const std::vector<CollisionObject>& objects,
                                   const std::vector<FusedGrids>& grids,
                                   const CollisionLossOptions& options = {},
                                   Device device = Device::cpu());

namespace detail {
struct CollisionProblemAccess;  // tests' access (api/src/pose_refinement_cuda.hpp)
}  // namespace detail

/// collision_loss of one scene, prepared once and evaluated at many poses: the objects' points
/// and SDF weights, the fused grids (copied: the caller's memory may go) and the options are
/// checked and packed by the constructor (errors as collision_loss's), and on Device::cuda(i)
/// uploaded once. evaluate() then costs only the forward and backward passes, as each step of
/// refine_poses does: for callers that drive their own optimiser or combine the loss with other
/// terms (ICP, priors). evaluate() may run concurrently from several threads (CUDA: one at a
/// time).
class CollisionProblem {
 public:
  CollisionProblem(const std::vector<CollisionObject>& objects,
                   const std::vector<FusedGrids>& grids, const CollisionLossOptions& options = {},
                   Device device = Device::cpu());
  ~CollisionProblem();
  CollisionProblem(CollisionProblem&&) noexcept;
  CollisionProblem& operator=(CollisionProblem&&) noexcept;

  /// Number of objects N.
  int object_count() const;
  /// The objects' poses as given to the constructor: N x 7 rows (qx, qy, qz, qw, tx, ty, tz).
  Eigen::MatrixXd initial_poses() const;
  /// Loss and gradients at `poses` (N x 7 rows qx, qy, qz, qw, tx, ty, tz; unnormalised
  /// quaternions, the objects' order): the values collision_loss gives for the objects with
  /// these poses. kShapeMismatch for another shape, kInvalidArgument for a non-finite row, a
  /// quaternion of norm outside (1e-6, 1e6) or a translation beyond 1e6 m. A moved-from problem
  /// refuses every call (kInvalidArgument).
  CollisionLossResult evaluate(const Eigen::MatrixXd& poses) const;

 private:
  friend struct detail::CollisionProblemAccess;
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// Options of refine_poses (defaults = MoreFusion's ICC).
struct RefineOptions {
  CollisionLossOptions loss;
  int max_iterations = 30;
  double lr_quaternion = 0.01;
  double lr_translation = 0.001;
  double adam_beta1 = 0.9, adam_beta2 = 0.999, adam_eps = 1e-8;
  /// Early stop (KERNEL_SPEC section 3), as MoreFusion's code runs it: after each Adam step, the
  /// largest |delta loss| over the last `early_stop_window` deltas of the loss history is tested
  /// against `early_stop_threshold`; `early_stop_patience` consecutive passes stop the
  /// refinement. The window fills from the start: with 3 losses it holds their 2 deltas (so the
  /// earliest stop is after `early_stop_patience + 1` steps). Disabled if patience <= 0.
  int early_stop_window = 10;
  double early_stop_threshold = 0.009;
  int early_stop_patience = 3;
  /// true: test only full windows (`early_stop_window` deltas), the stricter reading of the
  /// spec's sentence; the earliest stop is then after `early_stop_window + early_stop_patience`
  /// steps.
  bool early_stop_full_window = false;
};

/// Result of refine_poses.
struct RefineResult {
  std::vector<Eigen::Vector4d> quaternions_xyzw;  ///< normalised, w >= 0
  std::vector<Eigen::Vector3d> translations;
  /// Loss at the start of each iteration, then the loss at the returned poses
  /// (iterations + 1 values).
  std::vector<double> loss_history;
  int iterations = 0;  ///< Adam steps taken
  bool stopped_early = false;
};

/// Jointly refines the poses of all objects by Adam on collision_loss (grids stay fixed). The
/// objects' own poses are the initial values, their quaternions scaled to unit norm first (Adam
/// steps are about lr per component, so a quaternion of norm 2 would rotate half as fast);
/// the iterates are then left unnormalised, as in MoreFusion. Nothing passed in is modified. On
/// Device::cuda(i) the scene is uploaded once and every iteration's loss and gradient run on the
/// GPU (see collision_loss); Adam, the loss history and the early stop run on the host on the
/// N x 7 gradient, exactly as on the CPU. Iterates that leave the loss's range (a quaternion norm
/// outside (1e-6, 1e6), a translation beyond 1e6 m: learning rates far too large) stop the call
/// with kBackendError.
RefineResult refine_poses(const std::vector<CollisionObject>& objects,
                          const std::vector<FusedGrids>& grids, const RefineOptions& options = {},
                          Device device = Device::cpu());

/// Model points of a mesh: solid voxel centres at `pitch` (m) in the mesh frame, with signed
/// distance to the surface (positive inside).
struct ModelPoints {
  std::vector<float> points;  ///< n x 3
  std::vector<float> sdf;     ///< n
  std::int64_t size() const { return static_cast<std::int64_t>(sdf.size()); }
};

/// Loads a closed triangle mesh (any format assimp reads; units m) and voxelizes it solid at
/// `pitch`: voxel centres of a grid aligned to the mesh's bounding box, kept when inside by ray
/// parity along z (own code, no Embree), with the exact distance to the nearest triangle as SDF.
/// The mesh must be closed: parity is not checked, so an open one can fill or hollow columns.
/// Inside is decided by the parity of crossings, so closed parts must not overlap: a region
/// inside two parts (e.g. two boxes meshed separately, or a convex decomposition whose parts
/// overlap) counts as outside, and distances are then taken to the hidden inner faces too.
/// Merge such parts into one closed surface first (found by a review; not changed).
/// Throws kIoError / kParseError / kInvalidArgument (also when no voxel centre lies inside: a
/// part thinner than the pitch); kResourceLimit when the pitch gives more than
/// 1024 voxels along an axis or more than 2^28 points (the collision loss's limit), kOutOfMemory
/// when the voxelization runs out of memory.
ModelPoints model_points_from_mesh(const std::string& mesh_path, double pitch);

/// Same, from the bytes of a mesh file in memory (`size` bytes at `data`, not kept). `format_hint`
/// is the file extension that picks assimp's importer ("obj", "ply", "stl", "dae", ...; up to 16
/// letters or digits, empty = guess from the content). Throws kInvalidArgument (empty buffer, bad
/// hint, pitch), kParseError (assimp cannot read it, no triangles), kResourceLimit and
/// kOutOfMemory (as above).
ModelPoints model_points_from_mesh_memory(const void* data, std::size_t size,
                                          const std::string& format_hint, double pitch);

/// Same, from vertices (v x 3) and triangles (f x 3 vertex indices) in memory. Both also throw
/// kInvalidArgument when no voxel centre lies inside at the pitch.
ModelPoints model_points_from_triangles(const std::vector<float>& vertices,
                                        const std::vector<std::int32_t>& triangles, double pitch);

/// Options of icp().
struct IcpOptions {
  bool point_to_plane = true;  ///< else point-to-point
  int max_iterations = 30;
  double max_correspondence_distance = 0.02;  ///< m
  int normal_neighbours = 10;                 ///< k of the PCA normals of the observed points
  /// m (finite, >= 0): stop when an update moves the moved model points' centroid less than this
  /// and turns them less than 1e-6 rad
  double convergence_translation = 1e-6;
};

/// Result of icp().
struct IcpResult {
  Eigen::Vector4d quaternion_xyzw = Eigen::Vector4d(0, 0, 0, 1);
  Eigen::Vector3d translation = Eigen::Vector3d::Zero();
  int iterations = 0;
  double rmse = 0;  ///< of the inlier correspondences at the end, m
  std::int64_t inliers = 0;
};

/// Rigid ICP of model points (model frame) onto observed points (world), starting at the pose
/// (q, t) = T_W_M: nearest observed point per model point (exact, through a uniform grid of the
/// observed points), correspondences beyond max_correspondence_distance dropped; point-to-plane
/// (normals of the observed points) or point-to-point (closed form) updates, solved with Eigen.
/// An observed point whose normal_neighbours nearest coincide or lie on a line has no normal
/// and constrains nothing in point-to-plane; collinear point-to-point matches take the least
/// rotation that aligns their lines (the turn about the line is not observable). Point sets
/// above 2^26 points are kResourceLimit (also for pose_add and pose_add_s). Poses (here and in
/// pose_add, pose_add_s) need a finite quaternion with norm in (1e-12, 1e12) and a finite
/// translation within 1e9 m (kInvalidArgument).
IcpResult icp(PointsView<const float> model_points, PointsView<const float> observed,
              const Eigen::Vector4d& quaternion_xyzw, const Eigen::Vector3d& translation,
              const IcpOptions& options = {});

/// ADD: mean distance between the model points under two poses (m).
double pose_add(PointsView<const float> model_points, const Eigen::Vector4d& q1,
                const Eigen::Vector3d& t1, const Eigen::Vector4d& q2, const Eigen::Vector3d& t2);
/// ADD-S: mean distance from each point under pose 1 to the nearest point under pose 2 (m). Pass
/// the true pose first, as MoreFusion's and PoseCNN's evaluations do (their mean runs over the
/// true points); the two orders differ for asymmetric objects. Use points dense on the surface:
/// sparse points read errors nearer ADD, and interior points (solid voxel centres) find a near
/// neighbour inside the object whatever the error (it reads as about the lattice spacing).
double pose_add_s(PointsView<const float> model_points, const Eigen::Vector4d& q1,
                  const Eigen::Vector3d& t1, const Eigen::Vector4d& q2, const Eigen::Vector3d& t2);
/// Area under the accuracy-threshold curve for thresholds in [0, max_threshold], in [0, 1], as
/// YCB-Video's VOCap computes it (MoreFusion's ycb_video_add_auc, so figures compare with the
/// published tables): with the errors <= max sorted, d_1..d_k, the curve is i / n on
/// (d_{i-1}, d_i] and k / n up to max. That is the exact integral of P(error < th) plus
/// d_k / (n max). Errors in m; kInvalidArgument for none, a NaN or a negative one.
double pose_auc(const std::vector<double>& errors, double max_threshold = 0.1);
/// Fraction of errors below `threshold` (m); kInvalidArgument for none, a NaN or a negative one.
double pose_accuracy(const std::vector<double>& errors, double threshold = 0.02);

}  // namespace pilekit
