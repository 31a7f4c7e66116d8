#pragma once
/// @file collision.hpp
/// Collision checks of robot configurations (e.g. IK solutions) with FCL: self-collision between
/// non-adjacent links and collision of the links with scene obstacles, using the URDF's
/// collision meshes (loaded with assimp).

#include <Eigen/Core>
#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "pilekit/camera.hpp"
#include "pilekit/kinematics.hpp"

namespace pilekit {

/// Collision geometry of a robot described by a URDF, posed by a KinematicChain of that URDF.
/// Links checked: the chain's base, each joint's child link, and every link attached to one of
/// them by fixed joints or by joints outside the chain (e.g. panda_hand and the fingers, held at
/// their lower limit). Self-collision pairs: all pairs of links with geometry except (1) adjacent
/// ones, where links without collision geometry are seen through (panda_link7 and panda_hand are
/// adjacent through panda_link8), and (2) pairs whose geometry intersects both at the chain's
/// mid-limits configuration and at the zero configuration clamped into the limits (coarse hulls
/// that touch in ordinary poses, and rigidly attached links that always touch), as MoveIt's
/// setup assistant disables them; checked_pairs() lists the pairs kept. Joint values must be
/// finite and within 1e9 (rad or m): a chain whose continuous or "unlimited" joints have limits
/// beyond that (KinematicChain allows up to 1e30) can give IK solutions this model refuses; wrap
/// such joints into [-pi, pi] first. Thread safety: const member functions may run concurrently.
class RobotCollisionModel {
 public:
  /// Loads the collision meshes named in `urdf_path` (paths relative to the URDF's folder, or
  /// package:// paths resolved against it). Throws kIoError (a file cannot be opened or read),
  /// kParseError (the URDF, or a mesh's contents: no triangles, a non-finite vertex or one beyond
  /// 1e9 m), kInvalidArgument (the chain's links are not in this URDF), kResourceLimit (a mesh of
  /// more than 2^26 vertices or triangles), kBackendError (FCL cannot build a mesh's BVH) or
  /// kOutOfMemory.
  static RobotCollisionModel from_urdf_file(const std::string& urdf_path,
                                            const KinematicChain& chain);
  RobotCollisionModel(RobotCollisionModel&&) noexcept;
  RobotCollisionModel& operator=(RobotCollisionModel&&) noexcept;
  ~RobotCollisionModel();

  /// Adds a box obstacle (full edge lengths `size`, centred at `T_base_box`), base frame.
  void add_box(const Transform& T_base_box, const Eigen::Vector3d& size);
  /// Adds a triangle-mesh obstacle (vertices 3 x V, triangles 3 x F, indices into vertices).
  void add_mesh(const Eigen::Matrix3Xd& vertices, const Eigen::Matrix3Xi& triangles,
                const Transform& T_base_mesh);
  void clear_scene();
  int scene_size() const;

  /// Never check this pair (e.g. links whose coarse meshes always touch).
  void disable_pair(const std::string& link_a, const std::string& link_b);
  /// Link names with geometry, in the model's order.
  std::vector<std::string> links() const;
  /// Self-collision pairs that are checked.
  std::vector<std::pair<std::string, std::string>> checked_pairs() const;

  /// True when two checked links intersect at configuration q (dof of the chain).
  bool self_collision(const Eigen::VectorXd& q) const;
  /// True when any link intersects a scene obstacle at q.
  bool scene_collision(const Eigen::VectorXd& q) const;
  /// Names of the colliding (link, link-or-"scene:<index>") pairs at q, for diagnostics.
  std::vector<std::pair<std::string, std::string>> colliding_pairs(const Eigen::VectorXd& q) const;

  /// The collision geometry of one link at a configuration, in the chain's base frame.
  struct LinkMesh {
    std::string link;
    Eigen::Matrix3Xd vertices;   ///< 3 x V
    Eigen::Matrix3Xi triangles;  ///< 3 x F, indices into vertices, as loaded
    /// Pose of the geometry at q (base frame): vertices = pose * (the geometry as loaded), so
    /// pose.inverse() * vertices gives the mesh in its own frame, e.g. to build a rigid body once
    /// and move it with this pose.
    Transform pose = Transform::Identity();
  };
  /// Every link's collision meshes posed at q (for visualisation and debugging, e.g. writing the
  /// robot to a PLY). Mesh geometry is returned as loaded; URDF boxes as 12 triangles; spheres
  /// and cylinders are left out. Throws kShapeMismatch / kInvalidArgument for a bad q.
  std::vector<LinkMesh> link_meshes(const Eigen::VectorXd& q) const;
  /// The `pose` of each of link_meshes(q)'s entries, in the same order, without the vertices
  /// (e.g. to move rigid bodies built once from link_meshes along a path).
  std::vector<Transform> link_mesh_poses(const Eigen::VectorXd& q) const;
  /// For each column of qs (dof x B): 1 when in collision (self and/or scene as selected), over
  /// the CPU threads.
  std::vector<std::uint8_t> check(const Eigen::MatrixXd& qs, bool self = true,
                                  bool scene = true) const;

 private:
  struct Impl;
  explicit RobotCollisionModel(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace pilekit
