#pragma once
/// @file safetensors.hpp
/// Reading and writing PyTorch state_dicts in the safetensors format: an 8-byte little-endian
/// header length N, N bytes of JSON ({"name": {"dtype", "shape", "data_offsets": [begin, end]}},
/// plus an optional "__metadata__" object of strings), then the tensor bytes (offsets relative to
/// the end of the header). pilekit keeps every tensor as float32 on the host: F32, BF16 and F16
/// storage are converted on load (exactly: every BF16/F16 value is representable in float32).

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace pilekit {

/// A dense row-major float32 host tensor (a shape and its values).
struct Tensor {
  std::vector<std::int64_t> shape;  ///< sizes, outermost first; {} is a scalar (1 value)
  std::vector<float> data;          ///< product(shape) values, row-major

  Tensor() = default;
  /// A zero-filled tensor of the given shape. Both constructors throw kInvalidArgument for a
  /// negative dimension and kResourceLimit for more than 2^31 - 1 elements (before allocating).
  /// Out of memory, this constructor throws std::bad_alloc, as the std::vector it fills does:
  /// the library functions that build Tensors turn that into kOutOfMemory naming themselves.
  explicit Tensor(std::vector<std::int64_t> s);
  /// A tensor of the given shape holding `values` (size must match; throws kShapeMismatch).
  Tensor(std::vector<std::int64_t> s, std::vector<float> values);
  /// Number of elements (product of the shape; INT64_MAX when the product overflows).
  std::int64_t numel() const;
  /// "[a, b, c]".
  std::string shape_str() const;
};

/// Parameter name -> tensor, ordered by name (PyTorch names such as "encoder.0.weight").
using TensorDict = std::map<std::string, Tensor>;

/// Storage element type of a safetensors file.
enum class StorageDtype {
  kF32,   ///< IEEE binary32
  kBF16,  ///< bfloat16 (upper half of binary32); writing rounds to nearest even
  kF16,   ///< IEEE binary16; writing rounds to nearest even, out-of-range values become inf
};

/// Largest JSON header accepted (100 MiB, the limit of the reference implementation).
constexpr std::uint64_t kMaxSafetensorsHeaderBytes = std::uint64_t{100} << 20;
/// Largest tensor rank accepted.
constexpr int kMaxSafetensorsRank = 8;

/// Parses a safetensors image held in memory. Validates everything before returning: header
/// length within the file and within kMaxSafetensorsHeaderBytes, valid JSON, each entry's dtype
/// (F32, BF16 or F16; others are kUnsupported), shape (non-negative, rank <= 8, no overflow),
/// data_offsets (begin <= end, inside the data area, end - begin == numel * element size, no two
/// tensors overlapping), and a Tensor's limits (no dimension and no element count beyond
/// 2^31 - 1: kResourceLimit). Throws pilekit::Error (kParseError, kUnsupported or
/// kResourceLimit) whose message names the offending tensor, and kOutOfMemory.
TensorDict parse_safetensors(const void* bytes, std::size_t size);

/// Reads and parses a safetensors file (kIoError when it cannot be read or is not a regular
/// file; kOutOfMemory).
TensorDict read_safetensors(const std::string& path);

/// Serialises tensors to a safetensors image in `dtype` (names in map order, data packed in the
/// same order, header padded with spaces to a multiple of 8 bytes).
std::vector<std::uint8_t> serialize_safetensors(const TensorDict& tensors,
                                                StorageDtype dtype = StorageDtype::kF32);

/// Writes serialize_safetensors(tensors, dtype) to `path`, through a temporary file renamed over
/// `path` so that an existing file is never left half-written (kIoError on failure).
void write_safetensors(const std::string& path, const TensorDict& tensors,
                       StorageDtype dtype = StorageDtype::kF32);

/// float32 -> bfloat16 bits (round to nearest even; NaN stays NaN).
std::uint16_t float_to_bf16(float v) noexcept;
/// bfloat16 bits -> float32 (exact).
float bf16_to_float(std::uint16_t bits) noexcept;
/// float32 -> IEEE half bits (round to nearest even; overflow to inf; NaN stays NaN).
std::uint16_t float_to_f16(float v) noexcept;
/// IEEE half bits -> float32 (exact, subnormals included).
float f16_to_float(std::uint16_t bits) noexcept;

}  // namespace pilekit
