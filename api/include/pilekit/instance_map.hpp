#pragma once
/// @file instance_map.hpp
/// Object-level (instance) occupancy fusion and surrounding grids (MoreFusion §3.3.1, eq. 3.1 and
/// 3.2, fig. 3.3; KERNEL_SPEC section 1).
///
/// An InstanceMap holds one background OccupancyMap and one block-sparse OccupancyMap per object
/// instance. Per frame (depth, instance-label image, class id per label, intrinsics, T_W_C):
///  1. Tracking: each mapped instance's grid is ray cast into the camera (a pixel is in the
///     rendered mask when its ray meets an occupied voxel of that instance before 1.1 x the
///     pixel's measured depth, or before camera z = 1 m where the depth is invalid: depths and
///     ray ends are camera z, not distance along the ray). Each detected mask
///     (label l) is compared with every rendered mask of the same class: IoU = |M_l and R_i| /
///     |M_l or R_i|, coverage = |M_l and R_i| / |R_i|, counted over the pixels used (every
///     pixel_stride-th row and column) that are not labelled uncertain (those are in neither mask:
///     an eroded border would otherwise cut the IoU of small objects). The instance with the best
///     IoU is taken unless IoU < 0.4 and coverage < 0.9 (both thresholds configurable), in which
///     case a new instance is created. Several masks may match one instance (they are then fused
///     into it).
///  2. Fusion: pixels labelled `uncertain_label` are skipped entirely. For every other valid
///     pixel a ray is carved in the background grid (OctoMap semantics, see occupancy.hpp); its
///     end voxel is a hit in the background when the label is 0, and a miss (free) in the
///     background plus a hit in the instance's grid when the label is an instance. Instance grids
///     receive hits only: free-space rays update the background grid alone. Within one frame a
///     background voxel that is both a label-0 end point and passed/instance end point is a hit.
///
/// Validation (before anything changes): label image size, labels outside [0, class_ids.size()]
/// other than the uncertain label, finite rigid T_W_C, intrinsics, depth views; growth past a
/// memory cap, more than 65535 labels in a frame, or more than 2^26 (label, instance) pairs to
/// track are refused with the whole map unchanged (kResourceLimit). A frame is all or nothing:
/// the instance grids are updated first and the background last; when a grid's update fails
/// (the background's memory cap, or kOutOfMemory when host memory runs out), the instance grids
/// updated before it are put back (after the cap's refusal with their memory_bytes() too; out
/// of memory, capacity they gained may stay). Each frame copies the voxels of the mapped instances
/// it updates for that (instance grids are object-sized: on the 10-instance benchmark this was not
/// measurable).
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "pilekit/occupancy.hpp"

namespace pilekit {

/// Configuration of an InstanceMap.
struct InstanceMapConfig {
  /// The background grid (MoreFusion: 1 cm). Default: block-sparse, 1 cm, origin 0.
  OccupancyMapConfig background = [] {
    OccupancyMapConfig c;
    c.voxel_size = 0.01;
    return c;
  }();
  /// Pitch of each instance's grid [m], in [1e-5, 100]; <= 0: the background's voxel size.
  /// Instance grids share the background's origin and sensor model and are always block-sparse;
  /// the origin must lie within 2^20 instance voxels of the world origin too (checked when the
  /// map is made).
  double instance_voxel_size = -1.0;
  /// Memory cap of each instance grid [bytes]; at least one block's (about 14.5 KB).
  std::uint64_t instance_memory_cap_bytes = std::uint64_t{256} << 20;
  /// Label value of "uncertain" pixels (eroded mask borders), skipped entirely. Must not be in
  /// [0, number of labels].
  std::int32_t uncertain_label = -1;
  double iou_threshold = 0.4;       ///< new instance when IoU < this ...
  double coverage_threshold = 0.9;  ///< ... and coverage < this
  /// Only instances of the mask's class are candidates for matching (ours: MoreFusion's tracking,
  /// eq. 3.2, matches on IoU alone; set false for that, e.g. with a detector that confuses
  /// classes, where a misclassified mask would otherwise start a duplicate instance).
  bool match_class = true;
  /// Use every pixel_stride-th row and column (MoreFusion: 2), in [1, 65536]. Tracking uses the
  /// same pixels.
  int pixel_stride = 1;
  /// Ray-carving max range [m] for the background (<= 0: none; else in [1e-6, 1e9]).
  double max_range = -1.0;
  /// Tracking: rendered rays end at camera z = render_depth_factor x measured depth, or at
  /// camera z = render_invalid_range [m] for invalid depth pixels (> 0; at most 1e6 and 1e9).
  double render_depth_factor = 1.1;
  double render_invalid_range = 1.0;
};

/// One frame for InstanceMap::integrate.
struct InstanceFrame {
  DepthImage depth;
  /// Per-pixel label, same size as depth: 0 = no instance, 1..n = detected mask l,
  /// config.uncertain_label = skipped.
  ImageView<const std::int32_t> labels;
  /// class_ids[l - 1] is the class of mask l; its size n is the number of labels.
  std::vector<int> class_ids;
  CameraIntrinsics intrinsics;
  Transform T_W_C = Transform::Identity();
};

/// What integrate() decided for each mask.
struct InstanceFusionResult {
  /// instance_of_label[l - 1]: the instance id mask l was fused into, or -1 when mask l has no
  /// valid pixel in this frame or all of its points lie beyond max_range or outside the instance
  /// grids' key range (2^20 voxels from the origin along any axis).
  std::vector<int> instance_of_label;
  std::vector<double> iou;            ///< best IoU against a rendered instance (0 when none)
  std::vector<double> coverage;       ///< coverage of that instance's rendered mask
  std::vector<std::uint8_t> created;  ///< 1 when a new instance was created for the mask
  OccupancyUpdateStats background;    ///< the background update's counts
};

/// Per-object occupancy fusion with mask tracking (CPU backend).
class InstanceMap {
 public:
  explicit InstanceMap(const InstanceMapConfig& config, Device device = Device::cpu());
  ~InstanceMap();
  InstanceMap(InstanceMap&&) noexcept;
  InstanceMap& operator=(InstanceMap&&) noexcept;

  /// Tracks the frame's masks against the map, then fuses the frame (see the file comment).
  /// A camera outside the background's key range (2^20 voxels from its origin) is
  /// kInvalidArgument, the map unchanged, as for OccupancyMap::insert_depth.
  InstanceFusionResult integrate(const InstanceFrame& frame);

  /// Renders instance `id`'s mask by ray casting its grid into the camera (tracking's rule): a
  /// rows x cols image, 1 where rendered, 0 elsewhere (and on pixels skipped by pixel_stride).
  std::vector<std::uint8_t> render_mask(int id, const DepthImage& depth,
                                        const CameraIntrinsics& intrinsics,
                                        const Transform& T_W_C) const;

  /// Number of instances created so far (ids are 0 .. count - 1).
  int instance_count() const;
  /// Class id of instance `id`.
  int class_of(int id) const;
  /// The grid of instance `id`.
  const OccupancyMap& instance(int id) const;
  /// The background grid.
  const OccupancyMap& background() const;
  const InstanceMapConfig& config() const;

  /// Writes the whole map to `path`, to be read back by load(): the configuration (memory caps
  /// aside), the background grid, and every instance's class id and grid in id order, each grid
  /// as OccupancyMap::save writes it (its own header and CRC-32), behind a versioned header and
  /// followed by a CRC-32 of every byte before it. Written crash-safely as OccupancyMap::save.
  /// Throws kInvalidArgument for an empty path, kIoError; kOutOfMemory when the file's image does
  /// not fit (nothing is written).
  void save(const std::string& path) const;
  /// Reads a file written by save() into a new map on `device`: the same instances (ids and
  /// classes) and every grid's voxels bit for bit, so tracking and fusion of later frames give
  /// what they give on the saved map. The memory caps are the loader's, as for
  /// OccupancyMap::load: config().background.memory_cap_bytes = background_memory_cap_bytes and
  /// config().instance_memory_cap_bytes = instance_memory_cap_bytes, and each grid must fit its
  /// cap as loaded (kResourceLimit; a cap below one block of a sparse grid is
  /// kInvalidArgument). load() reads the file grid by grid and refuses a grid whose length is
  /// beyond the rest of the file or any grid within its cap before reading it (so a file costs
  /// about the memory of the map it holds plus one grid's bytes; its checksum is checked at the
  /// end); load_from_memory checks the checksum first. After the magic, version and header size
  /// (and in memory the checksum), the caps and the device are checked before the other header
  /// fields. Throws kIoError (unreadable, not a regular file), kParseError (not a
  /// pilekit instance map file, unsupported version, truncated, checksum mismatch, an inconsistent
  /// header, a grid file that OccupancyMap::load refuses or whose geometry is not the
  /// configuration's), kResourceLimit, kOutOfMemory, and the constructor's device errors.
  static InstanceMap load(const std::string& path, Device device = Device::cpu(),
                          std::uint64_t background_memory_cap_bytes = std::uint64_t{2} << 30,
                          std::uint64_t instance_memory_cap_bytes = std::uint64_t{256} << 20);
  /// Same from bytes in memory (what load() reads).
  static InstanceMap load_from_memory(const void* data, std::size_t size,
                                      Device device = Device::cpu(),
                                      std::uint64_t background_memory_cap_bytes = std::uint64_t{2}
                                                                                  << 30,
                                      std::uint64_t instance_memory_cap_bytes = std::uint64_t{256}
                                                                                << 20);

  struct Impl;
  const Impl& impl() const { return *impl_; }
  class Source;  ///< implementation detail: load()'s reader (bytes in memory, or a file)

 private:
  struct FromParts {};  // (a tag: a one-argument constructor would make InstanceMap({}) ambiguous)
  InstanceMap(std::unique_ptr<Impl> impl, FromParts);
  static InstanceMap load_parts(Source& src, Device device, std::uint64_t background_cap,
                                std::uint64_t instance_cap);
  InstanceFusionResult integrate_frame(const InstanceFrame& frame);
  std::unique_ptr<Impl> impl_;
};

/// Options of surrounding_grids.
struct SurroundingGridOptions {
  int grid_size = 32;  ///< G: cells per axis (G^3 cells), 1 .. 256
  /// Cells whose centre has z < ground_z are marked no-entry (free channel 1, the others 0) when
  /// ground_no_entry is set (the table surface under a pile).
  bool ground_no_entry = false;
  double ground_z = 0.0;
  /// "other" where another instance's or the background's p >= this
  double other_threshold = 0.97;
};

/// Channels around one target instance: G^3 floats each, index (ix * G + iy) * G + iz (z
/// fastest); cell (ix, iy, iz) has centre origin + ((ix, iy, iz) + 0.5) * pitch (world frame).
/// Values are looked up in the voxel (of each grid) that holds the cell centre.
struct SurroundingGrids {
  int grid_size = 0;
  double pitch = 0;            ///< object diagonal / G [m]
  Eigen::Vector3d origin;      ///< corner of cell (0, 0, 0): center - G / 2 * pitch
  std::vector<float> self;     ///< 1 where the target's grid is occupied (p > threshold), else 0
  /// 1 where another instance or the background has p >= other_threshold (thesis §3.3.3:
  /// "occupied space including background objects"), else 0
  std::vector<float> other;
  std::vector<float> free;     ///< 1 - p where the background is free (p <= 0.5), else 0
  std::vector<float> unknown;  ///< 1 where neither the background nor any instance observed
  // A cell is in one state (thesis §3.3.2): at most one channel is non-zero; self wins over
  // other, other over free (with ground_no_entry, ground cells are free = 1 only).
};

/// Surrounding grids of instance `target` (MoreFusion fig. 3.3): G^3 cells centred at `center_W`
/// with pitch = object_diagonal / G. Throws kInvalidArgument for a bad id, diagonal <= 0,
/// non-finite centre or G out of range, kOutOfMemory when the four G^3 channels do not fit.
/// Cells whose centre lies outside a grid's key range
/// (|i| >= 2^20 voxels: a far centre or a huge diagonal) hold nothing of that grid.
SurroundingGrids surrounding_grids(const InstanceMap& map, int target,
                                   const Eigen::Vector3d& center_W, double object_diagonal,
                                   const SurroundingGridOptions& options = {});

}  // namespace pilekit
