// TsdfVolume save/load. File layout (little-endian), version 1:
//   magic "PKTSDF\r\n" (8 bytes), u32 version, u32 header bytes (from the start, = 128),
//   u32 storage, u32 sdf_mode, u32 flags (1 colour, 2 labels), u32 num_labels,
//   f64 voxel_size, truncation, max_weight, origin[3], min_depth, max_depth,
//   i32 dims[3], u32 block_stride (0 in files written before it existed: read as 1),
//   u64 block count, zero padding to 128 bytes;
//   per block with any weight > 0 (sorted by key): u64 key, 512 x (f32 tsdf, f32 weight),
//   [512 x 3 f32 colour], [512 x (u16 label, u16 confidence)];
//   u32 CRC-32 (IEEE) of every byte before it.
// Writes go through detail::write_file_atomically (api/src/file_io.hpp): <path>.tmp.<pid>.<n>
// (created with O_EXCL, one per save) in the same directory, fsync, rename, fsync of the
// directory.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#include "api/src/file_io.hpp"
#include "api/src/tsdf_impl.hpp"
#include "api/src/validate.hpp"

namespace pilekit {

using detail::fail;
using detail::str;

namespace {

constexpr char kMagic[8] = {'P', 'K', 'T', 'S', 'D', 'F', '\r', '\n'};
constexpr std::uint32_t kVersion = 1;
constexpr std::size_t kHeaderBytes = 128;

using detail::crc32;
using detail::get_bytes;
using detail::put_bytes;

std::size_t block_bytes(const TsdfConfig& c) {
  return 8 + kernels::kTsdfBlockVoxels * TsdfVolume::bytes_per_voxel(c);
}

std::vector<unsigned char> serialize(const TsdfVolume::Impl& v) {
  const cpu::TsdfStore& s = v.host();
  const TsdfConfig& c = v.config;
  std::vector<std::int64_t> ids;
  for (std::int64_t id = 0; id < s.block_count(); ++id) {
    const kernels::TsdfVoxel* t = s.tsdf.block(static_cast<std::size_t>(id));
    if (std::any_of(t, t + kernels::kTsdfBlockVoxels,
                    [](const kernels::TsdfVoxel& x) { return x.weight > 0.0f; }))
      ids.push_back(id);
  }
  std::sort(ids.begin(), ids.end(), [&](std::int64_t a, std::int64_t b) {
    return s.keys[static_cast<std::size_t>(a)] < s.keys[static_cast<std::size_t>(b)];
  });
  const std::size_t bb = block_bytes(c);
  std::vector<unsigned char> out(kHeaderBytes + ids.size() * bb + 4, 0);
  std::memcpy(out.data(), kMagic, 8);
  put_bytes<std::uint32_t>(out, 8, kVersion);
  put_bytes<std::uint32_t>(out, 12, kHeaderBytes);
  put_bytes<std::uint32_t>(out, 16, c.storage == TsdfStorage::kDense ? 0 : 1);
  put_bytes<std::uint32_t>(out, 20, c.sdf_mode == SdfMode::kAlongRay ? 0 : 1);
  put_bytes<std::uint32_t>(out, 24, (c.with_color ? 1u : 0u) | (c.with_labels ? 2u : 0u));
  put_bytes<std::uint32_t>(out, 28, static_cast<std::uint32_t>(c.num_labels));
  const double d[9] = {c.voxel_size, c.truncation, c.max_weight, c.origin[0],
                       c.origin[1],  c.origin[2],  c.min_depth,  c.max_depth};
  for (int i = 0; i < 8; ++i) put_bytes<double>(out, 32 + 8 * i, d[i]);
  for (int i = 0; i < 3; ++i) put_bytes<std::int32_t>(out, 96 + 4 * i, c.dims[i]);
  put_bytes<std::uint32_t>(out, 108, static_cast<std::uint32_t>(c.block_stride));
  put_bytes<std::uint64_t>(out, 112, ids.size());
  std::size_t at = kHeaderBytes;
  for (std::int64_t id : ids) {
    const std::size_t i = static_cast<std::size_t>(id);
    put_bytes<std::uint64_t>(out, at, s.keys[i]);
    at += 8;
    std::memcpy(out.data() + at, s.tsdf.block(i), 512 * sizeof(kernels::TsdfVoxel));
    at += 512 * sizeof(kernels::TsdfVoxel);
    if (c.with_color) {
      std::memcpy(out.data() + at, s.color.block(i), 512 * sizeof(kernels::TsdfColor));
      at += 512 * sizeof(kernels::TsdfColor);
    }
    if (c.with_labels) {
      std::memcpy(out.data() + at, s.label.block(i), 512 * sizeof(kernels::TsdfLabel));
      at += 512 * sizeof(kernels::TsdfLabel);
    }
  }
  put_bytes<std::uint32_t>(out, at, crc32(out.data(), at));
  return out;
}

[[noreturn]] void parse_fail(const std::string& msg) {
  fail(ErrorCode::kParseError, "TSDF volume file: " + msg);
}

}  // namespace

void TsdfVolume::save(const std::string& path) const {
  detail::check_tsdf_live(impl_.get());
  std::vector<unsigned char> bytes;
  try {
    bytes = serialize(*impl_);
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory, "save: no memory for the file's " + str(memory_bytes()) +
                                      "-byte image; nothing was written");
  }
  detail::write_file_atomically(path, bytes.data(), bytes.size(), "save");
}

TsdfVolume TsdfVolume::load(const std::string& path, Device device, std::size_t cap) {
  // A file too large for any volume within the cap is refused before it is read (it was read
  // whole first; found by a review): a stored block is its voxels as in memory plus an 8-byte
  // key, and holds at least 4,096 bytes of them (tsdf and weight), so a volume within the cap
  // has at most cap (1 + 8 / 4096) bytes of blocks, besides the 128-byte header and the 4-byte
  // checksum.
  const std::uint64_t c64 = static_cast<std::uint64_t>(cap);
  const std::uint64_t most =
      c64 >= (std::uint64_t{1} << 62) ? ~std::uint64_t{0} : 132 + c64 + c64 / 512;
  const std::vector<unsigned char> bytes =
      detail::read_whole_file(path, most, c64, "TsdfVolume::load", "TSDF volume file");
  return load_from_memory(bytes.data(), bytes.size(), device, cap);
}

TsdfVolume TsdfVolume::load_from_memory(const void* data, std::size_t size, Device device,
                                        std::size_t cap) {
  if (data == nullptr && size > 0) fail(ErrorCode::kNullPointer, "load_from_memory: data is null");
  const unsigned char* b = static_cast<const unsigned char*>(data);
  if (size < kHeaderBytes + 4) parse_fail("too short (" + str(size) + " bytes) to hold a header");
  if (std::memcmp(b, kMagic, 8) != 0) parse_fail("not a pilekit TSDF file (bad magic)");
  const std::uint32_t version = get_bytes<std::uint32_t>(b, 8);
  if (version != kVersion) parse_fail("unsupported version " + str(version));
  if (get_bytes<std::uint32_t>(b, 12) != kHeaderBytes) parse_fail("bad header size");
  const std::uint32_t crc_stored = get_bytes<std::uint32_t>(b, size - 4);
  if (crc32(b, size - 4) != crc_stored) parse_fail("checksum mismatch (corrupt or truncated)");
  TsdfConfig c;
  const std::uint32_t storage = get_bytes<std::uint32_t>(b, 16),
                      mode = get_bytes<std::uint32_t>(b, 20),
                      flags = get_bytes<std::uint32_t>(b, 24);
  if (storage > 1 || mode > 1 || flags > 3) parse_fail("bad storage, mode or flags");
  c.storage = storage == 0 ? TsdfStorage::kDense : TsdfStorage::kBlockSparse;
  c.sdf_mode = mode == 0 ? SdfMode::kAlongRay : SdfMode::kAlongZ;
  c.with_color = flags & 1;
  c.with_labels = flags & 2;
  const std::uint32_t nl = get_bytes<std::uint32_t>(b, 28);
  if (nl > 65536) parse_fail("bad num_labels");
  c.num_labels = static_cast<int>(nl);
  c.voxel_size = get_bytes<double>(b, 32);
  c.truncation = get_bytes<double>(b, 40);
  c.max_weight = get_bytes<double>(b, 48);
  for (int i = 0; i < 3; ++i) c.origin[i] = get_bytes<double>(b, 56 + 8 * i);
  c.min_depth = get_bytes<double>(b, 80);
  c.max_depth = get_bytes<double>(b, 88);
  for (int i = 0; i < 3; ++i) c.dims[i] = get_bytes<std::int32_t>(b, 96 + 4 * i);
  const std::uint32_t stride = get_bytes<std::uint32_t>(b, 108);
  if (stride > 16) parse_fail("bad block_stride " + str(stride));
  c.block_stride = stride == 0 ? 1 : static_cast<int>(stride);
  c.memory_cap_bytes = cap;
  c.device = device;
  const std::uint64_t nblocks = get_bytes<std::uint64_t>(b, 112);
  for (std::size_t i = 120; i < kHeaderBytes; ++i)
    if (b[i] != 0) parse_fail("non-zero header padding");
  TsdfConfig checked;
  try {
    checked = detail::check_tsdf_config(c, ErrorCode::kParseError);
  } catch (const Error& e) {
    if (e.code() == ErrorCode::kResourceLimit) throw;  // a dense volume above memory_cap_bytes
    parse_fail("inconsistent header: " + e.message());
  }
  if (c.storage == TsdfStorage::kDense &&
      (checked.dims[0] != c.dims[0] || checked.dims[1] != c.dims[1] ||
       checked.dims[2] != c.dims[2]))
    parse_fail("dense dims are not multiples of 8");
  const std::size_t bb = block_bytes(c);
  const std::size_t payload = size - 4 - kHeaderBytes;
  if (payload % bb != 0 || payload / bb != nblocks)
    parse_fail("payload size does not match the block count " + str(nblocks));
  const std::size_t bpv = bytes_per_voxel(c);
  // (a first bound before anything is allocated; the exact one, with the pools' chunks, below)
  if (c.storage == TsdfStorage::kBlockSparse &&
      static_cast<double>(nblocks) * 512.0 * static_cast<double>(bpv) > static_cast<double>(cap))
    fail(ErrorCode::kResourceLimit, "the volume in the file needs more than memory_cap_bytes");
  if (device.is_cuda() && c.storage != TsdfStorage::kDense)
    fail(ErrorCode::kUnsupported,
         "block-sparse TSDF volumes have no CUDA backend; load it on Device::cpu()");
  detail::check_device_usable(Op::kTsdfIntegrate, device, "device");
  TsdfConfig host_config = checked;
  host_config.device = Device::cpu();
  TsdfVolume vol(host_config);  // dense cap checked here
  Impl& v = *vol.impl_;
  if (!v.store.dense && detail::tsdf_sparse_bytes(v, static_cast<std::size_t>(nblocks)) > cap)
    fail(ErrorCode::kResourceLimit,
         "the volume in the file needs " +
             str(detail::tsdf_sparse_bytes(v, static_cast<std::size_t>(nblocks))) + " bytes (its " +
             str(nblocks) + " blocks in whole pool chunks), more than " +
             "memory_cap_bytes = " + str(cap));
  std::vector<std::uint64_t> keys = detail::out_of_memory_as_error(
      "load", [&] { return std::vector<std::uint64_t>(static_cast<std::size_t>(nblocks)); });
  for (std::size_t i = 0; i < keys.size(); ++i) {
    keys[i] = get_bytes<std::uint64_t>(b, kHeaderBytes + i * bb);
    if (i > 0 && keys[i] <= keys[i - 1]) parse_fail("block keys are not strictly increasing");
    int bc[3];
    kernels::tsdf_key_to_block(keys[i], bc);
    if (kernels::tsdf_block_key(bc[0], bc[1], bc[2]) != keys[i]) parse_fail("bad block key");
    if (v.store.dense && v.store.find(bc[0], bc[1], bc[2]) < 0)
      parse_fail("block outside the dense box");
  }
  try {
    cpu::tsdf_allocate(v.store, keys);
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory, "allocating the loaded TSDF volume failed");
  }
  const float max_w = static_cast<float>(c.max_weight);
  for (std::size_t i = 0; i < keys.size(); ++i) {
    int bc[3];
    kernels::tsdf_key_to_block(keys[i], bc);
    const std::int64_t id = v.store.find(bc[0], bc[1], bc[2]);
    kernels::TsdfBlockRef r = v.store.ref(id);
    std::size_t at = kHeaderBytes + i * bb + 8;
    std::memcpy(r.tsdf, b + at, 512 * sizeof(kernels::TsdfVoxel));
    at += 512 * sizeof(kernels::TsdfVoxel);
    for (int l = 0; l < 512; ++l) {
      const kernels::TsdfVoxel& x = r.tsdf[l];
      if (!(x.tsdf >= -1.0f && x.tsdf <= 1.0f && x.weight >= 0.0f && x.weight <= max_w))
        parse_fail("voxel value out of range");
    }
    if (c.with_color) {
      std::memcpy(r.color, b + at, 512 * sizeof(kernels::TsdfColor));
      at += 512 * sizeof(kernels::TsdfColor);
      for (int l = 0; l < 512; ++l) {
        const kernels::TsdfColor& x = r.color[l];
        if (!(x.r >= 0 && x.r <= 255.5f && x.g >= 0 && x.g <= 255.5f && x.b >= 0 && x.b <= 255.5f))
          parse_fail("colour value out of range");
      }
    }
    if (c.with_labels) {
      std::memcpy(r.label, b + at, 512 * sizeof(kernels::TsdfLabel));
      for (int l = 0; l < 512; ++l)
        if (r.label[l].label >= c.num_labels) parse_fail("label beyond num_labels");
    }
  }
  if (device.is_cpu()) return vol;
#ifdef PILEKIT_HAS_CUDA
  TsdfVolume g(checked);
  const cpu::TsdfStore& h = v.store;
  const bool any = h.block_count() > 0;
  cuda::tsdf_upload(*g.impl_->gpu, any ? h.tsdf.block(0) : nullptr,
                    any && c.with_color ? h.color.block(0) : nullptr,
                    any && c.with_labels ? h.label.block(0) : nullptr);
  return g;
#else
  return vol;
#endif
}

}  // namespace pilekit
