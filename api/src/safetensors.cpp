#include "pilekit/safetensors.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <set>
#include <utility>

#include "api/src/file_io.hpp"
#include "api/src/validate.hpp"

namespace pilekit {

using detail::fail;
using detail::str;

namespace {

std::string shape_text(const std::vector<std::int64_t>& shape) {
  std::string s = "[";
  for (std::size_t i = 0; i < shape.size(); ++i) s += (i ? ", " : "") + str(shape[i]);
  return s + "]";
}

/// Refuses a negative dimension (kInvalidArgument) or more than 2^31 - 1 elements
/// (kResourceLimit), before anything is allocated.
void check_tensor_shape(const std::vector<std::int64_t>& shape) {
  std::int64_t n = 1;
  for (std::int64_t d : shape) {
    if (d < 0)
      fail(ErrorCode::kInvalidArgument,
           "Tensor: shape " + shape_text(shape) + " has a negative dimension");
    if (d != 0 && n > detail::kMaxViewElements / d)
      n = detail::kMaxViewElements + 1;
    else
      n *= d;
  }
  if (n > detail::kMaxViewElements)
    fail(ErrorCode::kResourceLimit,
         "Tensor: shape " + shape_text(shape) + " has more than 2^31 - 1 elements");
}

}  // namespace

Tensor::Tensor(std::vector<std::int64_t> s) : shape(std::move(s)) {
  check_tensor_shape(shape);
  data.assign(static_cast<std::size_t>(numel()), 0.0f);
}

Tensor::Tensor(std::vector<std::int64_t> s, std::vector<float> values)
    : shape(std::move(s)), data(std::move(values)) {
  check_tensor_shape(shape);
  if (static_cast<std::int64_t>(data.size()) != numel())
    fail(ErrorCode::kShapeMismatch, "Tensor: " + str(data.size()) + " values for shape " +
                                        shape_str() + " (" + str(numel()) + " elements)");
}

std::int64_t Tensor::numel() const {
  // Saturates instead of wrapping: a shape whose product overflows (say [2^32, 2^32], which
  // would wrap to 0 and match an empty data vector) then matches no data size. A zero dimension
  // makes the product 0 wherever it stands ([2^40, 2^40, 0] is empty, as check_tensor_shape
  // counts it).
  for (std::int64_t s : shape)
    if (s == 0) return 0;
  std::int64_t n = 1;
  for (std::int64_t s : shape)
    if (__builtin_mul_overflow(n, s, &n)) return std::numeric_limits<std::int64_t>::max();
  return n;
}

std::string Tensor::shape_str() const { return shape_text(shape); }

std::uint16_t float_to_bf16(float v) noexcept {
  std::uint32_t u;
  std::memcpy(&u, &v, 4);
  if (std::isnan(v)) return static_cast<std::uint16_t>((u >> 16) | 0x40);  // keep it a NaN
  u += 0x7FFF + ((u >> 16) & 1);
  return static_cast<std::uint16_t>(u >> 16);
}

float bf16_to_float(std::uint16_t bits) noexcept {
  const std::uint32_t u = static_cast<std::uint32_t>(bits) << 16;
  float v;
  std::memcpy(&v, &u, 4);
  return v;
}

float f16_to_float(std::uint16_t h) noexcept {
  const std::uint32_t sign = static_cast<std::uint32_t>(h & 0x8000) << 16;
  const int exp = (h >> 10) & 0x1F;
  const std::uint32_t mant = h & 0x3FF;
  std::uint32_t u;
  if (exp == 0x1F) {
    u = sign | 0x7F800000u | (mant << 13);
  } else if (exp != 0) {
    u = sign | (static_cast<std::uint32_t>(exp - 15 + 127) << 23) | (mant << 13);
  } else if (mant == 0) {
    u = sign;
  } else {  // subnormal: mant * 2^-24, exact in float32
    const float f = static_cast<float>(mant) * 5.9604644775390625e-8f;
    return sign ? -f : f;
  }
  float v;
  std::memcpy(&v, &u, 4);
  return v;
}

std::uint16_t float_to_f16(float v) noexcept {
  std::uint32_t u;
  std::memcpy(&u, &v, 4);
  const std::uint16_t sign = static_cast<std::uint16_t>((u >> 16) & 0x8000);
  const std::uint32_t a = u & 0x7FFFFFFFu;
  if (a > 0x7F800000u) return sign | 0x7E00;   // NaN
  if (a >= 0x477FF000u) return sign | 0x7C00;  // rounds to >= 65520: inf
  if (a < 0x38800000u) {                       // below the smallest normal half (2^-14)
    // Subnormal half: value / 2^-24 (exact), rounded to nearest even in integer arithmetic:
    // std::nearbyint followed the caller's rounding mode (found by a review). The truncation and
    // m - i are exact.
    const float m = std::fabs(v) * 16777216.0f;
    std::uint32_t i = static_cast<std::uint32_t>(m);
    const float frac = m - static_cast<float>(i);
    if (frac > 0.5f || (frac == 0.5f && (i & 1u))) ++i;
    return sign | static_cast<std::uint16_t>(i);
  }
  std::uint32_t r = a - (112u << 23);  // rebias exponent 127 -> 15
  r += 0xFFF + ((r >> 13) & 1);
  return sign | static_cast<std::uint16_t>(r >> 13);
}

namespace {

int element_size(StorageDtype d) { return d == StorageDtype::kF32 ? 4 : 2; }

const char* dtype_name(StorageDtype d) {
  return d == StorageDtype::kF32 ? "F32" : d == StorageDtype::kBF16 ? "BF16" : "F16";
}

std::uint64_t read_u64_le(const std::uint8_t* p) {
  std::uint64_t v = 0;
  for (int i = 7; i >= 0; --i) v = (v << 8) | p[i];
  return v;
}

struct Entry {
  std::string name;
  StorageDtype dtype;
  std::vector<std::int64_t> shape;
  std::uint64_t begin, end;
};

}  // namespace

namespace {

TensorDict parse(const void* bytes, std::size_t size) {
  const auto* p = static_cast<const std::uint8_t*>(bytes);
  if (p == nullptr && size != 0) fail(ErrorCode::kNullPointer, "safetensors: null data pointer");
  if (size < 8)
    fail(ErrorCode::kParseError,
         "safetensors: file is " + str(size) + " bytes, shorter than the 8-byte header length");
  const std::uint64_t n = read_u64_le(p);
  if (n > kMaxSafetensorsHeaderBytes)
    fail(ErrorCode::kResourceLimit, "safetensors: header length " + str(n) +
                                        " exceeds the limit of " + str(kMaxSafetensorsHeaderBytes) +
                                        " bytes");
  if (n > size - 8)
    fail(ErrorCode::kParseError, "safetensors: header length " + str(n) +
                                     " points past the end of the file (" + str(size - 8) +
                                     " bytes after the length)");
  const char* hb = reinterpret_cast<const char*>(p + 8);
  // Duplicate names: JSON objects keep the last of equal keys, so a second "w" would replace the
  // first unchecked (found by a review); the parse callback sees every top-level key.
  // The same holds for an entry's own fields ("data_offsets" twice: the last won; found by a
  // review) and __metadata__'s keys: `fields` holds the keys of the entry being parsed.
  std::set<std::string> names, fields;
  std::string current, duplicate, duplicate_field;
  const nlohmann::json::parser_callback_t on_key = [&](int depth, nlohmann::json::parse_event_t ev,
                                                       nlohmann::json& parsed) {
    if (ev != nlohmann::json::parse_event_t::key || !parsed.is_string() || !duplicate.empty() ||
        !duplicate_field.empty())
      return true;
    if (depth == 1) {
      current = parsed.get<std::string>();
      fields.clear();
      if (!names.insert(current).second) duplicate = current;
    } else if (depth == 2 && !current.empty() && !fields.insert(parsed.get<std::string>()).second) {
      duplicate_field = parsed.get<std::string>();
    }
    return true;
  };
  nlohmann::json header = nlohmann::json::parse(hb, hb + n, on_key, /*allow_exceptions=*/false);
  if (header.is_discarded())
    fail(ErrorCode::kParseError, "safetensors: the header is not valid JSON");
  if (!duplicate.empty())
    fail(ErrorCode::kParseError, "safetensors: tensor '" + duplicate + "' appears twice");
  if (!duplicate_field.empty())
    fail(ErrorCode::kParseError,
         "safetensors: tensor '" + current + "' has field '" + duplicate_field + "' twice");
  if (!header.is_object())
    fail(ErrorCode::kParseError, "safetensors: the header is not a JSON object");
  const std::uint64_t data_size = size - 8 - n;

  std::vector<Entry> entries;
  for (auto it = header.begin(); it != header.end(); ++it) {
    const std::string& name = it.key();
    const nlohmann::json& e = it.value();
    const std::string who = "safetensors: tensor '" + name + "'";
    if (name == "__metadata__") {
      if (!e.is_object())
        fail(ErrorCode::kParseError, "safetensors: __metadata__ is not an object");
      for (auto m = e.begin(); m != e.end(); ++m)
        if (!m.value().is_string())
          fail(ErrorCode::kParseError,
               "safetensors: __metadata__ value '" + m.key() + "' is not a string");
      continue;
    }
    if (!e.is_object()) fail(ErrorCode::kParseError, who + " is not a JSON object");
    auto d = e.find("dtype");
    auto s = e.find("shape");
    auto o = e.find("data_offsets");
    if (d == e.end() || !d->is_string())
      fail(ErrorCode::kParseError, who + " has no string 'dtype'");
    if (s == e.end() || !s->is_array()) fail(ErrorCode::kParseError, who + " has no 'shape' array");
    if (o == e.end() || !o->is_array() || o->size() != 2)
      fail(ErrorCode::kParseError, who + " has no two-element 'data_offsets'");
    Entry en;
    en.name = name;
    const std::string dt = d->get<std::string>();
    if (dt == "F32")
      en.dtype = StorageDtype::kF32;
    else if (dt == "BF16")
      en.dtype = StorageDtype::kBF16;
    else if (dt == "F16")
      en.dtype = StorageDtype::kF16;
    else
      fail(ErrorCode::kUnsupported,
           who + " has dtype " + dt + " (pilekit reads F32, BF16 and F16 only)");
    if (s->size() > static_cast<std::size_t>(kMaxSafetensorsRank))
      fail(ErrorCode::kResourceLimit,
           who + " has rank " + str(s->size()) + " (at most " + str(kMaxSafetensorsRank) + ")");
    std::uint64_t numel = 1;
    for (const auto& dim : *s) {
      if (!dim.is_number_unsigned())
        fail(ErrorCode::kParseError, who + " has a shape entry that is not a non-negative integer");
      const std::uint64_t v = dim.get<std::uint64_t>();
      // (a Tensor's limits; also for empty tensors, whose other sizes could exceed int64)
      if (v > static_cast<std::uint64_t>(detail::kMaxViewElements))
        fail(ErrorCode::kResourceLimit,
             who + " has a dimension of " + str(v) + " (at most 2^31-1 elements per tensor)");
      if (v > data_size || (v != 0 && numel > data_size / v)) {
        numel = data_size + 1;  // larger than anything the file can hold
        en.shape.push_back(static_cast<std::int64_t>(v));
        continue;
      }
      numel *= v;
      en.shape.push_back(static_cast<std::int64_t>(v));
    }
    for (const auto& off : *o)
      if (!off.is_number_unsigned())
        fail(ErrorCode::kParseError,
             who + " has a data_offsets entry that is not a non-negative integer");
    en.begin = (*o)[0].get<std::uint64_t>();
    en.end = (*o)[1].get<std::uint64_t>();
    if (en.begin > en.end)
      fail(ErrorCode::kParseError,
           who + " has data_offsets [" + str(en.begin) + ", " + str(en.end) + "] with begin > end");
    if (en.end > data_size)
      fail(ErrorCode::kParseError, who + " has data_offsets end " + str(en.end) +
                                       " past the data area of " + str(data_size) +
                                       " bytes (truncated file?)");
    if (numel > data_size || en.end - en.begin != numel * element_size(en.dtype))
      fail(ErrorCode::kParseError, who + " has " + str(en.end - en.begin) +
                                       " data bytes but its shape " + s->dump() + " needs " +
                                       (numel > data_size ? std::string("more than the file holds")
                                                          : str(numel * element_size(en.dtype))) +
                                       " (" + dtype_name(en.dtype) + ")");
    if (numel > static_cast<std::uint64_t>(detail::kMaxViewElements))
      fail(ErrorCode::kResourceLimit,
           who + " has " + str(numel) + " elements (a Tensor holds at most 2^31-1)");
    entries.push_back(std::move(en));
  }
  // No two tensors may share bytes.
  std::vector<const Entry*> by_offset;
  for (const Entry& en : entries) by_offset.push_back(&en);
  std::sort(by_offset.begin(), by_offset.end(), [](const Entry* a, const Entry* b) {
    return a->begin != b->begin ? a->begin < b->begin : a->end < b->end;
  });
  for (std::size_t i = 1; i < by_offset.size(); ++i)
    if (by_offset[i]->begin < by_offset[i - 1]->end)
      fail(ErrorCode::kParseError, "safetensors: tensor '" + by_offset[i]->name +
                                       "' overlaps tensor '" + by_offset[i - 1]->name + "'");

  TensorDict out;
  const std::uint8_t* data = p + 8 + n;
  for (const Entry& en : entries) {
    Tensor t;
    t.shape = en.shape;
    const std::size_t count = static_cast<std::size_t>(t.numel());
    t.data.resize(count);
    const std::uint8_t* src = data + en.begin;
    if (en.dtype == StorageDtype::kF32) {
      for (std::size_t i = 0; i < count; ++i) {
        std::uint32_t u = static_cast<std::uint32_t>(src[4 * i]) |
                          static_cast<std::uint32_t>(src[4 * i + 1]) << 8 |
                          static_cast<std::uint32_t>(src[4 * i + 2]) << 16 |
                          static_cast<std::uint32_t>(src[4 * i + 3]) << 24;
        std::memcpy(&t.data[i], &u, 4);
      }
    } else {
      const bool bf = en.dtype == StorageDtype::kBF16;
      for (std::size_t i = 0; i < count; ++i) {
        const std::uint16_t h = static_cast<std::uint16_t>(src[2 * i] | src[2 * i + 1] << 8);
        t.data[i] = bf ? bf16_to_float(h) : f16_to_float(h);
      }
    }
    out.emplace(en.name, std::move(t));
  }
  return out;
}

}  // namespace

TensorDict parse_safetensors(const void* bytes, std::size_t size) {
  // (the header's DOM and the tensors allocate in proportion to the input)
  return detail::out_of_memory_as_error("parse_safetensors", [&] { return parse(bytes, size); });
}

namespace {

/// Reads the regular file opened as `f` (its size from the open descriptor) and parses it.
TensorDict read_file(const std::string& path, detail::ReadableFile& f) {
  std::vector<std::uint8_t> buf(static_cast<std::size_t>(f.size()));
  f.read(buf.data(), buf.size());
  try {
    return parse_safetensors(buf.data(), buf.size());
  } catch (const Error& e) {
    throw Error(e.code(), e.message() + " (file '" + path + "')");
  }
}

}  // namespace

TensorDict read_safetensors(const std::string& path) {
  detail::ReadableFile f(path, "read_safetensors");
  return detail::out_of_memory_as_error("read_safetensors", [&] { return read_file(path, f); });
}

std::vector<std::uint8_t> serialize_safetensors(const TensorDict& tensors, StorageDtype dtype) {
  // (an unknown dtype was written as F16; found by a review)
  if (dtype != StorageDtype::kF32 && dtype != StorageDtype::kBF16 && dtype != StorageDtype::kF16)
    fail(ErrorCode::kInvalidArgument, "serialize_safetensors: dtype is not a StorageDtype (value " +
                                          str(static_cast<int>(dtype)) + ")");
  return detail::out_of_memory_as_error("serialize_safetensors", [&] {
    nlohmann::json header = nlohmann::json::object();
    std::uint64_t offset = 0;
    const int es = element_size(dtype);
    std::string last_name;
    for (const auto& kv : tensors) {
      const Tensor& t = kv.second;
      if (kv.first == "__metadata__")
        fail(ErrorCode::kInvalidArgument, "serialize_safetensors: '__metadata__' is reserved");
      for (std::int64_t s : t.shape)
        if (s < 0)
          fail(ErrorCode::kInvalidArgument,
               "serialize_safetensors: tensor '" + kv.first + "' has a negative size");
      if (static_cast<std::int64_t>(t.data.size()) != t.numel())
        fail(ErrorCode::kShapeMismatch, "serialize_safetensors: tensor '" + kv.first + "' has " +
                                            str(t.data.size()) + " values for shape " +
                                            t.shape_str());
      const std::uint64_t bytes = static_cast<std::uint64_t>(t.numel()) * es;
      try {  // the header is JSON, whose strings must be UTF-8 (dump() throws otherwise)
        (void)nlohmann::json(kv.first).dump();
      } catch (const nlohmann::json::exception&) {
        fail(ErrorCode::kInvalidArgument,
             "serialize_safetensors: a tensor name is not valid UTF-8 (after '" + last_name + "')");
      }
      last_name = kv.first;
      header[kv.first] = {{"dtype", dtype_name(dtype)},
                          {"shape", t.shape},
                          {"data_offsets", {offset, offset + bytes}}};
      offset += bytes;
    }
    std::string h = header.dump();
    while (h.size() % 8 != 0) h += ' ';
    std::vector<std::uint8_t> out(8 + h.size() + offset);
    const std::uint64_t n = h.size();
    for (int i = 0; i < 8; ++i) out[i] = static_cast<std::uint8_t>(n >> (8 * i));
    std::memcpy(out.data() + 8, h.data(), h.size());
    std::uint8_t* dst = out.data() + 8 + h.size();
    for (const auto& kv : tensors) {
      for (float v : kv.second.data) {
        if (dtype == StorageDtype::kF32) {
          std::uint32_t u;
          std::memcpy(&u, &v, 4);
          for (int i = 0; i < 4; ++i) *dst++ = static_cast<std::uint8_t>(u >> (8 * i));
        } else {
          const std::uint16_t b = dtype == StorageDtype::kBF16 ? float_to_bf16(v) : float_to_f16(v);
          *dst++ = static_cast<std::uint8_t>(b);
          *dst++ = static_cast<std::uint8_t>(b >> 8);
        }
      }
    }
    return out;
  });
}

void write_safetensors(const std::string& path, const TensorDict& tensors, StorageDtype dtype) {
  const std::vector<std::uint8_t> bytes = detail::out_of_memory_as_error(
      "write_safetensors", [&] { return serialize_safetensors(tensors, dtype); });
  detail::write_file_atomically(path, bytes.data(), bytes.size(), "write_safetensors");
}

}  // namespace pilekit
