#pragma once
/// @file occupancy.hpp
/// Log-odds occupancy maps (KERNEL_SPEC sections 0 and 1; OctoMap's sensor model by default).
///
/// Voxel grid: origin o (world, metres), pitch s; the voxel of a point p is
/// i = floor((p - o) / s) (evaluated in float32 as (p - o) * (1/s)), its centre o + (i + 0.5) s.
/// Each voxel holds a log-odds value L or "unknown" (never updated). Hit: L += log(p_hit /
/// (1 - p_hit)), miss: L += log(p_miss / (1 - p_miss)), then L is clamped to the log-odds of
/// [clamp_min, clamp_max]. A voxel is occupied when its probability is > occupied_threshold, free
/// when it is observed and not occupied, unknown otherwise (KERNEL_SPEC's "p > 0.5"; OctoMap's
/// isNodeOccupied tests >=, so a voxel exactly at the threshold, e.g. one hit with the threshold
/// set to prob_hit, is free here and occupied in an exported .bt).
///
/// Two update modes (OccupancyUpdateMode):
///  - kRayCarving (default), OctoMap's insertPointCloud semantics: for every point a 3-D DDA from
///    the sensor origin's voxel to the point's voxel; the voxels it passes (the origin voxel
///    included, the end voxel not) are misses and the end voxel is a hit. A point farther than
///    max_range (> 0) gives a ray shortened to max_range and no hit. Within one update every voxel
///    changes at most once: a voxel that is both hit and passed gets the hit only, and a voxel
///    passed by many rays gets one miss (as OctoMap's KeySets do).
///  - kProjective: no ray traversal; every voxel of the map's region (dense: the whole box;
///    block-sparse: the allocated blocks plus the blocks the rays reach) is projected into the
///    depth image (nearest pixel) and compared along the camera z axis: in front of the measured
///    depth by more than `projective_band` it is a miss, within the band a hit, behind it is not
///    touched. max_range is a ray length here too: where the measured point lies beyond it, the
///    voxels nearer than max_range along their ray are misses and the others are not touched.
///    Blocks of 8^3 voxels that lie behind the camera, project outside the image or lie beyond
///    every valid depth are skipped whole (both backends; the same voxels as testing each):
///    cost grows with the voxels in view, not with the rays; surfaces seen at grazing
///    angles and voxels between pixels can differ from ray carving, and it needs a depth image.
///
/// Storage (OccupancyStorage): kDense, a bounded box allocated at construction (voxels outside it
/// are ignored; the box is rounded up to whole 8^3 blocks), or kBlockSparse, hashed 8^3 blocks
/// allocated on demand (unbounded within |i| < 2^20). Both give identical values for voxels inside
/// a dense box. Memory is capped (memory_cap_bytes): a dense box beyond the cap is refused at
/// construction and a sparse update that would grow past it is refused, map unchanged, before
/// any voxel changes (ErrorCode::kResourceLimit). A sparse map's memory_bytes() stays within the
/// cap: 2,244 bytes per block at most (voxels, scratch bits, block table) plus the table's first
/// 12 KiB; a sparse cap must hold at least one block (14,532 bytes). The CPU's ray carving also
/// keeps a workspace between updates outside the cap, per worker thread: 65 bytes per cell of
/// its block window (dense: a cell per block; sparse: the box of the rays' blocks, at most
/// max(2^18, 64 x blocks) cells, so up to about 17 MB even for a small map), grown as needed and
/// not shrunk.
///
/// Determinism: the result of an update does not depend on the thread count or scheduling (each
/// voxel receives one order-independent update per call).
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "pilekit/camera.hpp"
#include "pilekit/device.hpp"
#include "pilekit/heightmap.hpp"
#include "pilekit/view.hpp"

namespace pilekit {

/// Inverse sensor model in probabilities (OctoMap's defaults). All in (0, 1).
struct OccupancySensorModel {
  double prob_hit = 0.7;            ///< P(occupied | hit): log-odds +0.8473
  double prob_miss = 0.4;           ///< P(occupied | miss): log-odds -0.4055
  double clamp_min = 0.12;          ///< lower clamp: log-odds -1.9924
  double clamp_max = 0.97;          ///< upper clamp: log-odds +3.4761
  double occupied_threshold = 0.5;  ///< occupied when p > this
};

/// How an occupancy map stores its voxels.
enum class OccupancyStorage {
  kDense,        ///< one bounded box, allocated at construction
  kBlockSparse,  ///< hashed 8 x 8 x 8 blocks, allocated on demand
};

/// Three-valued voxel state.
enum class VoxelState : std::uint8_t { kUnknown = 0, kFree = 1, kOccupied = 2 };

/// Geometry, storage and sensor model of an OccupancyMap.
struct OccupancyMapConfig {
  double voxel_size = 0.02;                          ///< s [m], in [1e-5, 100]
  /// o [m], world frame. Within 2^20 voxels of the world origin on every axis (the kernels take
  /// world coordinates in float32; dense boxes must lie there whole): farther is kInvalidArgument.
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  OccupancyStorage storage = OccupancyStorage::kBlockSparse;
  /// Dense only: voxels along x, y, z from the origin (each >= 1; rounded up to multiples of 8).
  Eigen::Vector3i dense_dims = Eigen::Vector3i(256, 256, 256);
  OccupancySensorModel model;
  /// Largest voxel storage (bytes) the map may hold: dense at construction, sparse on growth.
  std::uint64_t memory_cap_bytes = std::uint64_t{2} << 30;
};

/// The two update modes, see the file comment.
enum class OccupancyUpdateMode { kRayCarving, kProjective };

/// Options of one update.
struct OccupancyUpdateOptions {
  OccupancyUpdateMode mode = OccupancyUpdateMode::kRayCarving;
  /// Rays longer than this [m] are shortened to it and carry no hit; <= 0: no limit (OctoMap's
  /// negative max_range is no limit, but its 0 cuts every ray to nothing). Otherwise in
  /// [1e-6, 1e9].
  double max_range = -1.0;
  /// Ray-carving depth updates use every pixel_stride-th row and column (MoreFusion used 2);
  /// >= 1. The projective mode compares every voxel with the full image (the stride only thins
  /// the rays that choose which sparse blocks to allocate). At most 65536.
  int pixel_stride = 1;
  /// Ray carving: rays go to the centres of the distinct end voxels instead of to every point
  /// (OctoMap's insertPointCloud(..., discretize = true)): far fewer rays, slightly different free
  /// space. Off by default.
  bool discretize = false;
  /// Ray carving, approximate: each ray is traversed from its end point back towards the sensor
  /// and stops once it meets voxels that earlier rays of the same fixed group of consecutive
  /// points already passed (neighbouring rays converge on the sensor, so the rest of the path is
  /// nearly shared). Free space can then differ from OctoMap's on voxels that only the stopped
  /// part of a ray would have reached; results stay independent of the thread count. Not faster
  /// on the CPU: it runs a scalar walk, and the exact carving's SIMD walk measured 1.7-2.2x
  /// faster on the 7-Scenes benchmark frame (bench/RESULTS.md). Off by default.
  bool early_exit = false;
  /// Projective mode: half thickness of the hit band along z [m], at most 1e9; <= 0 means
  /// 0.5 * sqrt(3) * s.
  double projective_band = -1.0;
};

/// Counts after an update (what changed in this call).
struct OccupancyUpdateStats {
  std::int64_t rays = 0;  ///< rays cast: points used (discretize: distinct end voxels; 0 in the
                          ///< projective mode)
  std::int64_t hit_voxels = 0;   ///< distinct voxels updated as hits
  std::int64_t miss_voxels = 0;  ///< distinct voxels updated as misses
  std::int64_t new_blocks = 0;   ///< blocks allocated (block-sparse)
  /// Projective mode: blocks left out whole because none of their voxels can change (behind the
  /// camera, projecting outside the image, or beyond every valid depth); 0 in the ray modes.
  std::int64_t skipped_blocks = 0;
};

/// One observed voxel: its key i and its log-odds value.
struct OccupancyVoxel {
  Eigen::Vector3i key;
  float log_odds;
};

/// A log-odds occupancy map on one device (see supports()).
/// CUDA (Device::cuda(i)): dense storage only (block-sparse is refused with kUnsupported naming
/// config.storage); inputs are views on that device; ray carving (exact, not early_exit: that is
/// refused with kUnsupported) and the projective mode run on the GPU and give the CPU's values bit
/// for bit. Queries read a host mirror that the first query after an update downloads (4 bytes
/// per voxel, once); updates themselves transfer only a few counters. memory_bytes() counts the
/// voxel storage, which a CUDA map holds on the device and once more as the host mirror; device
/// workspace (about 30 bytes per ray, 12 more per strided pixel of depth input and 16 more per
/// point with discretize, plus 4 per claimed voxel; kept between updates) is extra.
/// Not synchronised: one writer at a time; const queries may run concurrently with each other.
/// A CPU update (either mode) that runs out of host memory throws kOutOfMemory with every block
/// and voxel as before (capacity reserved by then may stay, which memory_bytes() counts).
class OccupancyMap {
 public:
  /// Validates `config` (voxel size, model probabilities, origin within 2^20 voxels of the world
  /// origin, dense box within the memory cap) and
  /// allocates a dense box. Throws pilekit::Error (kInvalidArgument, kResourceLimit,
  /// kUnsupported for a device without this operation or block-sparse storage on CUDA,
  /// kDeviceUnavailable, kOutOfMemory for host or device memory).
  explicit OccupancyMap(const OccupancyMapConfig& config, Device device = Device::cpu());
  ~OccupancyMap();
  OccupancyMap(OccupancyMap&&) noexcept;
  OccupancyMap& operator=(OccupancyMap&&) noexcept;
  OccupancyMap(const OccupancyMap& other);
  OccupancyMap& operator=(const OccupancyMap& other);

  /// Inserts world-frame points (n x 3 float, metres) measured from `sensor_origin_W`. Non-finite
  /// points and points whose voxel lies outside the key range (|i| < 2^20) are skipped. A sensor
  /// origin outside the key range is kInvalidArgument (its rays cannot be traced). The
  /// projective mode needs a depth image and is refused here.
  OccupancyUpdateStats insert_points(PointsView<const float> points_W,
                                     const Eigen::Vector3d& sensor_origin_W,
                                     const OccupancyUpdateOptions& options = {});
  /// Inserts one depth image seen by a pinhole camera at T_W_C (camera to world); the sensor
  /// origin is T_W_C's translation (outside the key range: kInvalidArgument, as for
  /// insert_points). Invalid depth is skipped (uint16 0 / 65535, float <= 0 or non-finite);
  /// depth_scale must be in [1e-9, 1e3].
  OccupancyUpdateStats insert_depth(const DepthImage& depth, const CameraIntrinsics& intrinsics,
                                    const Transform& T_W_C,
                                    const OccupancyUpdateOptions& options = {});

  /// Voxel key of a world point, floor((p - o) / s) in float32 as in the kernels. Throws
  /// kInvalidArgument for a non-finite point or one outside the key range (|i| < 2^20).
  Eigen::Vector3i key_of(const Eigen::Vector3d& p_W) const;
  /// Centre of voxel `key` [m, world].
  Eigen::Vector3d center_of(const Eigen::Vector3i& key) const;
  /// Log-odds of a voxel; NaN when unknown (never updated or outside a dense box).
  float log_odds_at(const Eigen::Vector3i& key) const;
  /// Occupancy probability of a voxel; NaN when unknown.
  float probability_at(const Eigen::Vector3i& key) const;
  /// State of a voxel.
  VoxelState state_at(const Eigen::Vector3i& key) const;
  /// State of the voxel holding world point p.
  VoxelState state(const Eigen::Vector3d& p_W) const { return state_at(key_of(p_W)); }
  /// Every observed voxel, sorted by key (x, then y, then z). kOutOfMemory when the list (16
  /// bytes per voxel) does not fit.
  std::vector<OccupancyVoxel> observed_voxels() const;
  /// Number of voxels in each state among the stored ones (unknown counts stored-but-unknown).
  std::int64_t count(VoxelState s) const;
  /// Bytes of voxel storage held now (float log-odds + 2 scratch bits per voxel, 4.25 bytes per
  /// voxel, and the block table).
  std::uint64_t memory_bytes() const;
  /// Allocated 8^3 blocks (dense: all blocks of the box).
  std::int64_t block_count() const;
  /// Forgets every observation (dense keeps its allocation).
  void clear();

  const OccupancyMapConfig& config() const;
  Device device() const;
  /// Log-odds constants in use (hit, miss, clamp min, clamp max, occupied threshold).
  float log_odds_hit() const;
  float log_odds_miss() const;
  float log_odds_min() const;
  float log_odds_max() const;
  float log_odds_occupied() const;

  /// Writes the map as an OctoMap binary tree (.bt, occupied/free bits, readable by octovis and
  /// octomap::OcTree::readBinary) at the map's resolution. The map's origin must be a multiple of
  /// the voxel size on every axis so that voxels coincide with OctoMap's cells
  /// (kInvalidArgument otherwise), and every observed voxel within OctoMap's key range (16-bit
  /// keys: 2^15 voxels either side of the world origin; kInvalidArgument otherwise). Builds
  /// without liboctomap throw kUnsupported; out of host memory, kOutOfMemory (no file written).
  void save_octomap_bt(const std::string& path) const;
  /// True when this build can write .bt files (liboctomap was found at configure time).
  static bool octomap_export_available() noexcept;

  /// Writes the whole map to `path`, to be read back by load(): the configuration (storage,
  /// voxel size, origin, dense_dims, sensor model; not memory_cap_bytes) and the log-odds of every
  /// allocated block (dense: of every block that holds an observed voxel; a sparse map keeps its
  /// unobserved blocks, which the projective mode updates), behind a versioned header and
  /// followed by a CRC-32 of
  /// every byte before it. Written like TsdfVolume::save (a temporary file of this call's own in
  /// the same directory, flushed, renamed over `path`), so a crash leaves the old file or the new
  /// one. Unlike a .bt export it keeps the log-odds values and needs no liboctomap. A CUDA map
  /// writes its host mirror (downloaded first when stale). Throws kInvalidArgument for an empty
  /// path, kIoError; kOutOfMemory when the file's image (about 2 KB per stored block) does not
  /// fit (nothing is written).
  void save(const std::string& path) const;
  /// Reads a file written by save() into a new map on `device` whose cap is `memory_cap_bytes`:
  /// every voxel's log-odds bit for bit (unknown stays unknown), so queries and later updates
  /// give what they give on the saved map. Throws kIoError (unreadable, not a regular file),
  /// kParseError (not a pilekit occupancy file, unsupported version, truncated, checksum
  /// mismatch, an inconsistent header, blocks out of order or outside the map, log-odds outside
  /// the sensor model's clamps), kResourceLimit when the map needs more than memory_cap_bytes (a
  /// file larger than any such map is refused before it is read), kInvalidArgument when a
  /// block-sparse map's memory_cap_bytes holds no block (14,532 bytes; load() of a path usually
  /// meets the file-size bound first, kResourceLimit), kOutOfMemory, and the
  /// constructor's device errors (kDeviceUnavailable; kUnsupported for a block-sparse map on
  /// CUDA).
  static OccupancyMap load(const std::string& path, Device device = Device::cpu(),
                           std::uint64_t memory_cap_bytes = std::uint64_t{2} << 30);
  /// Same from bytes in memory (what load() reads).
  static OccupancyMap load_from_memory(const void* data, std::size_t size,
                                       Device device = Device::cpu(),
                                       std::uint64_t memory_cap_bytes = std::uint64_t{2} << 30);

  /// Implementation detail (backends reach the storage through it).
  struct Impl;
  Impl& impl() { return *impl_; }
  const Impl& impl() const { return *impl_; }

 private:
  std::unique_ptr<Impl> impl_;
};

/// log(p / (1 - p)) as float.
float occupancy_log_odds(double p);

}  // namespace pilekit
