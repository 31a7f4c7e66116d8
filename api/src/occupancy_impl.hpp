#pragma once
// OccupancyMap's private state, shared by api/src/occupancy.cpp and api/src/instance_map.cpp.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <memory>
#include <mutex>
#include <tuple>
#include <vector>

#include "backends/cpu/occupancy_cpu.hpp"
#include "pilekit/occupancy.hpp"

namespace pilekit {

namespace cuda {
class OccupancyCuda;  // backends/cuda/occupancy_cuda.hpp (only in builds with CUDA)
}
/// Deletes a CUDA store (defined in occupancy.cpp, so that Impl's layout is the same with and
/// without PILEKIT_HAS_CUDA).
struct OccupancyCudaDeleter {
  void operator()(cuda::OccupancyCuda* p) const noexcept;
};

// Bytes per 8^3 block: float log-odds and 2 scratch bits per voxel (4.25 bytes per voxel).
constexpr std::uint64_t kOccBytesPerBlock = kernels::kOccBlockVoxels * sizeof(float) + 128;
// The block table's bytes per block at most: hash slots (12 bytes each; at most 4 per block, as
// the table doubles when half full), the key (8) and the coordinates (12).
constexpr std::uint64_t kOccTableBytesPerBlock = 4 * 12 + 8 + 12;
// ... plus the table's first 1024 slots, which it holds however few blocks there are.
constexpr std::uint64_t kOccTableFixedBytes = 1024 * 12;
/// The smallest cap of a block-sparse map that holds one block (14,532 bytes).
constexpr std::uint64_t kOccMinSparseCapBytes =
    kOccTableFixedBytes + kOccBytesPerBlock + kOccTableBytesPerBlock;

struct OccupancyMap::Impl {
  OccupancyMapConfig cfg;
  Device device;
  // CPU maps: the storage. CUDA maps (dense only): the voxels live in `gpu` and `store` is a host
  // mirror of the same geometry, refreshed by host() on the first query after an update.
  // Why a lazy mirror: updates then cost no transfer at all (a stream of scans stays on the GPU),
  // and the first query after them pays one download of the log-odds (4 bytes per voxel, e.g.
  // 64 MB for a 256^3 box); queries read host memory, so the const queries (log_odds_at,
  // observed_voxels, count, export) keep the CPU code and stay safe to run concurrently.
  mutable cpu::OccupancyStore store;
  std::unique_ptr<cuda::OccupancyCuda, OccupancyCudaDeleter> gpu;
  mutable std::mutex mirror_mutex;
  mutable std::atomic<bool> mirror_stale{false};

  Impl() = default;
  Impl(const Impl& o);  // deep copy (device to device for a CUDA map)
  Impl& operator=(const Impl&) = delete;

  void init(const OccupancyMapConfig& c, Device d);
  /// The voxels in host memory (a CUDA map's mirror is downloaded first when stale).
  const cpu::OccupancyStore& host() const;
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
/// A sensor position whose voxel lies outside the key range of store s: kInvalidArgument.
void check_sensor_in_key_range(const cpu::OccupancyStore& s, const Eigen::Vector3d& p,
                               const std::string& name);
/// Options a CUDA map refuses (kUnsupported): early_exit.
void check_cuda_options(const OccupancyUpdateOptions& o);
void check_depth_image(const DepthImage& depth, Device device, const std::string& name);
/// The most bytes an occupancy map file of a map within `cap` can have: a stored block takes
/// 2,064 bytes and at least 2,176 in memory, so no more than the 128-byte header, the checksum
/// and the cap (OccupancyMap::load, and each grid of an InstanceMap file).
inline std::uint64_t occupancy_file_bound(std::uint64_t cap) {
  return cap >= (std::uint64_t{1} << 62) ? ~std::uint64_t{0} : 132 + cap;
}
/// The bytes OccupancyMap::save writes for `m` (api/src/volume_io_occupancy.cpp; InstanceMap's
/// files hold its grids so).
std::vector<unsigned char> occupancy_file_bytes(const OccupancyMap& m);
}  // namespace detail

}  // namespace pilekit
