#pragma once
/// @file camera.hpp
/// Pinhole intrinsics and rigid transforms named by their frames (T_W_C maps camera-frame points
/// to the world frame: x_W = T_W_C * x_C).

#include <Eigen/Geometry>

namespace pilekit {

/// A rigid transform (rotation + translation), e.g. T_W_C. Stored as a 4x4 isometry.
using Transform = Eigen::Isometry3d;

/// Pinhole camera: u = fx x/z + cx, v = fy y/z + cy; pixel (0, 0) is the centre of the top-left
/// pixel; x right, y down, z forward (OpenCV convention). Focal lengths and centre in pixels:
/// every operation refuses fx, fy outside [1e-6, 1e9] and cx, cy beyond +-1e9 (kInvalidArgument).
struct CameraIntrinsics {
  double fx = 0, fy = 0, cx = 0, cy = 0;

  /// The 7-Scenes / Kinect defaults (fx = fy = 585, cx = 320, cy = 240).
  static CameraIntrinsics kinect_default() { return {585.0, 585.0, 320.0, 240.0}; }
  /// From a 3x3 K matrix.
  static CameraIntrinsics from_matrix(const Eigen::Matrix3d& K) {
    return {K(0, 0), K(1, 1), K(0, 2), K(1, 2)};
  }
};

/// True when T's rotation block R satisfies max|R R^T - I| <= tol, det(R) > 0, and every entry of
/// T is finite. Real poses (e.g. KinectFusion output) are slightly non-orthonormal, hence `tol`.
bool is_rigid(const Transform& T, double tol = 1e-3);

/// A transform from a row-major 4x4 matrix (e.g. a 7-Scenes pose.txt); no re-orthonormalisation.
Transform transform_from_matrix(const Eigen::Matrix4d& M);

}  // namespace pilekit
