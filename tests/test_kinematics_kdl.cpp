// Kinematics: chains from the Panda URDF and the built-in Panda preset vs Orocos KDL (FK and
// Jacobian), the reference FK values of KERNEL_SPEC section 5, Jacobian vs finite differences,
// batched forward_kinematics vs the scalar KinematicChain::fk / jacobian, and IkSolver on many
// reachable targets with every success checked independently (limits + KinematicChain::fk).
// KDL parts need PILEKIT_HAVE_KDL (liborocos-kdl-dev + libkdl-parser-dev) and skip otherwise.

#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <functional>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include "support/data.hpp"
#include "support/odd_chain.hpp"

#ifdef PILEKIT_HAVE_KDL
#include <kdl/chain.hpp>
#include <kdl/chainfksolverpos_recursive.hpp>
#include <kdl/chainiksolverpos_lma.hpp>
#include <kdl/chainjnttojacsolver.hpp>
#include <kdl/tree.hpp>
#include <kdl_parser/kdl_parser.hpp>
#endif

using namespace pilekit;

namespace {

constexpr double kDeg = M_PI / 180.0;

std::string panda_urdf() { return testdata::data_dir() + "/panda/panda.urdf"; }
bool have_urdf() { return static_cast<bool>(std::ifstream(panda_urdf())); }
#define SKIP_WITHOUT_URDF()                                  \
  if (!have_urdf())                                          \
  GTEST_SKIP() << "Panda URDF not found at " << panda_urdf() \
               << " (set PILEKIT_DATA to the folder holding panda/panda.urdf)"

/// Angle of the relative rotation A^T B, accurate near 0 (atan2 on the quaternion, not acos).
double rotation_angle(const Eigen::Matrix3d& A, const Eigen::Matrix3d& B) {
  return Eigen::AngleAxisd(Eigen::Quaterniond(A.transpose() * B).normalized()).angle();
}
/// Angle between two unit vectors, accurate near 0.
double vector_angle(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  return std::atan2(a.cross(b).norm(), a.dot(b));
}
/// log(R) as a rotation vector.
Eigen::Vector3d rotation_log(const Eigen::Matrix3d& R) {
  const Eigen::AngleAxisd aa(Eigen::Quaterniond(R).normalized());
  return aa.angle() * aa.axis();
}
/// Rotation matrix of a unit quaternion given as x, y, z, w.
Eigen::Matrix3d quat_xyzw(double x, double y, double z, double w) {
  return Eigen::Quaterniond(w, x, y, z).normalized().toRotationMatrix();
}

/// Uniform random configurations within [lo, hi] (one per column), fixed seed.
Eigen::MatrixXd random_configs(const Eigen::VectorXd& lo, const Eigen::VectorXd& hi, int n,
                               unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  Eigen::MatrixXd q(lo.size(), n);
  for (int c = 0; c < n; ++c)
    for (int j = 0; j < lo.size(); ++j) q(j, c) = lo[j] + u(rng) * (hi[j] - lo[j]);
  return q;
}

/// The Panda datasheet limits (those of the preset).
const KinematicChain& preset() {
  static const KinematicChain c = KinematicChain::panda();
  return c;
}

/// Reachable targets: FK of uniform random in-limit configurations.
struct Targets {
  Eigen::MatrixXd q;  ///< generating configurations
  std::vector<Transform> T;
};
Targets make_targets(const KinematicChain& c, int n, unsigned seed) {
  Targets t;
  t.q = random_configs(c.lower(), c.upper(), n, seed);
  for (int i = 0; i < n; ++i) t.T.push_back(c.fk(t.q.col(i)));
  return t;
}

bool within_limits(const KinematicChain& c, const Eigen::VectorXd& q) {
  for (int j = 0; j < c.dof(); ++j)
    if (!(q[j] >= c.lower()[j] && q[j] <= c.upper()[j])) return false;
  return true;
}

/// Independent check of one IK answer: in the chain's limits and fk(q) within the tolerances.
/// Returns an empty string when fine, else why not.
std::string check_solution(const KinematicChain& c, const Eigen::VectorXd& q, const Transform& T,
                           double pos_tol, double rot_tol, bool free_z = false) {
  if (!q.allFinite()) return "non-finite q";
  if (!within_limits(c, q)) return "q outside the joint limits";
  const Transform F = c.fk(q);
  const double pe = (F.translation() - T.translation()).norm();
  const double re = free_z ? vector_angle(F.linear().col(2), T.linear().col(2))
                           : rotation_angle(F.linear(), T.linear());
  // A relative slack of 1e-9 only absorbs the difference between two ways of computing the error.
  if (pe > pos_tol * (1 + 1e-9)) return "position error " + std::to_string(pe) + " m";
  if (re > rot_tol * (1 + 1e-9)) return "rotation error " + std::to_string(re) + " rad";
  return "";
}

/// Expects `fn` to throw pilekit::Error with `code` and a message containing `needle`.
void expect_error(const std::function<void()>& fn, ErrorCode code, const std::string& needle,
                  const std::string& what) {
  try {
    fn();
    ADD_FAILURE() << what << ": no exception";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), code) << what << ": got " << to_string(e.code()) << ": " << e.what();
    EXPECT_NE(std::string(e.what()).find(needle), std::string::npos)
        << what << ": message does not name '" << needle << "': " << e.what();
  } catch (const std::exception& e) {
    ADD_FAILURE() << what << ": threw a non-pilekit exception: " << e.what();
  }
}

#ifdef PILEKIT_HAVE_KDL
KDL::Chain kdl_chain(const std::string& base, const std::string& tip) {
  KDL::Tree tree;
  EXPECT_TRUE(kdl_parser::treeFromFile(panda_urdf(), tree));
  KDL::Chain chain;
  EXPECT_TRUE(tree.getChain(base, tip, chain));
  return chain;
}
KDL::JntArray to_kdl(const Eigen::VectorXd& q) {
  KDL::JntArray a(static_cast<unsigned>(q.size()));
  a.data = q;
  return a;
}
Transform from_kdl(const KDL::Frame& f) {
  Transform T = Transform::Identity();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) T.linear()(r, c) = f.M(r, c);
    T.translation()[r] = f.p(r);
  }
  return T;
}
#endif

/// FK of `chain` vs KDL from panda_link0 to `kdl_tip`, followed by `kdl_after` (a fixed transform).
void compare_fk_with_kdl(const KinematicChain& chain, const std::string& kdl_tip,
                         const Transform& kdl_after, const char* what) {
#ifdef PILEKIT_HAVE_KDL
  const KDL::Chain kc = kdl_chain("panda_link0", kdl_tip);
  ASSERT_EQ(static_cast<int>(kc.getNrOfJoints()), chain.dof());
  KDL::ChainFkSolverPos_recursive fk(kc);
  const Eigen::MatrixXd q = random_configs(preset().lower(), preset().upper(), 1000, 12345);
  double worst_p = 0, worst_r = 0;
  for (int i = 0; i < q.cols(); ++i) {
    KDL::Frame f;
    ASSERT_GE(fk.JntToCart(to_kdl(q.col(i)), f), 0);
    const Transform ref = from_kdl(f) * kdl_after;
    const Transform got = chain.fk(q.col(i));
    worst_p = std::max(worst_p, (got.translation() - ref.translation()).norm());
    worst_r = std::max(worst_r, rotation_angle(got.linear(), ref.linear()));
  }
  EXPECT_LE(worst_p, 1e-9) << what;
  EXPECT_LE(worst_r, 1e-9) << what;
  std::printf("[ kdl fk   ] %s: worst position %.3g m, rotation %.3g rad over 1000 configs\n", what,
              worst_p, worst_r);
#else
  (void)chain, (void)kdl_tip, (void)kdl_after, (void)what;
  GTEST_SKIP() << "Orocos KDL / kdl_parser not found at configure time";
#endif
}

}  // namespace

// ---- (a) FK vs KDL ----------------------------------------------------------------------------

TEST(KinematicsKdl, UrdfChainFkMatchesKdl) {
  SKIP_WITHOUT_URDF();
  const auto c = KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_link8");
  EXPECT_EQ(c.dof(), 7);
  compare_fk_with_kdl(c, "panda_link8", Transform::Identity(), "URDF link0->link8");
}

TEST(KinematicsKdl, UrdfChainToHandWithToolMatchesKdl) {
  // panda_hand lies after two fixed joints (link7->link8->hand, the second rotated -pi/4 about z);
  // plus a tool transform on top.
  SKIP_WITHOUT_URDF();
  const Transform tool = KinematicChain::panda_suction_tool();
  const auto c = KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_hand", tool);
  EXPECT_EQ(c.tip_link(), "panda_hand");
  compare_fk_with_kdl(c, "panda_hand", tool, "URDF link0->hand + suction tool");
}

TEST(KinematicsKdl, PandaPresetFkMatchesKdl) {
  SKIP_WITHOUT_URDF();
  compare_fk_with_kdl(preset(), "panda_link8", Transform::Identity(), "panda() preset");
}

TEST(Kinematics, UrdfLimitsAreTheHardLimitsAndPresetTheDatasheet) {
  SKIP_WITHOUT_URDF();
  const auto c = KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_link8");
  Eigen::VectorXd hard_lo(7), hard_hi(7), ds_lo(7), ds_hi(7);
  hard_lo << -2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671;
  hard_hi << 2.9671, 1.8326, 2.9671, 0.0873, 2.9671, 3.8223, 2.9671;
  ds_lo << -2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973;
  ds_hi << 2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973;
  EXPECT_LE((c.lower() - hard_lo).cwiseAbs().maxCoeff(), 1e-12);
  EXPECT_LE((c.upper() - hard_hi).cwiseAbs().maxCoeff(), 1e-12);
  EXPECT_LE((preset().lower() - ds_lo).cwiseAbs().maxCoeff(), 1e-12);
  EXPECT_LE((preset().upper() - ds_hi).cwiseAbs().maxCoeff(), 1e-12);
  for (int j = 0; j < 7; ++j) {
    EXPECT_EQ(c.joints()[j].name, "panda_joint" + std::to_string(j + 1));
    EXPECT_EQ(preset().joints()[j].name, c.joints()[j].name);
    EXPECT_EQ(preset().joints()[j].child_link, c.joints()[j].child_link);
  }
}

// ---- (b) reference FK values (KERNEL_SPEC section 5, data README section 2) --------------------

TEST(Kinematics, ReferenceFkValues) {
  std::vector<std::pair<std::string, KinematicChain>> chains{{"panda() preset", preset()}};
  if (have_urdf())
    chains.emplace_back("URDF link0->link8",
                        KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_link8"));
  Eigen::VectorXd q_readme(7);
  q_readme << 0, -M_PI / 4, 0, -3 * M_PI / 4, 0, M_PI / 2, M_PI / 4;
  // Quaternions compared as rotation matrices: xyzw (1, 0, 0, 0) has w = 0, so a sign
  // normalisation to w >= 0 is ambiguous.
  struct Case {
    const char* name;
    Eigen::VectorXd q;
    Eigen::Vector3d p;
    Eigen::Matrix3d R;
    bool check_R;
  };
  const std::vector<Case> cases{
      {"q = 0", Eigen::VectorXd::Zero(7), {0.088, 0, 0.926}, quat_xyzw(1, 0, 0, 0), true},
      {"panda_home()",
       KinematicChain::panda_home(),
       {0.136083, 0, 0.837647},
       quat_xyzw(0.923880, -0.382683, 0, 0),
       true},
      {"README q", q_readme, {0.306891, 0, 0.590282}, Eigen::Matrix3d::Identity(), false},
  };
  EXPECT_LE((quat_xyzw(1, 0, 0, 0) - Eigen::Vector3d(1, -1, -1).asDiagonal().toDenseMatrix())
                .cwiseAbs()
                .maxCoeff(),
            1e-15);
  for (const auto& [cname, c] : chains) {
    for (const auto& k : cases) {
      const Transform T = c.fk(k.q);
      EXPECT_LE((T.translation() - k.p).cwiseAbs().maxCoeff(), 1e-6)
          << cname << ", " << k.name << ": position " << T.translation().transpose();
      if (k.check_R) {
        EXPECT_LE((T.linear() - k.R).cwiseAbs().maxCoeff(), 1e-6)
            << cname << ", " << k.name << ": rotation\n"
            << T.linear();
      }
    }
  }
  // The hand at the README configuration has rotation diag(1, -1, -1).
  if (have_urdf()) {
    const auto hand = KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_hand");
    const Transform T = hand.fk(q_readme);
    EXPECT_LE((T.linear() - quat_xyzw(1, 0, 0, 0)).cwiseAbs().maxCoeff(), 1e-6) << T.linear();
    EXPECT_LE((T.translation() - Eigen::Vector3d(0.306891, 0, 0.590282)).norm(), 1e-6);
  }
  // The suction tool: TCP 0.134 m beyond the flange along its z, rotated 45 degrees about z.
  const Transform tcp =
      KinematicChain::panda(KinematicChain::panda_suction_tool()).fk(Eigen::VectorXd::Zero(7));
  EXPECT_LE((tcp.translation() - Eigen::Vector3d(0.088, 0, 0.926 - 0.134)).norm(), 1e-12);
}

// ---- (c) Jacobian vs finite differences and vs KDL ---------------------------------------------

// Largest |J - central difference of fk| over the columns of q (h = 1e-6).
double worst_fd_jacobian_error(const KinematicChain& c, const Eigen::MatrixXd& q) {
  const double h = 1e-6;
  double worst = 0;
  for (int i = 0; i < q.cols(); ++i) {
    const Eigen::MatrixXd J = c.jacobian(q.col(i));
    for (int j = 0; j < c.dof(); ++j) {
      Eigen::VectorXd qp = q.col(i), qm = q.col(i);
      qp[j] += h;
      qm[j] -= h;
      const Transform Tp = c.fk(qp), Tm = c.fk(qm);
      const Eigen::Vector3d v = (Tp.translation() - Tm.translation()) / (2 * h);
      const Eigen::Vector3d w = rotation_log(Tp.linear() * Tm.linear().transpose()) / (2 * h);
      worst = std::max(worst, (J.col(j).head<3>() - v).cwiseAbs().maxCoeff());
      worst = std::max(worst, (J.col(j).tail<3>() - w).cwiseAbs().maxCoeff());
    }
  }
  return worst;
}

TEST(Kinematics, JacobianMatchesCentralDifferences) {
  for (const Transform& tool : {Transform::Identity(), KinematicChain::panda_suction_tool()}) {
    const KinematicChain c = KinematicChain::panda(tool);
    const Eigen::MatrixXd q = random_configs(c.lower(), c.upper(), 100, 777);
    ASSERT_EQ(c.jacobian(q.col(0)).cols(), 7);
    const double worst = worst_fd_jacobian_error(c, q);
    EXPECT_LE(worst, 1e-6);
    std::printf("[ fd jac   ] worst |J - FD| = %.3g\n", worst);
  }
}

TEST(KinematicsKdl, JacobianMatchesKdl) {
  SKIP_WITHOUT_URDF();
#ifdef PILEKIT_HAVE_KDL
  // KDL's Jacobian: rows (v, w) like ours, in the base frame, reference point = the KDL chain's
  // tip (panda_link8). With a tool, the reference point moves to the TCP: changeRefPoint by the
  // base-frame vector from link8 to the TCP.
  const KDL::Chain kc = kdl_chain("panda_link0", "panda_link8");
  KDL::ChainJntToJacSolver jac(kc);
  KDL::ChainFkSolverPos_recursive fk(kc);
  const Transform tool = KinematicChain::panda_suction_tool();
  const auto urdf = KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_link8");
  const auto urdf_tool = urdf.with_tool(tool);
  const Eigen::MatrixXd q = random_configs(preset().lower(), preset().upper(), 100, 4242);
  double worst[4] = {0, 0, 0, 0};
  for (int i = 0; i < q.cols(); ++i) {
    KDL::Jacobian J(7);
    ASSERT_GE(jac.JntToJac(to_kdl(q.col(i)), J), 0);
    KDL::Frame f;
    ASSERT_GE(fk.JntToCart(to_kdl(q.col(i)), f), 0);
    const Eigen::Matrix<double, 6, 7> J_flange = J.data;
    J.changeRefPoint(
        f.M * KDL::Vector(tool.translation()[0], tool.translation()[1], tool.translation()[2]));
    const Eigen::Matrix<double, 6, 7> J_tcp = J.data;
    worst[0] = std::max(worst[0], (urdf.jacobian(q.col(i)) - J_flange).cwiseAbs().maxCoeff());
    worst[1] = std::max(worst[1], (preset().jacobian(q.col(i)) - J_flange).cwiseAbs().maxCoeff());
    worst[2] = std::max(worst[2], (urdf_tool.jacobian(q.col(i)) - J_tcp).cwiseAbs().maxCoeff());
    worst[3] = std::max(
        worst[3], (KinematicChain::panda(tool).jacobian(q.col(i)) - J_tcp).cwiseAbs().maxCoeff());
  }
  const char* names[4] = {"URDF chain", "panda() preset", "URDF chain + tool", "preset + tool"};
  for (int k = 0; k < 4; ++k) {
    EXPECT_LE(worst[k], 1e-9) << names[k];
    std::printf("[ kdl jac  ] %s: worst |J - J_kdl| = %.3g\n", names[k], worst[k]);
  }
#else
  GTEST_SKIP() << "Orocos KDL / kdl_parser not found at configure time";
#endif
}

// ---- (d) batched forward_kinematics vs the scalar chain ----------------------------------------

namespace {

void check_batched_fk(const KinematicChain& c, int B, bool with_jacobian, std::int64_t pad,
                      const char* what) {
  const int n = c.dof();
  const std::int64_t ld = B + pad;  // row stride of every array (pad = 0: contiguous)
  const Eigen::MatrixXd qm = random_configs(c.lower(), c.upper(), B, 1000 + B);
  std::vector<double> q(n * ld, NAN), pos(3 * ld, NAN), rot(9 * ld, NAN),
      jac(with_jacobian ? 6 * n * ld : 0, NAN);
  for (int j = 0; j < n; ++j)
    for (int b = 0; b < B; ++b) q[j * ld + b] = qm(j, b);
  const ImageView<const double> qv(q.data(), {n, B}, {ld, 1});
  const ImageView<double> pv(pos.data(), {3, B}, {ld, 1}), rv(rot.data(), {9, B}, {ld, 1});
  ImageView<double> jv;
  if (with_jacobian) jv = ImageView<double>(jac.data(), {6 * n, B}, {ld, 1});
  forward_kinematics(c, qv, pv, rv, jv);
  double worst_p = 0, worst_r = 0, worst_j = 0;
  for (int b = 0; b < B; ++b) {
    const Transform T = c.fk(qm.col(b));
    for (int r = 0; r < 3; ++r) {
      worst_p = std::max(worst_p, std::abs(pos[r * ld + b] - T.translation()[r]));
      for (int k = 0; k < 3; ++k)
        worst_r = std::max(worst_r, std::abs(rot[(3 * r + k) * ld + b] - T.linear()(r, k)));
    }
    if (with_jacobian) {
      const Eigen::MatrixXd J = c.jacobian(qm.col(b));
      for (int j = 0; j < n; ++j)
        for (int r = 0; r < 6; ++r)
          worst_j = std::max(worst_j, std::abs(jac[(6 * j + r) * ld + b] - J(r, j)));
    }
  }
  // NaN never compares > worst, so check finiteness separately (a column left unwritten).
  for (int b = 0; b < B; ++b) {
    for (int r = 0; r < 3; ++r) ASSERT_TRUE(std::isfinite(pos[r * ld + b])) << what << " B=" << B;
    for (int r = 0; r < 9; ++r) ASSERT_TRUE(std::isfinite(rot[r * ld + b])) << what << " B=" << B;
    if (with_jacobian) {
      for (int r = 0; r < 6 * n; ++r)
        ASSERT_TRUE(std::isfinite(jac[r * ld + b])) << what << " B=" << B;
    }
  }
  // The padding between rows is not written.
  for (std::int64_t i = 0; i < static_cast<std::int64_t>(pos.size()); ++i)
    if (i % ld >= B) {
      ASSERT_TRUE(std::isnan(pos[i])) << what << ": padding written";
    }
  EXPECT_LE(worst_p, 1e-12) << what << " B=" << B;
  EXPECT_LE(worst_r, 1e-12) << what << " B=" << B;
  EXPECT_LE(worst_j, 1e-12) << what << " B=" << B;
}

}  // namespace

TEST(Kinematics, BatchedFkMatchesScalarChain) {
  std::vector<std::pair<std::string, KinematicChain>> chains{
      {"preset", preset()},
      {"preset + suction tool", KinematicChain::panda(KinematicChain::panda_suction_tool())}};
  if (have_urdf())
    chains.emplace_back("URDF link0->hand",
                        KinematicChain::from_urdf_file(panda_urdf(), "panda_link0", "panda_hand"));
  for (const auto& [name, c] : chains)
    for (int B : {1, 7, 64, 1000}) {
      check_batched_fk(c, B, true, 0, name.c_str());
      check_batched_fk(c, B, false, 0, name.c_str());
    }
}

KinematicChain odd_chain() { return testdata::odd_chain(); }

TEST(Kinematics, GeneralAxesAndPrismaticJoints) {
  const KinematicChain c = odd_chain();
  ASSERT_EQ(c.dof(), 7);
  EXPECT_EQ(c.joints()[1].type, JointType::kPrismatic);
  EXPECT_EQ(c.joints()[3].type, JointType::kPrismatic);
  // the scalar chain's Jacobian against central differences of its FK
  const Eigen::MatrixXd q = random_configs(c.lower(), c.upper(), 100, 31337);
  EXPECT_LE(worst_fd_jacobian_error(c, q), 1e-6);
  // a prismatic joint moves the tool along its axis, without rotating it
  Eigen::VectorXd q0 = c.mid_limits(), q1 = q0;
  q1[3] += 0.1;
  const Transform T0 = c.fk(q0), T1 = c.fk(q1);
  EXPECT_LE(rotation_angle(T0.linear(), T1.linear()), 1e-12);
  EXPECT_NEAR((T1.translation() - T0.translation()).norm(), 0.1, 1e-12);
  // the batched kernel (vector lanes and scalar tails) against the scalar chain
  for (int B : {1, 7, 64, 1000}) {
    check_batched_fk(c, B, true, 0, "odd chain");
    check_batched_fk(c, B, false, 0, "odd chain");
  }
  check_batched_fk(c, 64, true, 3, "odd chain, padded rows");
#ifdef PILEKIT_HAVE_KDL
  // and against KDL (kdl_parser reads the same URDF)
  KDL::Tree tree;
  ASSERT_TRUE(kdl_parser::treeFromString(testdata::kOddChainUrdf, tree));
  KDL::Chain kc;
  ASSERT_TRUE(tree.getChain("base", "tip", kc));
  KDL::ChainFkSolverPos_recursive fk(kc);
  double worst_p = 0, worst_r = 0;
  for (int i = 0; i < q.cols(); ++i) {
    KDL::Frame f;
    ASSERT_GE(fk.JntToCart(to_kdl(q.col(i)), f), 0);
    const Transform ref = from_kdl(f), got = c.fk(q.col(i));
    worst_p = std::max(worst_p, (got.translation() - ref.translation()).norm());
    worst_r = std::max(worst_r, rotation_angle(got.linear(), ref.linear()));
  }
  EXPECT_LE(worst_p, 1e-9);
  EXPECT_LE(worst_r, 1e-9);
#endif
}

TEST(KinematicsIk, GeneralAxesAndPrismaticJointsSolveReachableTargets) {
  const KinematicChain c = odd_chain();
  // targets from configurations inside the shrunk limits, so each has a solution the seeds can
  // reach
  const Eigen::VectorXd mid = c.mid_limits(), half = 0.5 * (c.upper() - c.lower());
  const Eigen::MatrixXd q = random_configs(mid - 0.9 * half, mid + 0.9 * half, 500, 2718);
  std::vector<Transform> T;
  for (int i = 0; i < q.cols(); ++i) T.push_back(c.fk(q.col(i)));
  const IkSolver solver(c);
  const IkResult r = solver.solve(T);
  int ok = 0;
  for (int i = 0; i < q.cols(); ++i) {
    if (!r.success[i]) continue;
    ++ok;
    EXPECT_EQ(check_solution(c, r.q.col(i), T[i], 1e-3, 1 * kDeg), "") << "target " << i;
  }
  std::printf("[ ik       ] odd chain: %d / %d solved\n", ok, int(q.cols()));
  EXPECT_GE(ok, 475);  // 95 %
}

TEST(Kinematics, BatchedFkPaddedRowStrides) {
  for (int B : {7, 64}) check_batched_fk(preset(), B, true, 5, "preset, padded rows");
}

TEST(Kinematics, BatchedFkBadShapes) {
  const int B = 8;
  std::vector<double> q(7 * B, 0.0), pos(3 * B), rot(9 * B), jac(42 * B);
  const auto qv = image_view<const double>(q.data(), 7, B);
  const auto pv = image_view(pos.data(), 3, B), rv = image_view(rot.data(), 9, B);
  expect_error(
      [&] { forward_kinematics(preset(), image_view<const double>(q.data(), 6, B), pv, rv); },
      ErrorCode::kShapeMismatch, "q", "q with 6 rows");
  expect_error([&] { forward_kinematics(preset(), qv, image_view(pos.data(), 3, B - 1), rv); },
               ErrorCode::kShapeMismatch, "position", "position with B-1 columns");
  expect_error([&] { forward_kinematics(preset(), qv, pv, image_view(rot.data(), 3, B)); },
               ErrorCode::kShapeMismatch, "rotation", "rotation with 3 rows");
  expect_error([&] { forward_kinematics(preset(), qv, pv, rv, image_view(jac.data(), 36, B)); },
               ErrorCode::kShapeMismatch, "jacobian", "jacobian with 36 rows");
  // Columns (the batch) must be contiguous.
  expect_error(
      [&] {
        forward_kinematics(preset(), ImageView<const double>(q.data(), {7, B / 2}, {B, 2}), pv, rv);
      },
      ErrorCode::kBadStride, "q", "q with column stride 2");
  expect_error(
      [&] {
        forward_kinematics(preset(), qv, pv, rv,
                           ImageView<double>(jac.data(), {42, B}, {B, 1}, Device::cuda(0)));
      },
      ErrorCode::kDeviceMismatch, "jacobian", "jacobian on another device");
  expect_error([&] { forward_kinematics(preset(), qv, ImageView<double>(), rv); },
               ErrorCode::kNullPointer, "position", "position left out");
}

// ---- (e) inverse kinematics --------------------------------------------------------------------

namespace {
const Targets& ik_targets() {  // 10,000 reachable targets, fixed seed
  static const Targets t = make_targets(preset(), 10000, 2024);
  return t;
}
/// Unsolved targets whose generating configuration lies outside the limits shrunk by `shrink`.
int failures_outside_shrunk_limits(const Targets& t, const IkResult& r, double shrink) {
  const Eigen::VectorXd mid = preset().mid_limits(),
                        half = 0.5 * shrink * (preset().upper() - preset().lower());
  int n = 0;
  for (int i = 0; i < static_cast<int>(r.success.size()); ++i)
    if (!r.success[i]) n += ((t.q.col(i) - mid).cwiseAbs() - half).maxCoeff() > 0;
  return n;
}
}  // namespace

TEST(KinematicsIk, DefaultOptionsSolve10kReachableTargets) {
  const auto& t = ik_targets();
  const IkSolver solver(preset());
  const auto t0 = std::chrono::steady_clock::now();
  const IkResult r = solver.solve(t.T);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const int n = static_cast<int>(t.T.size());
  ASSERT_EQ(static_cast<int>(r.success.size()), n);
  ASSERT_EQ(r.q.rows(), 7);
  ASSERT_EQ(r.q.cols(), n);
  ASSERT_EQ(static_cast<int>(r.position_error.size()), n);
  ASSERT_EQ(static_cast<int>(r.rotation_error.size()), n);
  ASSERT_EQ(static_cast<int>(r.iterations.size()), n);
  ASSERT_EQ(static_cast<int>(r.seeds_tried.size()), n);
  std::int64_t ok = 0, bad = 0;
  for (int i = 0; i < n; ++i) {
    EXPECT_GE(r.seeds_tried[i], 1);
    EXPECT_LE(r.seeds_tried[i], solver.options().max_seeds);
    EXPECT_LE(r.iterations[i], solver.options().max_seeds * solver.options().max_iterations);
    if (!r.success[i]) continue;
    ++ok;
    const std::string why = check_solution(preset(), r.q.col(i), t.T[i], 1e-3, 1 * kDeg);
    if (!why.empty() && bad++ < 10) ADD_FAILURE() << "target " << i << ": success but " << why;
    // The reported errors are the achieved ones.
    const Transform F = preset().fk(r.q.col(i));
    EXPECT_NEAR(r.position_error[i], (F.translation() - t.T[i].translation()).norm(), 1e-9);
    EXPECT_NEAR(r.rotation_error[i], rotation_angle(F.linear(), t.T[i].linear()), 1e-9);
  }
  EXPECT_EQ(bad, 0);
  EXPECT_EQ(r.solved(), ok);
  const double rate = static_cast<double>(ok) / n;
  const int outside = failures_outside_shrunk_limits(t, r, solver.options().limit_shrink);
  std::printf(
      "[ ik       ] pilekit default: %lld / %d solved (%.2f %%), %.3f s, %.0f targets/s; "
      "%d of the %lld failures have their generating configuration outside the %.0f %% "
      "shrunk limits\n",
      static_cast<long long>(ok), n, 100 * rate, secs, n / secs, outside,
      static_cast<long long>(n - ok), 100 * solver.options().limit_shrink);
  EXPECT_GE(rate, 0.995) << outside << " of the " << n - ok
                         << " failures come from configurations outside the shrunk limits";
}

TEST(KinematicsIk, FullLimitsSolve10kReachableTargets) {
  // The same targets with limit_shrink = 1: the solver may use every configuration the targets
  // were generated from.
  const auto& t = ik_targets();
  IkOptions o;
  o.limit_shrink = 1.0;
  const IkResult r = IkSolver(preset(), o).solve(t.T);
  std::int64_t bad = 0;
  for (int i = 0; i < static_cast<int>(t.T.size()); ++i) {
    if (!r.success[i]) continue;
    const std::string why = check_solution(preset(), r.q.col(i), t.T[i], 1e-3, 1 * kDeg);
    if (!why.empty() && bad++ < 10) ADD_FAILURE() << "target " << i << ": success but " << why;
  }
  EXPECT_EQ(bad, 0);
  const double rate = static_cast<double>(r.solved()) / t.T.size();
  std::printf("[ ik       ] pilekit limit_shrink 1: %.2f %% of %zu\n", 100 * rate, t.T.size());
  EXPECT_GE(rate, 0.995);
}

TEST(KinematicsIk, ReportedErrorsAreThoseOfTheReturnedQ) {
  // IkResult: q is "the best attempt even when unsuccessful" and position_error / rotation_error
  // are its errors, so fk(q) must reproduce them for every target, solved or not.
  const auto& t = ik_targets();
  const std::vector<Transform> targets(t.T.begin(), t.T.begin() + 2000);
  const IkResult r = IkSolver(preset()).solve(targets);
  int mismatched = 0, failed = 0;
  for (int i = 0; i < static_cast<int>(targets.size()); ++i) {
    failed += !r.success[i];
    const Transform F = preset().fk(r.q.col(i));
    const double pe = (F.translation() - targets[i].translation()).norm();
    const double re = rotation_angle(F.linear(), targets[i].linear());
    if (std::abs(pe - r.position_error[i]) > 1e-9 || std::abs(re - r.rotation_error[i]) > 1e-9) {
      if (mismatched++ < 5) {
        ADD_FAILURE() << "target " << i << (r.success[i] ? " (solved)" : " (unsolved)")
                      << ": reported " << r.position_error[i] << " m, " << r.rotation_error[i]
                      << " rad; fk(q) gives " << pe << " m, " << re << " rad";
      }
    }
  }
  EXPECT_EQ(mismatched, 0) << "of " << failed << " unsolved targets";
  // max_iterations = 1 from one given seed: one update of q, and its errors reported.
  IkOptions o;
  o.seeding = IkSeeding::kGiven;
  o.given_seeds = preset().mid_limits();
  o.max_seeds = 1;
  o.max_iterations = 1;
  const IkResult one = IkSolver(preset(), o).solve({targets[0]});
  ASSERT_FALSE(one.success[0]);
  EXPECT_EQ(one.iterations[0], 1);
  const Transform F = preset().fk(one.q.col(0));
  EXPECT_NEAR(one.position_error[0], (F.translation() - targets[0].translation()).norm(), 1e-9)
      << "q has moved " << (one.q.col(0) - preset().mid_limits()).norm()
      << " rad from the seed; the seed's own error is "
      << (preset().fk(preset().mid_limits()).translation() - targets[0].translation()).norm();
}

TEST(KinematicsIk, IsReproducible) {
  const auto& t = ik_targets();
  const std::vector<Transform> few(t.T.begin(), t.T.begin() + 300);
  const IkSolver solver(preset());
  const IkResult a = solver.solve(few), b = solver.solve(few);
  EXPECT_EQ(a.success, b.success);
  EXPECT_EQ(a.iterations, b.iterations);
  EXPECT_EQ((a.q - b.q).cwiseAbs().maxCoeff(), 0.0);
}

TEST(KinematicsIk, StrictOptionsSolve2kTargets) {
  const auto& t = ik_targets();
  const std::vector<Transform> targets(t.T.begin(), t.T.begin() + 2000);
  const IkOptions o = IkOptions::strict();
  EXPECT_EQ(o.position_tolerance, 1e-5);
  EXPECT_EQ(o.rotation_tolerance, 1e-5);
  const IkSolver solver(preset(), o);
  const IkResult r = solver.solve(targets);
  std::int64_t ok = 0, bad = 0;
  for (int i = 0; i < static_cast<int>(targets.size()); ++i) {
    if (!r.success[i]) continue;
    ++ok;
    const std::string why = check_solution(preset(), r.q.col(i), targets[i], 1e-5, 1e-5);
    if (!why.empty() && bad++ < 10) ADD_FAILURE() << "target " << i << ": success but " << why;
  }
  EXPECT_EQ(bad, 0);
  const double rate = static_cast<double>(ok) / targets.size();
  const int outside = failures_outside_shrunk_limits(t, r, o.limit_shrink);
  std::printf(
      "[ ik       ] pilekit strict: %.2f %% of %zu; %d of the %zu failures have their "
      "generating configuration outside the shrunk limits\n",
      100 * rate, targets.size(), outside, targets.size() - ok);
  EXPECT_GE(rate, 0.99) << outside << " of the " << targets.size() - ok
                        << " failures come from configurations outside the shrunk limits";
  // With limit_shrink = 1 (all of the generating configurations allowed).
  IkOptions full = o;
  full.limit_shrink = 1.0;
  const IkResult rf = IkSolver(preset(), full).solve(targets);
  std::int64_t okf = 0;
  for (int i = 0; i < static_cast<int>(targets.size()); ++i)
    okf += rf.success[i] && check_solution(preset(), rf.q.col(i), targets[i], 1e-5, 1e-5).empty();
  std::printf("[ ik       ] pilekit strict, limit_shrink 1: %.2f %% of %zu\n",
              100.0 * okf / targets.size(), targets.size());
  EXPECT_GE(static_cast<double>(okf) / targets.size(), 0.99);
}

TEST(KinematicsIk, FreeToolZRotation) {
  // Targets rotated about their own tool z axis by random angles: unreachable as full poses in
  // general, but the position and the tool z axis are reachable.
  const KinematicChain c = KinematicChain::panda(KinematicChain::panda_suction_tool());
  const Targets t = make_targets(c, 1000, 99);
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> ang(-M_PI, M_PI);
  std::vector<Transform> rotated;
  for (const auto& T : t.T)
    rotated.push_back(T * Eigen::AngleAxisd(ang(rng), Eigen::Vector3d::UnitZ()));
  IkOptions o;
  o.free_tool_z_rotation = true;
  const IkSolver solver(c, o);
  const IkResult r = solver.solve(rotated);
  std::int64_t ok = 0, bad = 0;
  for (int i = 0; i < static_cast<int>(rotated.size()); ++i) {
    if (!r.success[i]) continue;
    ++ok;
    const std::string why = check_solution(c, r.q.col(i), rotated[i], 1e-3, 1 * kDeg, true);
    if (!why.empty() && bad++ < 10) ADD_FAILURE() << "target " << i << ": success but " << why;
    EXPECT_LE(r.rotation_error[i], 1 * kDeg);
  }
  EXPECT_EQ(bad, 0);
  const double rate = static_cast<double>(ok) / rotated.size();
  std::printf("[ ik       ] pilekit free tool z: %.2f %% of %zu\n", 100 * rate, rotated.size());
  EXPECT_GE(rate, 0.99);
  // Without the free axis, a random twist about z makes most targets miss the 1 degree tolerance
  // at the generating configuration; the flag must really change the error measure.
  int far = 0;
  for (int i = 0; i < 100; ++i)
    far += rotation_angle(c.fk(t.q.col(i)).linear(), rotated[i].linear()) > 1 * kDeg;
  EXPECT_GT(far, 90);
}

TEST(KinematicsIk, ClosestToReferenceIsNoFartherThanFirstSuccess) {
  const auto& t = ik_targets();
  const std::vector<Transform> targets(t.T.begin() + 3000, t.T.begin() + 3200);
  IkOptions first;
  first.keep = IkKeep::kFirstSuccess;
  IkOptions closest = first;
  closest.keep = IkKeep::kClosestToReference;
  closest.reference = KinematicChain::panda_home();
  const IkResult a = IkSolver(preset(), first).solve(targets);
  const IkResult b = IkSolver(preset(), closest).solve(targets);
  int compared = 0, strictly_closer = 0;
  for (int i = 0; i < static_cast<int>(targets.size()); ++i) {
    if (a.success[i]) {
      EXPECT_TRUE(b.success[i]) << "target " << i;
    }
    if (!(a.success[i] && b.success[i])) continue;
    ++compared;
    const std::string why = check_solution(preset(), b.q.col(i), targets[i], 1e-3, 1 * kDeg);
    EXPECT_TRUE(why.empty()) << "target " << i << ": " << why;
    const double da = (a.q.col(i) - closest.reference).norm();
    const double db = (b.q.col(i) - closest.reference).norm();
    EXPECT_LE(db, da + 1e-12) << "target " << i;
    strictly_closer += db < da - 1e-6;
    EXPECT_GE(b.seeds_tried[i], a.seeds_tried[i]);
  }
  EXPECT_GE(compared, 195);
  std::printf("[ ik       ] closest-to-reference strictly closer on %d of %d targets\n",
              strictly_closer, compared);
}

// kSmallestError tries every seed and keeps the smallest error, each error in units of its
// tolerance (metres and radians are not added): never larger than the first success's.
TEST(KinematicsIk, SmallestErrorIsNoLargerThanFirstSuccess) {
  const auto& t = ik_targets();
  const std::vector<Transform> targets(t.T.begin() + 3200, t.T.begin() + 3400);
  IkOptions first;
  first.position_tolerance = 1e-2;  // loose tolerances: the seeds' errors differ widely
  first.rotation_tolerance = 5 * kDeg;
  first.max_seeds = 8;
  IkOptions smallest = first;
  smallest.keep = IkKeep::kSmallestError;
  const IkResult a = IkSolver(preset(), first).solve(targets);
  const IkResult b = IkSolver(preset(), smallest).solve(targets);
  const auto scaled = [&](const IkResult& r, int i) {
    return r.position_error[i] / first.position_tolerance +
           r.rotation_error[i] / first.rotation_tolerance;
  };
  int compared = 0, strictly_smaller = 0;
  for (int i = 0; i < static_cast<int>(targets.size()); ++i) {
    ASSERT_EQ(b.seeds_tried[i], smallest.max_seeds) << "target " << i;
    if (a.success[i]) {
      EXPECT_TRUE(b.success[i]) << "target " << i;
    }
    if (!(a.success[i] && b.success[i])) continue;
    ++compared;
    const std::string why = check_solution(preset(), b.q.col(i), targets[i],
                                           first.position_tolerance, first.rotation_tolerance);
    EXPECT_TRUE(why.empty()) << "target " << i << ": " << why;
    EXPECT_LE(scaled(b, i), scaled(a, i) + 1e-12) << "target " << i;
    strictly_smaller += scaled(b, i) < scaled(a, i) - 1e-9;
  }
  EXPECT_GE(compared, 195);
  EXPECT_GT(strictly_smaller, compared / 2);
  std::printf("[ ik       ] smallest-error strictly smaller on %d of %d targets\n",
              strictly_smaller, compared);
}

TEST(KinematicsIk, GivenExactSeedConvergesImmediately) {
  // Generating configurations inside the shrunk (96 %) limits, so the seed is a valid one.
  const KinematicChain& c = preset();
  const Eigen::VectorXd mid = c.mid_limits(), half = 0.5 * 0.9 * (c.upper() - c.lower());
  const Eigen::MatrixXd q = random_configs(mid - half, mid + half, 20, 31);
  for (int i = 0; i < q.cols(); ++i) {
    IkOptions o;
    o.seeding = IkSeeding::kGiven;
    o.given_seeds = q.col(i);
    const IkResult r = IkSolver(c, o).solve({c.fk(q.col(i))});
    ASSERT_TRUE(r.success[0]) << "config " << i;
    EXPECT_LE(r.iterations[0], 2) << "config " << i;
    EXPECT_EQ(r.seeds_tried[0], 1) << "config " << i;
    EXPECT_LE((r.q.col(0) - q.col(i)).cwiseAbs().maxCoeff(), 1e-3) << "config " << i;
  }
}

TEST(KinematicsIk, BadOptionsAndTargetsThrow) {
  const KinematicChain& c = preset();
  const std::vector<Transform> one{c.fk(KinematicChain::panda_home())};
  auto with = [&](const std::function<void(IkOptions&)>& edit) {
    return [&c, &one, edit] {
      IkOptions o;
      edit(o);
      IkSolver(c, o).solve(one);
    };
  };
  const ErrorCode kIA = ErrorCode::kInvalidArgument, kSM = ErrorCode::kShapeMismatch;
  expect_error([&] { IkSolver(c).solve({}); }, kIA, "targets is empty", "empty target list");
  Transform nan_t = one[0];
  nan_t.translation()[1] = NAN;
  expect_error([&] { IkSolver(c).solve({one[0], nan_t}); }, kIA, "targets[1]", "non-finite target");
  Transform inf_t = one[0];
  inf_t.linear()(0, 0) = INFINITY;
  expect_error([&] { IkSolver(c).solve({inf_t}); }, kIA, "targets[0]", "infinite rotation entry");
  Transform scaled = one[0];
  scaled.linear() *= 2.0;
  expect_error([&] { IkSolver(c).solve({scaled}); }, kIA, "targets[0]", "non-rigid target");
  for (double bad : {0.0, -1e-3, double(NAN)}) {
    expect_error(with([bad](IkOptions& o) { o.position_tolerance = bad; }), kIA,
                 "options.position_tolerance", "position_tolerance <= 0 / NaN");
    expect_error(with([bad](IkOptions& o) { o.rotation_tolerance = bad; }), kIA,
                 "options.rotation_tolerance", "rotation_tolerance <= 0 / NaN");
  }
  expect_error(with([](IkOptions& o) { o.max_iterations = 0; }), kIA, "options.max_iterations",
               "max_iterations 0");
  expect_error(with([](IkOptions& o) { o.max_seeds = 0; }), kIA, "options.max_seeds",
               "max_seeds 0");
  expect_error(with([](IkOptions& o) { o.limit_shrink = 0.0; }), kIA, "options.limit_shrink",
               "limit_shrink 0");
  expect_error(with([](IkOptions& o) { o.limit_shrink = 1.5; }), kIA, "options.limit_shrink",
               "limit_shrink 1.5");
  expect_error(with([](IkOptions& o) {
                 o.seeding = IkSeeding::kGiven;
                 o.given_seeds = Eigen::MatrixXd::Zero(6, 2);
               }),
               kSM, "options.given_seeds", "given_seeds with 6 rows");
  expect_error(with([](IkOptions& o) {
                 o.seeding = IkSeeding::kGiven;
                 Eigen::MatrixXd s(7, 1);
                 s.col(0) = KinematicChain::panda_home();
                 s(3, 0) = 0.5;  // joint 4's upper limit is -0.0698
                 o.given_seeds = s;
               }),
               kIA, "options.given_seeds(3, 0)", "given_seeds outside the limits");
  expect_error(with([](IkOptions& o) {
                 o.keep = IkKeep::kClosestToReference;
                 o.reference = Eigen::VectorXd::Zero(3);
               }),
               kSM, "options.reference", "reference of the wrong size");
  expect_error(with([](IkOptions& o) {
                 o.keep = IkKeep::kClosestToReference;
                 o.reference = KinematicChain::panda_home();
                 o.reference[2] = NAN;
               }),
               kIA, "options.reference", "non-finite reference");
  expect_error(with([](IkOptions& o) {
                 o.seeding = IkSeeding::kGiven;
                 o.given_seeds = Eigen::MatrixXd(7, 0);
               }),
               kSM, "options.given_seeds", "given_seeds with no column");
  expect_error(with([](IkOptions& o) {
                 o.seeding = IkSeeding::kGiven;
                 o.given_seeds = Eigen::MatrixXd::Zero(7, 1);
                 o.given_seeds(3, 0) = -1.0;
                 o.given_seeds(0, 0) = NAN;
               }),
               kIA, "options.given_seeds(0, 0)", "non-finite given seed");
  expect_error(with([](IkOptions& o) { o.max_iterations = -3; }), kIA, "options.max_iterations",
               "max_iterations < 0");
  // Given seeds are ignored unless seeding is kGiven; a wrong reference unless kClosestToReference.
  {
    IkOptions o;
    o.given_seeds = Eigen::MatrixXd::Zero(3, 3);
    o.reference = Eigen::VectorXd::Zero(2);
    EXPECT_NO_THROW(IkSolver(c, o).solve(one));
  }
}

TEST(Kinematics, BadChainsThrow) {
  SKIP_WITHOUT_URDF();
  const std::string f = panda_urdf();
  expect_error([&] { KinematicChain::from_urdf_file(f, "panda_link0", "panda_link9"); },
               ErrorCode::kInvalidArgument, "panda_link9", "unknown tip link");
  expect_error([&] { KinematicChain::from_urdf_file(f, "base_link", "panda_link8"); },
               ErrorCode::kInvalidArgument, "base_link", "unknown base link");
  expect_error([&] { KinematicChain::from_urdf_file(f, "panda_leftfinger", "panda_rightfinger"); },
               ErrorCode::kInvalidArgument, "panda_leftfinger",
               "non-serial path (finger to finger)");
  expect_error([&] { KinematicChain::from_urdf_file(f, "panda_link8", "panda_link0"); },
               ErrorCode::kInvalidArgument, "panda_link8", "tip above base");
  expect_error([&] { KinematicChain::from_urdf_file(f, "panda_link8", "panda_hand"); },
               ErrorCode::kInvalidArgument, "moving joint", "path with no moving joint");
  expect_error([&] { KinematicChain::from_urdf_string("<robot name='x'><link", "a", "b"); },
               ErrorCode::kParseError, "URDF", "URDF that does not parse");
  expect_error([&] { KinematicChain::from_urdf_string("not xml at all", "a", "b"); },
               ErrorCode::kParseError, "URDF", "text that is not XML");
  expect_error(
      [&] { KinematicChain::from_urdf_file(f + ".missing", "panda_link0", "panda_link8"); },
      ErrorCode::kIoError, ".missing", "missing URDF file");
  Transform scaled = Transform::Identity();
  scaled.linear() *= 3.0;
  expect_error([&] { KinematicChain::from_urdf_file(f, "panda_link0", "panda_link8", scaled); },
               ErrorCode::kInvalidArgument, "tool", "non-rigid tool");
  expect_error([&] { preset().fk(Eigen::VectorXd::Zero(6)); }, ErrorCode::kShapeMismatch, "q",
               "fk with 6 joint values");
  // The finger chain hand -> leftfinger is a valid one-joint prismatic chain.
  const auto finger = KinematicChain::from_urdf_file(f, "panda_hand", "panda_leftfinger");
  ASSERT_EQ(finger.dof(), 1);
  EXPECT_EQ(finger.joints()[0].type, JointType::kPrismatic);
  Eigen::VectorXd q1(1);
  q1 << 0.03;
  EXPECT_LE((finger.fk(q1).translation() - Eigen::Vector3d(0, 0.03, 0.0584)).norm(), 1e-12);
}

// ---- KDL LMA on the same targets, reported only ------------------------------------------------

TEST(KinematicsKdl, LmaSuccessRateReportOnly) {
  SKIP_WITHOUT_URDF();
#ifdef PILEKIT_HAVE_KDL
  const KDL::Chain kc = kdl_chain("panda_link0", "panda_link8");
  KDL::ChainIkSolverPos_LMA lma(kc);
  const auto& t = ik_targets();
  const KinematicChain& c = preset();
  const int n = 500, max_seeds = IkOptions{}.max_seeds;
  std::mt19937 rng(1);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  int ok = 0;
  const auto t0 = std::chrono::steady_clock::now();
  for (int i = 0; i < n; ++i) {
    const Transform& T = t.T[i];
    KDL::Frame goal;
    for (int r = 0; r < 3; ++r) {
      goal.p(r) = T.translation()[r];
      for (int k = 0; k < 3; ++k) goal.M(r, k) = T.linear()(r, k);
    }
    for (int s = 0; s < max_seeds; ++s) {
      Eigen::VectorXd seed = c.mid_limits();
      if (s > 0)
        for (int j = 0; j < 7; ++j) seed[j] = c.lower()[j] + u(rng) * (c.upper()[j] - c.lower()[j]);
      KDL::JntArray out(7);
      lma.CartToJnt(to_kdl(seed), goal, out);
      if (check_solution(c, out.data, T, 1e-3, 1 * kDeg).empty()) {
        ++ok;
        break;
      }
    }
  }
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf(
      "[ kdl lma  ] KDL LMA (mid-limits then random, %d seeds, datasheet limits, 1 mm / "
      "1 deg): %d / %d solved (%.1f %%), %.1f us per target\n",
      max_seeds, ok, n, 100.0 * ok / n, 1e6 * secs / n);
#else
  GTEST_SKIP() << "Orocos KDL / kdl_parser not found at configure time";
#endif
}
