#pragma once
// CUDA backend of batched kinematics and IK (plain C++ interface).

#include <cstdint>

#include "kernels/kinematics.hpp"

namespace pilekit {
namespace cuda {

/// Device pointers; B configurations, SoA rows with the given row strides.
void forward_kinematics(int device, const kernels::ChainParams& c, std::int64_t B, const double* q,
                        std::int64_t qs, double* pos, std::int64_t ps, double* rot, std::int64_t rs,
                        double* jac, std::int64_t js);
/// Host problem and outputs: targets are uploaded, results downloaded.
void ik_solve(int device, const kernels::IkProblem& p, const kernels::IkOutput& out);

}  // namespace cuda
}  // namespace pilekit
