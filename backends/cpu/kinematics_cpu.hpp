#pragma once
// CPU backend of batched kinematics and IK. Arguments are validated by api/src.

#include <cstdint>

#include "kernels/kinematics.hpp"

namespace pilekit {
namespace cpu {

/// Batched FK over B configurations (SoA rows with the given row strides, columns contiguous).
void forward_kinematics(const kernels::ChainParams& c, std::int64_t B, const double* q, std::int64_t qs, double* pos,
                        std::int64_t ps, double* rot, std::int64_t rs, double* jac, std::int64_t js);

/// One IK problem set: T targets (12 x T SoA: row-major R then p), seeds and selection rules.
struct IkProblem {
  kernels::ChainParams chain;  // limits already shrunk
  kernels::IkStepParams step;
  int max_iterations, max_seeds;
  int seeding;  // 0 mid then random, 1 random, 2 given
  std::uint64_t rng_seed;
  const double* given;  // dof x n_given, column-major (seed k at given + k * dof)
  int n_given;
  int keep;  // 0 first success, 1 smallest error, 2 closest to reference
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

void ik_solve(const IkProblem& p, const IkOutput& out);

}  // namespace cpu
}  // namespace pilekit
