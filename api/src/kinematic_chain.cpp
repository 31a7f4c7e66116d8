// Kinematic chains: URDF parsing (urdfdom), the Panda preset, and double-precision scalar FK and
// Jacobian on the host (the reference the batched kernels are tested against).


#include <cmath>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "api/src/urdf_model.hpp"
#include "api/src/validate.hpp"
#include "pilekit/kinematics.hpp"

namespace pilekit {

using detail::fail;
using detail::str;

class KinematicChainBuilder {
 public:
  static KinematicChain make() { return KinematicChain(); }
  static void set(KinematicChain& c, std::vector<ChainJoint> joints, std::string base,
                  std::string tip, Transform tip_offset, Transform tool, Eigen::VectorXd lo,
                  Eigen::VectorXd hi) {
    c.joints_ = std::move(joints);
    c.base_link_ = std::move(base);
    c.tip_link_ = std::move(tip);
    c.tip_offset_ = tip_offset;
    c.tool_ = tool;
    c.lower_ = std::move(lo);
    c.upper_ = std::move(hi);
  }
};

namespace {

Transform to_transform(const urdf::Pose& p) {
  Transform T = Transform::Identity();
  T.linear() =
      Eigen::Quaterniond(p.rotation.w, p.rotation.x, p.rotation.y, p.rotation.z).toRotationMatrix();
  T.translation() = Eigen::Vector3d(p.position.x, p.position.y, p.position.z);
  return T;
}

/// A joint origin the chain can use: a finite rotation and a translation within 1e9 m, the bound
/// of every other position (tools, collision origins). (1e17 m passed before, and rounding then
/// erased the links' offsets: FK, IK and the collision model's pair filter went wrong; found by
/// a review.)
void check_joint_origin(const urdf::Joint& j) {
  const urdf::Pose& p = j.parent_to_joint_origin_transform;
  const double xyz[3] = {p.position.x, p.position.y, p.position.z};
  for (int i = 0; i < 3; ++i)
    if (!(std::isfinite(xyz[i]) && std::fabs(xyz[i]) <= detail::kMaxPositionMetres))
      fail(ErrorCode::kParseError, "joint '" + j.name + "' has origin " + "xyz"[i] + " = " +
                                       str(xyz[i]) + ": must be finite and within 1e9 m");
  if (!(std::isfinite(p.rotation.x) && std::isfinite(p.rotation.y) && std::isfinite(p.rotation.z) &&
        std::isfinite(p.rotation.w)))
    fail(ErrorCode::kParseError, "joint '" + j.name + "' has a non-finite origin rotation");
}

KinematicChain chain_from_model(const urdf::ModelInterfaceSharedPtr& model, const std::string& base,
                                const std::string& tip, const Transform& tool) {
  if (!model) fail(ErrorCode::kParseError, "URDF does not parse");
  if (!model->getLink(base))
    fail(ErrorCode::kInvalidArgument,
         "base_link '" + base + "' is not a link of robot '" + model->getName() + "'");
  if (!model->getLink(tip))
    fail(ErrorCode::kInvalidArgument,
         "tip_link '" + tip + "' is not a link of robot '" + model->getName() + "'");
  detail::check_rigid(tool, "tool");
  // Walk from the tip up to the base; the base must be an ancestor of the tip (a serial path).
  std::vector<urdf::JointConstSharedPtr> path;
  for (urdf::LinkConstSharedPtr l = model->getLink(tip); l->name != base;) {
    const urdf::JointConstSharedPtr j = l->parent_joint;
    if (!j)
      fail(ErrorCode::kInvalidArgument, "no serial path from base_link '" + base +
                                            "' to tip_link '" + tip + "': '" + base +
                                            "' is not an ancestor of '" + tip + "'");
    path.push_back(j);
    if (path.size() > model->links_.size())
      fail(ErrorCode::kInvalidArgument, "the URDF's joints from tip_link '" + tip +
                                            "' up towards base_link '" + base +
                                            "' form a loop (joint '" + j->name + "')");
    l = model->getLink(j->parent_link_name);
    if (!l)
      fail(ErrorCode::kParseError, "joint '" + j->name + "' names a parent link '" +
                                       j->parent_link_name + "' that the URDF lacks");
  }
  std::vector<ChainJoint> joints;
  std::vector<double> lo, hi;
  Transform pending = Transform::Identity();  // fixed transforms since the last moving joint
  for (auto it = path.rbegin(); it != path.rend(); ++it) {
    const urdf::Joint& j = **it;
    check_joint_origin(j);
    const Transform origin = pending * to_transform(j.parent_to_joint_origin_transform);
    if (j.type == urdf::Joint::FIXED) {
      pending = origin;
      continue;
    }
    if (j.type == urdf::Joint::FLOATING || j.type == urdf::Joint::PLANAR ||
        j.type == urdf::Joint::UNKNOWN)
      fail(ErrorCode::kInvalidArgument,
           "joint '" + j.name + "' on the path is floating/planar: not a serial chain");
    // A mimic joint follows another joint: as a joint of its own it would be a free degree of
    // freedom the robot does not have (FK, the Jacobian and IK would all be wrong).
    if (j.mimic)
      fail(ErrorCode::kUnsupported, "joint '" + j.name + "' on the path mimics joint '" +
                                        j.mimic->joint_name +
                                        "': mimic joints are not supported in kinematic chains");
    ChainJoint cj;
    cj.name = j.name;
    cj.child_link = j.child_link_name;
    cj.type = j.type == urdf::Joint::PRISMATIC ? JointType::kPrismatic : JointType::kRevolute;
    cj.origin = origin;
    cj.continuous = j.type == urdf::Joint::CONTINUOUS;
    cj.axis = Eigen::Vector3d(j.axis.x, j.axis.y, j.axis.z);
    // scaled by its largest component first: the norm of an axis like (1e200, 0, 0) overflows,
    // and normalize() then gave (0, 0, 0) (found by a review)
    const double big = cj.axis.cwiseAbs().maxCoeff();
    if (!(big > 0) || !std::isfinite(big))
      fail(ErrorCode::kParseError, "joint '" + j.name + "' has a zero or non-finite axis");
    const double norm = cj.axis.norm();
    if (!(std::isfinite(norm) && norm > 1e-150)) cj.axis /= big;  // (else the same bits as before)
    cj.axis.normalize();
    double l = -M_PI, u = M_PI;
    if (j.type != urdf::Joint::CONTINUOUS) {
      if (!j.limits) fail(ErrorCode::kParseError, "joint '" + j.name + "' has no <limit>");
      l = j.limits->lower;
      u = j.limits->upper;
      // (with_limits' bounds, as a parse error of the file: the +-1e30 bound came back as
      // kInvalidArgument from with_limits before; found by a review)
      if (!(u - l >= 1e-9 && std::fabs(l) <= 1e30 && std::fabs(u) <= 1e30))
        fail(ErrorCode::kParseError, "joint '" + j.name + "' has <limit lower=" + str(l) +
                                         " upper=" + str(u) +
                                         ">: need both within +-1e30 and upper - lower >= 1e-9");
    }
    lo.push_back(l);
    hi.push_back(u);
    joints.push_back(cj);
    pending = Transform::Identity();
  }
  if (joints.empty())
    fail(ErrorCode::kInvalidArgument,
         "the path from '" + base + "' to '" + tip + "' has no moving joint");
  KinematicChain c = KinematicChainBuilder::make();
  KinematicChainBuilder::set(c, std::move(joints), base, tip, pending, tool,
                             Eigen::Map<Eigen::VectorXd>(lo.data(), lo.size()),
                             Eigen::Map<Eigen::VectorXd>(hi.data(), hi.size()));
  return c.with_limits(c.lower(), c.upper());  // validates the limits
}

void check_q(const KinematicChain& c, const Eigen::VectorXd& q) {
  if (q.size() != c.dof())
    fail(ErrorCode::kShapeMismatch,
         "q has " + str(q.size()) + " values for a chain of " + str(c.dof()) + " joints");
  if (!q.allFinite()) fail(ErrorCode::kInvalidArgument, "q has a non-finite value");
}

Transform joint_motion(const ChainJoint& j, double q) {
  Transform M = Transform::Identity();
  if (j.type == JointType::kRevolute)
    M.linear() = Eigen::AngleAxisd(q, j.axis).toRotationMatrix();
  else
    M.translation() = q * j.axis;
  return M;
}

}  // namespace

KinematicChain KinematicChain::from_urdf_file(const std::string& path, const std::string& base,
                                              const std::string& tip, const Transform& tool) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec))
    fail(ErrorCode::kIoError, "URDF file '" + path + "' does not exist or is not a regular file");
  std::ifstream in(path);
  if (!in) fail(ErrorCode::kIoError, "cannot open URDF file '" + path + "'");
  const std::string text = detail::out_of_memory_as_error("KinematicChain::from_urdf_file", [&] {
    std::stringstream ss;
    ss << in.rdbuf();
    return ss.str();
  });
  return from_urdf_string(text, base, tip, tool);
}

KinematicChain KinematicChain::from_urdf_string(const std::string& xml, const std::string& base,
                                                const std::string& tip, const Transform& tool) {
  return detail::out_of_memory_as_error("KinematicChain::from_urdf_string", [&] {
    // owned so that a model with a link loop is freed too
    const detail::UrdfModel model = detail::UrdfModel::parse(xml, false, "URDF");
    return chain_from_model(model.get(), base, tip, tool);
  });
}

KinematicChain KinematicChain::panda(const Transform& tool) {
  // Modified DH (Craig): T_{i-1,i} = RotX(alpha) TransX(a) RotZ(theta) TransZ(d); theta offsets 0.
  const double a[7] = {0, 0, 0, 0.0825, -0.0825, 0, 0.088};
  const double d[7] = {0.333, 0, 0.316, 0, 0.384, 0, 0};
  const double alpha[7] = {0, -M_PI / 2, M_PI / 2, M_PI / 2, -M_PI / 2, M_PI / 2, M_PI / 2};
  const double lo[7] = {-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973};
  const double hi[7] = {2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973};
  std::vector<ChainJoint> joints;
  for (int i = 0; i < 7; ++i) {
    ChainJoint j;
    j.name = "panda_joint" + std::to_string(i + 1);
    j.child_link = "panda_link" + std::to_string(i + 1);
    j.type = JointType::kRevolute;
    j.origin = Transform(Eigen::AngleAxisd(alpha[i], Eigen::Vector3d::UnitX())) *
               Eigen::Translation3d(a[i], 0, 0) * Eigen::Translation3d(0, 0, d[i]);
    j.axis = Eigen::Vector3d::UnitZ();
    joints.push_back(j);
  }
  Transform flange = Transform::Identity();
  flange.translation() = Eigen::Vector3d(0, 0, 0.107);
  KinematicChain c = KinematicChainBuilder::make();
  KinematicChainBuilder::set(c, std::move(joints), "panda_link0", "panda_link8", flange,
                             Transform::Identity(), Eigen::Map<const Eigen::VectorXd>(lo, 7),
                             Eigen::Map<const Eigen::VectorXd>(hi, 7));
  return c.with_tool(tool);
}

Transform KinematicChain::panda_suction_tool() {
  Transform T = Transform::Identity();
  T.linear() = Eigen::AngleAxisd(M_PI / 4, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  T.translation() = Eigen::Vector3d(0, 0, 0.134);
  return T;
}

Eigen::VectorXd KinematicChain::panda_home() {
  Eigen::VectorXd q(7);
  q << 0, -M_PI / 4, 0, -M_PI / 2, 0, M_PI / 4, M_PI / 4;
  return q;
}

KinematicChain KinematicChain::with_limits(const Eigen::VectorXd& lower,
                                           const Eigen::VectorXd& upper) const {
  if (lower.size() != dof() || upper.size() != dof())
    fail(ErrorCode::kShapeMismatch, "limits have " + str(lower.size()) + " / " + str(upper.size()) +
                                        " values for " + str(dof()) + " joints");
  for (int i = 0; i < dof(); ++i)
    // (bounded: the limit weights take up to the 4th power of the range, which must stay
    // finite and nonzero: above about 1e30 it overflows, below about 1e-77 it underflows and
    // the weights were NaN; URDFs write "no limit" as +-1e10 and such)
    if (!(std::isfinite(lower[i]) && std::isfinite(upper[i]) && upper[i] - lower[i] >= 1e-9 &&
          std::fabs(lower[i]) <= 1e30 && std::fabs(upper[i]) <= 1e30))
      fail(ErrorCode::kInvalidArgument,
           "limits of joint " + str(i) + " ('" + joints_[i].name +
               "') must be within +-1e30 with upper - lower >= 1e-9, got [" + str(lower[i]) + ", " +
               str(upper[i]) + "]");
  KinematicChain c = *this;
  c.lower_ = lower;
  c.upper_ = upper;
  return c;
}

KinematicChain KinematicChain::with_tool(const Transform& tool) const {
  detail::check_rigid(tool, "tool");
  KinematicChain c = *this;
  c.tool_ = tool;
  return c;
}

std::vector<Transform> KinematicChain::link_poses(const Eigen::VectorXd& q) const {
  check_q(*this, q);
  std::vector<Transform> out;
  Transform T = Transform::Identity();
  for (int i = 0; i < dof(); ++i) {
    T = T * joints_[i].origin * joint_motion(joints_[i], q[i]);
    out.push_back(T);
  }
  out.push_back(T * tip_offset_);
  return out;
}

Transform KinematicChain::fk(const Eigen::VectorXd& q) const {
  return link_poses(q).back() * tool_;
}

Eigen::Matrix<double, 6, Eigen::Dynamic> KinematicChain::jacobian(const Eigen::VectorXd& q) const {
  check_q(*this, q);
  std::vector<Transform> frames;  // joint frames (before the joint's motion, rotation same axis)
  Transform T = Transform::Identity();
  for (int i = 0; i < dof(); ++i) {
    frames.push_back(T * joints_[i].origin);
    T = frames.back() * joint_motion(joints_[i], q[i]);
  }
  const Eigen::Vector3d p_tool = (T * tip_offset_ * tool_).translation();
  Eigen::Matrix<double, 6, Eigen::Dynamic> J(6, dof());
  for (int i = 0; i < dof(); ++i) {
    const Eigen::Vector3d axis = frames[i].linear() * joints_[i].axis;
    if (joints_[i].type == JointType::kRevolute) {
      J.col(i).head<3>() = axis.cross(p_tool - frames[i].translation());
      J.col(i).tail<3>() = axis;
    } else {
      J.col(i).head<3>() = axis;
      J.col(i).tail<3>().setZero();
    }
  }
  return J;
}

}  // namespace pilekit
