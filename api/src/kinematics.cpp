// Batched forward kinematics and IK: validation, conversion of the chain to kernel parameters,
// backend dispatch.

#include "pilekit/kinematics.hpp"

#include <algorithm>
#include <cmath>

#include "api/src/validate.hpp"
#include "backends/cpu/kinematics_cpu.hpp"
#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/kinematics_cuda.hpp"
#endif

namespace pilekit {

using detail::fail;
using detail::str;

namespace {

// Rotation entries within 1e-15 of 0 or +-1 are snapped (cos(pi/2) is 6e-17 in double), so
// the kernels can skip zero terms of axis-permutation origins; the change is below 1e-15.
double snap(double v) {
  if (std::fabs(v) < 1e-15) return 0.0;
  if (std::fabs(v - 1.0) < 1e-15) return 1.0;
  if (std::fabs(v + 1.0) < 1e-15) return -1.0;
  return v;
}

void store_transform(const Transform& T, double* r, double* p) {
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) r[3 * i + j] = snap(T.linear()(i, j));
    p[i] = std::fabs(T.translation()[i]) < 1e-15 ? 0.0 : T.translation()[i];
  }
}

// The chain for kernels; seed/cost limits shrunk by `shrink` about their centres (1 = as given).
void check_kernel_dof(const KinematicChain& chain) {
  if (chain.dof() > kernels::kMaxChainDof)
    fail(ErrorCode::kResourceLimit, "chain has " + str(chain.dof()) +
                                        " joints; the kernels support at most " +
                                        str(kernels::kMaxChainDof));
}

kernels::ChainParams chain_params(const KinematicChain& chain, double shrink) {
  check_kernel_dof(chain);
  kernels::ChainParams c{};
  c.dof = chain.dof();
  for (int j = 0; j < c.dof; ++j) {
    const ChainJoint& jt = chain.joints()[j];
    store_transform(jt.origin, c.origin_r[j], c.origin_p[j]);
    for (int k = 0; k < 3; ++k) c.axis[j][k] = jt.axis[k];
    c.prismatic[j] = jt.type == JointType::kPrismatic;
    c.axis_is_z[j] = jt.axis == Eigen::Vector3d::UnitZ();
    const double mid = 0.5 * (chain.lower()[j] + chain.upper()[j]);
    // a continuous joint over a whole turn wraps: no limits to keep away from, seeds anywhere
    c.wrap[j] = jt.continuous && chain.upper()[j] - chain.lower()[j] >= 2 * M_PI * (1 - 1e-12);
    const double half = 0.5 * (chain.upper()[j] - chain.lower()[j]) * (c.wrap[j] ? 1.0 : shrink);
    c.lower[j] = std::max(chain.lower()[j], mid - half);  // never outside the limits by rounding
    c.upper[j] = std::min(chain.upper()[j], mid + half);
    c.q_min[j] = chain.lower()[j];
    c.q_max[j] = chain.upper()[j];
  }
  store_transform(chain.tip_offset() * chain.tool(), c.tip_r, c.tip_p);
  return c;
}

void check_soa(const TensorView<double, 2>& v, std::int64_t rows, std::int64_t B, Device dev,
               const char* name) {
  detail::check_view(v, name);
  if (v.shape[0] != rows || v.shape[1] != B)
    fail(ErrorCode::kShapeMismatch, std::string(name) + " is " + str(v.shape[0]) + " x " +
                                        str(v.shape[1]) + ", expected " + str(rows) + " x " +
                                        str(B));
  if (v.strides[1] != 1)
    fail(ErrorCode::kBadStride,
         std::string(name) + " must have strides[1] == 1 (batch contiguous)");
  detail::check_device(v, dev, name);
}

}  // namespace

void forward_kinematics(const KinematicChain& chain, ImageView<const double> q,
                        ImageView<double> position, ImageView<double> rotation,
                        ImageView<double> jacobian) {
  detail::check_view(q, "q");
  const Device dev = q.device;
  // (the memory itself: host memory labelled cuda:0 faulted the kernel; found by a review)
  detail::check_device(q, dev, "q");
  detail::check_device_usable(Op::kForwardKinematics, dev, "q");
  const std::int64_t B = q.shape[1];
  if (q.shape[0] != chain.dof())
    fail(ErrorCode::kShapeMismatch,
         "q has " + str(q.shape[0]) + " rows for a chain of " + str(chain.dof()) + " joints");
  if (q.strides[1] != 1)
    fail(ErrorCode::kBadStride, "q must have strides[1] == 1 (batch contiguous)");
  check_soa(position, 3, B, dev, "position");
  check_soa(rotation, 9, B, dev, "rotation");
  if (!jacobian.empty()) check_soa(jacobian, 6 * chain.dof(), B, dev, "jacobian");
  const kernels::ChainParams c = chain_params(chain, 1.0);
  if (dev.is_cpu()) {
    detail::out_of_memory_as_error("forward_kinematics", [&] {
      cpu::forward_kinematics(c, B, q.data, q.strides[0], position.data, position.strides[0],
                              rotation.data, rotation.strides[0], jacobian.data,
                              jacobian.strides[0]);
    });
  } else {
#ifdef PILEKIT_HAS_CUDA
    cuda::forward_kinematics(dev.index(), c, B, q.data, q.strides[0], position.data,
                             position.strides[0], rotation.data, rotation.strides[0], jacobian.data,
                             jacobian.strides[0]);
#endif
  }
}

IkOptions IkOptions::strict() {
  IkOptions o;
  o.position_tolerance = 1e-5;
  o.rotation_tolerance = 1e-5;
  o.max_iterations = 100;
  return o;
}

std::int64_t IkResult::solved() const {
  std::int64_t n = 0;
  for (auto s : success) n += s;
  return n;
}

IkSolver::IkSolver(KinematicChain chain, IkOptions options, Device device)
    : chain_(std::move(chain)), options_(std::move(options)), device_(device) {
  const IkOptions& o = options_;
  // (an unknown keep fell through to "closest to reference" without a reference, and the
  // kernel then read through a null pointer; an unknown seeding drew random seeds; found by a
  // review)
  if (o.seeding != IkSeeding::kMidThenRandom && o.seeding != IkSeeding::kRandom &&
      o.seeding != IkSeeding::kGiven)
    fail(ErrorCode::kInvalidArgument,
         "options.seeding is not an IkSeeding (value " + str(static_cast<int>(o.seeding)) + ")");
  if (o.keep != IkKeep::kFirstSuccess && o.keep != IkKeep::kSmallestError &&
      o.keep != IkKeep::kClosestToReference)
    fail(ErrorCode::kInvalidArgument,
         "options.keep is not an IkKeep (value " + str(static_cast<int>(o.keep)) + ")");
  detail::check_positive(o.position_tolerance, "options.position_tolerance");
  detail::check_positive(o.rotation_tolerance, "options.rotation_tolerance");
  if (o.max_iterations < 1)
    fail(ErrorCode::kInvalidArgument,
         "options.max_iterations must be >= 1, got " + str(o.max_iterations));
  if (o.max_seeds < 1)
    fail(ErrorCode::kInvalidArgument, "options.max_seeds must be >= 1, got " + str(o.max_seeds));
  if (o.max_iterations > 100000 || o.max_seeds > 100000 ||
      static_cast<std::int64_t>(o.max_iterations) * o.max_seeds > 100000000)
    fail(ErrorCode::kResourceLimit,
         "options.max_iterations x options.max_seeds = " + str(o.max_iterations) + " x " +
             str(o.max_seeds) + " exceeds the limit (each <= 1e5, product <= 1e8)");
  // (at least 1e-6: a shrunk range that rounds to 0 made the limit gradient 0 / 0 = NaN, and
  // every iterate jumped to the lower limits; found by a review)
  if (!(o.limit_shrink >= 1e-6 && o.limit_shrink <= 1))
    fail(ErrorCode::kInvalidArgument,
         "options.limit_shrink must be in [1e-6, 1], got " + str(o.limit_shrink));
  detail::check_positive(o.manipulability_limit, "options.manipulability_limit");
  if (!(std::isfinite(o.damping_gain) && o.damping_gain >= 0))
    fail(ErrorCode::kInvalidArgument, "options.damping_gain must be finite and >= 0");
  if (!(std::isfinite(o.null_space_gain) && o.null_space_gain >= 0))
    fail(ErrorCode::kInvalidArgument, "options.null_space_gain must be finite and >= 0");
  detail::check_positive(o.max_rotation_step, "options.max_rotation_step");
  detail::check_positive(o.max_position_step, "options.max_position_step");
  check_kernel_dof(chain_);
  if (o.seeding == IkSeeding::kGiven) {
    if (o.given_seeds.rows() != chain_.dof() || o.given_seeds.cols() < 1)
      fail(ErrorCode::kShapeMismatch, "options.given_seeds is " + str(o.given_seeds.rows()) +
                                          " x " + str(o.given_seeds.cols()) + ", expected " +
                                          str(chain_.dof()) + " x S (S >= 1)");
    for (int k = 0; k < o.given_seeds.cols(); ++k)
      for (int j = 0; j < chain_.dof(); ++j) {
        const double v = o.given_seeds(j, k);
        if (!(std::isfinite(v) && v >= chain_.lower()[j] && v <= chain_.upper()[j]))
          fail(ErrorCode::kInvalidArgument,
               "options.given_seeds(" + str(j) + ", " + str(k) + ") = " + str(v) +
                   " is outside the limits of joint '" + chain_.joints()[j].name + "'");
      }
  }
  if (o.keep == IkKeep::kClosestToReference) {
    if (o.reference.size() != chain_.dof())
      fail(ErrorCode::kShapeMismatch, "options.reference has " + str(o.reference.size()) +
                                          " values for " + str(chain_.dof()) + " joints");
    if (!o.reference.allFinite())
      fail(ErrorCode::kInvalidArgument, "options.reference has a non-finite value");
  }
  detail::check_device_usable(Op::kInverseKinematics, device_, "device");
}

IkResult IkSolver::solve(const std::vector<Transform>& targets) const {
  // (a raw std::bad_alloc escaped before; found by a review)
  return detail::out_of_memory_as_error("IkSolver::solve", [&] {
    if (targets.empty()) fail(ErrorCode::kInvalidArgument, "targets is empty");
    const std::int64_t T = static_cast<std::int64_t>(targets.size());
    std::vector<double> soa(12 * static_cast<std::size_t>(T));
    for (std::int64_t t = 0; t < T; ++t) {
      if (!targets[t].matrix().allFinite())
        fail(ErrorCode::kInvalidArgument, "targets[" + str(t) + "] has a non-finite entry");
      detail::check_rigid(targets[t], "targets[" + str(t) + "]");
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) soa[(3 * i + j) * T + t] = targets[t].linear()(i, j);
        soa[(9 + i) * T + t] = targets[t].translation()[i];
      }
    }
    const IkOptions& o = options_;
    kernels::IkProblem p{};
    p.chain = chain_params(chain_, o.limit_shrink);
    p.step = {o.position_tolerance,   o.rotation_tolerance,
              o.manipulability_limit, o.damping_gain,
              o.null_space_gain,      o.max_rotation_step,
              o.max_position_step,    o.free_tool_z_rotation ? 1 : 0};
    p.max_iterations = o.max_iterations;
    p.max_seeds = o.max_seeds;
    p.seeding = o.seeding == IkSeeding::kMidThenRandom ? 0
                : o.seeding == IkSeeding::kRandom      ? 1
                                                       : 2;
    p.rng_seed = o.rng_seed;
    p.given = o.seeding == IkSeeding::kGiven ? o.given_seeds.data() : nullptr;
    p.n_given = o.seeding == IkSeeding::kGiven ? static_cast<int>(o.given_seeds.cols()) : 0;
    p.keep = o.keep == IkKeep::kFirstSuccess ? 0 : o.keep == IkKeep::kSmallestError ? 1 : 2;
    p.reference = o.keep == IkKeep::kClosestToReference ? o.reference.data() : nullptr;
    p.T = T;
    p.targets = soa.data();
    IkResult r;
    r.success.assign(T, 0);
    r.q.resize(chain_.dof(), T);
    r.position_error.assign(T, 0);
    r.rotation_error.assign(T, 0);
    r.iterations.assign(T, 0);
    r.seeds_tried.assign(T, 0);
    const kernels::IkOutput out{r.success.data(),        r.q.data(),
                                r.position_error.data(), r.rotation_error.data(),
                                r.iterations.data(),     r.seeds_tried.data()};
    if (device_.is_cpu()) {
      cpu::ik_solve(p, out);
    } else {
#ifdef PILEKIT_HAS_CUDA
      cuda::ik_solve(device_.index(), p, out);
#endif
    }
    return r;
  });
}

}  // namespace pilekit
