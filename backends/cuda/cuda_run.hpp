#pragma once
// How a CUDA backend call runs (plain C++: included by api/src). On the GPU, or emulated for
// tests on machines without one: host buffers, every phase's elements on the host one after the
// other, in ascending or (`reverse`) descending order (results must not depend on it), and no
// CUDA call. The phases are functors with PK_HD call operators (backends/cuda/parallel_for.cuh:
// run_phases, sync_phases, PhaseDevice).

namespace pilekit {
namespace cuda {

struct CudaRun {
  bool emulate = false, reverse = false;
};

}  // namespace cuda
}  // namespace pilekit
