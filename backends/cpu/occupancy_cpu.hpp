#pragma once
// CPU backend of the occupancy map: the voxel store (dense box or hashed 8^3 blocks) and the
// update loops. Arguments are validated by api/src before these run.

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <limits>
#include <memory>
#include <new>
#include <vector>

#include "backends/cpu/block_hash.hpp"
#include "kernels/occupancy.hpp"
#include "pilekit/occupancy.hpp"

namespace pilekit {
namespace cpu {

/// Voxel storage shared by both layouts: blocks of 512 voxels, block b's voxel k at b * 512 + k.
constexpr int kOccBlockWords = kernels::kOccBlockVoxels * 2 / 64;  // 16 scratch words per block

/// Scratch of one task of the SIMD carving pass: one bit per voxel for the voxels its rays passed,
/// by cell of the pass's BlockWindow (cell c's voxels in words c * kWords .. c * kWords + kWords -
/// 1, bit k % 32 of word k / 32; for a dense store the cells are its blocks) and the cells it
/// touched; all zero between updates. Indexed by cell rather than by block, the lanes' word
/// indices need no block lookup first: the walk's one gather reads the bits directly, and the
/// cell's block is looked up once per cell when the sets are merged. Tasks take a free one from
/// the store's pool, so no voxel claim of the pass needs an atomic read-modify-write; the sets are
/// merged after the pass.
struct CarveLocal {
  static constexpr int kWords = kernels::kOccBlockVoxels / 32;  // 32-bit words per cell
  static constexpr int kWordShift = 4;                          // log2(kWords)
  static_assert(kWords == 1 << kWordShift, "one bit per voxel of a cell");
  /// Zero-filled words (calloc: the pages of cells no ray of the task reaches are never touched)
  struct Words {
    std::uint32_t* p = nullptr;
    std::size_t n = 0;
    Words() = default;
    Words(const Words&) = delete;
    Words& operator=(const Words&) = delete;
    ~Words() { std::free(p); }
    /// At least n zero words (the old ones, all zero, are given back when it grows).
    void reserve(std::size_t count) {
      if (count <= n) return;
      void* q = std::calloc(count, sizeof(std::uint32_t));
      if (q == nullptr) throw std::bad_alloc();
      std::free(p);
      p = static_cast<std::uint32_t*>(q);
      n = count;
    }
    std::uint32_t* data() { return p; }
  };
  Words words;
  std::vector<std::uint8_t> touched;  // per cell
  std::vector<std::int32_t> list;     // the cells with touched set
  std::atomic<bool> busy{false};
};

/// The pool of CarveLocal scratch a map keeps between updates: one set per task that can run at
/// once (the worker threads; one per chunk, up to 64, in ThreadSanitizer builds), each 65 bytes
/// per window cell (the store's blocks when dense; the rays' box, at most 64 cells per block or
/// 2^18 cells, when sparse), of which only the cells a task's rays reach are touched. Workspace:
/// not counted in memory_cap_bytes or memory_bytes(). A copy of a store starts with none.
struct CarvePool {
  std::vector<std::unique_ptr<CarveLocal>> slots;
  CarvePool() = default;
  CarvePool(const CarvePool&) {}
  CarvePool& operator=(const CarvePool&) {
    slots.clear();
    return *this;
  }
  CarvePool(CarvePool&&) noexcept = default;
  CarvePool& operator=(CarvePool&&) noexcept = default;
};

struct OccupancyStore {
  bool dense = false;
  int nb[3] = {0, 0, 0};        // dense: blocks per axis
  float origin[3] = {0, 0, 0};  // o [m]
  float voxel = 0.02f, inv_voxel = 50.0f;
  kernels::OccModel model{};
  float occupied_log_odds = 0.0f;
  std::vector<float> log_odds;      // NaN = unknown
  std::vector<std::uint64_t> bits;  // per-update scratch: 2 bits per voxel (hit, miss), 0 between
                                    // updates; block b's voxels in words b * 16 .. b * 16 + 15
  BlockHash table;                  // sparse: block key -> block index
  std::vector<std::uint64_t> block_keys;   // sparse: key of each block
  std::vector<std::int32_t> block_coords;  // sparse: bx, by, bz of each block
  std::uint64_t cap_blocks = 0;            // most blocks the memory cap allows
  CarvePool carve;                         // SIMD carving scratch (see CarvePool)

  std::int64_t block_count() const {
    return static_cast<std::int64_t>(log_odds.size() / kernels::kOccBlockVoxels);
  }
  /// Block index of block coordinates, or -1 (outside the dense box / not allocated).
  std::int64_t block_index(int bx, int by, int bz) const {
    if (dense) {
      if (bx < 0 || by < 0 || bz < 0 || bx >= nb[0] || by >= nb[1] || bz >= nb[2]) return -1;
      return (static_cast<std::int64_t>(bx) * nb[1] + by) * nb[2] + bz;
    }
    return table.find(kernels::occ_pack_block(bx, by, bz));
  }
  /// Storage index of voxel key k, or -1.
  std::int64_t voxel_index(const int k[3]) const {
    const std::int64_t b =
        block_index(k[0] >> kernels::kOccBlockShift, k[1] >> kernels::kOccBlockShift,
                    k[2] >> kernels::kOccBlockShift);
    return b < 0 ? -1 : b * kernels::kOccBlockVoxels + kernels::occ_voxel_offset(k[0], k[1], k[2]);
  }
  /// Block coordinates of block b.
  void block_of(std::int64_t b, int out[3]) const;
  void reset_dense(int nbx, int nby, int nbz);
  void clear();
};

/// Ray-carving update from n points (xyz at pts + i * stride) seen from `origin_W`.
/// max_range <= 0: unlimited. Throws kResourceLimit (store unchanged) when block-sparse growth
/// would pass cap_blocks. end_free (optional, per point, not with discretize): the end voxel of
/// point i is a miss instead of a hit (a hit from another point still wins). hits_only: no rays,
/// only the end voxels are updated (instance grids). early_exit: see
/// OccupancyUpdateOptions::early_exit.
OccupancyUpdateStats occupancy_insert_points(OccupancyStore& s, const float* pts, std::int64_t n,
                                             std::int64_t stride, const float origin_W[3],
                                             float max_range, bool discretize,
                                             const std::uint8_t* end_free = nullptr,
                                             bool hits_only = false, bool early_exit = false);

/// Block indices over a box of block coordinates [lo, lo + n): table[(x * n1 + y) * n2 + z]
/// (-1: no block), or, with table == nullptr, the dense store's own arithmetic (lo = 0, n = nb).
struct BlockWindow {
  int lo[3] = {0, 0, 0}, n[3] = {0, 0, 0};
  const std::int32_t* table = nullptr;
};

/// The exact carving pass over rays [begin, end) from o to q1 (voxel units, 3 per ray), SIMD lanes
/// = rays: every voxel OccDda emits after a ray's start voxel inside `win` is set in `local` (by
/// window cell; its words and touched cells sized to the window's cells); each ray's start voxel,
/// and for hit[i] == 2 its end voxel, and every voxel outside `win` is claimed as a miss in `bits`
/// (first claims appended to out as storage indices, blocks outside the window looked up one by
/// one); sparse voxels outside the window without a block go to overflow (x, y, z). Needs window
/// cells below 2^22 (32-bit queued voxel indices).
void carve_rays(const OccupancyStore& s, const BlockWindow& win, std::uint64_t* bits,
                CarveLocal& local, const float o[3], const float* q1, const std::uint8_t* hit,
                std::int64_t begin, std::int64_t end, std::vector<std::int64_t>& out,
                std::vector<std::int64_t>& overflow);

/// Per-chunk block collection of the sparse allocation pass, with a small direct-mapped cache
/// against repeats: keys (and coords) of blocks not in the store, in the order first added, a
/// block again after its cache slot was taken by another (merged away later: what counts is the
/// order in which each new block is first added).
struct BlockCollector {
  std::vector<std::uint64_t> keys;
  std::vector<std::int32_t> coords;
  std::uint64_t cache[256];
  BlockCollector() { std::fill(cache, cache + 256, ~std::uint64_t{0}); }
  void add(const OccupancyStore& s, int bx, int by, int bz) {
    const std::uint64_t key = kernels::occ_pack_block(bx, by, bz);
    const std::size_t slot = (key * 0x9E3779B97F4A7C15ull) >> 56;
    if (cache[slot] == key) return;
    cache[slot] = key;
    if (s.table.find(key) >= 0) return;
    keys.push_back(key);
    coords.push_back(bx);
    coords.push_back(by);
    coords.push_back(bz);
  }
};

/// The sparse allocation pass's walks of rays [begin, end) from c0 (block units) to
/// q1[i] * inv_edge: adds to col, per ray in order, its end block, then the blocks kernels::OccDda
/// emits over blocks. SIMD lanes = rays (the HWY_SCALAR path is the plain loop): the walks skip
/// the blocks `win` shows to be in the store already (add would drop them) and hand the others
/// over in ray order, so every new block is first added where the plain loop first adds it, and
/// the merged new blocks are the same, in the same order, on every target.
/// first (nullable): per cell of win (plus one spare entry at the end), -1 where the store has
/// the block, else the index in q1 of a ray whose walk listed it (INT32_MAX: none yet). A walk
/// drops a block whose entry is at most its ray's index: an earlier ray (of this chunk or of an
/// earlier one) or the same one listed it, so merged in ray order it is first added where it was
/// before. One array per task that can run at once, shared by the chunks it runs one after
/// another, in any order; ray indices below INT32_MAX (the "none" entry).
void collect_ray_blocks(const OccupancyStore& s, const BlockWindow& win, const float c0[3],
                        const float* q1, float inv_edge, std::int64_t begin, std::int64_t end,
                        BlockCollector& col, std::int32_t* first);

/// The rays' box of blocks (o's and the end points' blocks, one block of margin for float drift)
/// into win.lo and win.n; returns its cells.
std::int64_t ray_block_box(const float o[3], const std::vector<float>& q1, BlockWindow& win);

/// The block window of the carving pass (see occupancy_cpu.cpp); false when none can be built
/// (empty store, or 32-bit indices could overflow).
bool block_window(const OccupancyStore& s, const float o[3], const std::vector<float>& q1,
                  BlockWindow& win, std::vector<std::int32_t>& table);

/// A store's block count, table size and array capacities (which memory_bytes() reports), to go
/// back to after an update adds blocks (occupancy_give_back).
struct OccupancyMark {
  std::int64_t blocks = 0;
  std::size_t slots = 0;
  std::size_t caps[4] = {0, 0, 0, 0};  // log_odds, bits, block_keys, block_coords
};
OccupancyMark occupancy_mark(const OccupancyStore& s);
/// Back to the mark's blocks (the blocks added since drop; the table is rebuilt at its old size).
/// Scratch bits must be zero. Without `exact`, allocates nothing and capacity gained stays; with
/// it, the capacities go back too where the memory for that can be had (smaller arrays).
void occupancy_give_back(OccupancyStore& s, const OccupancyMark& mark, bool exact);

/// What an update can change in a store: its blocks (the mark) and its voxel values. For undoing
/// an update that succeeded, when an update of another store it goes with fails (InstanceMap).
struct OccupancySnapshot {
  OccupancyMark mark;
  std::vector<float> log_odds;
};
OccupancySnapshot occupancy_snapshot(const OccupancyStore& s);
/// Back to the snapshot's blocks and voxel values, between updates (occupancy_give_back, then
/// the values).
void occupancy_restore(OccupancyStore& s, const OccupancySnapshot& snap, bool exact);

/// Allocates the blocks with coordinates (bx, by, bz) at coords[3 i..3 i + 2] (unique, none
/// allocated yet) in a sparse store, in that order, every voxel unknown (OccupancyMap::load).
/// Throws kResourceLimit past cap_blocks or kOutOfMemory, with the store unchanged.
void occupancy_allocate_blocks(OccupancyStore& s, const std::vector<std::int32_t>& coords);

/// Blocks a hits-only update of n packed points would add to a sparse store (0 for dense).
std::int64_t new_blocks_for_points(const OccupancyStore& s, const float* pts, std::int64_t n);

/// Projective update of one float depth image (metres, <= 0 invalid; rows x cols contiguous).
/// r_cw, t_cw: T_C_W (row-major rotation). Sparse stores first allocate the blocks the rays reach.
OccupancyUpdateStats occupancy_projective(OccupancyStore& s, const float* depth_m, int rows,
                                          int cols, float fx, float fy, float cx, float cy,
                                          const float r_wc[9], const float t_wc[3], float band,
                                          float max_range, int pixel_stride);

/// World points (packed xyz) of the valid pixels of a depth image on every stride-th row/col.
std::vector<float> depth_to_points(const DepthImage& depth, const CameraIntrinsics& K,
                                   const Transform& T_W_C, int stride);
/// Depth as float metres (<= 0 invalid), contiguous rows x cols.
std::vector<float> depth_to_metres(const DepthImage& depth);

}  // namespace cpu
}  // namespace pilekit
