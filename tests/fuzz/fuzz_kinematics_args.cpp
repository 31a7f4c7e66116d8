// Fuzz target: argument validation and kernels of the kinematics API with fuzzed chains (the
// Panda preset or a 1..7-joint URDF chain written from the input: joint types, origins, axes,
// limits, NaN / inf / huge numbers), tools, limits, configurations, batched FK views (shapes,
// strides incl. 0 / -1) and IK options, seeds, references and targets. Anything other than a
// result or a pilekit::Error is a finding, and so is a chain that a refused call changed, an IK
// result of the wrong size or one outside the joint limits.

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include "fuzz/fuzz_input.hpp"
#include "pilekit/pilekit.hpp"
#include "support/digest.hpp"

namespace {

using pilekit::KinematicChain;
using pilekit::Transform;

std::string num(double v) {
  char b[40];
  std::snprintf(b, sizeof b, "%.17g", v);
  return b;
}

std::string urdf_chain(fuzz::Input& in, int joints) {
  static const char* const kTypes[] = {"revolute", "continuous", "prismatic", "fixed"};
  std::string s = "<robot name=\"f\"><link name=\"l0\"/>";
  for (int j = 1; j <= joints; ++j) {
    const char* type = kTypes[in.small(0, 3)];
    s += "<link name=\"l" + std::to_string(j) + "\"/><joint name=\"j" + std::to_string(j) +
         "\" type=\"" + type + "\"><parent link=\"l" + std::to_string(j - 1) +
         "\"/><child link=\"l" + std::to_string(j) + "\"/><origin xyz=\"" + num(in.real(0.003)) +
         " " + num(in.real(0.003)) + " " + num(in.real(0.003)) + "\" rpy=\"" + num(in.real()) +
         " " + num(in.real()) + " " + num(in.real()) + "\"/><axis xyz=\"" + num(in.real()) + " " +
         num(in.real()) + " " + num(in.real()) + "\"/><limit lower=\"" + num(in.real(0.03)) +
         "\" upper=\"" + num(in.real(0.03)) + "\" effort=\"1\" velocity=\"1\"/></joint>";
  }
  return s + "</robot>";
}

std::uint64_t digest(const KinematicChain& c) {
  pilekit::testdata::Digest d;
  d.pod(c.dof()).str(c.base_link()).str(c.tip_link());
  for (const auto& j : c.joints())
    d.str(j.name)
        .pod(j.type)
        .bytes(j.origin.matrix().data(), 16 * sizeof(double))
        .bytes(j.axis.data(), 3 * sizeof(double));
  d.bytes(c.tool().matrix().data(), 16 * sizeof(double));
  d.bytes(c.lower().data(), c.lower().size() * sizeof(double));
  d.bytes(c.upper().data(), c.upper().size() * sizeof(double));
  return d.value();
}

Eigen::VectorXd vec(fuzz::Input& in, int n, double scale = 0.03) {
  Eigen::VectorXd v(std::max(0, n));
  for (int i = 0; i < v.size(); ++i) v[i] = in.real(scale);
  return v;
}

void batched_fk(fuzz::Input& in, const KinematicChain& chain) {
  const int dof = chain.dof();
  const std::int64_t qr = dof + in.small(-1, 1) * in.bit(), b = in.small(-1, 6);
  std::int64_t qs0, qs1;
  fuzz::strides(in, qr, b, qs0, qs1);
  std::vector<double> q(fuzz::extent(qr, b, qs0, qs1));
  for (double& v : q) v = in.real(0.03);
  auto out_view = [&](std::int64_t rows, std::vector<double>& buf) {
    const std::int64_t r = rows + (in.get<std::uint8_t>() < 20 ? in.small(-1, 1) : 0);
    const std::int64_t c = in.get<std::uint8_t>() < 20 ? in.small(-1, 6) : b;
    std::int64_t s0, s1;
    fuzz::strides(in, r, c, s0, s1);
    buf.assign(fuzz::extent(r, c, s0, s1), -7.0);
    return pilekit::ImageView<double>(buf.data(), {r, c}, {s0, s1});
  };
  std::vector<double> pos, rot, jac;
  const auto P = out_view(3, pos);
  const auto R = out_view(9, rot);
  pilekit::ImageView<double> J;
  if (in.bit()) J = out_view(6 * dof, jac);
  pilekit::forward_kinematics(
      chain, pilekit::ImageView<const double>(q.data(), {qr, b}, {qs0, qs1}), P, R, J);
}

void ik(fuzz::Input& in, const KinematicChain& chain) {
  const int dof = chain.dof();
  pilekit::IkOptions o = in.bit() ? pilekit::IkOptions::strict() : pilekit::IkOptions{};
  if (in.bit()) o.position_tolerance = in.real(1e-3);
  if (in.bit()) o.rotation_tolerance = in.real(1e-3);
  o.max_iterations = in.small(-1, 12);
  o.max_seeds = in.small(-1, 4);
  o.seeding = static_cast<pilekit::IkSeeding>(in.small(0, 2));
  o.keep = static_cast<pilekit::IkKeep>(in.small(0, 2));
  o.rng_seed = in.get<std::uint8_t>();
  o.free_tool_z_rotation = in.bit();
  if (in.bit()) o.limit_shrink = in.real();
  if (in.bit()) {
    const int rows = dof + (in.bit() ? in.small(-1, 1) : 0), cols = in.small(0, 3);
    o.given_seeds = Eigen::MatrixXd(std::max(0, rows), cols);
    for (int i = 0; i < o.given_seeds.size(); ++i) o.given_seeds.data()[i] = in.real(0.03);
  }
  if (in.bit()) o.reference = vec(in, dof + (in.bit() ? in.small(-1, 1) : 0));
  if (in.bit()) o.manipulability_limit = in.real();
  if (in.bit()) o.damping_gain = in.real(1e-4);
  if (in.bit()) o.null_space_gain = in.real(1e-3);
  if (in.bit()) o.max_rotation_step = in.real();
  if (in.bit()) o.max_position_step = in.real();
  const pilekit::IkSolver solver(chain, o);
  std::vector<Transform> targets(in.small(0, 3));
  for (Transform& t : targets) t = in.bit() ? chain.fk(vec(in, dof)) : in.pose(0.005);
  const pilekit::IkResult r = solver.solve(targets);
  const auto T = static_cast<std::size_t>(targets.size());
  if (r.success.size() != T || r.q.rows() != dof || static_cast<std::size_t>(r.q.cols()) != T ||
      r.position_error.size() != T || r.rotation_error.size() != T || r.iterations.size() != T ||
      r.seeds_tried.size() != T)
    std::abort();
  for (std::size_t t = 0; t < T; ++t)
    for (int j = 0; j < dof; ++j) {
      const double v = r.q(j, static_cast<Eigen::Index>(t));
      if (!(v >= chain.lower()[j] && v <= chain.upper()[j])) std::abort();  // left the limits
    }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size > 4096) return 0;
  fuzz::Input in{data, size};
  try {
    const int kind = in.small(0, 7);
    KinematicChain chain =
        kind == 0   ? KinematicChain::panda(in.pose())
        : kind == 1 ? KinematicChain::panda(KinematicChain::panda_suction_tool())
                    : KinematicChain::from_urdf_string(urdf_chain(in, kind - 1), "l0",
                                                       "l" + std::to_string(kind - 1), in.pose());
    const int dof = chain.dof();
    const int ops = in.small(1, 4);
    for (int op = 0; op < ops; ++op) {
      const std::uint64_t before = digest(chain);
      try {
        switch (in.small(0, 6)) {
          case 0:
            chain = chain.with_limits(vec(in, dof + in.small(-1, 1) * in.bit()),
                                      vec(in, dof + in.small(-1, 1) * in.bit()));
            break;
          case 1:
            chain = chain.with_tool(in.pose());
            break;
          case 2:
            chain.fk(vec(in, dof + in.small(-1, 1) * in.bit()));
            break;
          case 3:
            chain.jacobian(vec(in, dof + in.small(-1, 1) * in.bit()));
            break;
          case 4:
            chain.link_poses(vec(in, dof + in.small(-1, 1) * in.bit()));
            break;
          case 5:
            batched_fk(in, chain);
            break;
          default:
            ik(in, chain);
            break;
        }
      } catch (const pilekit::Error&) {
        if (digest(chain) != before) std::abort();  // a refused call changed it
      }
    }
  } catch (const pilekit::Error&) {
  }
  return 0;
}
