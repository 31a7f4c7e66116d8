#pragma once
// OccupancyMap's private state, shared by api/src/occupancy.cpp and api/src/instance_map.cpp.

#include <algorithm>
#include <cmath>
#include <tuple>

#include "backends/cpu/occupancy_cpu.hpp"
#include "pilekit/occupancy.hpp"

namespace pilekit {

// Bytes per 8^3 block: float log-odds and 2 scratch bits per voxel (4.25 bytes per voxel).
constexpr std::uint64_t kOccBytesPerBlock = kernels::kOccBlockVoxels * sizeof(float) + 128;
constexpr std::uint64_t kOccTableBytesPerBlock = 48;  // hash slots (2x), key, coordinates

struct OccupancyMap::Impl {
  OccupancyMapConfig cfg;
  Device device;
  cpu::OccupancyStore store;

  void init(const OccupancyMapConfig& c, Device d);
  VoxelState state_of(float l) const {
    if (std::isnan(l)) return VoxelState::kUnknown;
    return l > store.occupied_log_odds ? VoxelState::kOccupied : VoxelState::kFree;
  }
  float log_odds_at(const Eigen::Vector3i& key) const;
  OccupancyUpdateStats insert_points(const float* pts, std::int64_t n, std::int64_t stride,
                                     const Eigen::Vector3d& origin,
                                     const OccupancyUpdateOptions& o);
  OccupancyUpdateStats insert_depth(const DepthImage& depth, const CameraIntrinsics& K,
                                    const Transform& T_W_C, const OccupancyUpdateOptions& o);
};

namespace detail {
void check_occupancy_config(const OccupancyMapConfig& c);
void check_update_options(const OccupancyUpdateOptions& o, const char* name);
void check_depth_image(const DepthImage& depth, Device device, const std::string& name);
}  // namespace detail

}  // namespace pilekit
