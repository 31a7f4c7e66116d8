#pragma once
// Files the library writes and reads whole: one way to replace a file without ever leaving it
// half written, and one check that a path to read is a regular file.

#include <cstddef>
#include <cstdint>
#include <string>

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

}  // namespace detail
}  // namespace pilekit
