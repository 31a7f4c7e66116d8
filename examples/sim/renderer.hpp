// Embree ray-cast rendering of the simulated scene from a pinhole camera: depth (z, metres),
// flat-shaded colour and instance labels, as the wrist RGB-D camera would see them.
#pragma once

#include <Eigen/Geometry>
#include <cstdint>
#include <memory>
#include <random>
#include <vector>

#include "examples/sim/mesh.hpp"
#include "pilekit/camera.hpp"

namespace pilekit_sim {

/// One rendered view. Pixels that hit nothing have depth 0 and label 0.
struct RgbdFrame {
  int width = 0, height = 0;
  std::vector<float> depth;     ///< z in the camera frame (m), row-major
  std::vector<uint8_t> rgb;     ///< 3 bytes per pixel
  std::vector<uint16_t> label;  ///< instance label of the mesh hit (as given to add_mesh)
};

/// A set of meshes, each placed by a pose, rendered with Embree (instancing: moving a mesh only
/// re-commits the top-level scene). Not thread-safe for modification; render() runs rows in
/// parallel internally.
class Renderer {
 public:
  Renderer();
  ~Renderer();
  Renderer(const Renderer&) = delete;
  Renderer& operator=(const Renderer&) = delete;

  /// Adds a mesh with its label and colour (RGB in [0, 1]); returns a handle.
  int add_mesh(const TriMesh& mesh, uint16_t label, const Eigen::Vector3f& color,
               const Eigen::Isometry3d& pose = Eigen::Isometry3d::Identity());
  void set_pose(int handle, const Eigen::Isometry3d& pose);
  void set_visible(int handle, bool visible);

  /// Renders a width x height view. `depth_noise` (m, standard deviation, scaled by z^2 as for
  /// structured-light sensors) is drawn from `rng` when positive.
  RgbdFrame render(const pilekit::CameraIntrinsics& K, const Eigen::Isometry3d& T_W_C, int width,
                   int height, double depth_noise = 0.0, std::mt19937* rng = nullptr);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// A camera pose at `eye` looking at `target` with the image's "up" towards `up` (world frame),
/// in the OpenCV convention (z forward, y down).
Eigen::Isometry3d look_at(const Eigen::Vector3d& eye, const Eigen::Vector3d& target,
                          const Eigen::Vector3d& up = Eigen::Vector3d::UnitZ());

}  // namespace pilekit_sim
