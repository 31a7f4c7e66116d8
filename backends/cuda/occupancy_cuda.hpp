#pragma once
// CUDA backend of the dense occupancy map (plain C++ interface, no CUDA header). Block-sparse maps
// have no CUDA backend (their block table would need a GPU hash map); api/src refuses them.
//
// The voxels (float log-odds, NaN = unknown, and the 2-bit claim words) live on the device in the
// CPU store's dense block-major layout, so storage indices are the CPU's. Ray carving is the CPU
// backend's algorithm as phases over an element index:
//   1. per point: grid coordinates (discretize: one ray per distinct end voxel, by a device hash
//      set), 2. per ray: the max-range rule and a bound on the voxels its DDA emits,
//   3. per ray: its end voxel claimed as a hit (atomicOr on the claim word), 4. per ray:
//      kernels::OccDda's voxels claimed as misses (a voxel already claimed keeps its first claim),
//   5. per claimed voxel: kernels::occ_update and the claim word cleared.
// The claim set does not depend on the order in which rays run (hits all precede misses), and each
// claimed voxel gets one order-independent update, so the map equals the CPU's bit for bit.
// The projective mode is one thread per voxel of the box running kernels::occ_projective.
//
// The same phase functions also run on the host, one element after the other, in ascending or
// descending order, with host buffers (`emulate`), for tests on machines without a GPU.
#include <cstdint>
#include <memory>

#include "kernels/occupancy.hpp"

namespace pilekit {
namespace cuda {

/// Geometry and sensor model of a dense box (cpu::OccupancyStore's values).
struct OccCudaGrid {
  int nb[3] = {0, 0, 0};  ///< blocks of 8^3 voxels per axis
  float origin[3] = {0, 0, 0};
  float voxel = 0, inv_voxel = 0;
  kernels::OccModel model{};
};

/// Counts of one update (OccCudaStats without new_blocks, which is 0 for dense maps).
struct OccCudaStats {
  std::int64_t rays = 0, hit_voxels = 0, miss_voxels = 0, skipped_blocks = 0;
};

/// A depth image in device memory: exactly one of u16 (scaled by `scale` to metres; 0 and 65535
/// invalid) and f32 (metres; non-finite or <= 0 invalid), element (v, u) at v * s0 + u * s1.
struct OccCudaDepth {
  const std::uint16_t* u16 = nullptr;
  const float* f32 = nullptr;
  std::int64_t rows = 0, cols = 0, s0 = 0, s1 = 0;
  float scale = 0.001f;
};

/// A dense occupancy box on one CUDA device (or, emulated, in host memory). Arguments are
/// validated by api/src before any call. Throws pilekit::Error (kOutOfMemory, kBackendError);
/// never exits. Workspace buffers grow with the largest update and are kept between updates.
class OccupancyCuda {
 public:
  /// Allocates the box (every voxel unknown) on CUDA device `device`; with `emulate`, touches no
  /// CUDA runtime: host buffers, phases run on the host in ascending or (`reverse`) descending
  /// element order.
  OccupancyCuda(const OccCudaGrid& grid, int device, bool emulate = false, bool reverse = false);
  ~OccupancyCuda();
  OccupancyCuda(const OccupancyCuda&) = delete;
  OccupancyCuda& operator=(const OccupancyCuda&) = delete;

  /// A deep copy of the voxels (device to device), without the workspace.
  std::unique_ptr<OccupancyCuda> clone() const;

  /// Ray carving from n points at pts[i * s0 + a * s1] (device memory), seen from origin_W.
  /// max_range <= 0: unlimited.
  OccCudaStats insert_points(const float* pts, std::int64_t n, std::int64_t s0, std::int64_t s1,
                             const float origin_W[3], float max_range, bool discretize);
  /// Ray carving from the valid pixels of every stride-th row and column of a device depth image
  /// (kernels::occ_backproject with r_wc, t_wc = T_W_C; the sensor origin is t_wc).
  OccCudaStats insert_depth(const OccCudaDepth& depth, float fx, float fy, float cx, float cy,
                            const float r_wc[9], const float t_wc[3], int stride, float max_range,
                            bool discretize);
  /// The projective mode (see OccupancyUpdateMode::kProjective) of a device depth image.
  OccCudaStats projective(const OccCudaDepth& depth, float fx, float fy, float cx, float cy,
                          const float r_wc[9], const float t_wc[3], float band, float max_range);
  /// Every voxel unknown again.
  void clear();
  /// Copies the log-odds of every voxel (voxels() floats, storage order) to host memory.
  void download(float* log_odds) const;
  /// Replaces the log-odds of every voxel with voxels() floats (storage order) from host memory
  /// (OccupancyMap::load; the scratch bits stay zero).
  void upload(const float* log_odds);
  std::int64_t voxels() const;
  /// Device bytes held now: the voxels plus the workspace.
  std::uint64_t device_bytes() const;

  struct Impl;

 private:
  explicit OccupancyCuda(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace cuda
}  // namespace pilekit
