#pragma once
/// @file kinematics.hpp
/// Serial kinematic chains (from a URDF, or the built-in Franka Panda preset), batched forward
/// kinematics and geometric Jacobians, and batched inverse kinematics over many targets x seeds
/// (thesis §2.5, KERNEL_SPEC section 5). Lengths in metres, angles in radians, poses as
/// T_base_tool (tool frame to chain base frame).

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <string>
#include <vector>

#include "pilekit/camera.hpp"
#include "pilekit/device.hpp"
#include "pilekit/view.hpp"

namespace pilekit {

/// Joint kinds a chain can move. Fixed joints on the path are folded into the next segment.
enum class JointType { kRevolute, kPrismatic };

/// One moving joint of a chain: x_parent = origin * Motion(axis, q) * x_child.
struct ChainJoint {
  std::string name;        ///< URDF joint name
  std::string child_link;  ///< URDF link this joint moves
  JointType type = JointType::kRevolute;
  Transform origin = Transform::Identity();  ///< parent link (or previous joint) -> joint frame
  Eigen::Vector3d axis = Eigen::Vector3d::UnitZ();  ///< unit axis in the joint frame
  /// A URDF continuous joint: limits [-pi, pi]. While its range spans at least a whole turn, IK
  /// moves an iterate that leaves the range back by whole turns (instead of clamping it), gives
  /// it no joint-limit cost, draws its seeds over the whole range (no limit_shrink), and
  /// kClosestToReference measures its distance the shorter way round.
  bool continuous = false;
};

/// A serial chain between two links, plus a fixed tool transform after the last link.
class KinematicChain {
 public:
  /// Parses `urdf_path` (urdfdom) and builds the chain base_link -> tip_link. Limits come from the
  /// URDF's <limit> (continuous joints get [-pi, pi], and IK wraps them: ChainJoint). Throws
  /// kIoError, kParseError (the URDF does not parse; on the path: a zero or non-finite axis, a
  /// missing <limit>, limits outside +-1e30 or less than 1e-9 apart, a joint origin that is not
  /// finite or beyond 1e9 m), kInvalidArgument (unknown link names; a path that is not serial
  /// from base to tip; a tool that is not rigid), kUnsupported (a mimic joint on the path),
  /// kOutOfMemory.
  static KinematicChain from_urdf_file(const std::string& urdf_path, const std::string& base_link,
                                       const std::string& tip_link,
                                       const Transform& tool = Transform::Identity());
  /// Same from URDF text.
  static KinematicChain from_urdf_string(const std::string& urdf_xml, const std::string& base_link,
                                         const std::string& tip_link,
                                         const Transform& tool = Transform::Identity());
  /// Built-in Franka Panda, panda_link0 -> panda_link8 (the flange), modified-DH geometry of
  /// KERNEL_SPEC section 5 and the datasheet joint limits (not the URDF's wider hard limits).
  static KinematicChain panda(const Transform& tool = Transform::Identity());
  /// The suction tool: TCP 0.134 m beyond panda_link8 along its z, rotated 45 degrees about z.
  static Transform panda_suction_tool();
  /// The Panda's home configuration [0, -pi/4, 0, -pi/2, 0, pi/4, pi/4].
  static Eigen::VectorXd panda_home();

  int dof() const { return static_cast<int>(joints_.size()); }
  const std::vector<ChainJoint>& joints() const { return joints_; }
  const std::string& base_link() const { return base_link_; }
  const std::string& tip_link() const { return tip_link_; }
  /// Fixed transform from the last joint's child link to the tip link (fixed joints after it).
  const Transform& tip_offset() const { return tip_offset_; }
  /// Fixed tool transform after the tip link (T_tip_tool).
  const Transform& tool() const { return tool_; }
  const Eigen::VectorXd& lower() const { return lower_; }
  const Eigen::VectorXd& upper() const { return upper_; }
  Eigen::VectorXd mid_limits() const { return 0.5 * (lower_ + upper_); }

  /// A copy with other joint limits (size dof(); finite, within +-1e30, upper - lower >= 1e-9).
  /// A continuous joint given a range narrower than a whole turn (2 pi) is clamped to it.
  /// Batched FK and IK on the CPU evaluate revolute joints beyond 1e15 rad as NaN (their
  /// vector sine and cosine reduce angles up to there; random IK seeds are drawn within the
  /// limits, so keep "no limit" limits below that, e.g. the URDF habit of +-1e10).
  KinematicChain with_limits(const Eigen::VectorXd& lower, const Eigen::VectorXd& upper) const;
  /// A copy with another tool transform (rigid).
  KinematicChain with_tool(const Transform& tool) const;

  /// T_base_tool at q (double precision, host). Throws kShapeMismatch / kInvalidArgument.
  Transform fk(const Eigen::VectorXd& q) const;
  /// Geometric Jacobian of the tool frame in the base frame: rows (v_x, v_y, v_z, w_x, w_y, w_z).
  Eigen::Matrix<double, 6, Eigen::Dynamic> jacobian(const Eigen::VectorXd& q) const;
  /// T_base_link of every joint's child link (index i = joints()[i].child_link), then the tip.
  std::vector<Transform> link_poses(const Eigen::VectorXd& q) const;

 private:
  KinematicChain() = default;
  std::vector<ChainJoint> joints_;
  std::string base_link_, tip_link_;
  Transform tip_offset_ = Transform::Identity();
  Transform tool_ = Transform::Identity();
  Eigen::VectorXd lower_, upper_;
  friend class KinematicChainBuilder;
};

/// Batched forward kinematics on `device` for B configurations stored joint-major (structure of
/// arrays): q is dof x B (q(j, b) = joint j of configuration b). Outputs, each B columns:
/// position 3 x B; rotation 9 x B (row-major R: rotation(3 r + c, b) = R(r, c)); jacobian
/// (optional) 6*dof x B with jacobian(6 j + r, b) = J(r, j). All views on one device.
void forward_kinematics(const KinematicChain& chain, ImageView<const double> q,
                        ImageView<double> position, ImageView<double> rotation,
                        ImageView<double> jacobian = {});

/// How seeds are chosen for each target.
enum class IkSeeding {
  kMidThenRandom,  ///< first the middle of the (shrunk) limits, then uniform random (TRAC-IK
                   ///< protocol)
  kRandom,         ///< uniform random within the (shrunk) limits
  kGiven,          ///< IkOptions::given_seeds, in order (then uniform random if more are needed)
};

/// Which solution is kept per target.
enum class IkKeep {
  kFirstSuccess,        ///< stop at the first seed that meets the tolerances (fastest)
  kSmallestError,       ///< try every seed, keep the successful one with the smallest error,
                        ///< position / position_tolerance + rotation / rotation_tolerance
  kClosestToReference,  ///< try every seed, keep the successful one nearest IkOptions::reference
                        ///< (continuous joints: the shorter way round)
};

/// Options of the damped-least-squares IK (defaults = the authors' solver, KERNEL_SPEC §5).
struct IkOptions {
  double position_tolerance = 1e-3;                  ///< metres, > 0
  double rotation_tolerance = 0.017453292519943295;  ///< radians (1 degree), > 0
  int max_iterations = 50;                           ///< per seed, >= 1
  int max_seeds = 32;                                ///< attempts per target, >= 1
  IkSeeding seeding = IkSeeding::kMidThenRandom;
  std::uint64_t rng_seed = 0;         ///< fixed: results are reproducible
  Eigen::MatrixXd given_seeds;        ///< dof x S, for IkSeeding::kGiven
  bool free_tool_z_rotation = false;  ///< ignore rotation about the tool z axis (suction grasps)
  /// Joint limits shrunk about their centres, in [1e-6, 1]: seeds are drawn inside the shrunk
  /// limits and the joint-limit weights / null-space avoidance keep away from them; iterates are
  /// clamped to the real limits, so solutions near a limit are still found and never leave it.
  /// (Continuous joints over a whole turn are not shrunk and wrap: ChainJoint::continuous.)
  double limit_shrink = 0.96;
  IkKeep keep = IkKeep::kFirstSuccess;
  Eigen::VectorXd reference;          ///< dof, for IkKeep::kClosestToReference
  double manipulability_limit = 0.1;  ///< damping k = gain (1 - m/limit)^2 when m < limit
  double damping_gain = 0.001;
  double null_space_gain = 0.01;   ///< joint-limit avoidance in the null space
  double max_rotation_step = 0.5;  ///< radians: rotation error clipped per iteration
  double max_position_step = 0.2;  ///< metres: position error clipped per iteration (ours)

  /// Tolerances of 1e-5 m and 1e-5 rad, and max_iterations 100 (the defaults: 1 mm, 1 degree,
  /// 50).
  static IkOptions strict();
};

/// Per-target results (T targets).
struct IkResult {
  std::vector<std::uint8_t> success;   ///< 1 when q(:, t) meets the tolerances
  Eigen::MatrixXd q;  ///< dof x T; the best attempt even when unsuccessful (smallest error as
                      ///< kSmallestError measures it)
  std::vector<double> position_error;  ///< metres
  std::vector<double> rotation_error;  ///< radians (about the free axis excluded when set)
  std::vector<int> iterations;         ///< total iterations spent on the target, all seeds
  std::vector<int> seeds_tried;
  std::int64_t solved() const;
};

/// Batched IK solver for one chain on one device.
class IkSolver {
 public:
  /// Validates the options against the chain: kInvalidArgument (a value out of range, an
  /// unknown seeding or keep, a given seed outside the limits), kShapeMismatch (given_seeds or
  /// reference of the wrong size), kResourceLimit (max_iterations x max_seeds over its bound, a
  /// chain of more than 12 joints), kDeviceUnavailable / kUnsupported (the device).
  IkSolver(KinematicChain chain, IkOptions options = {}, Device device = Device::cpu());
  /// Solves T_base_tool targets. Throws kInvalidArgument on non-finite or non-rigid targets or
  /// an empty list, kOutOfMemory when the results do not fit.
  IkResult solve(const std::vector<Transform>& targets) const;
  const KinematicChain& chain() const { return chain_; }
  const IkOptions& options() const { return options_; }
  Device device() const { return device_; }

 private:
  KinematicChain chain_;
  IkOptions options_;
  Device device_;
};

}  // namespace pilekit
