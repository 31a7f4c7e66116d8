// OccupancyMap save/load. File layout (little-endian), version 1:
//   magic "PKOCCM\r\n" (8 bytes), u32 version, u32 header bytes (from the start, = 128),
//   u32 storage (0 dense, 1 block-sparse), u32 flags (0),
//   f64 voxel_size, origin[3], prob_hit, prob_miss, clamp_min, clamp_max, occupied_threshold,
//   i32 dense_dims[3] (as configured, before rounding up to blocks), u32 0,
//   u64 block count, zero padding to 128 bytes;
//   per block (block-sparse: every allocated block; dense: every block with an observed voxel),
//   in increasing (bx, by, bz) order: i32 bx, by, bz, u32 0,
//   512 x f32 log-odds in the store's order within the block (x, then y, then z fastest; NaN:
//   unknown);
//   u32 CRC-32 (IEEE) of every byte before it.
// Writes go through detail::write_file_atomically (api/src/file_io.hpp), as TSDF volumes do.
#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "api/src/file_io.hpp"
#include "api/src/occupancy_cuda_emulated.hpp"
#include "api/src/occupancy_impl.hpp"
#include "api/src/validate.hpp"
#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/occupancy_cuda.hpp"
#endif

namespace pilekit {

using detail::fail;
using detail::str;

namespace {

constexpr char kMagic[8] = {'P', 'K', 'O', 'C', 'C', 'M', '\r', '\n'};
constexpr std::uint32_t kVersion = 1;
constexpr std::size_t kHeaderBytes = 128;
constexpr std::size_t kBlockVoxels = static_cast<std::size_t>(kernels::kOccBlockVoxels);
constexpr std::size_t kBlockBytes = 16 + kBlockVoxels * sizeof(float);
// Block coordinates of keys within |i| < 2^20 (kernels::kOccMaxKey).
constexpr int kBlockLimit = kernels::kOccMaxKey >> kernels::kOccBlockShift;

using detail::get_bytes;
using detail::put_bytes;

std::vector<unsigned char> serialize(const OccupancyMapConfig& c, const cpu::OccupancyStore& s) {
  const std::int64_t nb = s.block_count();
  std::vector<std::array<int, 3>> coords;
  std::vector<std::int64_t> ids;
  for (std::int64_t b = 0; b < nb; ++b) {
    const float* l = &s.log_odds[static_cast<std::size_t>(b) * kBlockVoxels];
    // (a sparse map keeps its unobserved blocks too: the projective mode updates every allocated
    // block in view, so the loaded map must have the same blocks to update as the saved one)
    if (s.dense && std::all_of(l, l + kBlockVoxels, [](float v) { return std::isnan(v); }))
      continue;
    std::array<int, 3> bc;
    s.block_of(b, bc.data());
    coords.push_back(bc);
    ids.push_back(b);
  }
  std::vector<std::size_t> order(ids.size());
  for (std::size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::sort(order.begin(), order.end(),
            [&](std::size_t a, std::size_t b) { return coords[a] < coords[b]; });
  std::vector<unsigned char> out(kHeaderBytes + ids.size() * kBlockBytes + 4, 0);
  std::memcpy(out.data(), kMagic, 8);
  put_bytes<std::uint32_t>(out, 8, kVersion);
  put_bytes<std::uint32_t>(out, 12, kHeaderBytes);
  put_bytes<std::uint32_t>(out, 16, c.storage == OccupancyStorage::kDense ? 0 : 1);
  put_bytes<std::uint32_t>(out, 20, 0);
  const OccupancySensorModel& m = c.model;
  const double d[9] = {c.voxel_size, c.origin[0], c.origin[1], c.origin[2],         m.prob_hit,
                       m.prob_miss,  m.clamp_min, m.clamp_max, m.occupied_threshold};
  for (int i = 0; i < 9; ++i) put_bytes<double>(out, 24 + 8 * i, d[i]);
  for (int a = 0; a < 3; ++a) put_bytes<std::int32_t>(out, 96 + 4 * a, c.dense_dims[a]);
  put_bytes<std::uint64_t>(out, 112, ids.size());
  std::size_t at = kHeaderBytes;
  for (const std::size_t i : order) {
    for (int a = 0; a < 3; ++a) put_bytes<std::int32_t>(out, at + 4 * a, coords[i][a]);
    at += 16;
    std::memcpy(out.data() + at, &s.log_odds[static_cast<std::size_t>(ids[i]) * kBlockVoxels],
                kBlockVoxels * sizeof(float));
    at += kBlockVoxels * sizeof(float);
  }
  put_bytes<std::uint32_t>(out, at, detail::crc32(out.data(), at));
  return out;
}

[[noreturn]] void parse_fail(const std::string& msg) {
  fail(ErrorCode::kParseError, "occupancy map file: " + msg);
}

// The whole load, with the map made by make(config): the public load makes it on the caller's
// device, the tests' emulated load on the emulated CUDA store.
template <typename Make>
OccupancyMap load_bytes(const void* data, std::size_t size, std::uint64_t cap, Make make) {
  if (data == nullptr && size > 0) fail(ErrorCode::kNullPointer, "load_from_memory: data is null");
  const unsigned char* b = static_cast<const unsigned char*>(data);
  if (size < kHeaderBytes + 4) parse_fail("too short (" + str(size) + " bytes) to hold a header");
  if (std::memcmp(b, kMagic, 8) != 0) parse_fail("not a pilekit occupancy map file (bad magic)");
  const std::uint32_t version = get_bytes<std::uint32_t>(b, 8);
  if (version != kVersion) parse_fail("unsupported version " + str(version));
  if (get_bytes<std::uint32_t>(b, 12) != kHeaderBytes) parse_fail("bad header size");
  if (detail::crc32(b, size - 4) != get_bytes<std::uint32_t>(b, size - 4))
    parse_fail("checksum mismatch (corrupt or truncated)");
  const std::uint32_t storage = get_bytes<std::uint32_t>(b, 16);
  if (storage > 1 || get_bytes<std::uint32_t>(b, 20) != 0) parse_fail("bad storage or flags");
  OccupancyMapConfig c;
  c.storage = storage == 0 ? OccupancyStorage::kDense : OccupancyStorage::kBlockSparse;
  c.voxel_size = get_bytes<double>(b, 24);
  for (int a = 0; a < 3; ++a) c.origin[a] = get_bytes<double>(b, 32 + 8 * a);
  c.model.prob_hit = get_bytes<double>(b, 56);
  c.model.prob_miss = get_bytes<double>(b, 64);
  c.model.clamp_min = get_bytes<double>(b, 72);
  c.model.clamp_max = get_bytes<double>(b, 80);
  c.model.occupied_threshold = get_bytes<double>(b, 88);
  for (int a = 0; a < 3; ++a) c.dense_dims[a] = get_bytes<std::int32_t>(b, 96 + 4 * a);
  const std::uint64_t nblocks = get_bytes<std::uint64_t>(b, 112);
  for (std::size_t i = 108; i < 112; ++i)
    if (b[i] != 0) parse_fail("non-zero header padding");
  for (std::size_t i = 120; i < kHeaderBytes; ++i)
    if (b[i] != 0) parse_fail("non-zero header padding");
  // The header's own fields (the cap is the caller's, checked below).
  c.memory_cap_bytes = std::numeric_limits<std::uint64_t>::max();
  try {
    detail::check_occupancy_config(c);
  } catch (const Error& e) {
    parse_fail("inconsistent header: " + e.message());
  }
  if (c.storage == OccupancyStorage::kBlockSparse && cap < kOccMinSparseCapBytes)
    fail(ErrorCode::kInvalidArgument, "load: memory_cap_bytes = " + str(cap) +
                                          " holds no block of a block-sparse map (it needs at "
                                          "least " +
                                          str(kOccMinSparseCapBytes) + " bytes)");
  c.memory_cap_bytes = cap;
  const std::size_t payload = size - 4 - kHeaderBytes;
  if (payload % kBlockBytes != 0 || payload / kBlockBytes != nblocks)
    parse_fail("payload size does not match the block count " + str(nblocks));
  const std::size_t n = static_cast<std::size_t>(nblocks);
  // Block coordinates: strictly increasing, inside the dense box or the key range.
  // (in 64 bits: a sparse map's dense_dims are not checked and may be near INT_MAX)
  const std::int64_t e = kernels::kOccBlockEdge;
  const std::int64_t box[3] = {(c.dense_dims[0] + e - 1) / e, (c.dense_dims[1] + e - 1) / e,
                               (c.dense_dims[2] + e - 1) / e};
  std::vector<std::int32_t> coords =
      detail::out_of_memory_as_error("load", [&] { return std::vector<std::int32_t>(3 * n); });
  for (std::size_t i = 0; i < n; ++i) {
    const std::size_t at = kHeaderBytes + i * kBlockBytes;
    for (int a = 0; a < 3; ++a) {
      const std::int32_t v = get_bytes<std::int32_t>(b, at + 4 * a);
      const bool inside = c.storage == OccupancyStorage::kDense
                              ? v >= 0 && v < box[a]
                              : v >= -kBlockLimit && v < kBlockLimit;
      if (!inside)
        parse_fail("block " + str(i) + " lies outside the " +
                   (c.storage == OccupancyStorage::kDense ? "dense box" : "key range"));
      coords[3 * i + a] = v;
    }
    if (get_bytes<std::uint32_t>(b, at + 12) != 0) parse_fail("non-zero block padding");
    if (i > 0 && !std::lexicographical_compare(coords.begin() + 3 * (i - 1), coords.begin() + 3 * i,
                                               coords.begin() + 3 * i, coords.begin() + 3 * i + 3))
      parse_fail("blocks are not in strictly increasing (bx, by, bz) order");
  }
  OccupancyMap map = make(c);  // dense: the box within the cap (kResourceLimit otherwise)
  OccupancyMap::Impl& impl = map.impl();
  cpu::OccupancyStore& s = impl.store;
  if (!s.dense) {
    if (nblocks > s.cap_blocks)
      fail(ErrorCode::kResourceLimit, "load: the map in the file has " + str(nblocks) +
                                          " blocks, more than memory_cap_bytes = " + str(cap) +
                                          " allows (" + str(s.cap_blocks) + ")");
    cpu::occupancy_allocate_blocks(s, coords);
  }
  const float lmin = s.model.lmin, lmax = s.model.lmax;
  const float unknown = std::numeric_limits<float>::quiet_NaN();
  for (std::size_t i = 0; i < n; ++i) {
    const std::int64_t id = s.block_index(coords[3 * i], coords[3 * i + 1], coords[3 * i + 2]);
    float* dst = &s.log_odds[static_cast<std::size_t>(id) * kBlockVoxels];
    std::memcpy(dst, b + kHeaderBytes + i * kBlockBytes + 16, kBlockVoxels * sizeof(float));
    for (std::size_t l = 0; l < kBlockVoxels; ++l) {
      if (std::isnan(dst[l]))
        dst[l] = unknown;  // one NaN for unknown, whatever bits the file had
      else if (!(dst[l] >= lmin && dst[l] <= lmax))
        parse_fail("log-odds " + str(dst[l]) + " in block " + str(i) +
                   " outside the sensor model's clamps");
    }
  }
#ifdef PILEKIT_HAS_CUDA
  if (impl.gpu) {
    impl.gpu->upload(s.log_odds.data());
    impl.mirror_stale.store(false);
  }
#endif
  return map;
}

}  // namespace

namespace detail {

std::vector<unsigned char> occupancy_file_bytes(const OccupancyMap& m) {
  return serialize(m.impl().cfg, m.impl().host());
}

}  // namespace detail

void OccupancyMap::save(const std::string& path) const {
  if (path.empty()) fail(ErrorCode::kInvalidArgument, "save: path is empty");
  const std::vector<unsigned char> bytes =
      detail::out_of_memory_as_error("OccupancyMap::save (nothing was written)",
                                     [&] { return detail::occupancy_file_bytes(*this); });
  detail::write_file_atomically(path, bytes.data(), bytes.size(), "OccupancyMap::save");
}

OccupancyMap OccupancyMap::load(const std::string& path, Device device, std::uint64_t cap) {
  const std::vector<unsigned char> bytes = detail::read_whole_file(
      path, detail::occupancy_file_bound(cap), cap, "OccupancyMap::load", "occupancy map file");
  return load_from_memory(bytes.data(), bytes.size(), device, cap);
}

OccupancyMap OccupancyMap::load_from_memory(const void* data, std::size_t size, Device device,
                                            std::uint64_t cap) {
  return load_bytes(data, size, cap,
                    [&](const OccupancyMapConfig& c) { return OccupancyMap(c, device); });
}

namespace detail {

OccupancyMap occupancy_load_cuda_emulated(const void* data, std::size_t size) {
  return load_bytes(data, size, std::uint64_t{2} << 30,
                    [](const OccupancyMapConfig& c) { return occupancy_map_cuda_emulated(c); });
}

}  // namespace detail

}  // namespace pilekit
