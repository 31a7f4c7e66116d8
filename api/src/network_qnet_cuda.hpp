#pragma once
// QNetwork::score's CUDA path, host side (api/src/network_qnet_cuda.cpp): the action-independent
// terms on the host, then backends/cuda/qnetwork_cuda.cu. A friend of QNetwork (it reads the
// weights); not part of the public API.

#include <cstdint>
#include <vector>

#include "backends/cuda/qnetwork_cuda.hpp"  // plain C++ declarations, no CUDA header
#include "pilekit/network.hpp"

namespace pilekit {
namespace detail {

struct QNetworkCuda {
  /// The backend's arguments: args points into the two vectors and into the network.
  struct Prepared {
    std::vector<float> fuse_term, token_terms;
    cuda::QNetCudaArgs args;
  };
  /// The action-independent terms of observation `ob` (n tokens per action), on the host.
  static void prepare(const QNetwork& net, const QObservation& ob, std::int64_t n, Prepared& p);
  /// QNetwork::score on CUDA device `device` (arguments and device already checked by the
  /// caller); n tokens per action. Returns A x 2.
  static Tensor score(const QNetwork& net, const QObservation& ob, const ActionSet& actions,
                      std::int64_t n, Device device);
  /// For tests, on any machine: the same host preparation, then the CUDA kernel's per-lane code
  /// run on the host, one phase at a time over the 32 lanes in ascending or descending order
  /// (a lane reading what another lane writes in the same phase would make the two orders
  /// differ). Arguments must be valid (unchecked). kUnsupported in a build without CUDA.
  static Tensor emulate(const QNetwork& net, const QObservation& ob, const ActionSet& actions,
                        bool reverse_lanes);
};

}  // namespace detail
}  // namespace pilekit
