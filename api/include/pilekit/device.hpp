#pragma once
/// @file device.hpp
/// Devices, and which operations each backend implements.

#include <string>

namespace pilekit {

/// A compute device: the host CPU (threads + SIMD) or one CUDA GPU.
class Device {
 public:
  enum class Type { kCpu = 0, kCuda = 1 };

  /// The host CPU.
  static Device cpu() noexcept { return Device(Type::kCpu, 0); }
  /// CUDA GPU number `index` (0-based, as cudaSetDevice counts them).
  static Device cuda(int index = 0) noexcept { return Device(Type::kCuda, index); }

  Device() noexcept = default;
  Type type() const noexcept { return type_; }
  int index() const noexcept { return index_; }
  bool is_cpu() const noexcept { return type_ == Type::kCpu; }
  bool is_cuda() const noexcept { return type_ == Type::kCuda; }

  /// True when the device exists and can run work now. The CPU is always available; a CUDA
  /// device is available when this build has the CUDA backend, the runtime reports at least
  /// index+1 devices (any runtime error, e.g. no driver, counts as "no GPU") and its compute
  /// capability is at least the oldest of the build's CUDA architectures (8.0 by default:
  /// CMAKE_CUDA_ARCHITECTURES 80 90).
  ///
  /// CUDA work runs on the device's legacy default stream. Inputs that the caller produced on a
  /// non-blocking stream must be synchronised before the call. A view labelled Device::cuda(i)
  /// must point at device i's own memory, managed memory, or mapped pinned host memory; anything
  /// else is refused with kDeviceMismatch before a kernel runs, also memory a GPU could reach
  /// otherwise (pageable host memory on HMM/ATS systems, a peer GPU's memory with P2P).
  bool is_available() const;

  /// "cpu" or "cuda:N".
  std::string str() const;

  friend bool operator==(Device a, Device b) noexcept {
    return a.type_ == b.type_ && a.index_ == b.index_;
  }
  friend bool operator!=(Device a, Device b) noexcept { return !(a == b); }

 private:
  Device(Type t, int i) noexcept : type_(t), index_(i) {}
  Type type_ = Type::kCpu;
  int index_ = 0;
};

/// Number of usable CUDA devices (0 without the CUDA backend or without a working driver), as the
/// driver reported it at the first call: it is asked once per process.
int cuda_device_count();

/// True when this library was compiled with the CUDA backend.
bool built_with_cuda() noexcept;

/// Public operations, for capability queries.
enum class Op {
  kHeightmapFromDepth,
  kHeightmapFromPoints,
  kHeightmapFillHoles,
  kHeightmapDifference,
  kForwardKinematics,
  kInverseKinematics,
  kTsdfIntegrate,    ///< TsdfVolume construction, integrate, deintegrate, reset, clear_box
  kTsdfExtractMesh,  ///< TsdfVolume::extract_mesh
  kTsdfRaycast,      ///< TsdfVolume::raycast
  kTsdfSaveLoad,     ///< TsdfVolume::save / load
  kNetworkInference,    ///< pilekit::nn layers and HeightmapEncoder (CPU only); QNetwork::score
                        ///< is kQNetworkScore, ReorientScorer's rows kReorientScorerRows
  kReorientScorerRows,  ///< ReorientScorer's MLP over candidate rows (CPU and CUDA)
  kOccupancyUpdate,     ///< OccupancyMap updates (ray carving, projective)
  kInstanceFusion,      ///< InstanceMap integrate / tracking
  kSurroundingGrids,    ///< surrounding_grids
  kVoxelizePoints,  ///< voxelize_points and its backward pass
  kCollisionLoss,   ///< collision_loss
  kRefinePoses,     ///< refine_poses
  kQNetworkScore,   ///< QNetwork::score (CPU; CUDA for the per-action work, FP32 only)
};

/// Name of an operation, e.g. "heightmap_from_depth".
const char* to_string(Op op) noexcept;

/// True when `op` is implemented for `device`'s backend in this build (like ggml's supports_op).
/// This says nothing about whether the device is present: see Device::is_available().
bool supports(Op op, Device device) noexcept;

/// Number of worker threads the CPU backend uses (oneTBB's current concurrency).
int cpu_thread_count();

/// Name of the SIMD instruction set Highway dispatches to on this CPU, e.g. "AVX2".
std::string cpu_simd_target();

}  // namespace pilekit
