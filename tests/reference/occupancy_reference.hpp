#pragma once
// Scalar references for the occupancy kernels: one ray at a time into std::set / std::map, no
// blocks, no threads, no marks. They restate the formulas of pilekit/occupancy.hpp (float32,
// each operation rounded) independently of kernels/occupancy.hpp.

#include <array>
#include <cstdint>
#include <map>
#include <vector>

#include "pilekit/occupancy.hpp"

namespace pilekit {
namespace reference {

using Key = std::array<int, 3>;

/// A map from voxel keys to log-odds (absent = unknown).
struct RefOccupancy {
  float origin[3] = {0, 0, 0};
  float voxel = 0.02f;
  float hit = 0, miss = 0, lmin = 0, lmax = 0, occ = 0;
  std::map<Key, float> L;
  /// Dense boxes: only keys in [0, dims) are stored (dims = -1: unbounded).
  std::array<int, 3> dims{-1, -1, -1};
  explicit RefOccupancy(const OccupancyMapConfig& c);
  bool inside(const Key& k) const;
};

/// The voxels passed by the segment q0 -> q1 (voxel units), OctoMap's traversal rules.
std::vector<Key> ray_voxels(const float q0[3], const float q1[3]);

/// Ray carving of n packed xyz points from `origin` (OctoMap insertPointCloud semantics).
void insert_points(RefOccupancy& m, const std::vector<float>& pts, const float origin[3],
                   float max_range, bool discretize);

/// Ray carving where the end voxel of point i is a miss when end_free[i] (an instance end point in
/// the background grid); a hit from another point wins, as for passed voxels.
void insert_points_labelled(RefOccupancy& m, const std::vector<float>& pts,
                            const std::vector<std::uint8_t>& end_free, const float origin[3]);
/// Hits at the voxels of the points, each distinct voxel once (instance grids).
void insert_hits(RefOccupancy& m, const std::vector<float>& pts);
/// The map's voxels as OccupancyVoxel, sorted by key.
std::vector<OccupancyVoxel> voxels_of(const RefOccupancy& m);
/// Tracking's render of one grid: pixel (every stride-th) is 1 when the DDA from the camera voxel
/// to the voxel at factor x depth (or invalid_range along z) passes or ends in an occupied voxel.
std::vector<std::uint8_t> render_mask(const RefOccupancy& m, const std::vector<float>& depth,
                                      int rows, int cols, const CameraIntrinsics& K,
                                      const Transform& T_W_C, int stride, float factor,
                                      float invalid_range);

/// Projective update of the voxels with keys in [lo, hi] (inclusive) against a float depth image
/// (metres, <= 0 invalid), T_W_C given as row-major r[9], t[3].
void projective_update(RefOccupancy& m, const std::vector<float>& depth, int rows, int cols,
                       const CameraIntrinsics& K, const Transform& T_W_C, float band,
                       float max_range, const Key& lo, const Key& hi);

}  // namespace reference
}  // namespace pilekit
