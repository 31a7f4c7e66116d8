#include "pilekit/camera.hpp"

#include <cmath>
#include <string>

#include "api/src/validate.hpp"

namespace pilekit {

bool is_rigid(const Transform& T, double tol) {
  const Eigen::Matrix4d& M = T.matrix();
  if (!M.allFinite()) return false;
  if (M(3, 0) != 0 || M(3, 1) != 0 || M(3, 2) != 0 || M(3, 3) != 1) return false;
  const Eigen::Matrix3d R = M.topLeftCorner<3, 3>();
  const double err = (R * R.transpose() - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
  return err <= tol && R.determinant() > 0;
}

Transform transform_from_matrix(const Eigen::Matrix4d& M) {
  Transform T;
  T.matrix() = M;
  return T;
}

namespace detail {

void check_intrinsics(const CameraIntrinsics& K, const std::string& name) {
  check_positive(K.fx, (name + ".fx").c_str());
  check_positive(K.fy, (name + ".fy").c_str());
  check_finite(K.cx, (name + ".cx").c_str());
  check_finite(K.cy, (name + ".cy").c_str());
  // The kernels take them in float: bounded so that the float is what was meant (fx = 1e39 was
  // inf there, and every ray went along the optical axis; 1e-40 was 0).
  const double v[4] = {K.fx, K.fy, K.cx, K.cy};
  const char* what[4] = {".fx", ".fy", ".cx", ".cy"};
  for (int i = 0; i < 4; ++i)
    if (!(std::fabs(v[i]) <= 1e9) || (i < 2 && v[i] < 1e-6))
      fail(ErrorCode::kInvalidArgument,
           name + what[i] + " = " + str(v[i]) +
               (i < 2 ? " (focal lengths must be in [1e-6, 1e9] pixels)"
                      : " (principal point coordinates must be within +-1e9 pixels)"));
}

void check_rigid(const Transform& T, const std::string& name) {
  if (!is_rigid(T, 1e-3))
    fail(ErrorCode::kInvalidArgument,
         name +
             " is not a rigid transform within 1e-3 (need finite entries, last row 0 0 0 1, "
             "|R R^T - I| <= 1e-3, det R > 0)");
  check_position(T.translation(), name + "'s translation");
}

void check_position(const Eigen::Vector3d& p, const std::string& name) {
  for (int a = 0; a < 3; ++a) check_finite(p[a], name.c_str());
  if (!(p.cwiseAbs().maxCoeff() <= kMaxPositionMetres))
    fail(ErrorCode::kInvalidArgument,
         name + " is beyond 1e9 m (" + std::to_string(p.cwiseAbs().maxCoeff()) + ")");
}

}  // namespace detail
}  // namespace pilekit
