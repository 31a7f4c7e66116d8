#pragma once
// CPU backend of batched kinematics and IK. Arguments are validated by api/src.

#include <cstdint>

#include "kernels/kinematics.hpp"

namespace pilekit {
namespace cpu {

/// Batched FK over B configurations (SoA rows with the given row strides, columns contiguous).
void forward_kinematics(const kernels::ChainParams& c, std::int64_t B, const double* q,
                        std::int64_t qs, double* pos, std::int64_t ps, double* rot, std::int64_t rs,
                        double* jac, std::int64_t js);

void ik_solve(const kernels::IkProblem& p, const kernels::IkOutput& out);

}  // namespace cpu
}  // namespace pilekit
