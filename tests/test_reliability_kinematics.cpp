// Reliability of the kinematics and collision families (issue 8): a bad-input matrix whose every
// row must raise its ErrorCode and leave outputs and objects unchanged (digests before/after),
// determinism for 1 and 2 threads, and concurrent const use of one object from several threads.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <functional>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "pilekit/collision.hpp"
#include "pilekit/kinematics.hpp"
#include "support/bad_input_matrix.hpp"
#include "support/data.hpp"
#include "support/digest.hpp"
#include "support/expect_error.hpp"

using namespace pilekit;
using testdata::Digest;

namespace {

const KinematicChain& chain() {
  static const KinematicChain c = KinematicChain::panda(KinematicChain::panda_suction_tool());
  return c;
}

Digest digest_of(const KinematicChain& c) {
  Digest d;
  d.str(c.base_link()).str(c.tip_link()).pod(c.dof());
  for (int j = 0; j < c.dof(); ++j) d.pod(c.lower()[j]).pod(c.upper()[j]);
  d.bytes(c.tool().matrix().data(), sizeof(double) * 16);
  return d;
}

Digest digest_of(const IkSolver& s) {
  Digest d = digest_of(s.chain());
  const IkOptions& o = s.options();
  d.pod(o.position_tolerance).pod(o.rotation_tolerance).pod(o.max_iterations).pod(o.max_seeds);
  d.pod(o.seeding).pod(o.rng_seed).pod(o.free_tool_z_rotation).pod(o.limit_shrink).pod(o.keep);
  d.pod(o.manipulability_limit).pod(o.damping_gain).pod(o.null_space_gain);
  d.pod(o.max_rotation_step).pod(o.max_position_step);
  d.pod(o.given_seeds.rows()).pod(o.given_seeds.cols()).pod(o.reference.size());
  d.bytes(o.given_seeds.data(), sizeof(double) * o.given_seeds.size());
  d.bytes(o.reference.data(), sizeof(double) * o.reference.size());
  d.pod(s.device().index()).pod(s.device().is_cpu());
  return d;
}

Eigen::MatrixXd random_configs(int n, unsigned seed) {
  std::mt19937 rng(seed);
  Eigen::MatrixXd q(chain().dof(), n);
  for (int b = 0; b < n; ++b)
    for (int j = 0; j < chain().dof(); ++j)
      q(j, b) = std::uniform_real_distribution<double>(chain().lower()[j], chain().upper()[j])(rng);
  return q;
}

// Row-major dof x B copy for the batched FK views.
std::vector<double> joint_major(const Eigen::MatrixXd& q) {
  std::vector<double> v(q.size());
  for (int j = 0; j < q.rows(); ++j)
    for (int b = 0; b < q.cols(); ++b) v[static_cast<size_t>(j) * q.cols() + b] = q(j, b);
  return v;
}

struct BadRow {
  std::string what;
  ErrorCode code;
  std::string needle;
  std::function<void()> call;
};

}  // namespace

TEST(ReliabilityKinematics, ForwardKinematicsBadInputMatrixLeavesOutputsUnchanged) {
  const int B = 16;
  const std::vector<double> q = joint_major(random_configs(B, 3));
  std::vector<double> pos(3 * B, 7.0), rot(9 * B, 7.0), jac(42 * B, 7.0);
  std::vector<double> q_nan = q;
  q_nan[5] = NAN;
  const auto qv = image_view<const double>(q.data(), 7, B);
  const auto pv = image_view(pos.data(), 3, B);
  const auto rv = image_view(rot.data(), 9, B);
  const auto jv = image_view(jac.data(), 42, B);
  const std::vector<BadRow> rows = {
      {"q with 6 rows", ErrorCode::kShapeMismatch, "q",
       [&] { forward_kinematics(chain(), image_view<const double>(q.data(), 6, B), pv, rv, jv); }},
      {"position too narrow", ErrorCode::kShapeMismatch, "position",
       [&] { forward_kinematics(chain(), qv, image_view(pos.data(), 3, B - 1), rv, jv); }},
      {"rotation 3 rows", ErrorCode::kShapeMismatch, "rotation",
       [&] { forward_kinematics(chain(), qv, pv, image_view(rot.data(), 3, B), jv); }},
      {"jacobian 36 rows", ErrorCode::kShapeMismatch, "jacobian",
       [&] { forward_kinematics(chain(), qv, pv, rv, image_view(jac.data(), 36, B)); }},
      {"position missing", ErrorCode::kNullPointer, "position",
       [&] { forward_kinematics(chain(), qv, ImageView<double>(), rv, jv); }},
      {"jacobian on CUDA", ErrorCode::kDeviceMismatch, "jacobian",
       [&] {
         forward_kinematics(chain(), qv, pv, rv,
                            ImageView<double>(jac.data(), {42, B}, {B, 1}, Device::cuda(0)));
       }},
      {"q column stride 2", ErrorCode::kBadStride, "q",
       [&] {
         forward_kinematics(chain(), ImageView<const double>(q.data(), {7, B / 2}, {B, 2}), pv, rv,
                            jv);
       }},
  };
  const std::uint64_t before = Digest().vec(pos).vec(rot).vec(jac).value(),
                      chain_before = digest_of(chain()).value();
  for (const BadRow& r : rows) {
    EXPECT_TRUE(testdata::ThrowsError(r.call, r.code, r.needle)) << r.what;
    EXPECT_EQ(Digest().vec(pos).vec(rot).vec(jac).value(), before) << r.what << " wrote output";
    EXPECT_EQ(digest_of(chain()).value(), chain_before) << r.what;
  }
  // A NaN joint value is not refused (documented): it propagates to that configuration's outputs
  // only.
  forward_kinematics(chain(), image_view<const double>(q_nan.data(), 7, B), pv, rv, jv);
  EXPECT_TRUE(std::isnan(pos[5]));
  for (int b = 0; b < B; ++b)
    if (b != 5) EXPECT_TRUE(std::isfinite(pos[b])) << b;
}

TEST(ReliabilityKinematics, IkSolveBadInputMatrixLeavesTheSolverUnchanged) {
  const IkSolver solver(chain());
  const std::uint64_t before = digest_of(solver).value();
  const Transform good = chain().fk(KinematicChain::panda_home());
  Transform nan_t = good, scaled = good, inf_t = good;
  nan_t.translation()[2] = NAN;
  scaled.linear() *= 1.5;
  inf_t.linear()(1, 1) = INFINITY;
  const std::vector<BadRow> rows = {
      {"no targets", ErrorCode::kInvalidArgument, "targets", [&] { solver.solve({}); }},
      {"NaN translation", ErrorCode::kInvalidArgument, "targets[1]",
       [&] {
         solver.solve({good, nan_t});
       }},
      {"non-rigid", ErrorCode::kInvalidArgument, "targets[0]", [&] { solver.solve({scaled}); }},
      {"infinite rotation", ErrorCode::kInvalidArgument, "targets[2]",
       [&] {
         solver.solve({good, good, inf_t});
       }},
  };
  std::vector<BadRow> all = rows;
  if (cuda_device_count() == 0)
    all.push_back({"unavailable CUDA device", ErrorCode::kDeviceUnavailable, "device",
                   [&] { IkSolver(chain(), IkOptions{}, Device::cuda(0)).solve({good}); }});
  for (const BadRow& r : all) {
    EXPECT_TRUE(testdata::ThrowsError(r.call, r.code, r.needle)) << r.what;
    EXPECT_EQ(digest_of(solver).value(), before) << r.what;
  }
}

TEST(ReliabilityKinematics, IkIsBitIdenticalForOneAndTwoThreadsAndAcrossRuns) {
  std::vector<Transform> targets;
  const Eigen::MatrixXd q = random_configs(400, 11);
  for (int b = 0; b < q.cols(); ++b) targets.push_back(chain().fk(q.col(b)));
  const IkSolver solver(chain());
  IkResult one, two, again;
  {
    tbb::global_control gc(tbb::global_control::max_allowed_parallelism, 1);
    one = solver.solve(targets);
  }
  {
    tbb::global_control gc(tbb::global_control::max_allowed_parallelism, 2);
    two = solver.solve(targets);
    again = solver.solve(targets);
  }
  for (const IkResult* r : {&two, &again}) {
    EXPECT_EQ(r->success, one.success);
    EXPECT_EQ(r->iterations, one.iterations);
    EXPECT_EQ(r->seeds_tried, one.seeds_tried);
    ASSERT_EQ(r->q.size(), one.q.size());
    EXPECT_EQ(std::memcmp(r->q.data(), one.q.data(), sizeof(double) * one.q.size()), 0);
  }
  EXPECT_GT(one.solved(), 390);  // the targets are reachable: the comparison is not vacuous
}

TEST(ReliabilityKinematics, ConcurrentSolvesOnOneSolverMatchSequentialResults) {
  std::vector<Transform> targets;
  const Eigen::MatrixXd q = random_configs(200, 5);
  for (int b = 0; b < q.cols(); ++b) targets.push_back(chain().fk(q.col(b)));
  const IkSolver solver(chain());
  const IkResult ref = solver.solve(targets);
  std::vector<IkResult> out(4);
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t) threads.emplace_back([&, t] { out[t] = solver.solve(targets); });
  for (auto& th : threads) th.join();
  for (const IkResult& r : out) {
    EXPECT_EQ(r.success, ref.success);
    EXPECT_EQ((r.q - ref.q).cwiseAbs().maxCoeff(), 0.0);
  }
}

TEST(ReliabilityCollision, ConcurrentChecksAndIndependentModelsMatchSequentialResults) {
  const std::string urdf = testdata::data_dir() + "/panda/panda.urdf";
  if (!std::ifstream(urdf).good()) GTEST_SKIP() << "Panda URDF not found at " << urdf;
  RobotCollisionModel a = RobotCollisionModel::from_urdf_file(urdf, chain());
  RobotCollisionModel b = RobotCollisionModel::from_urdf_file(urdf, chain());
  Transform box = Transform::Identity();
  box.translation() = Eigen::Vector3d(0.5, 0.0, 0.2);
  a.add_box(box, Eigen::Vector3d(0.2, 0.2, 0.4));
  const Eigen::MatrixXd qs = random_configs(300, 9);
  const std::vector<std::uint8_t> ref_a = a.check(qs), ref_b = b.check(qs);
  int hits = 0;
  for (auto v : ref_a) hits += v;
  EXPECT_GT(hits, 0);
  EXPECT_LT(hits, 300);
  std::vector<std::vector<std::uint8_t>> out(4);
  std::vector<std::thread> threads;
  // Two threads share model a (const queries), two use model b (independent object).
  for (int t = 0; t < 4; ++t) threads.emplace_back([&, t] { out[t] = (t < 2 ? a : b).check(qs); });
  for (auto& th : threads) th.join();
  EXPECT_EQ(out[0], ref_a);
  EXPECT_EQ(out[1], ref_a);
  EXPECT_EQ(out[2], ref_b);
  EXPECT_EQ(out[3], ref_b);
}

// IkOptions' enums are checked like its numbers: an unknown keep fell through to "closest to
// reference" without a reference and the kernel read through a null pointer (a crash); an unknown
// seeding drew random seeds (found by a review).
TEST(ReliabilityKinematics, IkSolverRefusesUnknownEnumValues) {
  IkOptions bad_keep;
  bad_keep.keep = static_cast<IkKeep>(3);
  EXPECT_TRUE(testdata::ThrowsError([&] { IkSolver(chain(), bad_keep); },
                                    ErrorCode::kInvalidArgument, "options.keep"));
  IkOptions bad_seeding;
  bad_seeding.seeding = static_cast<IkSeeding>(7);
  EXPECT_TRUE(testdata::ThrowsError([&] { IkSolver(chain(), bad_seeding); },
                                    ErrorCode::kInvalidArgument, "options.seeding"));
  IkOptions ok;  // every real value still builds
  for (IkKeep k : {IkKeep::kFirstSuccess, IkKeep::kSmallestError, IkKeep::kClosestToReference})
    for (IkSeeding sd : {IkSeeding::kMidThenRandom, IkSeeding::kRandom, IkSeeding::kGiven}) {
      ok.keep = k;
      ok.seeding = sd;
      ok.reference = KinematicChain::panda_home();
      ok.given_seeds = KinematicChain::panda_home();
      EXPECT_NO_THROW(IkSolver(chain(), ok));
    }
}

namespace {
// A one-joint URDF chain a -> b whose joint has the given origin and limit attributes.
std::string one_joint_urdf(const std::string& origin, const std::string& limit) {
  return "<robot name=\"r\"><link name=\"a\"/><link name=\"b\"/>"
         "<joint name=\"j\" type=\"revolute\"><parent link=\"a\"/><child link=\"b\"/>"
         "<origin " +
         origin + "/><axis xyz=\"0 0 1\"/><limit " + limit +
         " effort=\"1\" velocity=\"1\"/></joint></robot>";
}
}  // namespace

// Joint origins are bounded like tools and collision origins (1e9 m), and URDF limits beyond
// +-1e30 are a parse error of the file like the other limit errors (they came back as
// kInvalidArgument from with_limits; found by a review).
TEST(ReliabilityKinematics, UrdfJointOriginsAndLimitsAreRangeChecked) {
  const std::string lim = "lower=\"-1\" upper=\"1\"";
  EXPECT_NO_THROW(
      KinematicChain::from_urdf_string(one_joint_urdf("xyz=\"1e9 0 0\"", lim), "a", "b"));
  EXPECT_TRUE(testdata::ThrowsError(
      [&] { KinematicChain::from_urdf_string(one_joint_urdf("xyz=\"1e17 0 0\"", lim), "a", "b"); },
      ErrorCode::kParseError, "joint 'j' has origin x"));
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        KinematicChain::from_urdf_string(one_joint_urdf("xyz=\"0 0 -1e300\"", lim), "a", "b");
      },
      ErrorCode::kParseError, "joint 'j' has origin z"));
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        KinematicChain::from_urdf_string(
            one_joint_urdf("xyz=\"0 0 0\"", "lower=\"-1e31\" upper=\"1\""), "a", "b");
      },
      ErrorCode::kParseError, "within +-1e30"));
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        KinematicChain::from_urdf_string(one_joint_urdf("xyz=\"0 0 0\"", "lower=\"1\" upper=\"0\""),
                                         "a", "b");
      },
      ErrorCode::kParseError, "upper - lower >= 1e-9"));
}

// Out of memory in IkSolver::solve is kOutOfMemory naming the call (a raw std::bad_alloc escaped
// before; found by a review). 400k targets need 38 MB of the solver's own arrays.
TEST(ReliabilityKinematics, IkSolveOutOfMemoryIsAnError) {
  testdata::expect_scenario_in_fresh_process([] {
    const IkSolver solver(chain());
    const std::vector<Transform> targets(400000, chain().fk(KinematicChain::panda_home()));
    testdata::AddressSpaceCap cap(std::uint64_t{8} << 20);
    if (!cap.active()) return std::string("address-space cap unavailable");
    return testdata::ThrowsError([&] { solver.solve(targets); }, ErrorCode::kOutOfMemory,
                                 "IkSolver::solve")
               ? std::string()
               : std::string("IkSolver::solve: not kOutOfMemory");
  });
}
