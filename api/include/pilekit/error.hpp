#pragma once
/// @file error.hpp
/// The one exception type of pilekit. Every public operation validates all its arguments before it
/// changes any state, and reports bad input as a pilekit::Error whose message names the argument.

#include <stdexcept>
#include <string>

namespace pilekit {

/// What went wrong, for callers that branch on the kind of failure.
enum class ErrorCode {
  kInvalidArgument = 1,  ///< a value out of its allowed range (non-finite, <= 0, not rigid, ...)
  kNullPointer,          ///< a view with a null data pointer where data is required
  kBadStride,            ///< a view whose strides are invalid or overlap
  kShapeMismatch,        ///< arrays that must agree in shape do not
  kDeviceUnavailable,    ///< the requested device does not exist on this machine
  kDeviceMismatch,       ///< arguments live on different devices
  kUnsupported,          ///< this build has no backend for the operation on that device
  kResourceLimit,  ///< a request larger than the documented limits (refused before allocating)
  kOutOfMemory,    ///< an allocation failed
  kBackendError,   ///< a CUDA or solver call failed
  kIoError,        ///< a file could not be read or written
  kParseError,     ///< a file's contents are malformed
};

/// Short stable name of an error code, e.g. "InvalidArgument".
const char* to_string(ErrorCode code) noexcept;

/// Exception thrown by every pilekit operation on failure.
class Error : public std::runtime_error {
 public:
  Error(ErrorCode code, const std::string& message);
  /// The kind of failure.
  ErrorCode code() const noexcept { return code_; }
  /// The message without the "pilekit: <code>: " prefix what() carries (to wrap an error in
  /// another with more context without repeating the prefix).
  const std::string& message() const noexcept { return message_; }

 private:
  ErrorCode code_;
  std::string message_;
};

}  // namespace pilekit
