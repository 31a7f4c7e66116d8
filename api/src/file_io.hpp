#pragma once
// Files the library writes and reads whole: one way to replace a file without ever leaving it
// half written, and one check that a path to read is a regular file.

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

namespace pilekit {
namespace detail {

/// Writes `size` bytes to `path` so that a reader sees the old file or the new one, never a part:
/// a temporary file of this call's own (<path>.tmp.<pid>.<n>, created with O_EXCL, so writers to
/// one path from several threads or processes never write into each other's file, and a user's
/// <path>.tmp is never touched), fsync, rename over `path`, fsync of the directory. Errors are
/// kIoError naming `who` and the file; the temporary file is removed on every failure (a killed
/// process leaves its own behind). The new file has mode 0644 (less the umask): replacing a file
/// does not keep its permissions.
void write_file_atomically(const std::string& path, const void* data, std::size_t size,
                           const std::string& who);

/// The size in bytes of the regular file `path`; kIoError naming `who` for anything else
/// (opening a FIFO would wait for a writer; a directory "opens" and sizes as LLONG_MAX on some
/// file systems).
std::uint64_t regular_file_size(const std::string& path, const std::string& who);

/// True for a readable regular file (a directory opens as an ifstream on Linux, so check).
bool readable_regular_file(const std::string& path);

/// A regular file open for reading, its size taken from the open descriptor (fstat), so that a
/// file renamed over the path by a concurrent write_file_atomically is either the one read, whole,
/// or not opened at all (a stat of the path before opening could see the other file's size).
/// A path that is not a regular file is refused before it is opened (regular_file_size); the
/// opened file is checked again (O_NONBLOCK, so that a FIFO swapped in meanwhile does not wait
/// for a writer).
class ReadableFile {
 public:
  /// kIoError naming `who` and the path: cannot open, or not a regular file.
  ReadableFile(const std::string& path, const std::string& who);
  ~ReadableFile();
  ReadableFile(const ReadableFile&) = delete;
  ReadableFile& operator=(const ReadableFile&) = delete;
  std::uint64_t size() const { return size_; }
  /// The next n bytes into p; kIoError naming the path when a read fails or the file ends first.
  void read(void* p, std::size_t n);

 private:
  int fd_ = -1;
  std::uint64_t size_ = 0;
  std::string path_, who_;
};

/// CRC-32 (IEEE 802.3, reflected, as zlib's crc32) of n bytes: the checksum that ends the
/// library's volume and map files (TsdfVolume, OccupancyMap, InstanceMap). Chains as zlib's:
/// crc32(b, nb, crc32(a, na)) is the CRC-32 of a followed by b.
std::uint32_t crc32(const unsigned char* p, std::size_t n, std::uint32_t previous = 0);

/// A value's bytes into / out of a little-endian byte image (the library's file layouts; the
/// hosts it builds for are little-endian).
template <typename T>
void put_bytes(std::vector<unsigned char>& b, std::size_t at, T v) {
  std::memcpy(b.data() + at, &v, sizeof(T));
}
template <typename T>
T get_bytes(const unsigned char* b, std::size_t at) {
  T v;
  std::memcpy(&v, b + at, sizeof(T));
  return v;
}

/// Reads the whole regular file `path` (a `what`, e.g. "TSDF volume file") for the loader `who`:
/// kIoError when it is not a readable regular file or the read fails; kResourceLimit, before
/// anything is read, when it has more than `most` bytes, the most that an object within the
/// loader's memory cap `cap` can need; kOutOfMemory when its bytes do not fit in memory.
std::vector<unsigned char> read_whole_file(const std::string& path, std::uint64_t most,
                                           std::uint64_t cap, const std::string& who,
                                           const std::string& what);

}  // namespace detail
}  // namespace pilekit
