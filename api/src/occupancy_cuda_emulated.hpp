#pragma once
// An OccupancyMap whose updates run the CUDA backend's phase functions on the host
// (backends/cuda/occupancy_cuda.cu with host buffers, one element after the other), for tests on
// machines without a GPU. The map reports Device::cpu() and takes host views; everything else
// (validation, the host mirror, queries, copies) is the CUDA map's path. Not part of the public
// API.

#include <cstddef>

#include "pilekit/occupancy.hpp"

namespace pilekit {
namespace detail {

/// A dense map (kUnsupported for block-sparse) with the emulated CUDA store; `reverse` runs every
/// phase's elements in descending order (results must be bit-identical to ascending). kUnsupported
/// in a build without CUDA.
OccupancyMap occupancy_map_cuda_emulated(const OccupancyMapConfig& config, bool reverse = false);

/// OccupancyMap::load_from_memory into a map made by occupancy_map_cuda_emulated (the CUDA load's
/// path: the voxels are uploaded into the emulated store).
OccupancyMap occupancy_load_cuda_emulated(const void* data, std::size_t size);

}  // namespace detail
}  // namespace pilekit
