#pragma once
/// @file heightmap.hpp
/// Heightmaps from depth images or world-frame points (SafePicking §4.4.2, ReorientBot §5.3.1,
/// KERNEL_SPEC section 4), Laplace hole filling, and the heightmap safety metric (§4.5.3).
///
/// Cell of a world point (x, y, z): col = floor((x - x_min) / cell), row = floor((y - y_min) /
/// cell) with x_min = center_x - cols*cell/2, y_min = center_y - rows*cell/2 (no y flip: row 0 is
/// the smallest y). A point is kept when z_min <= z < z_max. The cell value is the maximum over its
/// points of z - z_min (ValueMode::kRelativeToZMin, SafePicking) or z (kAbsoluteZ, ReorientBot).
/// Empty cells are 0. The target-mask channel of a cell is the mask of its highest point (on equal
/// heights a masked point wins), as the original "sort by z, scatter" code gives. Several views
/// fuse by the same maximum, so the result does not depend on the order of views or threads: the
/// CPU backend is bit-identical for any thread count and to the CUDA backend.
///
/// Arithmetic (float32, each operation rounded, no FMA), shared by every backend:
///   ray = ((u - cx) / fx, (v - cy) / fy, 1);  p_W = (R ray) z + t  with R ray evaluated as
///   (ray_x R[:,0] + (ray_y R[:,1] + R[:,2])); col = floor((x - x_min) * (1/cell)).

#include <cstdint>
#include <vector>

#include "pilekit/camera.hpp"
#include "pilekit/device.hpp"
#include "pilekit/view.hpp"

namespace pilekit {

/// What a heightmap cell holds.
enum class ValueMode {
  kRelativeToZMin,  ///< max z - z_min (SafePicking: z range [-0.05, 0.5) gives z + 0.05)
  kAbsoluteZ,       ///< max z (ReorientBot: z range [0, 0.5))
};

/// Extent, resolution and value convention of a heightmap. Lengths in metres, world frame.
struct HeightmapSpec {
  double center_x = 0.0;     ///< world x of the heightmap centre [m]
  double center_y = 0.0;     ///< world y of the heightmap centre [m]
  double cell_size = 0.004;  ///< cell edge [m], in [1e-9, 1e9]
  int rows = 128;            ///< cells along y, >= 1 (rows, cols <= 16384 and rows * cols <= 2^22)
  int cols = 128;            ///< cells along x, >= 1
  double z_min = -0.05;      ///< lowest kept z [m] (inclusive)
  /// highest kept z [m] (exclusive), > z_min. Also checked (kInvalidArgument): |z_min|, |z_max|
  /// <= 1e30, z_max > z_min once rounded to float, |centre| + half the extent < 1e30 m along x
  /// and y, and value_mode one of the ValueMode values.
  double z_max = 0.5;
  ValueMode value_mode = ValueMode::kRelativeToZMin;
  /// Fill empty cells enclosed by observed cells by solving Laplace's equation (off by default,
  /// as the original systems did not inpaint). Filled cells get no target-mask bit.
  bool fill_holes = false;

  /// SafePicking's heightmap centred at the grasp point (x, y): 128 x 128 x 4 mm, z in [-0.05,
  /// 0.5).
  static HeightmapSpec safepicking(double grasp_x, double grasp_y);
  /// ReorientBot's heightmap centred at the pile centre (x, y): 128 x 128 x 4 mm, absolute z in
  /// [0, 0.5).
  static HeightmapSpec reorientbot(double pile_x, double pile_y);
};

/// A depth image: uint16 (value * depth_scale metres; 0 and 65535 invalid) or float32 metres
/// (0, negative, NaN and infinite invalid). Exactly one of the two views is set.
struct DepthImage {
  ImageView<const std::uint16_t> u16;
  ImageView<const float> f32;
  double depth_scale = 0.001;  ///< metres per uint16 unit (millimetres by default)

  DepthImage() = default;
  /// uint16 depth, `scale` metres per unit.
  DepthImage(ImageView<const std::uint16_t> depth, double scale = 0.001)
      : u16(depth), depth_scale(scale) {}
  /// float32 depth in metres.
  DepthImage(ImageView<const float> depth) : f32(depth) {}
  std::int64_t rows() const { return u16.empty() ? f32.shape[0] : u16.shape[0]; }
  std::int64_t cols() const { return u16.empty() ? f32.shape[1] : u16.shape[1]; }
  Device device() const { return u16.empty() ? f32.device : u16.device; }
};

/// One camera view: depth, optional target mask (non-zero = target pixel, same size as depth),
/// intrinsics and the camera pose T_W_C.
struct DepthFrame {
  DepthImage depth;
  ImageView<const std::uint8_t> mask;  ///< optional; leave empty for no mask channel
  CameraIntrinsics intrinsics;
  Transform T_W_C = Transform::Identity();
};

/// Output views (all rows x cols of the spec, on one device). `height` is required; `mask`
/// (target-mask channel, 0/1) and `observed` (1 where at least one point landed, before hole
/// filling) are optional.
struct HeightmapOutput {
  ImageView<float> height;
  ImageView<std::uint8_t> mask;
  ImageView<std::uint8_t> observed;
};

/// Builds a heightmap from one or more depth views, fused by maximum. All views and outputs must
/// be on one available device that supports Op::kHeightmapFromDepth. Throws pilekit::Error (and
/// writes nothing) on bad input.
void heightmap_from_depth(const std::vector<DepthFrame>& frames, const HeightmapSpec& spec,
                          const HeightmapOutput& out);

/// Builds a heightmap from world-frame points (n x 3 float), with an optional per-point target
/// mask (n, non-zero = target). Same conventions and guarantees as heightmap_from_depth. An empty
/// cloud (n = 0) is refused (kInvalidArgument, as every empty view): a caller whose filtered
/// cloud can come out empty handles that case itself (a heightmap with no cell observed).
void heightmap_from_points(PointsView<const float> points_W,
                           ArrayView<const std::uint8_t> point_mask, const HeightmapSpec& spec,
                           const HeightmapOutput& out);

/// A host-owned heightmap (row-major, rows x cols).
struct Heightmap {
  HeightmapSpec spec;
  std::vector<float> height;
  std::vector<std::uint8_t> mask;
  std::vector<std::uint8_t> observed;
  float at(int row, int col) const {
    return height[static_cast<std::size_t>(row) * spec.cols + col];
  }
  HeightmapOutput view();
};

/// Convenience: heightmap_from_depth on the CPU into a new host Heightmap.
Heightmap make_heightmap(const std::vector<DepthFrame>& frames, const HeightmapSpec& spec);
/// Convenience: heightmap_from_points on the CPU into a new host Heightmap.
Heightmap make_heightmap(PointsView<const float> points_W, ArrayView<const std::uint8_t> point_mask,
                         const HeightmapSpec& spec);

/// Fills, in place, the empty cells (observed == 0) of `height` that belong to a 4-connected
/// empty region not touching the border, by solving the discrete Laplace equation with the
/// observed cells as boundary values (sparse Cholesky, SuiteSparse CHOLMOD). Returns the number of
/// cells filled. Host (CPU) views only. An observed cell at a hole's rim that is not finite is
/// kInvalidArgument, a system too large for CHOLMOD's int indices kResourceLimit; `height` is
/// unchanged on any error.
std::int64_t fill_heightmap_holes(ImageView<float> height, ImageView<const std::uint8_t> observed);

/// Real-world safety metric (SafePicking §4.5.3) between heightmaps before and after a task.
struct HeightmapDifference {
  double changed_fraction_percent = 0;  ///< changed cells / compared cells * 100
  double volume_litres = 0;             ///< sum over changed cells of |dh| * cell^2, in litres
  std::int64_t changed_cells = 0;       ///< cells with |dh| > threshold, not excluded
  std::int64_t compared_cells = 0;      ///< cells not excluded
};

/// Compares `before` and `after` (same shape, same device), excluding cells where `exclude_before`
/// or `exclude_after` (optional target masks) is non-zero, and cells where either height is NaN.
/// A cell changed when |after - before| > threshold. Infinite heights are compared like any
/// other: the same infinity on both sides is unchanged (|dh| is NaN, not > threshold), an
/// infinity on one side is changed and makes volume_litres infinite. `changed_mask` (optional)
/// receives 1 for changed cells, 0 elsewhere.
HeightmapDifference heightmap_difference(ImageView<const float> before,
                                         ImageView<const float> after,
                                         ImageView<const std::uint8_t> exclude_before,
                                         ImageView<const std::uint8_t> exclude_after,
                                         double cell_size, double threshold = 0.01,
                                         ImageView<std::uint8_t> changed_mask = {});

}  // namespace pilekit
