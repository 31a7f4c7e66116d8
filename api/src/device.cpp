#include "pilekit/device.hpp"

#include <tbb/info.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <vector>

#include "api/src/validate.hpp"
#include "backends/cpu/cpu_info.hpp"
#include "backends/cpu/parallel_for.hpp"
#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/cuda_runtime_api.hpp"
#endif

namespace pilekit {

int cuda_device_count() {
#ifdef PILEKIT_HAS_CUDA
  static const int count = cuda::device_count();  // the driver is asked once per process
  return count;
#else
  return 0;
#endif
}

bool built_with_cuda() noexcept {
#ifdef PILEKIT_HAS_CUDA
  return true;
#else
  return false;
#endif
}

bool Device::is_available() const {
  if (is_cpu()) return index_ == 0;
  if (!(index_ >= 0 && index_ < cuda_device_count())) return false;
#ifdef PILEKIT_HAS_CUDA
  // A device older than the build's kernels has none to run (its first launch failed with
  // cudaErrorNoKernelImageForDevice, as kBackendError; found by a review): not available.
  // Asked once per device (up to 64 of them).
  static const std::vector<int> capability = [] {
    std::vector<int> c(static_cast<std::size_t>(std::min(cuda_device_count(), 64)));
    for (std::size_t i = 0; i < c.size(); ++i) c[i] = cuda::compute_capability(static_cast<int>(i));
    return c;
  }();
  // (beyond the first 64 devices, asked each time: they skipped the check before; found by a
  // review)
  const int cc = index_ < static_cast<int>(capability.size())
                     ? capability[static_cast<std::size_t>(index_)]
                     : cuda::compute_capability(index_);
  if (cc < cuda::kMinComputeCapability) return false;
#endif
  return true;
}

void detail::check_device_memory(const void* p, Device device, const std::string& name) {
#ifdef PILEKIT_HAS_CUDA
  // (on a device that is not there the operation reports kDeviceUnavailable; the runtime could
  // not classify the memory anyway)
  if (!device.is_available()) return;
  const int where = cuda::pointer_device(p);
  if (where == cuda::kAnyDevice || where == device.index()) return;
  detail::fail(ErrorCode::kDeviceMismatch,
               name + " is labelled " + device.str() + " but its memory is " +
                   (where == cuda::kHostMemory ? std::string("host memory")
                                               : "on " + Device::cuda(where).str()));
#else
  (void)p;
  (void)device;
  (void)name;
#endif
}

std::string Device::str() const {
  return is_cpu() ? std::string("cpu") : "cuda:" + std::to_string(index_);
}

const char* to_string(Op op) noexcept {
  switch (op) {
    case Op::kHeightmapFromDepth:
      return "heightmap_from_depth";
    case Op::kHeightmapFromPoints:
      return "heightmap_from_points";
    case Op::kHeightmapFillHoles:
      return "heightmap_fill_holes";
    case Op::kHeightmapDifference:
      return "heightmap_difference";
    case Op::kForwardKinematics:
      return "forward_kinematics";
    case Op::kInverseKinematics:
      return "inverse_kinematics";
    case Op::kTsdfIntegrate:
      return "tsdf_integrate";
    case Op::kTsdfExtractMesh:
      return "tsdf_extract_mesh";
    case Op::kTsdfRaycast:
      return "tsdf_raycast";
    case Op::kTsdfSaveLoad:
      return "tsdf_save_load";
    case Op::kNetworkInference:
      return "network_inference";
    case Op::kReorientScorerRows:
      return "reorient_scorer_rows";
    case Op::kOccupancyUpdate:
      return "occupancy_update";
    case Op::kInstanceFusion:
      return "instance_fusion";
    case Op::kSurroundingGrids:
      return "surrounding_grids";
    case Op::kVoxelizePoints:
      return "voxelize_points";
    case Op::kCollisionLoss:
      return "collision_loss";
    case Op::kRefinePoses:
      return "refine_poses";
    case Op::kQNetworkScore:
      return "qnetwork_score";
  }
  return "unknown";
}

bool supports(Op op, Device device) noexcept {
  if (device.is_cpu()) return true;
  if (!built_with_cuda()) return false;
  switch (op) {
    case Op::kHeightmapFromDepth:
    case Op::kHeightmapFromPoints:
    case Op::kHeightmapDifference:
    case Op::kForwardKinematics:
    case Op::kInverseKinematics:
    case Op::kReorientScorerRows:
    case Op::kQNetworkScore:  // per-action work on the GPU, the encoder on the host
    case Op::kVoxelizePoints:
    case Op::kCollisionLoss:  // host inputs, uploaded per call (collision_loss_cuda.cu)
    case Op::kRefinePoses:    // every iteration's loss and gradient on the GPU, Adam on the host
      return true;
    case Op::kNetworkInference:  // layers and encoder: CPU only (see docs/network.md)
    case Op::kInstanceFusion:
    case Op::kSurroundingGrids:
      return false;
    case Op::kHeightmapFillHoles:  // a host sparse solve; heightmap_from_* round-trips through the
                                   // host
      return false;
    case Op::kOccupancyUpdate:  // dense maps only: block-sparse on CUDA is refused with
                                // kUnsupported at construction (occupancy_cuda.hpp)
      return true;
    case Op::kTsdfIntegrate:  // dense volumes only: a block-sparse volume on CUDA is refused
    case Op::kTsdfRaycast:    // with kUnsupported at construction (no GPU hash map)
      return true;
    case Op::kTsdfExtractMesh:  // a CUDA volume is copied to the host and meshed / saved there
    case Op::kTsdfSaveLoad:
      return false;
  }
  return false;
}

int cpu_thread_count() { return cpu::thread_count(); }

std::string cpu_simd_target() { return cpu::simd_target_name(); }

namespace detail {

void check_device_usable(Op op, Device device, const std::string& name) {
  if (!device.is_available())
    fail(ErrorCode::kDeviceUnavailable,
         name + " is on " + device.str() + ", which is not available on this machine" +
             (device.is_cuda() && !built_with_cuda() ? " (pilekit was built without CUDA)" : ""));
  if (!supports(op, device))
    fail(ErrorCode::kUnsupported,
         std::string(to_string(op)) + " has no " + device.str() + " backend in this build");
}

}  // namespace detail
}  // namespace pilekit
