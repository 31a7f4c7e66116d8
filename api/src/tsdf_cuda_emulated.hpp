#pragma once
// A TsdfVolume whose operations run the CUDA backend's phase functors on the host
// (backends/cuda/tsdf_cuda.cu with host buffers, one element after the other), for tests on
// machines without a GPU. The volume takes host views and reports Device::cpu(), so validation
// is the CPU volume's, except the label maximum (cuda::tsdf_max_label, emulated too); the updates,
// the host copy, meshing and save are the CUDA volume's path. Not part of the public API.

#include "pilekit/tsdf.hpp"

namespace pilekit {
namespace detail {

/// A dense volume (kUnsupported for block-sparse) with the emulated CUDA store; `reverse` runs
/// every phase's elements in descending order (results must be bit-identical to ascending).
/// kUnsupported in a build without CUDA. (Declared in pilekit/tsdf.hpp, the volume's friend.)
TsdfVolume tsdf_volume_cuda_emulated(const TsdfConfig& config, bool reverse = false);

}  // namespace detail
}  // namespace pilekit
