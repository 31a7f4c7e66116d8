#pragma once
// CPU backend of instance fusion: ray-cast mask rendering of an instance grid, and the
// surrounding-grid sampler. Arguments are validated by api/src before these run.

#include <cstdint>
#include <vector>

#include "backends/cpu/occupancy_cpu.hpp"

namespace pilekit {
namespace cpu {

/// Camera of one frame in float: T_W_C as row-major r_wc, t_wc, and pinhole intrinsics.
struct FrameCamera {
  float r_wc[9], t_wc[3];
  float fx, fy, cx, cy;
  int rows, cols;
};

/// Renders the mask of one instance grid (1 where the pixel's ray meets an occupied voxel before
/// depth_factor x its depth, or before invalid_range along z for invalid pixels) on every
/// stride-th row and column; out is rows x cols (other pixels are left 0).
void render_instance_mask(const OccupancyStore& s, const float* depth_m, const FrameCamera& cam,
                          int stride, float depth_factor, float invalid_range, std::uint8_t* out);

/// True when some allocated block of `s` overlaps the world box [lo, hi] (m) padded by a voxel.
bool store_overlaps_box(const OccupancyStore& s, const double lo[3], const double hi[3]);

/// One grid's lookup for the surrounding sampler.
struct SurroundingSource {
  const OccupancyStore* store;
  int role;  // 0 = self, 1 = other, 2 = background
};

/// Fills G^3 cells of the four channels (see pilekit::SurroundingGrids).
void sample_surrounding(const std::vector<SurroundingSource>& sources, const double origin[3],
                        double pitch, int G, float other_log_odds, bool ground, double ground_z,
                        float* self, float* other, float* free_ch, float* unknown);

}  // namespace cpu
}  // namespace pilekit
