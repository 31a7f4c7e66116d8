#pragma once
// Tests only: while a HeightmapCudaEmulation is alive on a thread, the heightmap functions called
// there with host (Device::cpu()) views run the CUDA backend's phase functors on the host
// (backends/cuda/heightmap_cuda.cu, one element after the other) instead of the CPU backend.
// Validation, hole filling and everything else stay the CPU call's. Not part of the public API;
// kUnsupported in a build without CUDA.

namespace pilekit {
namespace detail {

class HeightmapCudaEmulation {
 public:
  /// `reverse`: every phase's elements in descending order (results must not change).
  explicit HeightmapCudaEmulation(bool reverse = false);
  ~HeightmapCudaEmulation();
  HeightmapCudaEmulation(const HeightmapCudaEmulation&) = delete;
  HeightmapCudaEmulation& operator=(const HeightmapCudaEmulation&) = delete;

 private:
  int previous_;
};

}  // namespace detail
}  // namespace pilekit
