#pragma once
// Per-lane kinematics math (KERNEL_SPEC section 5): forward kinematics, geometric Jacobian and
// one damped-least-squares IK iteration, written once as templates on a lane-traits type L
// (kinematics_lanes.inc). L = ScalarLanes (one double: CUDA threads and scalar tails) or, in the
// CPU backend, a Highway vector of doubles (one configuration per lane, as VAMP batches them).

#include <cmath>
#include <cstdint>

#include "kernels/pk_hd.hpp"

namespace pilekit {
namespace kernels {

constexpr int kMaxChainDof = 12;

/// A chain flattened for kernels: per joint the fixed origin (row-major R, p), the unit axis,
/// the kind; the fixed tip transform (tip offset * tool); for IK the shrunk limits (seeds and
/// the joint-limit cost) and the real limits (the clamp: solutions never leave them; wrapping
/// joints are moved back by whole turns instead, and their limits are not shrunk).
struct ChainParams {
  int dof;
  double origin_r[kMaxChainDof][9];
  double origin_p[kMaxChainDof][3];
  double axis[kMaxChainDof][3];
  int prismatic[kMaxChainDof];
  int axis_is_z[kMaxChainDof];  // (0, 0, 1): the joint motion is a plain z rotation/translation
  double tip_r[9];
  double tip_p[3];
  double lower[kMaxChainDof];
  double upper[kMaxChainDof];
  double q_min[kMaxChainDof];
  double q_max[kMaxChainDof];
  int wrap[kMaxChainDof];  // continuous, range a whole turn: q wraps by turns into [q_min, q_max]
};

/// Constants of one IK iteration (IkOptions converted once).
struct IkStepParams {
  double position_tolerance, rotation_tolerance;
  double manipulability_limit, damping_gain, null_space_gain;
  double max_rotation_step, max_position_step;
  int free_tool_z;
};

/// A batched IK problem as every backend receives it (plain data, host pointers): T targets
/// (12 x T SoA: row-major R then p), seeds and the selection rule.
struct IkProblem {
  ChainParams chain;  // limits already shrunk (not those of wrapping joints)
  IkStepParams step;
  int max_iterations, max_seeds;
  int seeding;  // 0 mid then random, 1 random, 2 given
  std::uint64_t rng_seed;
  const double* given;  // dof x n_given, column-major (seed k at given + k * dof)
  int n_given;
  int keep;                 // 0 first success, 1 smallest error, 2 closest to reference
  const double* reference;  // dof
  std::int64_t T;
  const double* targets;  // 12 x T
};
/// Per-target outputs, host arrays of T (q: dof x T column-major).
struct IkOutput {
  std::uint8_t* success;
  double* q;
  double* position_error;
  double* rotation_error;
  int* iterations;
  int* seeds_tried;
};

/// Traits for one double per lane.
struct ScalarLanes {
  using V = double;
  using M = bool;
  PK_HD static V set(double x) { return x; }
  PK_HD static V load(const double* p) { return *p; }
  PK_HD static void store(V v, double* p) { *p = v; }
  PK_HD static V sqrt(V x) { return ::sqrt(x); }
  PK_HD static V abs(V x) { return ::fabs(x); }
  PK_HD static V floor(V x) { return ::floor(x); }
  PK_HD static V min(V a, V b) { return a < b ? a : b; }
  PK_HD static V max(V a, V b) { return a > b ? a : b; }
  PK_HD static V atan(V x) { return ::atan(x); }
  PK_HD static void sincos(V x, V* s, V* c) {
    *s = ::sin(x);
    *c = ::cos(x);
  }
  PK_HD static M lt(V a, V b) { return a < b; }
  PK_HD static M le(V a, V b) { return a <= b; }
  PK_HD static M land(M a, M b) { return a && b; }
  PK_HD static M lor(M a, M b) { return a || b; }
  PK_HD static V select(M m, V a, V b) { return m ? a : b; }
};

#include "kernels/kinematics_lanes.inc"

/// Squared distance of q (stride apart) to the reference, wrapping joints by the shorter way
/// round (kClosestToReference).
PK_HD double ik_reference_distance2(const ChainParams& c, const double* q, std::int64_t stride,
                                    const double* ref) {
  double s = 0;
  for (int j = 0; j < c.dof; ++j) {
    double d = q[j * stride] - ref[j];
    if (c.wrap[j]) d = ::remainder(d, 6.283185307179586);
    s += d * d;
  }
  return s;
}

/// The error by which attempts are compared (kSmallestError, and the best unsuccessful attempt):
/// each error in units of its tolerance, so metres and radians are not added (ours).
PK_HD double ik_error_score(double position_error, double rotation_error, const IkStepParams& o) {
  return position_error / o.position_tolerance + rotation_error / o.rotation_tolerance;
}

/// Counter-based random numbers (splitmix64), so seed k of target t is the same on every backend
/// and for any scheduling of the work.
PK_HD std::uint64_t splitmix64(std::uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

/// Joint j of random seed `attempt` for target `t`: uniform in [lower, upper).
PK_HD double random_seed_value(std::uint64_t rng_seed, std::int64_t t, int attempt, int j,
                               double lower, double upper) {
  const std::uint64_t h =
      splitmix64(rng_seed ^ splitmix64(static_cast<std::uint64_t>(t) * 0x100000001B3ull +
                                       static_cast<std::uint64_t>(attempt) * 1315423911ull +
                                       static_cast<std::uint64_t>(j)));
  const double u = static_cast<double>(h >> 11) * (1.0 / 9007199254740992.0);
  return lower + u * (upper - lower);
}

/// Joint j of seed `attempt` for target t. seeding: 0 = mid-limits first then random, 1 =
/// random, 2 = the given seeds (dof x n_given, column-major) first then random.
PK_HD double ik_seed_value(int seeding, std::uint64_t rng_seed, const double* given, int n_given,
                           int dof, const ChainParams& c, std::int64_t t, int attempt, int j) {
  if (seeding == 0 && attempt == 0) return 0.5 * (c.lower[j] + c.upper[j]);
  if (seeding == 2 && attempt < n_given) return given[attempt * dof + j];
  return random_seed_value(rng_seed, t, attempt, j, c.lower[j], c.upper[j]);
}

}  // namespace kernels
}  // namespace pilekit
