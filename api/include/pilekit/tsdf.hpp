#pragma once
/// @file tsdf.hpp
/// Truncated signed distance volume (KERNEL_SPEC section 2): projective TSDF fusion of depth
/// frames with optional colour and per-voxel instance labels, de-integration, box clearing,
/// marching-cubes meshing, ray-cast rendering, and crash-safe save/load.
///
/// Grid: origin o, voxel size s; voxel index i = floor((p - o) / s), voxel centre o + (i + 0.5) s
/// (KERNEL_SPEC section 0). Voxels are grouped into blocks of 8 x 8 x 8. Two storages, the same
/// voxels and meshes bit for bit on the same inputs (ray casts can differ in the last bits: the
/// rays are clipped to different boxes, so their samples lie at different points):
///   - TsdfStorage::kDense: a bounded box [o, o + dims s) with dims rounded up to multiples of 8,
///     allocated once;
///   - TsdfStorage::kBlockSparse: blocks allocated on first touch (hashed), within 2^20 blocks of
///     the origin along each axis (+-42 km at 5 mm; band samples beyond are dropped).
/// The kernels work in float32 in the volume's own frame (p - o, formed in double on the host),
/// so precision depends on the distance from o, not from the world's 0: put o near the scene
/// (a volume 10 km from the world origin fuses as one at 0). Mesh vertices come back in world
/// coordinates, rounded once to float.
///
/// Integration of a frame (depth, optional colour and labels, intrinsics, T_W_C):
///   1. every valid pixel marks the blocks its truncation band passes through (the ray sampled
///      every half block between depths d - trunc and d + trunc); with TsdfConfig::block_stride
///      s > 1 only the pixels whose column and row are multiples of s;
///   2. every voxel of a marked block is projected into the image (nearest pixel); with the
///      measured depth d and the voxel's camera-frame point (x, y, z):
///      sdf = d - z (SdfMode::kAlongZ) or (d - z) |(x, y, z)| / z (kAlongRay, the distance along
///      the viewing ray); voxels with sdf < -truncation (hidden behind the surface) are skipped;
///      tsdf = min(1, sdf / truncation) in [-1, 1];
///   3. running average tsdf <- (tsdf w + tsdf_new) / (w + 1), w <- min(w + 1, max_weight);
///      colour is averaged with the same weights (so in a colour volume every frame should carry
///      colour: a frame without it adds weight but no colour, which darkens the average);
///      labels vote (same label: confidence + 1 up to
///      the cap, another label: confidence - 1, replaced when it would reach 0).
/// Invalid depth (0, 65535 for uint16; <= 0 / NaN / inf for float) and depths outside
/// [min_depth, max_depth] are ignored. Arithmetic is float32 without FMA on every backend.
///
/// De-integration applies the inverse update (tsdf <- (tsdf w - tsdf_new) / (w - 1), w <- w - 1)
/// to the same voxels. It is the exact inverse in real arithmetic while no voxel's weight hit the
/// cap; in float32 it restores the tsdf and colour to within rounding (a few ulps per frame),
/// the weight exactly, and a voxel whose weight returns to 0 is exactly (0, 0) again. Label
/// confidences are restored exactly unless a label was replaced in between; a voxel whose weight
/// returns to 0 has no label again (0, 0). Once a voxel's
/// weight was capped, de-integration is only approximate (the cap loses information).
#include <array>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "pilekit/camera.hpp"
#include "pilekit/device.hpp"
#include "pilekit/heightmap.hpp"  // DepthImage
#include "pilekit/view.hpp"

namespace pilekit {

/// How voxels are stored.
enum class TsdfStorage {
  kDense,        ///< bounded box, allocated at construction
  kBlockSparse,  ///< hashed 8^3 blocks, allocated on first touch (|block index| < 2^20)
};

/// Which distance the projective SDF measures.
enum class SdfMode {
  kAlongRay,  ///< along the viewing ray through the voxel (as Open3D's legacy TSDF volumes)
  kAlongZ,    ///< along the camera z axis (KinectFusion, Open3D's t::geometry::VoxelBlockGrid)
};

/// Configuration of a TsdfVolume. Lengths in metres, world frame.
struct TsdfConfig {
  TsdfStorage storage = TsdfStorage::kBlockSparse;
  double voxel_size = 0.005;  ///< voxel edge s [m], in [1e-5, 100]
  double truncation =
      0.04;  ///< truncation [m], > 0, <= 1e4 and <= 1024 voxel_size (ReorientBot: 0.04 at 5 mm)
  double max_weight = 255.0;  ///< weight cap, in [1, 65535]
  SdfMode sdf_mode = SdfMode::kAlongRay;
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();  ///< grid origin o (dense: min corner)
  std::array<int, 3> dims = {256, 256, 256};  ///< dense only: voxels per axis (rounded up to 8)
  bool with_color = false;                    ///< keep an RGB average per voxel (12 bytes)
  bool with_labels = false;                   ///< keep an instance label + confidence (4 bytes)
  int num_labels = 0;       ///< with_labels: labels in frames must be < num_labels (<= 65536)
  double min_depth = 0.0;   ///< measured depths below are ignored [m]
  double max_depth = 10.0;  ///< measured depths above are ignored [m]
  /// Block finding reads every block_stride-th pixel of every block_stride-th row, in [1, 16]
  /// (1: every pixel, the default; Open3D's VoxelBlockGrid reads every 4th). A larger stride
  /// finds a frame's blocks faster but leaves out blocks that only skipped pixels' truncation
  /// bands pass through (small or thin structures, depth edges, near the camera), so their
  /// voxels miss that frame. The voxel update reads every pixel either way.
  int block_stride = 1;
  /// Largest voxel memory the volume may hold [bytes]; a dense volume above it is refused at
  /// construction, a sparse volume refuses (with no change) an integrate that would grow past it.
  std::size_t memory_cap_bytes = std::size_t{4} << 30;
  Device device = Device::cpu();
};

/// One frame to integrate. Optional images (colour rows x cols x 3 uint8 RGB, labels rows x cols
/// uint16) must match the depth image's size; leave them empty when not used.
struct TsdfFrame {
  DepthImage depth;
  TensorView<const std::uint8_t, 3> color;
  ImageView<const std::uint16_t> labels;
  CameraIntrinsics intrinsics;
  Transform T_W_C = Transform::Identity();
};

/// Value of one voxel (host copy).
struct TsdfVoxelValue {
  float tsdf = 0, weight = 0;
  float r = 0, g = 0, b = 0;
  std::uint16_t label = 0, confidence = 0;
};

/// Triangle mesh in the world frame. Triangles wind counter-clockwise seen from the free side
/// (tsdf > 0); normals point to the free side.
struct TsdfMesh {
  std::vector<float> vertices;          ///< 3 per vertex [m]
  std::vector<float> normals;           ///< 3 per vertex, unit
  std::vector<std::uint8_t> colors;     ///< 3 per vertex (with_color), else empty
  std::vector<std::uint16_t> labels;    ///< 1 per vertex (with_labels), else empty
  std::vector<std::int32_t> triangles;  ///< 3 vertex indices per triangle
  std::size_t vertex_count() const { return vertices.size() / 3; }
  std::size_t triangle_count() const { return triangles.size() / 3; }
};

/// Ray-cast images of a volume (host, row-major rows x cols).
struct TsdfRendering {
  int rows = 0, cols = 0;
  std::vector<float> depth;           ///< camera z of the surface [m], 0 where no surface
  std::vector<float> normals;         ///< 3 per pixel, world frame, 0 where no surface
  std::vector<std::uint8_t> colors;   ///< 3 per pixel (with_color), else empty
  std::vector<std::uint16_t> labels;  ///< 1 per pixel (with_labels), else empty
};

class TsdfVolume;
namespace detail {
/// Tests only (api/src/tsdf_cuda_emulated.hpp): a dense volume on the CUDA backend's code, run on
/// the host.
TsdfVolume tsdf_volume_cuda_emulated(const TsdfConfig& config, bool reverse);
}  // namespace detail

/// A TSDF volume on one device. Move-only. Every operation validates all arguments first and
/// throws pilekit::Error leaving the volume unchanged. Running out of host memory in integrate is
/// kOutOfMemory with the volume unchanged (blocks allocated for the frame before the failure are
/// given back).
///
/// Devices: every operation runs on the CPU. On a CUDA device only dense volumes exist (a
/// block-sparse config is refused with kUnsupported whether or not a GPU is there; a build without
/// CUDA refuses the device itself, kDeviceUnavailable); integrate, deintegrate, reset, clear_box
/// and raycast run on the GPU (frame views must then be in that GPU's memory); extract_mesh, save
/// and voxel read a host copy of the whole volume, downloaded by the first of them after each
/// change (and kept: host memory of the volume's size besides memory_bytes()), on the CPU.
class TsdfVolume {
 public:
  /// Allocates (dense) or prepares (sparse) a volume. Throws kInvalidArgument for a bad config
  /// (naming the field) and kResourceLimit when a dense volume exceeds config.memory_cap_bytes.
  explicit TsdfVolume(const TsdfConfig& config);
  ~TsdfVolume();
  /// A moved-from volume may only be assigned to or destroyed; any other call throws
  /// kInvalidArgument.
  TsdfVolume(TsdfVolume&&) noexcept;
  TsdfVolume& operator=(TsdfVolume&&) noexcept;
  TsdfVolume(const TsdfVolume&) = delete;
  TsdfVolume& operator=(const TsdfVolume&) = delete;

  /// Bytes of voxel data per voxel for a configuration: 8 (tsdf + weight as float32) + 12
  /// (colour) + 4 (label + confidence as uint16).
  static std::size_t bytes_per_voxel(const TsdfConfig& config);
  std::size_t bytes_per_voxel() const;
  /// The configuration (dims as rounded up).
  const TsdfConfig& config() const;
  /// Voxel bytes held now: block capacity x 512 x bytes_per_voxel (a sparse volume allocates
  /// blocks in chunks of 64, so this is rounded up to whole chunks; dense: all blocks).
  std::size_t memory_bytes() const;
  /// Allocated blocks (dense: all of them).
  std::int64_t block_count() const;

  /// Fuses one frame (see the file comment for the exact update). Throws, leaving the volume
  /// unchanged, for: no depth image or a null view (kNullPointer); colour or labels whose size
  /// does not match the depth (kShapeMismatch); image rows not contiguous, strides[1] != 1
  /// (kBadStride); views on another device (kDeviceMismatch); labels >= num_labels, non-finite
  /// or non-rigid T_W_C, bad intrinsics, a depth_scale outside [1e-9, 1e3], colour/labels given
  /// to a volume without them (kInvalidArgument); depth images beyond 65535 x 65535 and sparse
  /// growth past the memory cap (kResourceLimit); out of host memory: kOutOfMemory (see the class
  /// comment).
  void integrate(const TsdfFrame& frame);
  /// Removes a frame integrated before, with the same inputs (see the file comment).
  void deintegrate(const TsdfFrame& frame);
  /// Sets every voxel to its initial state (weight 0); a sparse volume frees its blocks.
  void reset();
  /// Sets every voxel whose centre o + (i + 0.5) s (config origin and voxel size, in double) lies
  /// in the closed box [lo, hi] to its initial state. Blocks stay allocated.
  void clear_box(const Eigen::Vector3d& lo, const Eigen::Vector3d& hi);

  /// The voxel with global index i; false (and *out untouched) when it is not allocated.
  bool voxel(const Eigen::Vector3i& index, TsdfVoxelValue* out) const;

  /// Marching cubes on the tsdf zero level over cells whose 8 corner voxels (voxel centres) all
  /// have weight > 0. Vertices on shared cell edges are shared; vertex colour is interpolated
  /// along the edge, the label is that of the nearer end; normals are area-weighted face normals.
  /// Output order is deterministic (blocks by coordinates). kResourceLimit for a mesh beyond
  /// int32 indices (2^31 - 1 vertices or (2^31 - 1) / 3 triangles); kOutOfMemory when host memory
  /// runs out (the scratch is about 3.3 KB per allocated block, surface or not).
  TsdfMesh extract_mesh() const;

  /// Renders the surface (first + to - crossing of the trilinearly interpolated tsdf) seen by a
  /// camera of `rows` x `cols` pixels with `intrinsics` at T_W_C, searched along each pixel's ray
  /// between camera z depths min_depth and max_depth [m] (the rendered depth is camera z too).
  /// rows and cols in [1, 65535] (kInvalidArgument), rows x cols at most 2^26 pixels
  /// (kResourceLimit beyond, refused before allocating the images); kOutOfMemory when the images
  /// (21 bytes per pixel) do not fit.
  TsdfRendering raycast(const CameraIntrinsics& intrinsics, const Transform& T_W_C, int rows,
                        int cols, double min_depth = 0.1, double max_depth = 5.0) const;

  /// Writes the volume to `path`: versioned header, voxel payload, CRC-32 of everything before
  /// it. Written to a temporary file in the same directory, flushed, then renamed over `path`, so
  /// a crash leaves either the old or the new file. Throws kIoError.
  void save(const std::string& path) const;
  /// Reads a file written by save(). Throws kIoError (unreadable, not a regular file) or
  /// kParseError (not a pilekit TSDF file, unsupported version, truncated, checksum mismatch,
  /// inconsistent header), kResourceLimit when the volume would exceed `memory_cap_bytes` (a
  /// file larger than any such volume is refused before it is read),
  /// kOutOfMemory, and for `device` the constructor's device errors (kDeviceUnavailable,
  /// kUnsupported: a sparse volume on CUDA).
  static TsdfVolume load(const std::string& path, Device device = Device::cpu(),
                         std::size_t memory_cap_bytes = std::size_t{4} << 30);
  /// Same from bytes in memory (what load() reads).
  static TsdfVolume load_from_memory(const void* data, std::size_t size,
                                     Device device = Device::cpu(),
                                     std::size_t memory_cap_bytes = std::size_t{4} << 30);

  struct Impl;

 private:
  friend TsdfVolume detail::tsdf_volume_cuda_emulated(const TsdfConfig& config, bool reverse);
  explicit TsdfVolume(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace pilekit
