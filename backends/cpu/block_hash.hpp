#pragma once
// Generic block-sparse index for voxel volumes (TSDF, occupancy): an open-addressing hash from a
// 64-bit packed block coordinate to a dense block id, plus a chunked pool of fixed-size blocks.
// Inserting is single-threaded; find() is read-only and safe from many threads at once.
#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

namespace pilekit {
namespace cpu {

/// Hash from a non-zero-sentinel 64-bit key to an int32 id. Keys equal to kEmpty are not allowed
/// (packed block keys never are: see kernels::tsdf_block_key).
class BlockHash {
 public:
  static constexpr std::uint64_t kEmpty = ~std::uint64_t{0};

  /// Id of `key`, or -1.
  std::int32_t find(std::uint64_t key) const {
    if (slots_.empty()) return -1;
    for (std::size_t i = slot(key);; i = (i + 1) & mask_) {
      const Slot& s = slots_[i];
      if (s.key == key) return s.id;
      if (s.key == kEmpty) return -1;
    }
  }
  /// Inserts `key` with `id` (key must be absent).
  void insert(std::uint64_t key, std::int32_t id) {
    if ((size_ + 1) * 2 > slots_.size()) grow();
    place(key, id);
    ++size_;
  }
  std::size_t size() const { return size_; }
  /// Bytes the table holds.
  std::size_t bytes() const { return slots_.size() * sizeof(Slot); }
  void clear() {
    slots_.clear();
    mask_ = 0;
    size_ = 0;
  }
  /// Makes room for `n` keys in total without further rehashing.
  void reserve(std::size_t n) {
    while (n * 2 > slots_.size()) grow();
  }

 private:
  struct Slot {
    std::uint64_t key;
    std::int32_t id;
  };
  static std::size_t slot(std::uint64_t key, std::size_t mask) {
    std::uint64_t h = key * 0x9E3779B97F4A7C15ull;
    h ^= h >> 29;
    return static_cast<std::size_t>(h) & mask;
  }
  std::size_t slot(std::uint64_t key) const { return slot(key, mask_); }
  static void place(std::vector<Slot>& slots, std::size_t mask, std::uint64_t key,
                    std::int32_t id) {
    std::size_t i = slot(key, mask);
    while (slots[i].key != kEmpty) i = (i + 1) & mask;
    slots[i] = Slot{key, id};
  }
  void place(std::uint64_t key, std::int32_t id) { place(slots_, mask_, key, id); }
  // The doubled table is built aside and swapped in: a failed allocation leaves this one as it
  // was (strong guarantee).
  void grow() {
    const std::size_t n = slots_.empty() ? 1024 : slots_.size() * 2;
    std::vector<Slot> fresh(n, Slot{kEmpty, -1});
    for (const Slot& s : slots_)
      if (s.key != kEmpty) place(fresh, n - 1, s.key, s.id);
    slots_.swap(fresh);
    mask_ = n - 1;
  }
  std::vector<Slot> slots_;
  std::size_t mask_ = 0;
  std::size_t size_ = 0;
};

/// Fixed-size blocks of T (block_elems each) in chunks of chunk_blocks blocks, zero-initialised;
/// pointers stay valid while blocks are added.
template <typename T>
class BlockPool {
 public:
  BlockPool() = default;
  BlockPool(std::size_t block_elems, std::size_t chunk_blocks)
      : block_elems_(block_elems), chunk_blocks_(chunk_blocks) {}
  /// Grows to `n` blocks (new ones zero). A failed allocation frees the chunks this call added
  /// and leaves the pool as it was (strong guarantee).
  void resize(std::size_t n) {
    const std::size_t before = chunks_.size();
    try {
      while (chunks_.size() * chunk_blocks_ < n) {
        std::unique_ptr<T[]> c(new T[block_elems_ * chunk_blocks_]());
        chunks_.push_back(std::move(c));  // on failure c still owns the chunk
      }
    } catch (...) {
      chunks_.resize(before);
      throw;
    }
    blocks_ = n;
  }
  /// Back to `n` blocks held in `chunks` chunks (a previous size and chunk count of this pool:
  /// undoes resize calls made since).
  void shrink_to(std::size_t n, std::size_t chunks) {
    if (chunks < chunks_.size()) chunks_.resize(chunks);
    blocks_ = n;
  }
  std::size_t chunk_count() const { return chunks_.size(); }
  T* block(std::size_t i) {
    return chunks_[i / chunk_blocks_].get() + (i % chunk_blocks_) * block_elems_;
  }
  const T* block(std::size_t i) const {
    return chunks_[i / chunk_blocks_].get() + (i % chunk_blocks_) * block_elems_;
  }
  std::size_t size() const { return blocks_; }
  /// Blocks the allocated chunks can hold.
  std::size_t capacity() const { return chunks_.size() * chunk_blocks_; }
  std::size_t chunk_blocks() const { return chunk_blocks_; }
  void clear() {
    chunks_.clear();
    blocks_ = 0;
  }

 private:
  std::size_t block_elems_ = 0, chunk_blocks_ = 1;
  std::vector<std::unique_ptr<T[]>> chunks_;
  std::size_t blocks_ = 0;
};

}  // namespace cpu
}  // namespace pilekit
