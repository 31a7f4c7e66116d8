#pragma once
// The scalar lane primitives of the lane-generic kernels (kernels/*_lanes.inc): a lane is a float
// and a lane mask a bool. The CPU backend defines the same names over Highway vectors and masks
// (backends/cpu/hwy_lanes.inc) inside each Highway target namespace before it includes an .inc,
// so one text of the math compiles to scalar code (CUDA, the scalar reference) and to vectors.
// NaN: lane_min / lane_max return the second operand when the first is NaN (fminf semantics,
// and x86 min/max return their second operand when either is NaN); callers keep the second
// operand finite.
#include <cmath>

#include "kernels/pk_hd.hpp"

namespace pilekit {
namespace kernels {

PK_HD float lane_min(float a, float b) { return fminf(a, b); }
PK_HD float lane_max(float a, float b) { return fmaxf(a, b); }
PK_HD float lane_floor(float a) { return floorf(a); }
PK_HD float lane_ceil(float a) { return ceilf(a); }
PK_HD float lane_sqrt(float a) { return sqrtf(a); }
PK_HD bool lane_and(bool a, bool b) { return a && b; }
/// !a && b (Highway's AndNot order).
PK_HD bool lane_andnot(bool a, bool b) { return !a && b; }
PK_HD float lane_select(bool m, float a, float b) { return m ? a : b; }
PK_HD double lane_min(double a, double b) { return fmin(a, b); }
PK_HD double lane_max(double a, double b) { return fmax(a, b); }
PK_HD double lane_sqrt(double a) { return sqrt(a); }
PK_HD double lane_select(bool m, double a, double b) { return m ? a : b; }

}  // namespace kernels
}  // namespace pilekit
