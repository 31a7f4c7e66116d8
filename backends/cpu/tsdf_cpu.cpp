// CPU backend of the TSDF volume: oneTBB over pixels (block marking), blocks (integration,
// meshing) and pixels (ray casting); the per-voxel math is kernels/tsdf.hpp.
#include "backends/cpu/tsdf_cpu.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <string>
#include <type_traits>

#include "backends/cpu/parallel_for.hpp"
#include "kernels/marching_cubes.hpp"
#include "pilekit/error.hpp"

namespace pilekit {
namespace cpu {

using kernels::kTsdfBlockVoxels;
using kernels::TsdfBlockRef;
using kernels::TsdfColor;
using kernels::TsdfLabel;
using kernels::TsdfVoxel;

namespace {
constexpr std::size_t kSparseChunkBlocks = 64;

int chunk_count(std::int64_t n) {
  return static_cast<int>(std::max<std::int64_t>(
      1, std::min<std::int64_t>(n, static_cast<std::int64_t>(thread_count()) * 8)));
}
}  // namespace

void TsdfStore::init(bool dense_storage, const int dims_blocks[3], bool color_on, bool labels_on) {
  dense = dense_storage;
  with_color = color_on;
  with_labels = labels_on;
  hash.clear();
  keys.clear();
  std::size_t n = 0, chunk = kSparseChunkBlocks;
  if (dense) {
    for (int a = 0; a < 3; ++a) nb[a] = dims_blocks[a];
    n = static_cast<std::size_t>(nb[0]) * nb[1] * nb[2];
    chunk = std::max<std::size_t>(n, 1);
  }
  tsdf = BlockPool<TsdfVoxel>(kTsdfBlockVoxels, chunk);
  color = BlockPool<TsdfColor>(kTsdfBlockVoxels, chunk);
  label = BlockPool<TsdfLabel>(kTsdfBlockVoxels, chunk);
  if (dense) {
    tsdf.resize(n);
    if (with_color) color.resize(n);
    if (with_labels) label.resize(n);
    keys.resize(n);
    for (int x = 0; x < nb[0]; ++x)
      for (int y = 0; y < nb[1]; ++y)
        for (int z = 0; z < nb[2]; ++z)
          keys[(static_cast<std::size_t>(x) * nb[1] + y) * nb[2] + z] =
              kernels::tsdf_block_key(x, y, z);
  }
}

std::int64_t TsdfStore::find(int bx, int by, int bz) const {
  if (dense) {
    if (bx < 0 || by < 0 || bz < 0 || bx >= nb[0] || by >= nb[1] || bz >= nb[2]) return -1;
    return (static_cast<std::int64_t>(bx) * nb[1] + by) * nb[2] + bz;
  }
  if (bx < -kernels::kTsdfBlockLimit || bx >= kernels::kTsdfBlockLimit ||
      by < -kernels::kTsdfBlockLimit || by >= kernels::kTsdfBlockLimit ||
      bz < -kernels::kTsdfBlockLimit || bz >= kernels::kTsdfBlockLimit)
    return -1;
  return hash.find(kernels::tsdf_block_key(bx, by, bz));
}

TsdfBlockRef TsdfStore::ref(std::int64_t id) {
  TsdfBlockRef r;
  r.tsdf = tsdf.block(static_cast<std::size_t>(id));
  r.color = with_color ? color.block(static_cast<std::size_t>(id)) : nullptr;
  r.label = with_labels ? label.block(static_cast<std::size_t>(id)) : nullptr;
  kernels::tsdf_key_to_block(keys[static_cast<std::size_t>(id)], r.b);
  return r;
}

namespace {

// Sorts keys ascending (the order std::sort gives): least significant digit first, 8-bit digits,
// skipping the digits every key shares (a frame's block keys differ in a few low bits of each
// coordinate). About 35k keys a frame at 5 mm, where std::sort took ~5 % of the integration.
void radix_sort(std::vector<std::uint64_t>& keys) {
  const std::size_t n = keys.size();
  if (n < 2) return;
  std::vector<std::size_t> count(8 * 256, 0);  // (size_t: 2^32 keys wrapped 32-bit counts)
  for (const std::uint64_t k : keys)
    for (int d = 0; d < 8; ++d) ++count[256 * d + ((k >> (8 * d)) & 255)];
  std::vector<std::uint64_t> tmp(n);
  std::uint64_t* src = keys.data();
  std::uint64_t* dst = tmp.data();
  for (int d = 0; d < 8; ++d) {
    std::size_t* c = &count[256 * d];
    if (c[(src[0] >> (8 * d)) & 255] == n) continue;  // every key has this digit
    std::size_t sum = 0;
    for (int b = 0; b < 256; ++b) {
      const std::size_t v = c[b];
      c[b] = sum;
      sum += v;
    }
    for (std::size_t i = 0; i < n; ++i) dst[c[(src[i] >> (8 * d)) & 255]++] = src[i];
    std::swap(src, dst);
  }
  if (src != keys.data()) std::copy(src, src + n, keys.data());
}

template <typename DepthT>
std::vector<std::uint64_t> touched_blocks(const TsdfStore& store, const kernels::TsdfFrameParams& p,
                                          ImageView<const DepthT> depth) {
  // rows 0, s, 2s, ... (the pixels of a row likewise, in tsdf_row_blocks)
  const std::int64_t s = p.block_stride;
  const std::int64_t rows = (depth.shape[0] + s - 1) / s, cols = depth.shape[1];
  const int chunks = chunk_count(rows);
  std::vector<std::vector<std::uint64_t>> parts(chunks);
  parallel_chunks(rows, chunks, [&](int c, std::int64_t r0, std::int64_t r1) {
    constexpr int kCache = 1024;
    std::uint64_t cache[kCache];
    std::fill(cache, cache + kCache, BlockHash::kEmpty);
    std::vector<std::uint64_t>& out = parts[c];
    thread_local TsdfRowMemo memo;  // reused: no allocation per frame
    memo.v = TsdfRowMemo::kNoRow;
    for (std::int64_t v = r0 * s; v < r1 * s; v += s) {
      const DepthT* row = depth.data + v * depth.strides[0];
      tsdf_row_blocks(p, row, static_cast<int>(v), static_cast<int>(cols),
                      store.dense ? store.nb : nullptr, cache, kCache - 1, out, &memo);
    }
  });
  std::size_t total = 0;
  for (const auto& v : parts) total += v.size();
  std::vector<std::uint64_t> keys;
  keys.reserve(total);
  for (const auto& v : parts) keys.insert(keys.end(), v.begin(), v.end());
  radix_sort(keys);
  keys.erase(std::unique(keys.begin(), keys.end()), keys.end());
  return keys;
}

template <typename DepthT>
void update(TsdfStore& store, const kernels::TsdfFrameParams& p, const TsdfFrame& f,
            ImageView<const DepthT> depth, const std::vector<std::int64_t>& ids, int sign) {
  std::vector<TsdfBlockRef> refs;
  refs.reserve(ids.size());
  for (const std::int64_t id : ids)
    if (id >= 0) refs.push_back(store.ref(id));
  const auto fd = kernels::tsdf_frame_data<DepthT>(depth, f.color, f.labels);
  // 16-bit depth integrates from metres converted once per frame (kernels::tsdf_depth_value, so
  // the same values; the float path below reads them with one gather per vector of voxels)
  kernels::TsdfFrameData<float> fm{};
  std::unique_ptr<float[]> metres;  // (not zero-filled first: every value is written)
  if constexpr (std::is_same<DepthT, std::uint16_t>::value) {
    if (sign > 0 && !refs.empty()) {
      const std::int64_t rows = depth.shape[0], cols = depth.shape[1];
      metres.reset(new float[static_cast<std::size_t>(rows * cols)]);
      parallel_for(
          rows,
          [&](std::int64_t v) {
            const DepthT* row = depth.data + v * depth.strides[0];
            tsdf_depth_metres(row, cols, p.depth_scale,  // (rows are contiguous)
                              &metres[static_cast<std::size_t>(v * cols)]);
          },
          16);
      fm.depth = metres.get();
      fm.depth_stride = cols;
      fm.color = fd.color;
      fm.color_stride_row = fd.color_stride_row;
      fm.color_stride_col = fd.color_stride_col;
      fm.color_stride_ch = fd.color_stride_ch;
      fm.labels = fd.labels;
      fm.labels_stride = fd.labels_stride;
    }
  }
  // (every block runs, also where oneTBB cannot start a task: never half a frame)
  parallel_for_all(
      static_cast<std::int64_t>(refs.size()),
      [&](std::int64_t i) {
        const TsdfBlockRef& r = refs[static_cast<std::size_t>(i)];
        if (sign > 0) {  // vectors over the block's voxels
          // a task runs consecutive indices: the next block is most often i + 1's
          const std::size_t n = static_cast<std::size_t>(i) + 1;
          const TsdfVoxel* next = n < refs.size() ? refs[n].tsdf : nullptr;
          if constexpr (std::is_same<DepthT, float>::value)
            tsdf_integrate_block(p, fd, r, next);
          else
            tsdf_integrate_block(p, fm, r, next);  // (the metres of the 16-bit frame)
          return;
        }
        for (int l = 0; l < kTsdfBlockVoxels; ++l) kernels::tsdf_update_voxel(p, fd, r, l, sign);
      },
      4);
}

// Voxel lookup by global index for the read kernels; caches the last block.
struct StoreAccessor {
  const TsdfStore* s;
  mutable int cb[3] = {0x7fffffff, 0, 0};
  mutable const TsdfVoxel* cp = nullptr;
  const TsdfVoxel* voxel(int ix, int iy, int iz) const {
    const int bx = ix >> 3, by = iy >> 3, bz = iz >> 3;
    if (bx != cb[0] || by != cb[1] || bz != cb[2]) {
      const std::int64_t id = s->find(bx, by, bz);
      cp = id < 0 ? nullptr : s->tsdf.block(static_cast<std::size_t>(id));
      cb[0] = bx;
      cb[1] = by;
      cb[2] = bz;
    }
    return cp == nullptr ? nullptr : cp + ((ix & 7) << 6) + ((iy & 7) << 3) + (iz & 7);
  }
  std::int64_t block_id(int ix, int iy, int iz) const { return s->find(ix >> 3, iy >> 3, iz >> 3); }
};

const kernels::McTable& mc_table() {
  static const kernels::McTable table = [] {
    kernels::McTable t;
    kernels::mc_build_table(&t);
    return t;
  }();
  return table;
}

int local_index(int lx, int ly, int lz) { return (lx << 6) | (ly << 3) | lz; }

// Set bits of a byte (inline: without -mpopcnt, __builtin_popcount is a libgcc call).
inline int pop8(std::uint8_t v) {
  v = static_cast<std::uint8_t>(v - ((v >> 1) & 0x55));
  v = static_cast<std::uint8_t>((v & 0x33) + ((v >> 2) & 0x33));
  return (v + (v >> 4)) & 0x0f;
}

}  // namespace

std::vector<std::uint64_t> tsdf_touched_blocks(const TsdfStore& store,
                                               const kernels::TsdfFrameParams& p,
                                               const TsdfFrame& frame) {
  if (!frame.depth.u16.empty()) return touched_blocks(store, p, frame.depth.u16);
  return touched_blocks(store, p, frame.depth.f32);
}

std::int64_t tsdf_find_blocks(const TsdfStore& store, const std::vector<std::uint64_t>& keys,
                              std::vector<std::int64_t>& ids) {
  ids.resize(keys.size());
  std::atomic<std::int64_t> missing{0};
  parallel_chunks(static_cast<std::int64_t>(keys.size()),
                  chunk_count(static_cast<std::int64_t>(keys.size()) / 256),
                  [&](int, std::int64_t i0, std::int64_t i1) {
                    std::int64_t m = 0;
                    for (std::int64_t i = i0; i < i1; ++i) {
                      const std::uint64_t k = keys[static_cast<std::size_t>(i)];
                      std::int64_t id;
                      if (store.dense) {
                        int b[3];
                        kernels::tsdf_key_to_block(k, b);
                        id = store.find(b[0], b[1], b[2]);
                      } else {
                        id = store.hash.find(k);  // (a key out of range is in no table)
                      }
                      ids[static_cast<std::size_t>(i)] = id;
                      m += id < 0;
                    }
                    missing.fetch_add(m, std::memory_order_relaxed);
                  });
  return missing.load();
}

void tsdf_allocate(TsdfStore& store, const std::vector<std::uint64_t>& keys,
                   std::vector<std::int64_t>& ids, std::int64_t missing) {
  if (store.dense || missing <= 0) return;
  std::size_t n = store.keys.size();
  const std::size_t fresh = static_cast<std::size_t>(missing);
  const std::size_t total = n + fresh;
  // Allocate everything first: a failed allocation gives back what this call added to the pools
  // (the hash and the key list only reserve, which leaves their contents as they were).
  const TsdfStoreMark mark = tsdf_mark(store);
  try {
    store.keys.reserve(total);
    store.hash.reserve(total);
    store.tsdf.resize(total);
    if (store.with_color) store.color.resize(total);
    if (store.with_labels) store.label.resize(total);
  } catch (...) {
    tsdf_give_back(store, mark);
    throw;
  }
  for (std::size_t i = 0; i < keys.size(); ++i) {
    if (ids[i] >= 0) continue;
    store.hash.insert(keys[i], static_cast<std::int32_t>(n));
    store.keys.push_back(keys[i]);
    ids[i] = static_cast<std::int64_t>(n++);
  }
}

TsdfStoreMark tsdf_mark(const TsdfStore& store) {
  TsdfStoreMark m;
  m.blocks = store.keys.size();
  m.pool_blocks[0] = store.tsdf.size();
  m.pool_blocks[1] = store.color.size();
  m.pool_blocks[2] = store.label.size();
  m.chunks[0] = store.tsdf.chunk_count();
  m.chunks[1] = store.color.chunk_count();
  m.chunks[2] = store.label.chunk_count();
  m.slots = store.hash.slots();
  return m;
}

void tsdf_give_back(TsdfStore& store, const TsdfStoreMark& mark) {
  store.tsdf.shrink_to(mark.pool_blocks[0], mark.chunks[0]);
  store.color.shrink_to(mark.pool_blocks[1], mark.chunks[1]);
  store.label.shrink_to(mark.pool_blocks[2], mark.chunks[2]);
  if (store.keys.size() == mark.blocks) return;
  store.keys.resize(mark.blocks);
  store.hash.reset(mark.slots);
  for (std::size_t b = 0; b < mark.blocks; ++b)
    store.hash.insert(store.keys[b], static_cast<std::int32_t>(b));
}

void tsdf_allocate(TsdfStore& store, const std::vector<std::uint64_t>& keys) {
  if (store.dense) return;
  std::vector<std::int64_t> ids;
  const std::int64_t missing = tsdf_find_blocks(store, keys, ids);
  tsdf_allocate(store, keys, ids, missing);
}

void tsdf_update(TsdfStore& store, const kernels::TsdfFrameParams& p, const TsdfFrame& frame,
                 const std::vector<std::int64_t>& ids, int sign) {
  if (!frame.depth.u16.empty())
    update(store, p, frame, frame.depth.u16, ids, sign);
  else
    update(store, p, frame, frame.depth.f32, ids, sign);
}

void tsdf_clear_box(TsdfStore& store, const kernels::TsdfIndexBox& box) {
  parallel_for_all(
      store.block_count(),
      [&](std::int64_t id) {
        TsdfBlockRef r = store.ref(id);
        for (int a = 0; a < 3; ++a)
          if (r.b[a] * 8 + 7 < box.lo[a] || r.b[a] * 8 > box.hi[a])
            return;  // the block misses the box
        for (int l = 0; l < kTsdfBlockVoxels; ++l) {
          const int ix = r.b[0] * 8 + (l >> 6), iy = r.b[1] * 8 + ((l >> 3) & 7),
                    iz = r.b[2] * 8 + (l & 7);
          if (!kernels::tsdf_voxel_in_box(ix, iy, iz, box)) continue;
          r.tsdf[l] = TsdfVoxel{0.0f, 0.0f};
          if (r.color) r.color[l] = TsdfColor{0.0f, 0.0f, 0.0f};
          if (r.label) r.label[l] = TsdfLabel{0, 0};
        }
      },
      4);
}

TsdfMesh tsdf_extract_mesh(const TsdfStore& store, const kernels::TsdfGridParams& g,
                           const double world_origin[3]) {
  const kernels::McTable& table = mc_table();
  const std::int64_t nblocks = store.block_count();
  // deterministic order: blocks by key
  std::vector<std::int64_t> order(static_cast<std::size_t>(nblocks));
  for (std::int64_t i = 0; i < nblocks; ++i) order[static_cast<std::size_t>(i)] = i;
  if (!store.dense)
    std::sort(order.begin(), order.end(), [&](std::int64_t a, std::int64_t b) {
      return store.keys[static_cast<std::size_t>(a)] < store.keys[static_cast<std::size_t>(b)];
    });
  // neighbours: nbr[id * 8 + (dx | dy << 1 | dz << 2)]
  std::vector<std::int64_t> nbr(static_cast<std::size_t>(nblocks) * 8);
  parallel_for(nblocks, [&](std::int64_t id) {
    int b[3];
    kernels::tsdf_key_to_block(store.keys[static_cast<std::size_t>(id)], b);
    for (int k = 0; k < 8; ++k)
      nbr[static_cast<std::size_t>(id * 8 + k)] =
          store.find(b[0] + (k & 1), b[1] + ((k >> 1) & 1), b[2] + ((k >> 2) & 1));
  });
  const std::size_t nvox = static_cast<std::size_t>(nblocks) * kTsdfBlockVoxels;
  std::vector<std::uint8_t> used(nvox, 0);
  std::vector<std::int32_t> vbase(nvox, 0);
  std::vector<std::int64_t> tri_count(static_cast<std::size_t>(nblocks), 0),
      vert_count(static_cast<std::size_t>(nblocks), 0);

  // corner voxel of a cell: local coordinates in 0..8 relative to block `id`
  auto corner = [&](std::int64_t id, int lx, int ly, int lz, std::int64_t* out_id,
                    int* out_local) -> const TsdfVoxel* {
    const int k = (lx >> 3) | ((ly >> 3) << 1) | ((lz >> 3) << 2);
    const std::int64_t nid = k == 0 ? id : nbr[static_cast<std::size_t>(id * 8 + k)];
    if (nid < 0) return nullptr;
    const int l = local_index(lx & 7, ly & 7, lz & 7);
    if (out_id) *out_id = nid;
    if (out_local) *out_local = l;
    return store.tsdf.block(static_cast<std::size_t>(nid)) + l;
  };
  // corner tests of every block, per column along z (one bit per voxel)
  std::vector<std::uint8_t> col_obs(static_cast<std::size_t>(nblocks) * 64),
      col_neg(static_cast<std::size_t>(nblocks) * 64);
  parallel_for(
      nblocks,
      [&](std::int64_t id) {
        tsdf_column_masks(store.tsdf.block(static_cast<std::size_t>(id)),
                          &col_obs[static_cast<std::size_t>(id) * 64],
                          &col_neg[static_cast<std::size_t>(id) * 64]);
      },
      16);
  // Marching-cubes index of every cell of block `id` (0 where a corner is missing or unobserved,
  // and for cells without a sign change, which the passes skip): the 9 x 9 corner columns of
  // 9 bits (this block and its +x, +y, +z neighbours) from the column masks.
  auto block_cubes = [&](std::int64_t id, std::uint8_t* cubes) {
    std::int64_t nid[8];
    for (int k = 0; k < 8; ++k) nid[k] = k == 0 ? id : nbr[static_cast<std::size_t>(id * 8 + k)];
    std::uint16_t obs[9][9], neg[9][9];
    for (int x = 0; x < 9; ++x)
      for (int y = 0; y < 9; ++y) {
        const int kxy = (x >> 3) | ((y >> 3) << 1);
        const std::size_t c = static_cast<std::size_t>(((x & 7) << 3) | (y & 7));
        std::uint16_t o = 0, n = 0;
        if (nid[kxy] >= 0) {
          o = col_obs[static_cast<std::size_t>(nid[kxy]) * 64 + c];
          n = col_neg[static_cast<std::size_t>(nid[kxy]) * 64 + c];
        }
        if (nid[kxy | 4] >= 0) {  // z = 8: voxel 0 of the +z neighbour's column
          o = static_cast<std::uint16_t>(o | ((col_obs[static_cast<std::size_t>(nid[kxy | 4]) * 64 + c] & 1u) << 8));
          n = static_cast<std::uint16_t>(n | ((col_neg[static_cast<std::size_t>(nid[kxy | 4]) * 64 + c] & 1u) << 8));
        }
        obs[x][y] = o;
        neg[x][y] = n;
      }
    std::fill(cubes, cubes + kTsdfBlockVoxels, std::uint8_t{0});
    for (int lx = 0; lx < 8; ++lx)
      for (int ly = 0; ly < 8; ++ly) {
        // the cell at z has corners z and z + 1 of the four columns (lx + dx, ly + dy)
        const unsigned o = obs[lx][ly] & obs[lx + 1][ly] & obs[lx][ly + 1] & obs[lx + 1][ly + 1];
        const unsigned n0 = neg[lx][ly], n1 = neg[lx + 1][ly], n2 = neg[lx][ly + 1],
                       n3 = neg[lx + 1][ly + 1];
        const unsigned all = n0 & n1 & n2 & n3, any = n0 | n1 | n2 | n3;
        // cells with every corner observed and a sign change (index not 0 or 255)
        unsigned live = (o & (o >> 1)) & (any | (any >> 1)) & ~(all & (all >> 1)) & 0xffu;
        while (live) {
          const int z = __builtin_ctz(live);
          live &= live - 1;
          const unsigned c = ((n0 >> z) & 1) | (((n1 >> z) & 1) << 1) | (((n2 >> z) & 1) << 2) |
                             (((n3 >> z) & 1) << 3) | (((n0 >> (z + 1)) & 1) << 4) |
                             (((n1 >> (z + 1)) & 1) << 5) | (((n2 >> (z + 1)) & 1) << 6) |
                             (((n3 >> (z + 1)) & 1) << 7);
          cubes[local_index(lx, ly, z)] = static_cast<std::uint8_t>(c);
        }
      }
  };
  std::vector<std::uint8_t> cubes(nvox);

  // pass 1: triangles per block, mark the cell edges that carry a vertex (owner = lower corner)
  parallel_for(
      nblocks,
      [&](std::int64_t id) {
        std::int64_t tris = 0;
        std::uint8_t* cb = cubes.data() + static_cast<std::size_t>(id) * kTsdfBlockVoxels;
        block_cubes(id, cb);
        for (int l = 0; l < kTsdfBlockVoxels; ++l) {
          const int lx = l >> 6, ly = (l >> 3) & 7, lz = l & 7;
          const int c = cb[l];
          if (c == 0 || c == 255) continue;
          for (int j = 0; table.tri[c][j] >= 0; ++j) {
            const int e = table.tri[c][j];
            const int a = kernels::mc_edge_corner(e, 0);
            std::int64_t oid = 0;
            int ol = 0;
            corner(id, lx + (a & 1), ly + ((a >> 1) & 1), lz + ((a >> 2) & 1), &oid, &ol);
            // An edge is marked by every triangle of up to four cells that uses it: a relaxed
            // load first skips the locked OR (the costly part of this pass) when it is set.
            std::uint8_t* u = &used[static_cast<std::size_t>(oid) * kTsdfBlockVoxels + ol];
            const auto bit = static_cast<std::uint8_t>(1u << (e >> 2));
            if (!(__atomic_load_n(u, __ATOMIC_RELAXED) & bit))
              __atomic_fetch_or(u, bit, __ATOMIC_RELAXED);
            if (j % 3 == 0) ++tris;
          }
        }
        tri_count[static_cast<std::size_t>(id)] = tris;
      },
      4);
  parallel_for(
      nblocks,
      [&](std::int64_t id) {
        std::int64_t n = 0;
        const std::uint8_t* u = used.data() + static_cast<std::size_t>(id) * kTsdfBlockVoxels;
        for (int l = 0; l < kTsdfBlockVoxels; ++l) n += pop8(u[l]);
        vert_count[static_cast<std::size_t>(id)] = n;
      },
      16);
  std::vector<std::int64_t> vstart(static_cast<std::size_t>(nblocks)),
      tstart(static_cast<std::size_t>(nblocks));
  std::int64_t nv = 0, nt = 0;
  for (std::int64_t id : order) {
    vstart[static_cast<std::size_t>(id)] = nv;
    tstart[static_cast<std::size_t>(id)] = nt;
    nv += vert_count[static_cast<std::size_t>(id)];
    nt += tri_count[static_cast<std::size_t>(id)];
  }
  // the mesh's indices are int32 (found by a review: beyond 2^31 - 1 vertices they wrapped)
  if (nv > std::numeric_limits<std::int32_t>::max() ||
      nt > std::numeric_limits<std::int32_t>::max() / 3)
    throw Error(ErrorCode::kResourceLimit,
                "extract_mesh: " + std::to_string(nv) + " vertices and " + std::to_string(nt) +
                    " triangles; a mesh holds at most 2^31 - 1 vertices and (2^31 - 1) / 3 "
                    "triangles (int32 indices)");
  TsdfMesh mesh;
  mesh.vertices.resize(static_cast<std::size_t>(nv) * 3);
  mesh.normals.assign(static_cast<std::size_t>(nv) * 3, 0.0f);
  if (store.with_color) mesh.colors.resize(static_cast<std::size_t>(nv) * 3);
  if (store.with_labels) mesh.labels.resize(static_cast<std::size_t>(nv));
  mesh.triangles.resize(static_cast<std::size_t>(nt) * 3);

  // pass 2: vertices
  parallel_for(
      nblocks,
      [&](std::int64_t id) {
        std::int64_t v = vstart[static_cast<std::size_t>(id)];
        int b[3];
        kernels::tsdf_key_to_block(store.keys[static_cast<std::size_t>(id)], b);
        const std::size_t base = static_cast<std::size_t>(id) * kTsdfBlockVoxels;
        for (int l = 0; l < kTsdfBlockVoxels; ++l) {
          vbase[base + l] = static_cast<std::int32_t>(v);
          const std::uint8_t m = used[base + l];
          if (m == 0) continue;
          const int lx = l >> 6, ly = (l >> 3) & 7, lz = l & 7;
          const TsdfVoxel& v0 = store.tsdf.block(static_cast<std::size_t>(id))[l];
          for (int axis = 0; axis < 3; ++axis) {
            if (!((m >> axis) & 1)) continue;
            std::int64_t oid = 0;
            int ol = 0;
            const TsdfVoxel* v1 =
                corner(id, lx + (axis == 0), ly + (axis == 1), lz + (axis == 2), &oid, &ol);
            const float t = kernels::mc_edge_t(v0.tsdf, v1->tsdf);
            const int gi[3] = {b[0] * 8 + lx, b[1] * 8 + ly, b[2] * 8 + lz};
            float* out = &mesh.vertices[static_cast<std::size_t>(v) * 3];
            for (int a = 0; a < 3; ++a) {
              float local = g.origin[a] + (static_cast<float>(gi[a]) + 0.5f) * g.voxel_size;
              if (a == axis) local += t * g.voxel_size;
              out[a] = static_cast<float>(world_origin[a] + static_cast<double>(local));
            }
            if (store.with_color) {
              const TsdfColor& c0 = store.color.block(static_cast<std::size_t>(id))[l];
              const TsdfColor& c1 = store.color.block(static_cast<std::size_t>(oid))[ol];
              const float c[3] = {c0.r + t * (c1.r - c0.r), c0.g + t * (c1.g - c0.g),
                                  c0.b + t * (c1.b - c0.b)};
              for (int a = 0; a < 3; ++a)
                mesh.colors[static_cast<std::size_t>(v) * 3 + a] =
                    static_cast<std::uint8_t>(std::min(255.0f, std::max(0.0f, c[a] + 0.5f)));
            }
            if (store.with_labels) {
              mesh.labels[static_cast<std::size_t>(v)] =
                  t < 0.5f ? store.label.block(static_cast<std::size_t>(id))[l].label
                           : store.label.block(static_cast<std::size_t>(oid))[ol].label;
            }
            ++v;
          }
        }
      },
      4);
  // pass 3: triangles
  parallel_for(
      nblocks,
      [&](std::int64_t id) {
        std::int64_t t = tstart[static_cast<std::size_t>(id)] * 3;
        const std::uint8_t* cb = cubes.data() + static_cast<std::size_t>(id) * kTsdfBlockVoxels;
        for (int l = 0; l < kTsdfBlockVoxels; ++l) {
          const int lx = l >> 6, ly = (l >> 3) & 7, lz = l & 7;
          const int c = cb[l];
          if (c == 0 || c == 255) continue;
          for (int j = 0; table.tri[c][j] >= 0; ++j) {
            const int e = table.tri[c][j];
            const int a = kernels::mc_edge_corner(e, 0), axis = e >> 2;
            std::int64_t oid = 0;
            int ol = 0;
            corner(id, lx + (a & 1), ly + ((a >> 1) & 1), lz + ((a >> 2) & 1), &oid, &ol);
            const std::size_t o = static_cast<std::size_t>(oid) * kTsdfBlockVoxels + ol;
            mesh.triangles[static_cast<std::size_t>(t++)] =
                vbase[o] + pop8(static_cast<std::uint8_t>(used[o] & ((1u << axis) - 1)));
          }
        }
      },
      4);
  // area-weighted vertex normals (serial: each vertex sums its triangles in triangle order)
  for (std::int64_t i = 0; i < nt; ++i) {
    const std::int32_t* tri = &mesh.triangles[static_cast<std::size_t>(i) * 3];
    const float* p0 = &mesh.vertices[static_cast<std::size_t>(tri[0]) * 3];
    const float* p1 = &mesh.vertices[static_cast<std::size_t>(tri[1]) * 3];
    const float* p2 = &mesh.vertices[static_cast<std::size_t>(tri[2]) * 3];
    const float e1[3] = {p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]};
    const float e2[3] = {p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]};
    const float n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2],
                        e1[0] * e2[1] - e1[1] * e2[0]};
    for (int k = 0; k < 3; ++k)
      for (int a = 0; a < 3; ++a) mesh.normals[static_cast<std::size_t>(tri[k]) * 3 + a] += n[a];
  }
  parallel_for(nv, [&](std::int64_t i) {
    float* n = &mesh.normals[static_cast<std::size_t>(i) * 3];
    const float len = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    if (len > 0.0f)
      for (int a = 0; a < 3; ++a) n[a] /= len;
  });
  return mesh;
}

TsdfRendering tsdf_raycast(const TsdfStore& store, const kernels::TsdfGridParams& g,
                           const CameraIntrinsics& K, const float r_wc[9], const float t_wc[3],
                           int rows, int cols, float min_depth, float max_depth) {
  TsdfRendering out;
  out.rows = rows;
  out.cols = cols;
  const std::size_t n = static_cast<std::size_t>(rows) * cols;
  out.depth.assign(n, 0.0f);
  out.normals.assign(n * 3, 0.0f);
  if (store.with_color) out.colors.assign(n * 3, 0);
  if (store.with_labels) out.labels.assign(n, 0);
  const float fx = static_cast<float>(K.fx), fy = static_cast<float>(K.fy),
              cx = static_cast<float>(K.cx), cy = static_cast<float>(K.cy);
  // the box of the allocated blocks: rays are cast only where it is
  if (store.block_count() == 0) return out;
  int bmin[3], bmax[3];
  if (store.dense) {
    for (int a = 0; a < 3; ++a) bmin[a] = 0, bmax[a] = store.nb[a];
  } else {
    for (int a = 0; a < 3; ++a)
      bmin[a] = kernels::kTsdfBlockLimit, bmax[a] = -kernels::kTsdfBlockLimit;
    for (const std::uint64_t key : store.keys) {
      int b[3];
      kernels::tsdf_key_to_block(key, b);
      for (int a = 0; a < 3; ++a)
        bmin[a] = std::min(bmin[a], b[a]), bmax[a] = std::max(bmax[a], b[a] + 1);
    }
  }
  float lo[3], hi[3];
  kernels::tsdf_block_box(g, bmin, bmax, lo, hi);
  parallel_for(
      rows,
      [&](std::int64_t v) {
        StoreAccessor acc{&store};
        for (int u = 0; u < cols; ++u) {
          const float rc[3] = {(static_cast<float>(u) - cx) / fx, (static_cast<float>(v) - cy) / fy,
                               1.0f};
          const float len = std::sqrt(rc[0] * rc[0] + rc[1] * rc[1] + 1.0f);
          float d[3];
          for (int a = 0; a < 3; ++a)
            d[a] = (r_wc[3 * a] * rc[0] + r_wc[3 * a + 1] * rc[1] + r_wc[3 * a + 2]) / len;
          kernels::TsdfHit hit;
          float t0 = min_depth * len, t1 = max_depth * len;
          if (!kernels::tsdf_clip_ray(t_wc, d, lo, hi, &t0, &t1) ||
              !kernels::tsdf_cast_ray(g, acc, t_wc, d, t0, t1, &hit))
            continue;
          const std::size_t i = static_cast<std::size_t>(v) * cols + u;
          out.depth[i] = hit.t / len;
          for (int a = 0; a < 3; ++a) out.normals[i * 3 + a] = hit.n[a];
          const std::int64_t id = acc.block_id(hit.voxel[0], hit.voxel[1], hit.voxel[2]);
          if (id < 0) continue;
          const int l = local_index(hit.voxel[0] & 7, hit.voxel[1] & 7, hit.voxel[2] & 7);
          if (store.with_color) {
            const TsdfColor& c = store.color.block(static_cast<std::size_t>(id))[l];
            const float cc[3] = {c.r, c.g, c.b};
            for (int a = 0; a < 3; ++a)
              out.colors[i * 3 + a] =
                  static_cast<std::uint8_t>(std::min(255.0f, std::max(0.0f, cc[a] + 0.5f)));
          }
          if (store.with_labels)
            out.labels[i] = store.label.block(static_cast<std::size_t>(id))[l].label;
        }
      },
      1);
  return out;
}

}  // namespace cpu
}  // namespace pilekit
