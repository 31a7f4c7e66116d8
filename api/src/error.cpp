#include "pilekit/error.hpp"

namespace pilekit {

const char* to_string(ErrorCode code) noexcept {
  switch (code) {
    case ErrorCode::kInvalidArgument:
      return "InvalidArgument";
    case ErrorCode::kNullPointer:
      return "NullPointer";
    case ErrorCode::kBadStride:
      return "BadStride";
    case ErrorCode::kShapeMismatch:
      return "ShapeMismatch";
    case ErrorCode::kDeviceUnavailable:
      return "DeviceUnavailable";
    case ErrorCode::kDeviceMismatch:
      return "DeviceMismatch";
    case ErrorCode::kUnsupported:
      return "Unsupported";
    case ErrorCode::kResourceLimit:
      return "ResourceLimit";
    case ErrorCode::kOutOfMemory:
      return "OutOfMemory";
    case ErrorCode::kBackendError:
      return "BackendError";
    case ErrorCode::kIoError:
      return "IoError";
    case ErrorCode::kParseError:
      return "ParseError";
  }
  return "Unknown";
}

Error::Error(ErrorCode code, const std::string& message)
    : std::runtime_error(std::string("pilekit: ") + to_string(code) + ": " + message),
      code_(code),
      message_(message) {}

}  // namespace pilekit
