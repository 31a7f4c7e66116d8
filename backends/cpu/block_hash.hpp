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

/// Hash from a 64-bit key to an int32 id (open addressing, linear probing, power-of-two slot
/// count, at most half full), used by the TSDF and occupancy stores and as a "seen" set. Keys
/// equal to kEmpty are not allowed (packed block keys never are: see kernels::tsdf_block_key
/// and kernels::occ_pack_block). Keys and ids are kept in separate arrays (12 bytes a slot).
class BlockHash {
 public:
  static constexpr std::uint64_t kEmpty = ~std::uint64_t{0};

  /// Id of `key`, or -1.
  std::int32_t find(std::uint64_t key) const {
    if (keys_.empty()) return -1;
    for (std::size_t i = slot(key, mask_);; i = (i + 1) & mask_) {
      const std::uint64_t k = keys_[i];
      if (k == key) return ids_[i];
      if (k == kEmpty) return -1;
    }
  }
  /// Inserts key -> id when `key` is absent; returns whether it was inserted.
  bool insert(std::uint64_t key, std::int32_t id) {
    if ((size_ + 1) * 2 > keys_.size()) grow(keys_.empty() ? 1024 : keys_.size() * 2);
    std::size_t i = slot(key, mask_);
    while (keys_[i] != kEmpty) {
      if (keys_[i] == key) return false;
      i = (i + 1) & mask_;
    }
    keys_[i] = key;
    ids_[i] = id;
    ++size_;
    return true;
  }
  std::size_t size() const { return size_; }
  /// Bytes a table of n slots holds when its arrays are exactly that size.
  static std::size_t bytes_for(std::size_t n) {
    return n * (sizeof(std::uint64_t) + sizeof(std::int32_t));
  }
  /// Bytes the table holds (its arrays' capacity: reset() to fewer slots keeps the memory).
  std::size_t bytes() const {
    return keys_.capacity() * sizeof(std::uint64_t) + ids_.capacity() * sizeof(std::int32_t);
  }
  /// Slot count (a power of two, or 0); reset(n) empties the table at n slots: n a power of two
  /// no larger than slots() (it then reuses the arrays: no allocation), or 0.
  std::size_t slots() const { return keys_.size(); }
  void reset(std::size_t slots) {
    if (slots == 0) return clear();
    keys_.assign(slots, kEmpty);
    ids_.assign(slots, -1);
    mask_ = slots - 1;
    size_ = 0;
  }
  void clear() {
    keys_ = {};
    ids_ = {};
    mask_ = 0;
    size_ = 0;
  }
  /// Makes room for `n` keys in total without further growth (strong guarantee).
  void reserve(std::size_t n) {
    std::size_t cap = keys_.empty() ? 1024 : keys_.size();
    while (n * 2 > cap) cap *= 2;
    if (cap != keys_.size()) grow(cap);
  }

 private:
  static std::size_t slot(std::uint64_t key, std::size_t mask) {
    std::uint64_t h = key ^ (key >> 31);
    h *= 0x9E3779B97F4A7C15ull;
    h ^= h >> 29;
    return static_cast<std::size_t>(h) & mask;
  }
  // The larger table is built aside and swapped in: a failed allocation leaves this one as it
  // was (strong guarantee).
  void grow(std::size_t cap) {
    std::vector<std::uint64_t> nk(cap, kEmpty);
    std::vector<std::int32_t> ni(cap, -1);
    const std::size_t m = cap - 1;
    for (std::size_t i = 0; i < keys_.size(); ++i) {
      if (keys_[i] == kEmpty) continue;
      std::size_t h = slot(keys_[i], m);
      while (nk[h] != kEmpty) h = (h + 1) & m;
      nk[h] = keys_[i];
      ni[h] = ids_[i];
    }
    keys_.swap(nk);
    ids_.swap(ni);
    mask_ = m;
  }
  std::vector<std::uint64_t> keys_;
  std::vector<std::int32_t> ids_;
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
      shrink_to(blocks_, before);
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
