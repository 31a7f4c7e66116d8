// Joint-space motion planning for the pick pipeline: OMPL RRT-Connect over R^dof with path
// simplification (KERNEL_SPEC section 7); validity = joint limits + self-collision + links vs
// scene (pilekit::RobotCollisionModel, FCL) + the grasped object vs scene (FCL).
#pragma once

#include <Eigen/Geometry>
#include <memory>
#include <optional>
#include <vector>

#include "examples/sim/mesh.hpp"
#include "pilekit/collision.hpp"
#include "pilekit/kinematics.hpp"

namespace pilekit_pick {

/// A planned path: joint waypoints (dof each), start and goal included.
using JointPath = std::vector<Eigen::VectorXd>;

/// Sum of joint-space distances between consecutive waypoints (rad), the ReorientBot
/// trajectory length.
double trajectory_length(const JointPath& path);

/// Straight joint-space interpolation with waypoints at most `max_step` rad apart (inf-norm).
JointPath interpolate(const JointPath& path, double max_step);

class JointPlanner {
 public:
  /// `robot` must outlive the planner; its scene obstacles are the ones checked.
  JointPlanner(const pilekit::KinematicChain& chain, const pilekit::RobotCollisionModel& robot);
  ~JointPlanner();

  /// Obstacles the grasped object must not hit (world = robot base frame).
  void set_object_obstacles(
      const std::vector<std::pair<pilekit_sim::TriMesh, Eigen::Isometry3d>>& obstacles);
  /// The held object: its mesh and its pose in the tool (TCP) frame.
  void attach(const pilekit_sim::TriMesh& mesh, const Eigen::Isometry3d& T_tcp_obj);
  void detach();

  /// True when q is within limits and collision-free (robot self/scene, held object vs scene).
  bool valid(const Eigen::VectorXd& q) const;
  /// True when every configuration along the straight segment a -> b (steps of 0.02 rad) is valid.
  bool segment_valid(const Eigen::VectorXd& a, const Eigen::VectorXd& b) const;

  /// Seeds OMPL's random numbers (all planners of the process) so that plans repeat from run to
  /// run; call once, before the first plan().
  static void seed(unsigned seed);

  /// RRT-Connect from `start` to `goal` within `time_limit` seconds, then simplified. Empty when
  /// either end is invalid or no path was found in time. A valid straight start-goal segment is
  /// returned as it is, without a tree. The states of each motion are checked on the CPU threads
  /// in parallel.
  std::optional<JointPath> plan(const Eigen::VectorXd& start, const Eigen::VectorXd& goal,
                                double time_limit = 1.0) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace pilekit_pick
