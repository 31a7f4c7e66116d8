#pragma once
// TsdfVolume's state, shared by api/src/tsdf.cpp (operations) and api/src/volume_io_tsdf.cpp
// (save/load).
#include "backends/cpu/tsdf_cpu.hpp"
#include "kernels/tsdf.hpp"
#include "pilekit/error.hpp"
#include "pilekit/tsdf.hpp"

namespace pilekit {

struct TsdfVolume::Impl {
  TsdfConfig config;  // dims rounded up to multiples of 8
  cpu::TsdfStore store;
};

namespace detail {
/// Validates a configuration (throws `code`, naming the field, prefixed by `prefix`) and returns
/// it with dims rounded up; checks the dense memory cap (kResourceLimit).
TsdfConfig check_tsdf_config(const TsdfConfig& c, ErrorCode code = ErrorCode::kInvalidArgument);
/// Grid parameters (float32) of a configuration.
kernels::TsdfGridParams tsdf_grid_params(const TsdfConfig& c);
/// Bytes a dense volume of this (rounded) configuration holds.
std::size_t tsdf_dense_bytes(const TsdfConfig& c);
}  // namespace detail

}  // namespace pilekit
