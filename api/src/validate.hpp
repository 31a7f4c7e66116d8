#pragma once
// Argument validation shared by every operation in api/src. Each check throws pilekit::Error
// naming the argument, before any state changes.

#include <cmath>
#include <new>
#include <sstream>
#include <string>

#include "pilekit/camera.hpp"
#include "pilekit/device.hpp"
#include "pilekit/error.hpp"
#include "pilekit/view.hpp"

namespace pilekit {
namespace detail {

/// Largest number of elements one view may address (indices are 32-bit inside kernels).
constexpr std::int64_t kMaxViewElements = (std::int64_t{1} << 31) - 1;

[[noreturn]] inline void fail(ErrorCode code, const std::string& msg) { throw Error(code, msg); }

/// Runs f() and returns its result; std::bad_alloc becomes kOutOfMemory "who: out of memory".
/// For entry points whose whole body is one step that cannot be half done (the others catch
/// around the step they roll back, with a message naming what ran out).
template <typename F>
auto out_of_memory_as_error(const char* who, F&& f) -> decltype(f()) {
  try {
    return f();
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory, std::string(who) + ": out of memory");
  }
}

template <typename T>
std::string str(const T& v) {
  std::ostringstream s;
  s << v;
  return s.str();
}

inline void check_finite(double v, const char* name) {
  if (!std::isfinite(v))
    fail(ErrorCode::kInvalidArgument, std::string(name) + " must be finite, got " + str(v));
}
inline void check_positive(double v, const char* name) {
  if (!(std::isfinite(v) && v > 0))
    fail(ErrorCode::kInvalidArgument, std::string(name) + " must be finite and > 0, got " + str(v));
}

/// Checks a required view: non-null, positive shape, positive non-overlapping row-major strides,
/// size within limits. `name` is the argument's name for the message.
template <typename T, int N>
void check_view(const TensorView<T, N>& v, const std::string& name) {
  if (v.data == nullptr) fail(ErrorCode::kNullPointer, name + " has a null data pointer");
  for (int k = 0; k < N; ++k) {
    if (v.shape[k] <= 0)
      fail(ErrorCode::kInvalidArgument,
           name + " has shape[" + str(k) + "] = " + str(v.shape[k]) + " (must be >= 1)");
    if (v.strides[k] <= 0)
      fail(ErrorCode::kBadStride,
           name + " has strides[" + str(k) + "] = " + str(v.strides[k]) + " (must be >= 1)");
    // (before the overlap test, whose products would overflow beyond these)
    if (v.shape[k] > kMaxViewElements || v.strides[k] > kMaxViewElements)
      fail(ErrorCode::kResourceLimit, name + " is larger than the limit of 2^31-1 elements");
  }
  for (int k = 0; k + 1 < N; ++k) {
    // Row-major without overlap: one step along k must skip the whole extent of the next
    // dimension j > k that is stepped. Dimensions of size 1 are never stepped, so their strides
    // are free (as in is_contiguous()) and the chain of checks passes over them (found by a
    // review; comparing against a size-1 neighbour's free stride let overlapping rows through).
    if (v.shape[k] == 1) continue;
    int j = k + 1;
    while (j < N && v.shape[j] == 1) ++j;
    if (j == N) break;
    if (v.strides[k] < v.shape[j] * v.strides[j])
      fail(ErrorCode::kBadStride, name + " has strides[" + str(k) + "] = " + str(v.strides[k]) +
                                      " smaller than shape[" + str(j) + "] * strides[" + str(j) +
                                      "] = " + str(v.shape[j] * v.strides[j]) + " (rows overlap)");
  }
  std::int64_t extent = 1;
  for (int k = 0; k < N; ++k) {
    extent += (v.shape[k] - 1) * v.strides[k];
    if (extent > kMaxViewElements)
      fail(ErrorCode::kResourceLimit, name + " spans more than the limit of 2^31-1 elements");
  }
}

/// A view labelled `device` (a CUDA device) must point at memory that device can read: its own
/// device memory, managed memory or mapped pinned host memory (kDeviceMismatch otherwise; a
/// host pointer, or memory of another GPU, faulted in the kernels and lost the context for the
/// whole process; found by a review). device.cpp; no-op without the CUDA backend.
void check_device_memory(const void* p, Device device, const std::string& name);

/// Checks that `view` is on `device` (and, on a CUDA device, that its memory is readable there).
template <typename T, int N>
void check_device(const TensorView<T, N>& v, Device device, const std::string& name) {
  if (v.device != device)
    fail(ErrorCode::kDeviceMismatch,
         name + " is on " + v.device.str() + " but the operation runs on " + device.str());
  if (device.is_cuda() && v.data != nullptr) check_device_memory(v.data, device, name);
}

template <typename T, int N>
void check_shape(const TensorView<T, N>& v, std::int64_t rows, std::int64_t cols,
                 const std::string& name) {
  if (v.shape[0] != rows || v.shape[1] != cols)
    fail(ErrorCode::kShapeMismatch, name + " is " + str(v.shape[0]) + " x " + str(v.shape[1]) +
                                        ", expected " + str(rows) + " x " + str(cols));
}

/// Checks that `device` exists now and that this build implements `op` on it.
void check_device_usable(Op op, Device device, const std::string& name);

void check_intrinsics(const CameraIntrinsics& K, const std::string& name);
/// Positions (camera translations, sensor origins) the float kernels take: finite, |x| <= 1e9 m
/// per axis (a double finite as such can be inf as a float, and its square is inf from 1.8e19,
/// which turned rays into NaN; found by a review).
constexpr double kMaxPositionMetres = 1e9;
void check_position(const Eigen::Vector3d& p, const std::string& name);
/// Rigid within 1e-3 and a translation check_position accepts.
void check_rigid(const Transform& T, const std::string& name);

}  // namespace detail
}  // namespace pilekit
