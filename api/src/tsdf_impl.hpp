#pragma once
// TsdfVolume's state, shared by api/src/tsdf.cpp (operations) and api/src/volume_io_tsdf.cpp
// (save/load).
#include <memory>
#include <mutex>
#include <new>

#include "backends/cpu/tsdf_cpu.hpp"
#include "kernels/tsdf.hpp"
#include "pilekit/error.hpp"
#include "pilekit/tsdf.hpp"
#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/tsdf_cuda.hpp"
#endif

namespace pilekit {

struct TsdfVolume::Impl {
  TsdfConfig config;  // dims rounded up to multiples of 8
  // CPU volumes: the storage. CUDA volumes: a host copy, downloaded by host() on the first read
  // after a change (mirror_stale, set by every update of the device volume), under a lock: the
  // const reads (voxel, extract_mesh, save) may run at the same time on one volume. (Before, each
  // read rebuilt the copy unlocked: two concurrent reads freed each other's memory; found by a
  // review.)
  mutable cpu::TsdfStore store;
  mutable std::mutex mirror_mutex;
  mutable bool mirror_stale = true;
#ifdef PILEKIT_HAS_CUDA
  std::unique_ptr<cuda::TsdfCudaStore> gpu;
#endif
  bool on_gpu() const {
#ifdef PILEKIT_HAS_CUDA
    return gpu != nullptr;
#else
    return false;
#endif
  }
  /// Marks the host copy of a CUDA volume out of date (every update of the device volume).
  void device_changed() {
    const std::lock_guard<std::mutex> lock(mirror_mutex);
    mirror_stale = true;
  }
  /// The voxels in host memory (a CUDA volume's copy is downloaded first when out of date;
  /// kOutOfMemory when it cannot be allocated).
  const cpu::TsdfStore& host() const {
#ifdef PILEKIT_HAS_CUDA
    if (gpu) {
      const std::lock_guard<std::mutex> lock(mirror_mutex);
      if (mirror_stale) {
        try {
          store.init(true, gpu->nb, config.with_color, config.with_labels);
        } catch (const std::bad_alloc&) {
          throw Error(ErrorCode::kOutOfMemory,
                      "TsdfVolume: no host memory for the copy of the CUDA volume");
        }
        const bool any = store.block_count() > 0;
        cuda::tsdf_download(*gpu, any ? store.tsdf.block(0) : nullptr,
                            any && config.with_color ? store.color.block(0) : nullptr,
                            any && config.with_labels ? store.label.block(0) : nullptr);
        mirror_stale = false;
      }
    }
#endif
    return store;
  }
};

namespace detail {
/// Validates a configuration (throws `code`, naming the field, prefixed by `prefix`) and returns
/// it with dims rounded up; checks the dense memory cap (kResourceLimit).
TsdfConfig check_tsdf_config(const TsdfConfig& c, ErrorCode code = ErrorCode::kInvalidArgument);
/// Grid parameters (float32) of a configuration.
kernels::TsdfGridParams tsdf_grid_params(const TsdfConfig& c);
/// Voxel bytes a sparse volume holds with `blocks` blocks (its pools grow in whole chunks): what
/// integrate and load check against memory_cap_bytes, and what memory_bytes() reports.
std::size_t tsdf_sparse_bytes(const TsdfVolume::Impl& v, std::size_t blocks);
/// kInvalidArgument for a moved-from volume (null state), as RobotCollisionModel's.
inline void check_tsdf_live(const TsdfVolume::Impl* v) {
  if (v == nullptr) throw Error(ErrorCode::kInvalidArgument, "TsdfVolume was moved from");
}
}  // namespace detail

}  // namespace pilekit
