#pragma once
// CUDA backend of the TSDF volume, dense storage only (block-sparse volumes have no CUDA backend:
// their hash would need a GPU hash map). Plain C++ interface; buffers hold device memory. The
// per-voxel and per-pixel math is kernels/tsdf.hpp, the same functions as the CPU backend, so a
// dense CUDA volume is bit-identical to a dense CPU volume (no FMA on either side).
#include <cstdint>

#include "backends/cuda/cuda_run.hpp"
#include "kernels/tsdf.hpp"
#include "pilekit/buffer.hpp"
#include "pilekit/tsdf.hpp"

namespace pilekit {
namespace cuda {

/// A dense block-major volume of nb[0] x nb[1] x nb[2] blocks on one GPU.
struct TsdfCudaStore {
  int device = 0;
  /// Host emulation (set before tsdf_init; CudaRun): the buffers are host memory and every phase
  /// runs on the host.
  CudaRun mode;
  /// The buffers' device: Device::cuda(device), or Device::cpu() when emulated.
  Device dev() const;
  int nb[3] = {0, 0, 0};
  bool with_color = false, with_labels = false;
  DeviceBuffer<kernels::TsdfVoxel> tsdf;
  DeviceBuffer<kernels::TsdfColor> color;
  DeviceBuffer<kernels::TsdfLabel> label;
  DeviceBuffer<std::uint8_t> flags;  // per block: touched by the current frame
  std::int64_t blocks() const { return std::int64_t{nb[0]} * nb[1] * nb[2]; }
};

/// Allocates and zeroes the store.
void tsdf_init(TsdfCudaStore& s, int device, const int nb[3], bool color, bool labels);
/// Largest label in a label image on the store's device (host memory when emulated).
std::uint32_t tsdf_max_label(const TsdfCudaStore& s, ImageView<const std::uint16_t> labels);
/// Integrates (sign 1) or de-integrates (sign -1) a frame whose views are on the store's device.
void tsdf_update(TsdfCudaStore& s, const kernels::TsdfFrameParams& p, const TsdfFrame& f, int sign);
void tsdf_reset(TsdfCudaStore& s);
/// Resets every voxel whose index lies in `box` (inclusive).
void tsdf_clear_box(TsdfCudaStore& s, const kernels::TsdfIndexBox& box);
/// Copies the whole volume to host arrays of blocks() x 512 elements (colour/label may be null).
void tsdf_download(const TsdfCudaStore& s, kernels::TsdfVoxel* tsdf, kernels::TsdfColor* color,
                   kernels::TsdfLabel* label);
/// Copies host arrays (as tsdf_download writes them) to the device.
void tsdf_upload(TsdfCudaStore& s, const kernels::TsdfVoxel* tsdf, const kernels::TsdfColor* color,
                 const kernels::TsdfLabel* label);
/// Ray casting (see TsdfVolume::raycast), results copied to the host.
TsdfRendering tsdf_raycast(const TsdfCudaStore& s, const kernels::TsdfGridParams& g,
                           const CameraIntrinsics& K, const float r_wc[9], const float t_wc[3],
                           int rows, int cols, float min_depth, float max_depth);

}  // namespace cuda
}  // namespace pilekit
