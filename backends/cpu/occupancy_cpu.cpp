#include "backends/cpu/occupancy_cpu.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <new>

#include "backends/cpu/parallel_for.hpp"
#include "pilekit/error.hpp"

namespace pilekit {
namespace cpu {

namespace {

using kernels::kOccBlockShift;
using kernels::kOccBlockVoxels;

constexpr float kNan = std::numeric_limits<float>::quiet_NaN();
// Most window cells of the allocation walks' first-listed tables (4 bytes a cell per task).
constexpr std::int64_t kFirstListedCells = std::int64_t{1} << 18;

int chunk_count(std::int64_t n) {
  // Fixed chunking: per-chunk lists are independent of the thread count.
  return static_cast<int>(std::max<std::int64_t>(1, std::min<std::int64_t>(64, n / 512)));
}

// Per-update scratch: two bits per voxel (hit, miss) in OccupancyStore::bits, zero between
// updates (the bits set by an update are cleared through its hit and miss lists).
constexpr std::uint64_t kHitBit = 1, kMissBit = 2;
// Early exit: a ray stops after this many consecutive voxels already passed by its chunk.
constexpr int kEarlyExitRun = 4;

/// Claims voxel v for a hit (bit) or a miss: true when this call is the first to mark the voxel
/// in this update (neither bit set before). Concurrent callers on one voxel: exactly one wins.
inline bool claim(std::uint64_t* bits, std::int64_t v, std::uint64_t bit) {
  std::uint64_t* w = bits + (v >> 5);
  const int sh = static_cast<int>(v & 31) * 2;
  const std::uint64_t both = std::uint64_t{3} << sh;
  if (__atomic_load_n(w, __ATOMIC_RELAXED) & both) return false;
  return (__atomic_fetch_or(w, bit << sh, __ATOMIC_RELAXED) & both) == 0;
}

/// Zeroes the scratch words of the listed voxels. Called once no claim of the update is left to
/// run: every bit set in such a word then belongs to some list, so the word's final value is 0
/// whichever list clears it, and a plain (relaxed atomic) store does without the locked and.
void clear_bits(std::uint64_t* bits, const std::vector<std::int64_t>& list, std::int64_t limit) {
  for (std::int64_t v : list)
    if (v < limit) __atomic_store_n(bits + (v >> 5), std::uint64_t{0}, __ATOMIC_RELAXED);
}

/// Bit i of m at bit 2 i (the low bit of voxel i's pair in a 64-bit claim word).
inline std::uint64_t spread_pairs(std::uint32_t m) {
  std::uint64_t x = m;
  x = (x | (x << 16)) & 0x0000FFFF0000FFFFull;
  x = (x | (x << 8)) & 0x00FF00FF00FF00FFull;
  x = (x | (x << 4)) & 0x0F0F0F0F0F0F0F0Full;
  x = (x | (x << 2)) & 0x3333333333333333ull;
  x = (x | (x << 1)) & 0x5555555555555555ull;
  return x;
}

/// Exactly `slots` scratch sets for the carving pass, sized to `cells` window cells (new words
/// zero).
void size_carve_pool(OccupancyStore& s, int slots, std::int64_t cells) {
  auto& pool = s.carve.slots;
  if (static_cast<int>(pool.size()) > slots) pool.resize(slots);
  while (static_cast<int>(pool.size()) < slots) pool.push_back(std::make_unique<CarveLocal>());
  // at least one cell: the walk's gathers read word 0 for lanes outside the window
  const std::size_t nc = static_cast<std::size_t>(std::max<std::int64_t>(cells, 1));
  for (auto& l : pool) {
    l->words.reserve(nc * CarveLocal::kWords);
    if (l->touched.size() < nc) l->touched.resize(nc, 0);
  }
}

/// Claims a free slot (get(x).busy false -> true) of a pool with a slot per task that can run at
/// once, so one is free: oneTBB runs at most the arena's concurrency of one loop's tasks at a
/// time, and the tasks holding slots never wait, so no thread takes a second task meanwhile.
template <class Pool, class Get>
auto& claim_free_slot(Pool& slots, Get get) {
  for (;;)
    for (auto& x : slots) {
      auto& t = get(x);
      bool expected = false;
      if (!t.busy.load(std::memory_order_relaxed) &&
          t.busy.compare_exchange_strong(expected, true, std::memory_order_acquire))
        return t;
    }
}

/// Gives a claimed slot back when it goes out of scope, also when its task throws.
template <class T>
struct SlotRelease {
  T* p = nullptr;
  ~SlotRelease() {
    if (p) p->busy.store(false, std::memory_order_release);
  }
};

/// A free scratch set of the carving pool.
CarveLocal& acquire_carve(OccupancyStore& s) {
  return claim_free_slot(s.carve.slots,
                         [](std::unique_ptr<CarveLocal>& l) -> CarveLocal& { return *l; });
}

/// The carving tasks' voxel sets into the shared claim bits: every voxel some task's rays passed
/// that no claim of this update holds yet (a hit, a ray's start voxel, an instance end voxel) is
/// claimed as a miss and listed, once; the voxels of window cells without a block go to overflow
/// (sparse). The scratch is zero again afterwards. Cells in parallel (each block's claim words are
/// this pass's alone: plain stores).
void merge_carve(OccupancyStore& s, const BlockWindow& win, std::uint64_t* bits,
                 std::vector<std::vector<std::int64_t>>& misses,
                 std::vector<std::vector<std::int64_t>>& overflow) {
  // local word j and claim word j of a block hold the same 32 voxels
  static_assert(CarveLocal::kWords == kOccBlockWords, "one local word per claim word");
  auto& pool = s.carve.slots;
  std::vector<std::int32_t> cells;
  for (auto& l : pool) {
    for (std::int32_t c : l->list) {
      l->touched[c] = 0;
      cells.push_back(c);
    }
    l->list.clear();
  }
  std::sort(cells.begin(), cells.end());
  cells.erase(std::unique(cells.begin(), cells.end()), cells.end());
  parallel_chunks(
      static_cast<std::int64_t>(cells.size()), static_cast<int>(misses.size()),
      [&](int c, std::int64_t b0, std::int64_t e0) {
        for (std::int64_t i = b0; i < e0; ++i) {
          const std::int64_t cell = cells[i];
          // a dense store's window is its box, whose cells are its blocks
          const std::int64_t b = win.table != nullptr ? win.table[cell] : cell;
          for (int j = 0; j < CarveLocal::kWords; ++j) {
            std::uint32_t m = 0;
            for (auto& l : pool) {
              std::uint32_t& w = l->words.data()[cell * CarveLocal::kWords + j];
              if (w == 0) continue;  // (no store: a slot's untouched zero pages stay unmapped)
              m |= w;
              w = 0;
            }
            if (m == 0) continue;
            if (b < 0) {  // no block: voxel keys for the overflow pass
              const std::int64_t rz = cell % win.n[2], ry = (cell / win.n[2]) % win.n[1],
                                 rx = cell / (std::int64_t{win.n[2]} * win.n[1]);
              for (std::uint32_t f = m; f != 0; f &= f - 1) {
                int k[3];
                kernels::occ_voxel_key(
                    static_cast<int>(win.lo[0] + rx), static_cast<int>(win.lo[1] + ry),
                    static_cast<int>(win.lo[2] + rz), j * 32 + __builtin_ctz(f), k);
                overflow[c].insert(overflow[c].end(), {k[0], k[1], k[2]});
              }
              continue;
            }
            std::uint64_t& w = bits[b * kOccBlockWords + j];
            const std::uint64_t held = (w | (w >> 1)) & 0x5555555555555555ull;
            const std::uint64_t fresh = spread_pairs(m) & ~held;
            if (fresh == 0) continue;
            w |= fresh * kMissBit;
            for (std::uint64_t f = fresh; f != 0; f &= f - 1)
              misses[c].push_back(b * kOccBlockVoxels + j * 32 + (__builtin_ctzll(f) >> 1));
          }
        }
      });
}

/// Caches the last block looked up by one ray.
struct BlockCursor {
  const OccupancyStore* s;
  int bx = 1 << 30, by = 0, bz = 0;
  std::int64_t base = -1;
  /// Storage index of voxel k, or -1 (no block).
  std::int64_t index(const int k[3]) {
    const int x = k[0] >> kOccBlockShift, y = k[1] >> kOccBlockShift, z = k[2] >> kOccBlockShift;
    if (x != bx || y != by || z != bz) {
      bx = x;
      by = y;
      bz = z;
      const std::int64_t b = s->block_index(x, y, z);
      base = b < 0 ? -1 : b * kOccBlockVoxels;
    }
    return base < 0 ? -1 : base + kernels::occ_voxel_offset(k[0], k[1], k[2]);
  }
};

/// Grid coordinates of point p; false when non-finite or out of the key range.
inline bool grid_point(const OccupancyStore& s, const float* p, float q[3]) {
  return kernels::occ_grid_point(p, s.origin, s.inv_voxel, q);
}

/// Shrinks v back to `size` elements and exactly `cap` capacity (a failed update's rollback: the
/// memory the map reports must not change either).
template <typename T>
void restore_vector(std::vector<T>& v, std::size_t size, std::size_t cap) {
  v.resize(size);
  if (v.capacity() == cap) return;
  std::vector<T> w;
  w.reserve(cap);
  w.assign(v.begin(), v.end());
  v.swap(w);
}

/// Allocates the given (unique, new) block keys in a sparse store, or throws kResourceLimit and
/// leaves the store as it was.
void allocate_blocks(OccupancyStore& s, const std::vector<std::uint64_t>& keys,
                     const std::vector<std::int32_t>& coords) {
  if (keys.empty()) return;
  const std::uint64_t total = static_cast<std::uint64_t>(s.block_count()) + keys.size();
  if (total > s.cap_blocks)
    throw Error(ErrorCode::kResourceLimit,
                "occupancy map: this update needs " + std::to_string(total) +
                    " blocks, more than memory_cap_bytes allows (" + std::to_string(s.cap_blocks) +
                    " blocks); map unchanged");
  std::int64_t b = s.block_count();
  // Allocate everything first: a failed allocation gives the voxels back and leaves every block
  // and voxel as it was (the table and the key lists only reserved; capacity they gained stays,
  // which memory_bytes() reports), reported as kOutOfMemory.
  const std::size_t voxels = s.log_odds.size(), words = s.bits.size();
  // The arrays grow by doubling (repeated updates copy each voxel O(1) times), but never past
  // the cap: memory_bytes() reports their capacity, which must stay within memory_cap_bytes (a
  // plain resize could double a 0.6-cap array to 1.2 caps).
  const auto grow = [&](auto& v, std::size_t n, std::uint64_t per_block) {
    if (n <= v.capacity()) return;
    const std::size_t most = static_cast<std::size_t>(s.cap_blocks * per_block);
    v.reserve(std::max(n, std::min(most, 2 * v.capacity())));
  };
  try {
    s.table.reserve(static_cast<std::size_t>(total));
    grow(s.block_keys, static_cast<std::size_t>(total), 1);
    grow(s.block_coords, 3 * static_cast<std::size_t>(total), 3);
    grow(s.log_odds, total * kOccBlockVoxels, kOccBlockVoxels);
    grow(s.bits, total * kOccBlockWords, kOccBlockWords);
    s.log_odds.resize(total * kOccBlockVoxels, kNan);
    s.bits.resize(total * kOccBlockWords, std::uint64_t{0});
  } catch (const std::bad_alloc&) {
    s.log_odds.resize(voxels);
    s.bits.resize(words);
    throw Error(ErrorCode::kOutOfMemory, "occupancy map: allocating " +
                                             std::to_string(keys.size()) +
                                             " blocks failed; no block or voxel changed");
  }
  for (std::size_t i = 0; i < keys.size(); ++i, ++b) {
    s.table.insert(keys[i], static_cast<std::int32_t>(b));
    s.block_keys.push_back(keys[i]);
    s.block_coords.insert(s.block_coords.end(), coords.begin() + 3 * i, coords.begin() + 3 * i + 3);
  }
}

/// Merges chunk collections into unique new keys (first-seen order over chunks).
void merge_new_blocks(const OccupancyStore& s, std::vector<BlockCollector>& parts,
                      std::vector<std::uint64_t>& keys, std::vector<std::int32_t>& coords) {
  BlockHash seen;
  for (BlockCollector& p : parts)
    for (std::size_t i = 0; i < p.keys.size(); ++i)
      if (seen.insert(p.keys[i], 0)) {
        keys.push_back(p.keys[i]);
        coords.insert(coords.end(), p.coords.begin() + 3 * i, p.coords.begin() + 3 * i + 3);
      }
}

/// Sparse only: allocates every block a segment list reaches (coarse DDA over blocks), so that
/// the fine pass finds its blocks; voxels it still misses (float edge cases) go to an overflow
/// list handled serially.
void allocate_for_rays(OccupancyStore& s, const std::vector<float>& q0,
                       const std::vector<float>& q1, const std::vector<std::uint8_t>& hit,
                       std::int64_t n, bool hits_only = false) {
  const int chunks = chunk_count(n);
  std::vector<BlockCollector> parts(chunks);
  // The blocks the store holds before the pass, for the walks to skip; for an empty store the
  // rays' box with no blocks.
  BlockWindow win;
  std::vector<std::int32_t> table;
  static const std::int32_t kNoBlock = -1;
  bool have = !hits_only && block_window(s, q0.data(), q1, win, table);
  if (!have && !hits_only && !s.dense && s.block_count() == 0) {
    const std::int64_t cells = ray_block_box(q0.data(), q1, win);
    if (cells <= kFirstListedCells) {
      table.assign(static_cast<std::size_t>(cells), -1);
      win.table = table.data();
      have = true;
    }
  }
  if (!have) {
    win = BlockWindow{};
    win.table = &kNoBlock;
  }
  // Per task that can run at once, the first-listed table of collect_ray_blocks over the window
  // (filled at the task's first chunk): the walks of later rays drop the blocks earlier rays
  // listed, which near the sensor are most of them.
  const std::int64_t cells = std::int64_t{win.n[0]} * win.n[1] * win.n[2];
  const bool filter = have && win.table != nullptr && cells > 0 && cells <= kFirstListedCells &&
                      n < std::numeric_limits<std::int32_t>::max();
  struct FirstListed {
    std::vector<std::int32_t> v;
    std::atomic<bool> busy{false};
  };
  std::vector<FirstListed> firsts(filter ? max_concurrent_tasks(chunks) : 0);
  const float inv_edge = 1.0f / static_cast<float>(kernels::kOccBlockEdge);
  const float* o = q0.data();
  parallel_chunks(n, chunks, [&](int c, std::int64_t b, std::int64_t e) {
    BlockCollector& col = parts[c];
    SlotRelease<FirstListed> r;
    if (filter) {
      r.p = &claim_free_slot(firsts, [](FirstListed& f) -> FirstListed& { return f; });
      std::vector<std::int32_t>& v = r.p->v;
      if (v.empty()) {
        v.resize(static_cast<std::size_t>(cells) + 1);
        for (std::int64_t i = 0; i < cells; ++i)
          v[i] = win.table[i] >= 0 ? -1 : std::numeric_limits<std::int32_t>::max();
        v[cells] = std::numeric_limits<std::int32_t>::max();
      }
    }
    const float c0[3] = {o[0] * inv_edge, o[1] * inv_edge, o[2] * inv_edge};
    if (!hits_only)
      col.add(s, kernels::occ_floor(c0[0]), kernels::occ_floor(c0[1]), kernels::occ_floor(c0[2]));
    if (hits_only) {
      for (std::int64_t i = b; i < e; ++i) {
        const float* p = &q1[3 * i];
        const float c1[3] = {p[0] * inv_edge, p[1] * inv_edge, p[2] * inv_edge};
        col.add(s, kernels::occ_floor(c1[0]), kernels::occ_floor(c1[1]),
                kernels::occ_floor(c1[2]));
      }
      return;
    }
    collect_ray_blocks(s, win, c0, q1.data(), inv_edge, b, e, col, r.p ? r.p->v.data() : nullptr);
  });
  std::vector<std::uint64_t> keys;
  std::vector<std::int32_t> coords;
  merge_new_blocks(s, parts, keys, coords);
  allocate_blocks(s, keys, coords);
}

OccupancyUpdateStats apply_lists(OccupancyStore& s, std::vector<std::vector<std::int64_t>>& hits,
                                 std::vector<std::vector<std::int64_t>>& misses) {
  OccupancyUpdateStats st;
  float* L = s.log_odds.data();
  const kernels::OccModel m = s.model;
  const int parts = static_cast<int>(hits.size());
  std::uint64_t* bits = s.bits.data();
  const std::int64_t nv = static_cast<std::int64_t>(s.log_odds.size());
  // (every part runs, also where oneTBB cannot start its task: the map never keeps half an update)
  parallel_chunks_all(parts, parts, [&](int c, std::int64_t, std::int64_t) {
    for (std::int64_t v : hits[c]) L[v] = kernels::occ_update(L[v], m.hit, m.lmin, m.lmax);
    for (std::int64_t v : misses[c]) L[v] = kernels::occ_update(L[v], m.miss, m.lmin, m.lmax);
    clear_bits(bits, hits[c], nv);
    clear_bits(bits, misses[c], nv);
  });
  for (int c = 0; c < parts; ++c) {
    st.hit_voxels += static_cast<std::int64_t>(hits[c].size());
    st.miss_voxels += static_cast<std::int64_t>(misses[c].size());
  }
  return st;
}

}  // namespace

void occupancy_allocate_blocks(OccupancyStore& s, const std::vector<std::int32_t>& coords) {
  std::vector<std::uint64_t> keys;
  try {
    keys.resize(coords.size() / 3);
  } catch (const std::bad_alloc&) {
    throw Error(ErrorCode::kOutOfMemory, "occupancy map: allocating " +
                                             std::to_string(coords.size() / 3) +
                                             " blocks failed; no block or voxel changed");
  }
  for (std::size_t i = 0; i < keys.size(); ++i)
    keys[i] = kernels::occ_pack_block(coords[3 * i], coords[3 * i + 1], coords[3 * i + 2]);
  allocate_blocks(s, keys, coords);
}

std::int64_t ray_block_box(const float o[3], const std::vector<float>& q1, BlockWindow& win) {
  // floor and the shift are monotonic: the extreme blocks are those of the extreme coordinates
  float flo[3] = {o[0], o[1], o[2]}, fhi[3] = {o[0], o[1], o[2]};
  for (std::size_t i = 0; i < q1.size(); i += 3)
    for (int a = 0; a < 3; ++a) {
      const float x = q1[i + a];
      flo[a] = x < flo[a] ? x : flo[a];
      fhi[a] = x > fhi[a] ? x : fhi[a];
    }
  int lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    lo[a] = kernels::occ_floor(flo[a]) >> kOccBlockShift;
    hi[a] = kernels::occ_floor(fhi[a]) >> kOccBlockShift;
  }
  std::int64_t cells = 1;
  for (int a = 0; a < 3; ++a) {
    win.lo[a] = lo[a] - 1;
    win.n[a] = hi[a] - lo[a] + 3;
    cells *= win.n[a];
  }
  return cells;
}

/// The block window of the SIMD carving pass, whose cells index the tasks' voxel sets: for a
/// dense store the box itself (cell = block); for a sparse one the blocks of the rays' bounding
/// box (plus one block of margin for float drift; the pass looks anything outside up in the hash
/// table), with a table of their block indices for the merge, when it costs at most 64 cells per
/// allocated block or 2^18 cells, else empty. False when the pass's 32-bit indices could
/// overflow: its queued voxel indices are cell * 512 + offset, so below 2^22 blocks (then the
/// per-voxel loop runs).
bool block_window(const OccupancyStore& s, const float o[3], const std::vector<float>& q1,
                  BlockWindow& win, std::vector<std::int32_t>& table) {
  constexpr std::int64_t kLimit = std::int64_t{1} << 22;
  // (a sparse store's cells are counted below; the block limit is the dense store's, whose cells
  // are its blocks, and kept for sparse stores, which pass it only past 2^31 voxels)
  if (s.block_count() == 0 || s.block_count() >= kLimit) return false;
  if (s.dense) {
    for (int a = 0; a < 3; ++a) {
      win.lo[a] = 0;
      win.n[a] = s.nb[a];
    }
    win.table = nullptr;
    return true;
  }
  const std::int64_t cells = ray_block_box(o, q1, win);
  if (cells >= kLimit ||
      cells > std::max<std::int64_t>(std::int64_t{1} << 18, 64 * s.block_count())) {
    static const std::int32_t kNoBlock = -1;
    win.n[0] = win.n[1] = win.n[2] = 0;  // an empty table: the pass looks every block up
    win.table = &kNoBlock;
    return true;
  }
  table.assign(static_cast<std::size_t>(cells), -1);
  for (std::int64_t b = 0; b < s.block_count(); ++b) {
    int r[3];
    bool in = true;
    for (int a = 0; a < 3; ++a) {
      r[a] = s.block_coords[3 * b + a] - win.lo[a];
      in = in && r[a] >= 0 && r[a] < win.n[a];
    }
    if (in)
      table[(static_cast<std::int64_t>(r[0]) * win.n[1] + r[1]) * win.n[2] + r[2]] =
          static_cast<std::int32_t>(b);
  }
  win.table = table.data();
  return true;
}

void OccupancyStore::block_of(std::int64_t b, int out[3]) const {
  if (dense) {
    out[2] = static_cast<int>(b % nb[2]);
    out[1] = static_cast<int>((b / nb[2]) % nb[1]);
    out[0] = static_cast<int>(b / (static_cast<std::int64_t>(nb[1]) * nb[2]));
  } else {
    out[0] = block_coords[3 * b];
    out[1] = block_coords[3 * b + 1];
    out[2] = block_coords[3 * b + 2];
  }
}

void OccupancyStore::reset_dense(int nbx, int nby, int nbz) {
  dense = true;
  nb[0] = nbx;
  nb[1] = nby;
  nb[2] = nbz;
  const std::size_t n = static_cast<std::size_t>(nbx) * nby * nbz * kOccBlockVoxels;
  log_odds.assign(n, kNan);
  bits.assign(n / 32, 0);
}

void OccupancyStore::clear() {
  if (dense) {
    std::fill(log_odds.begin(), log_odds.end(), kNan);
  } else {
    log_odds.clear();
    bits.clear();
    log_odds.shrink_to_fit();
    bits.shrink_to_fit();
    table.clear();
    block_keys.clear();
    block_coords.clear();
    carve.slots.clear();
  }
}

OccupancyUpdateStats occupancy_insert_points(OccupancyStore& s, const float* pts, std::int64_t n,
                                             std::int64_t stride, const float origin_W[3],
                                             float max_range, bool discretize,
                                             const std::uint8_t* end_free, bool hits_only,
                                             bool early_exit) {
  OccupancyUpdateStats stats;
  float o[3];
  // Without rays or a range the origin is not used (instance grids: their key range can end
  // nearer than the camera); otherwise the API refuses an origin outside the key range.
  const bool origin_used = !hits_only || max_range > 0;
  if (n <= 0 || (!grid_point(s, origin_W, o) && origin_used)) return stats;
  if (!origin_used) o[0] = o[1] = o[2] = 0.0f;
  const float max_vox = max_range > 0 ? max_range * s.inv_voxel : -1.0f;

  // 1. Segment ends in voxel units (parallel), and the hit flag after the max-range rule.
  std::vector<float> qp;
  std::vector<std::uint8_t> efree;
  std::int64_t m = 0;
  std::vector<float> q1;
  std::vector<std::uint8_t> hit;
  try {  // (nothing changes in this step: out of memory here is kOutOfMemory, map unchanged)
    if (discretize) {
      // OctoMap's discretize: one ray per distinct end voxel, to that voxel's centre.
      BlockHash seen;
      qp.reserve(3 * 4096);
      for (std::int64_t i = 0; i < n; ++i) {
        float q[3];
        if (!grid_point(s, pts + i * stride, q)) continue;
        const int k[3] = {kernels::occ_floor(q[0]), kernels::occ_floor(q[1]),
                          kernels::occ_floor(q[2])};
        const std::uint64_t key = kernels::occ_pack_block(k[0], k[1], k[2]);
        if (!seen.insert(key, 0)) continue;
        for (int a = 0; a < 3; ++a) qp.push_back(static_cast<float>(k[a]) + 0.5f);
        ++m;
      }
    } else {
      qp.resize(3 * n);
      std::vector<std::uint8_t> ok(n);
      parallel_for(n, [&](std::int64_t i) { ok[i] = grid_point(s, pts + i * stride, &qp[3 * i]); });
      if (end_free) efree.resize(n);
      for (std::int64_t i = 0; i < n; ++i)
        if (ok[i]) {
          if (m != i) std::memcpy(&qp[3 * m], &qp[3 * i], 3 * sizeof(float));
          if (end_free) efree[m] = end_free[i];
          ++m;
        }
      qp.resize(3 * m);
    }
    stats.rays = m;
    if (m == 0) return stats;
    q1.resize(3 * m);
    hit.resize(m);
    // hit[i]: 1 = end voxel is a hit, 2 = end voxel is a miss (instance end point in the
    // background), 0 = no end voxel (beyond max range).
    parallel_for(m, [&](std::int64_t i) {
      const bool in_range = kernels::occ_ray_end(o, &qp[3 * i], max_vox, &q1[3 * i]);
      hit[i] = !in_range ? 0 : (!efree.empty() && efree[i] ? 2 : 1);
    });
  } catch (const std::bad_alloc&) {
    throw Error(ErrorCode::kOutOfMemory,
                "occupancy update ran out of memory; no block or voxel changed");
  }

  // 2. Sparse: allocate the blocks the segments reach (refused as a whole past the cap).
  // what a failed update goes back to (blocks, table size, capacities: memory_bytes reports them)
  const OccupancyMark mark = occupancy_mark(s);
  const std::int64_t blocks_before = mark.blocks;
  // Out of memory anywhere in steps 2-4 (lists, scratch, blocks): all-zero scratch bits (claimed
  // bits may not be listed yet) and the old blocks, without allocating; capacity gained stays.
  // Then kOutOfMemory: no block or voxel changed.
  const auto out_of_memory = [&]() {
    std::fill(s.bits.begin(), s.bits.end(), std::uint64_t{0});
    s.carve.slots.clear();
    if (!s.dense && s.block_count() != blocks_before) occupancy_give_back(s, mark, false);
    return Error(ErrorCode::kOutOfMemory,
                 "occupancy update ran out of memory; no block or voxel changed");
  };
  std::vector<std::vector<std::int64_t>> hits, misses, overflow;
  try {
    std::vector<float> q0v(o, o + 3);
    if (!s.dense) allocate_for_rays(s, q0v, q1, hit, m, hits_only);

    std::uint64_t* bits = s.bits.data();

    // 3. Hits first (so that a voxel both hit and passed keeps the hit only), then the rays.
    const int chunks = chunk_count(m);
    hits.resize(chunks);
    misses.resize(chunks);
    overflow.resize(chunks);
    parallel_chunks(m, chunks, [&](int c, std::int64_t b, std::int64_t e) {
      BlockCursor cur{&s};
      for (std::int64_t i = b; i < e; ++i) {
        if (hit[i] != 1) continue;
        const float* q = &q1[3 * i];
        const int k[3] = {kernels::occ_floor(q[0]), kernels::occ_floor(q[1]),
                          kernels::occ_floor(q[2])};
        const std::int64_t v = cur.index(k);
        if (v >= 0 && claim(bits, v, kHitBit)) hits[c].push_back(v);
      }
    });
    if (!hits_only && early_exit) {
      // The backward traversal never reaches the sensor's voxel: one miss for it (unless it is
      // hit), as any ray leaving it would give.
      const int ko[3] = {kernels::occ_floor(o[0]), kernels::occ_floor(o[1]),
                         kernels::occ_floor(o[2])};
      bool leaves = false;
      for (std::int64_t i = 0; i < m && !leaves; ++i)
        leaves = kernels::occ_floor(q1[3 * i]) != ko[0] ||
                 kernels::occ_floor(q1[3 * i + 1]) != ko[1] ||
                 kernels::occ_floor(q1[3 * i + 2]) != ko[2];
      const std::int64_t v = s.voxel_index(ko);
      if (leaves && v >= 0 && claim(bits, v, kMissBit)) misses[0].push_back(v);
    }
    BlockWindow win;
    std::vector<std::int32_t> win_table;
    const bool simd = !hits_only && !early_exit && block_window(s, o, q1, win, win_table);
    // a scratch set per task that can run at once
    if (simd)
      size_carve_pool(s, max_concurrent_tasks(chunks),
                      std::int64_t{win.n[0]} * win.n[1] * win.n[2]);
    if (!hits_only) {
      try {
        parallel_chunks(m, chunks, [&](int c, std::int64_t b, std::int64_t e) {
          if (simd) {
            SlotRelease<CarveLocal> r{&acquire_carve(s)};
            carve_rays(s, win, bits, *r.p, o, q1.data(), hit.data(), b, e, misses[c], overflow[c]);
            return;
          }
          BlockCursor cur{&s};
          std::vector<std::uint64_t> seen(early_exit ? 4096 : 0, ~std::uint64_t{0});
          std::vector<std::int64_t>& out = misses[c];
          auto visit = [&](const int k[3]) {
            const std::int64_t v = cur.index(k);
            if (v < 0) {
              if (!s.dense) overflow[c].insert(overflow[c].end(), {k[0], k[1], k[2]});
              return;
            }
            if (claim(bits, v, kMissBit)) out.push_back(v);
          };
          for (std::int64_t i = b; i < e; ++i) {
            if (hit[i] == 2) {
              const float* q = &q1[3 * i];
              const int ke[3] = {kernels::occ_floor(q[0]), kernels::occ_floor(q[1]),
                                 kernels::occ_floor(q[2])};
              const std::int64_t v = cur.index(ke);
              if (v >= 0 && claim(bits, v, kMissBit)) out.push_back(v);
            }
            kernels::OccDda dda;
            int k[3];
            if (!early_exit) {  // stores past the SIMD pass's 32-bit indices
              dda.init(o, &q1[3 * i]);
              while (dda.next(k)) visit(k);
              continue;
            }
            // Backwards from the end point; stop at the first voxel an earlier ray of this chunk
            // passed (a per-chunk cache over fixed chunks: independent of the threads).
            dda.init(&q1[3 * i], o);
            if (!dda.next(k)) continue;  // the ray's own end voxel
            int run = 0;
            while (dda.next(k)) {
              const std::uint64_t key = kernels::occ_pack_block(k[0], k[1], k[2]);
              const std::size_t slot = (key * 0x9E3779B97F4A7C15ull) >> 52;
              if (seen[slot] == key) {
                if (++run >= kEarlyExitRun) break;
                continue;
              }
              run = 0;
              seen[slot] = key;
              visit(k);
            }
          }
        });
        if (simd) merge_carve(s, win, bits, misses, overflow);
      } catch (...) {
        s.carve.slots.clear();  // (half-filled or half-merged sets: the pool starts from zero)
        throw;
      }
    }

    // 4. Sparse overflow (voxels of blocks the coarse pass did not reach): serial.
    if (!s.dense) {
      std::vector<BlockCollector> col(1);
      for (auto& ov : overflow)
        for (std::size_t j = 0; j < ov.size(); j += 3)
          col[0].add(s, static_cast<int>(ov[j]) >> kOccBlockShift,
                     static_cast<int>(ov[j + 1]) >> kOccBlockShift,
                     static_cast<int>(ov[j + 2]) >> kOccBlockShift);
      std::vector<std::uint64_t> keys;
      std::vector<std::int32_t> coords;
      merge_new_blocks(s, col, keys, coords);
      try {
        allocate_blocks(s, keys, coords);
      } catch (const Error&) {
        // Roll back: clear this update's scratch bits and drop its blocks.
        for (int c = 0; c < chunks; ++c) {
          clear_bits(bits, hits[c], blocks_before * kOccBlockVoxels);
          clear_bits(bits, misses[c], blocks_before * kOccBlockVoxels);
        }
        occupancy_give_back(s, mark, true);
        throw;
      }
      bits = s.bits.data();
      for (auto& ov : overflow)
        for (std::size_t j = 0; j < ov.size(); j += 3) {
          const int k[3] = {static_cast<int>(ov[j]), static_cast<int>(ov[j + 1]),
                            static_cast<int>(ov[j + 2])};
          const std::int64_t v = s.voxel_index(k);
          if (v >= 0 && claim(bits, v, kMissBit)) misses[0].push_back(v);
        }
    }
  } catch (const std::bad_alloc&) {
    throw out_of_memory();
  }

  // 5. One update per distinct voxel.
  OccupancyUpdateStats applied = apply_lists(s, hits, misses);
  stats.hit_voxels = applied.hit_voxels;
  stats.miss_voxels = applied.miss_voxels;
  stats.new_blocks = s.block_count() - blocks_before;
  return stats;
}

namespace {

/// The projective loop's camera and map constants.
struct Cam {
  float rcw[9], tcw[3], origin[3], voxel, fx, fy, cx, cy, band, max_range, far_depth;
  int rows, cols;
};

}  // namespace

OccupancyUpdateStats occupancy_projective(OccupancyStore& s, const float* depth_m, int rows,
                                          int cols, float fx, float fy, float cx, float cy,
                                          const float r_wc[9], const float t_wc[3], float band,
                                          float max_range, int pixel_stride) {
  OccupancyUpdateStats stats;
  const OccupancyMark mark = occupancy_mark(s);
  const std::int64_t blocks_before = mark.blocks;
  // Everything this update allocates comes before its first voxel changes: running out of memory
  // gives back the blocks it added (unobserved so far), allocating nothing, then kOutOfMemory.
  // (allocate_blocks reports its own failures with the store unchanged.)
  constexpr int kMaxChunks = 256;
  std::vector<std::int64_t> nh, nm, ns;
  try {
    nh.assign(kMaxChunks, 0);
    nm.assign(kMaxChunks, 0);
    ns.assign(kMaxChunks, 0);
    if (!s.dense) {
      // The blocks the rays of the (strided) pixels reach, up to the measured depth + band.
      std::vector<float> pts;
      for (std::int64_t v = 0; v < rows; v += pixel_stride)
        for (std::int64_t u = 0; u < cols; u += pixel_stride) {
          float d = depth_m[static_cast<std::int64_t>(v) * cols + u];
          if (!(d > 0.0f)) continue;
          if (max_range > 0.0f && d > max_range) d = max_range;
          d += band;
          float p[3];
          kernels::occ_backproject(static_cast<float>(u), static_cast<float>(v), d, fx, fy, cx, cy,
                                   r_wc, t_wc, p);
          pts.insert(pts.end(), p, p + 3);
        }
      const std::int64_t n = static_cast<std::int64_t>(pts.size() / 3);
      std::vector<float> q1(pts.size());
      std::vector<std::uint8_t> hit(n, 1);
      float o[3];
      if (!grid_point(s, t_wc, o)) return stats;
      std::int64_t m = 0;
      for (std::int64_t i = 0; i < n; ++i)
        if (grid_point(s, &pts[3 * i], &q1[3 * m])) ++m;
      q1.resize(3 * m);
      std::vector<float> q0v(o, o + 3);
      allocate_for_rays(s, q0v, q1, hit, m);
    }
  } catch (const std::bad_alloc&) {
    if (!s.dense && s.block_count() != blocks_before) occupancy_give_back(s, mark, false);
    throw Error(ErrorCode::kOutOfMemory,
                "occupancy update ran out of memory; no block or voxel changed");
  }
  // T_C_W from T_W_C.
  float rcw[9], tcw[3];
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) rcw[3 * a + b] = r_wc[3 * b + a];
  for (int a = 0; a < 3; ++a)
    tcw[a] = -(rcw[3 * a] * t_wc[0] + (rcw[3 * a + 1] * t_wc[1] + rcw[3 * a + 2] * t_wc[2]));
  const std::int64_t nb = s.block_count();
  float* L = s.log_odds.data();
  const kernels::OccModel m = s.model;
  // Blocks none of whose voxels can change are skipped (kernels::occ_projective_skip_block).
  float far_depth = 0.0f;
  for (std::int64_t i = 0; i < static_cast<std::int64_t>(rows) * cols; ++i)
    if (depth_m[i] > far_depth) far_depth = depth_m[i];  // (false for NaN)
  const int chunks =
      static_cast<int>(std::max<std::int64_t>(1, std::min<std::int64_t>(kMaxChunks, nb)));
  // (every chunk runs, also where oneTBB cannot start its task: never half an update)
  parallel_chunks_all(nb, chunks, [&](int ch, std::int64_t b0, std::int64_t b1) {
    // The loop's inputs as locals: the log-odds stores could alias captured floats, which the
    // compiler then reloads after every update.
    Cam local;
    std::copy(rcw, rcw + 9, local.rcw);
    std::copy(tcw, tcw + 3, local.tcw);
    std::copy(s.origin, s.origin + 3, local.origin);
    local.voxel = s.voxel;
    local.fx = fx, local.fy = fy, local.cx = cx, local.cy = cy;
    local.band = band, local.max_range = max_range, local.far_depth = far_depth;
    local.rows = rows, local.cols = cols;
    const kernels::OccModel mod = m;
    float* const Lc = L;
    const float* const dm = depth_m;
    const auto at = [dm, cc = local.cols](int r, int c) {
      return dm[static_cast<std::int64_t>(r) * cc + c];
    };
    std::int64_t hits = 0, misses = 0, skipped = 0;
    for (std::int64_t b = b0; b < b1; ++b) {
      int bc[3];
      s.block_of(b, bc);
      if (kernels::occ_projective_skip_block(bc, local.origin, local.voxel, local.rcw, local.tcw,
                                             local.fx, local.fy, local.cx, local.cy, local.rows,
                                             local.cols, local.band, local.far_depth)) {
        ++skipped;
        continue;
      }
      float* const lb = Lc + b * kOccBlockVoxels;
      for (int k = 0; k < kOccBlockVoxels; ++k) {
        int key[3];
        kernels::occ_voxel_key(bc[0], bc[1], bc[2], k, key);
        float c[3];
        kernels::occ_voxel_centre(local.origin, local.voxel, key, c);
        const int r =
            kernels::occ_projective(c, local.rcw, local.tcw, local.fx, local.fy, local.cx, local.cy,
                                    local.rows, local.cols, local.band, local.max_range, at);
        if (r == kernels::kOccHit) {
          lb[k] = kernels::occ_update(lb[k], mod.hit, mod.lmin, mod.lmax);
          ++hits;
        } else if (r == kernels::kOccMiss) {
          lb[k] = kernels::occ_update(lb[k], mod.miss, mod.lmin, mod.lmax);
          ++misses;
        }
      }
    }
    nh[ch] = hits;
    nm[ch] = misses;
    ns[ch] = skipped;
  });
  for (int c = 0; c < chunks; ++c) {
    stats.hit_voxels += nh[c];
    stats.miss_voxels += nm[c];
    stats.skipped_blocks += ns[c];
  }
  stats.new_blocks = s.block_count() - blocks_before;
  return stats;
}

namespace {

/// Back to the first `blocks` blocks: the arrays shrink to them and a sparse store's table is
/// rebuilt with `slots` slots (its size when it held them, no more than now). Without `exact`
/// the table's arrays are reused: allocates nothing. With it, a table grown since gets arrays of
/// exactly that size where they can be had.
void truncate_blocks(OccupancyStore& s, std::int64_t blocks, std::size_t slots, bool exact) {
  const std::size_t n = static_cast<std::size_t>(blocks);
  s.log_odds.resize(n * kOccBlockVoxels);
  s.bits.resize(n * kOccBlockWords);
  if (s.dense) return;
  s.block_keys.resize(n);
  s.block_coords.resize(3 * n);
  if (exact && s.table.bytes() != BlockHash::bytes_for(slots)) {
    try {  // a table of exactly `slots` slots (the arrays it grew into go)
      BlockHash t;
      t.reset(slots);
      for (std::int64_t b = 0; b < blocks; ++b)
        t.insert(s.block_keys[b], static_cast<std::int32_t>(b));
      s.table = std::move(t);
      return;
    } catch (const std::bad_alloc&) {  // then in the arrays it has
    }
  }
  s.table.reset(slots);
  for (std::int64_t b = 0; b < blocks; ++b)
    s.table.insert(s.block_keys[b], static_cast<std::int32_t>(b));
}

}  // namespace

OccupancyMark occupancy_mark(const OccupancyStore& s) {
  OccupancyMark mark;
  mark.blocks = s.block_count();
  mark.slots = s.table.slots();
  mark.caps[0] = s.log_odds.capacity();
  mark.caps[1] = s.bits.capacity();
  mark.caps[2] = s.block_keys.capacity();
  mark.caps[3] = s.block_coords.capacity();
  return mark;
}

void occupancy_give_back(OccupancyStore& s, const OccupancyMark& mark, bool exact) {
  truncate_blocks(s, mark.blocks, mark.slots, exact);
  if (!exact) return;
  try {  // each step leaves the store valid when it throws; what is done stays done
    restore_vector(s.log_odds, s.log_odds.size(), mark.caps[0]);
    restore_vector(s.bits, s.bits.size(), mark.caps[1]);
    restore_vector(s.block_keys, s.block_keys.size(), mark.caps[2]);
    restore_vector(s.block_coords, s.block_coords.size(), mark.caps[3]);
  } catch (const std::bad_alloc&) {
  }
}

OccupancySnapshot occupancy_snapshot(const OccupancyStore& s) {
  OccupancySnapshot snap;
  snap.mark = occupancy_mark(s);
  snap.log_odds = s.log_odds;
  return snap;
}

void occupancy_restore(OccupancyStore& s, const OccupancySnapshot& snap, bool exact) {
  occupancy_give_back(s, snap.mark, exact);
  std::copy(snap.log_odds.begin(), snap.log_odds.end(), s.log_odds.begin());
}

std::int64_t new_blocks_for_points(const OccupancyStore& s, const float* pts, std::int64_t n) {
  if (s.dense) return 0;
  BlockHash seen;
  std::int64_t count = 0;
  for (std::int64_t i = 0; i < n; ++i) {
    float q[3];
    if (!grid_point(s, pts + 3 * i, q)) continue;
    const int b[3] = {kernels::occ_floor(q[0]) >> kOccBlockShift,
                      kernels::occ_floor(q[1]) >> kOccBlockShift,
                      kernels::occ_floor(q[2]) >> kOccBlockShift};
    if (s.block_index(b[0], b[1], b[2]) >= 0) continue;
    count += seen.insert(kernels::occ_pack_block(b[0], b[1], b[2]), 0);
  }
  return count;
}

std::vector<float> depth_to_metres(const DepthImage& depth) {
  const int rows = static_cast<int>(depth.rows()), cols = static_cast<int>(depth.cols());
  std::vector<float> out(static_cast<std::size_t>(rows) * cols);
  const float scale = static_cast<float>(depth.depth_scale);
  parallel_for(
      rows,
      [&](std::int64_t v) {
        for (int u = 0; u < cols; ++u) {
          float d;
          if (!depth.u16.empty()) {
            const std::uint16_t r =
                depth.u16.data[v * depth.u16.strides[0] + u * depth.u16.strides[1]];
            d = (r == 0 || r == 65535) ? 0.0f : static_cast<float>(r) * scale;
          } else {
            d = depth.f32.data[v * depth.f32.strides[0] + u * depth.f32.strides[1]];
            if (!std::isfinite(d) || !(d > 0.0f)) d = 0.0f;
          }
          out[static_cast<std::size_t>(v) * cols + u] = d;
        }
      },
      8);
  return out;
}

std::vector<float> depth_to_points(const DepthImage& depth, const CameraIntrinsics& K,
                                   const Transform& T_W_C, int stride) {
  const std::vector<float> d = depth_to_metres(depth);
  const int rows = static_cast<int>(depth.rows()), cols = static_cast<int>(depth.cols());
  float r[9], t[3];
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) r[3 * a + b] = static_cast<float>(T_W_C.linear()(a, b));
    t[a] = static_cast<float>(T_W_C.translation()(a));
  }
  const float fx = static_cast<float>(K.fx), fy = static_cast<float>(K.fy),
              cx = static_cast<float>(K.cx), cy = static_cast<float>(K.cy);
  std::vector<float> pts;
  pts.reserve(3 * static_cast<std::size_t>(rows / stride + 1) *
              static_cast<std::size_t>(cols / stride + 1));  // (in size_t: no int overflow)
  for (std::int64_t v = 0; v < rows; v += stride)
    for (std::int64_t u = 0; u < cols; u += stride) {
      const float z = d[static_cast<std::size_t>(v) * cols + u];
      if (!(z > 0.0f)) continue;
      float p[3];
      kernels::occ_backproject(static_cast<float>(u), static_cast<float>(v), z, fx, fy, cx, cy, r,
                               t, p);
      pts.insert(pts.end(), p, p + 3);
    }
  return pts;
}

}  // namespace cpu
}  // namespace pilekit
