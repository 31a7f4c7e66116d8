#include "api/src/file_io.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cstring>
#include <fstream>

#include "api/src/validate.hpp"

namespace pilekit {
namespace detail {

void write_file_atomically(const std::string& path, const void* data, std::size_t size,
                           const std::string& who) {
  static std::atomic<unsigned> serial{0};
  const std::size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "." : path.substr(0, slash + 1);
  // <path>.tmp.<pid>.<n>, with the file name cut to 200 bytes first: a valid name near NAME_MAX
  // (255) made the temporary's too long (found by a review)
  const std::size_t base_begin = slash == std::string::npos ? 0 : slash + 1;
  const std::string stem = path.size() - base_begin > 200 ? path.substr(0, base_begin + 200) : path;
  std::string tmp;
  int fd = -1;
  for (int attempt = 0; fd < 0; ++attempt) {
    tmp = stem + ".tmp." + std::to_string(::getpid()) + "." + std::to_string(serial++);
    fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0644);
    if (fd < 0 && (errno != EEXIST || attempt >= 100))
      fail(ErrorCode::kIoError, who + ": cannot create " + tmp + ": " + std::strerror(errno));
  }
  const unsigned char* bytes = static_cast<const unsigned char*>(data);
  std::size_t done = 0;
  while (done < size) {
    const ssize_t w = ::write(fd, bytes + done, size - done);
    if (w < 0) {
      if (errno == EINTR) continue;
      const std::string err = std::strerror(errno);
      ::close(fd);
      ::unlink(tmp.c_str());
      fail(ErrorCode::kIoError, who + ": writing " + tmp + " failed: " + err);
    }
    done += static_cast<std::size_t>(w);
  }
  const bool synced = ::fsync(fd) == 0;
  const std::string sync_err = synced ? "" : std::strerror(errno);
  const bool closed = ::close(fd) == 0;  // (closed whether or not the sync worked)
  if (!synced || !closed) {
    const std::string err = synced ? std::strerror(errno) : sync_err;
    ::unlink(tmp.c_str());
    fail(ErrorCode::kIoError, who + ": flushing " + tmp + " failed: " + err);
  }
  if (::rename(tmp.c_str(), path.c_str()) != 0) {
    const std::string err = std::strerror(errno);
    ::unlink(tmp.c_str());
    fail(ErrorCode::kIoError, who + ": renaming " + tmp + " to " + path + " failed: " + err);
  }
  // The rename made durable. An I/O error here is reported (the new file is in place, but a
  // crash may still lose the rename: it was ignored before; found by a review); a folder that
  // cannot be opened or a file system without directory fsync (EINVAL) is not an error.
  const int dfd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd >= 0) {
    const bool dir_synced = ::fsync(dfd) == 0 || errno != EIO;
    ::close(dfd);
    if (!dir_synced)
      fail(ErrorCode::kIoError, who + ": " + path +
                                    " was replaced, but syncing its folder failed (I/O error): "
                                    "a crash now may leave the old file");
  }
}

std::uint64_t regular_file_size(const std::string& path, const std::string& who) {
  struct stat st;
  if (::stat(path.c_str(), &st) != 0)
    fail(ErrorCode::kIoError, who + ": cannot open " + path + ": " + std::strerror(errno));
  if (!S_ISREG(st.st_mode))
    fail(ErrorCode::kIoError, who + ": cannot open " + path + " (not a regular file)");
  return static_cast<std::uint64_t>(st.st_size);
}

bool readable_regular_file(const std::string& path) {
  struct stat st;
  if (::stat(path.c_str(), &st) != 0 || !S_ISREG(st.st_mode)) return false;
  return static_cast<bool>(std::ifstream(path));
}

std::uint32_t crc32(const unsigned char* p, std::size_t n, std::uint32_t previous) {
  static const std::vector<std::uint32_t> table = [] {
    std::vector<std::uint32_t> t(256);
    for (std::uint32_t i = 0; i < 256; ++i) {
      std::uint32_t c = i;
      for (int k = 0; k < 8; ++k) c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
      t[i] = c;
    }
    return t;
  }();
  std::uint32_t c = previous ^ 0xFFFFFFFFu;
  for (std::size_t i = 0; i < n; ++i) c = table[(c ^ p[i]) & 0xFF] ^ (c >> 8);
  return c ^ 0xFFFFFFFFu;
}

ReadableFile::ReadableFile(const std::string& path, const std::string& who)
    : path_(path), who_(who) {
  // Refused before opening when the path is not a regular file (opening a device node or a FIFO
  // can have effects of its own); the opened file's fstat below is what counts, though.
  regular_file_size(path, who);
  fd_ = ::open(path.c_str(), O_RDONLY | O_NONBLOCK | O_CLOEXEC);
  if (fd_ < 0)
    fail(ErrorCode::kIoError, who + ": cannot open " + path + ": " + std::strerror(errno));
  struct stat st;
  if (::fstat(fd_, &st) != 0 || !S_ISREG(st.st_mode)) {
    ::close(fd_);
    fd_ = -1;
    fail(ErrorCode::kIoError, who + ": cannot open " + path + " (not a regular file)");
  }
  size_ = static_cast<std::uint64_t>(st.st_size);
}

ReadableFile::~ReadableFile() {
  if (fd_ >= 0) ::close(fd_);
}

void ReadableFile::read(void* p, std::size_t n) {
  unsigned char* out = static_cast<unsigned char*>(p);
  std::size_t done = 0;
  while (done < n) {
    const ssize_t r = ::read(fd_, out + done, n - done);
    if (r < 0 && errno == EINTR) continue;
    if (r < 0)
      fail(ErrorCode::kIoError, who_ + ": reading " + path_ + " failed: " + std::strerror(errno));
    if (r == 0)
      fail(ErrorCode::kIoError, who_ + ": reading " + path_ + " failed: the file ended early");
    done += static_cast<std::size_t>(r);
  }
}

std::vector<unsigned char> read_whole_file(const std::string& path, std::uint64_t most,
                                           std::uint64_t cap, const std::string& who,
                                           const std::string& what) {
  ReadableFile f(path, who);
  const std::uint64_t size = f.size();
  if (size > most)
    fail(ErrorCode::kResourceLimit,
         who + ": " + what + " " + path + " has " + std::to_string(size) +
             " bytes: more than anything within memory_cap_bytes = " + std::to_string(cap) +
             " can need");
  std::vector<unsigned char> bytes;
  try {
    bytes.resize(static_cast<std::size_t>(size));
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory,
         who + ": no memory to read the " + std::to_string(size) + "-byte file " + path);
  }
  f.read(bytes.data(), bytes.size());
  return bytes;
}

}  // namespace detail
}  // namespace pilekit
