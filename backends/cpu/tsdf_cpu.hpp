#pragma once
// CPU backend of the TSDF volume: storage (dense block-major array or hashed blocks, both as
// 8^3 blocks) and the loops over pixels, blocks and voxels. Arguments are validated by api/src.
#include <cstdint>
#include <limits>
#include <vector>

#include "backends/cpu/block_hash.hpp"
#include "kernels/tsdf.hpp"
#include "pilekit/tsdf.hpp"

namespace pilekit {
namespace cpu {

/// Voxel storage. Dense: nb[0] x nb[1] x nb[2] blocks from block (0, 0, 0) (the origin is the
/// box's min corner), all allocated in one chunk. Sparse: blocks in allocation order, `keys[id]`
/// the packed block coordinate of block id.
struct TsdfStore {
  bool dense = false;
  bool with_color = false, with_labels = false;
  int nb[3] = {0, 0, 0};
  BlockPool<kernels::TsdfVoxel> tsdf;
  BlockPool<kernels::TsdfColor> color;
  BlockPool<kernels::TsdfLabel> label;
  BlockHash hash;                   // sparse only
  std::vector<std::uint64_t> keys;  // block id -> key (both storages)

  /// Sets up an empty store (dense: allocates every block).
  void init(bool dense_storage, const int dims_blocks[3], bool color_on, bool labels_on);
  std::int64_t block_count() const { return static_cast<std::int64_t>(keys.size()); }
  /// Id of the block at block coordinates b, or -1.
  std::int64_t find(int bx, int by, int bz) const;
  kernels::TsdfBlockRef ref(std::int64_t id);
  /// Blocks the pools could hold without allocating.
  std::size_t capacity_blocks() const { return tsdf.capacity(); }
  std::size_t chunk_blocks() const { return tsdf.chunk_blocks(); }
};

/// A sparse store's block count, pool chunks and hash size, to go back to (tsdf_give_back).
struct TsdfStoreMark {
  std::size_t blocks = 0, slots = 0;
  std::size_t pool_blocks[3] = {0, 0, 0}, chunks[3] = {0, 0, 0};  // tsdf, color, label
};
TsdfStoreMark tsdf_mark(const TsdfStore& store);
/// Back to the blocks of `mark` (taken before blocks were added, and no voxel of the added blocks
/// written since): the pools free the chunks added since, the key list shrinks and the hash is
/// rebuilt in its arrays at its old size. Allocates nothing; the hash's grown arrays stay.
void tsdf_give_back(TsdfStore& store, const TsdfStoreMark& mark);

/// Sorted unique block keys touched by the truncation band of a frame (dense: only those inside
/// the box).
std::vector<std::uint64_t> tsdf_touched_blocks(const TsdfStore& store,
                                               const kernels::TsdfFrameParams& p,
                                               const TsdfFrame& frame);
/// The id of each of `keys` (-1: not allocated; dense: outside the box), looked up in parallel;
/// the return value is the number of -1 ids.
std::int64_t tsdf_find_blocks(const TsdfStore& store, const std::vector<std::uint64_t>& keys,
                              std::vector<std::int64_t>& ids);
/// Allocates the blocks of `keys` whose id is -1 (sparse only; `missing` of them, as
/// tsdf_find_blocks returned) and writes their new ids. Either every block is allocated or (an
/// allocation threw) the store and `ids` are unchanged.
void tsdf_allocate(TsdfStore& store, const std::vector<std::uint64_t>& keys,
                   std::vector<std::int64_t>& ids, std::int64_t missing);
/// Allocates the missing blocks among `keys` (sparse only).
void tsdf_allocate(TsdfStore& store, const std::vector<std::uint64_t>& keys);
/// Integrates (sign 1) or de-integrates (sign -1) the frame into the blocks `ids` (of
/// tsdf_find_blocks / tsdf_allocate; -1 ids are skipped).
void tsdf_update(TsdfStore& store, const kernels::TsdfFrameParams& p, const TsdfFrame& frame,
                 const std::vector<std::int64_t>& ids, int sign);
/// Integrates (sign 1) a frame, with depth in metres, into one block with SIMD lanes = voxels
/// (tsdf_integrate_cpu.cpp; 16-bit frames are converted first, tsdf_depth_metres);
/// bit-identical to kernels::tsdf_update_voxel over the block's voxels. `next` (may be null): the
/// voxels of the block the caller integrates next, prefetched while this one runs (a block's 4 KiB
/// are otherwise read at the latency of the last-level cache: the volume does not fit in L2).
void tsdf_integrate_block(const kernels::TsdfFrameParams& p, const kernels::TsdfFrameData<float>& f,
                          const kernels::TsdfBlockRef& blk, const kernels::TsdfVoxel* next);
/// Metres of n raw 16-bit depth values (kernels::tsdf_depth_value, as vectors: the same bits).
void tsdf_depth_metres(const std::uint16_t* raw, std::int64_t n, float scale, float* out);
/// The block coordinates of one image row's band samples, kept by tsdf_row_blocks for the next
/// row, which drops a sample whose block is the same sample's of the pixel above (that block is
/// in `out` already). Reuse one per sequence of rows; `v` = kNoRow forgets the row (no row minus
/// a block stride equals it, so a stale memo is never taken for the row above).
struct TsdfRowMemo {
  static constexpr int kSamples = 16;  // samples per pixel held (later ones are not compared)
  static constexpr int kNoRow = std::numeric_limits<int>::min();
  int v = kNoRow;               // the image row held
  int cols = 0, stride = 0;     // the row's pixels at the block stride; lanes per sample
  bool packed = false;          // b holds packed blocks (below) instead of x, y, z, ok
  // [sample < kSamples][x, y, z, ok][stride], or packed: [sample < kSamples][key][stride] with
  // key = the block's coordinates mod 1024 in 10 bits each (1 << 30: no block)
  std::vector<std::int32_t> b;
  std::vector<std::int32_t> n;  // per group of SIMD lanes: the samples held
};
/// Appends the blocks the truncation bands of image row v pass through (kernels::
/// tsdf_pixel_blocks of every valid pixel u that is a multiple of p.block_stride, SIMD lanes =
/// those pixels; the caller visits the rows that are multiples of it); dense_nb: the dense box in
/// blocks, or null. `cache` (cache_mask + 1 entries) skips keys seen recently; keys may repeat.
/// memo (nullable): the previous row's samples. It is used when it holds row v - block_stride; the
/// caller must reset it (v = kNoRow) whenever the frame, the parameters or `out` change.
void tsdf_row_blocks(const kernels::TsdfFrameParams& p, const std::uint16_t* row, int v, int cols,
                     const int* dense_nb, std::uint64_t* cache, int cache_mask,
                     std::vector<std::uint64_t>& out, TsdfRowMemo* memo);
void tsdf_row_blocks(const kernels::TsdfFrameParams& p, const float* row, int v, int cols,
                     const int* dense_nb, std::uint64_t* cache, int cache_mask,
                     std::vector<std::uint64_t>& out, TsdfRowMemo* memo);
/// Marching cubes' corner tests of a block's 64 columns (x << 3 | y): bit z of obs[c] is
/// weight > 0, of neg[c] tsdf < 0.
void tsdf_column_masks(const kernels::TsdfVoxel* blk, std::uint8_t* obs, std::uint8_t* neg);
/// Resets every voxel whose global index lies in `box` (inclusive; TsdfVolume::
/// clear_box turns its box into these index ranges).
void tsdf_clear_box(TsdfStore& store, const kernels::TsdfIndexBox& box);
/// Marching cubes (see TsdfVolume::extract_mesh).
/// `world_origin`: added to the vertices in double (one rounding to float), from the volume's own
/// frame (g's) to the world.
TsdfMesh tsdf_extract_mesh(const TsdfStore& store, const kernels::TsdfGridParams& g,
                           const double world_origin[3]);
/// Ray casting (see TsdfVolume::raycast). r_wc row-major camera->world rotation, t_wc position.
TsdfRendering tsdf_raycast(const TsdfStore& store, const kernels::TsdfGridParams& g,
                           const CameraIntrinsics& K, const float r_wc[9], const float t_wc[3],
                           int rows, int cols, float min_depth, float max_depth);

}  // namespace cpu
}  // namespace pilekit
